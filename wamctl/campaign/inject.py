"""Fault injectors: controller wrappers that misbehave on cue, and a backend tap.

Nothing here changes a production code path. The injectors are ordinary
:class:`~wamctl.controllers.Controller` objects that wrap a healthy controller
and alter its command from tick ``at`` on; :class:`BackendTap` shadows one
backend *instance's* ``read``/``write``/``idle`` to record what the loop did,
so the campaign can check, independently of the loop's own bookkeeping, what
reached the arm before and after a fault.

Injected faults and the limit each one breaks (``robot`` = :mod:`wamctl.robot`):

=====================  =====================================================
:class:`NonFinite`     ``tau_j = NaN`` (a controller bug)
:class:`TorqueBeyond`  ``|tau_j| = factor * TORQUE_LIMIT_j``, factor > 1
:class:`TorqueStep`    ``tau_j += factor * TORQUE_RATE_LIMIT_j * T`` (one tick)
:class:`TorquePush`    ``tau = g(q) + u_k e_j`` with ``u_k`` ramped at a legal
                       rate to ``0.9 TORQUE_LIMIT_j``: the joint accelerates
                       until it breaks its velocity limit
:class:`Stall`         the controller takes ``seconds`` per tick for ``ticks``
                       ticks (an overrun burst on the wall clock)
=====================  =====================================================

Driving a joint through its position limit needs no injector: a
:class:`~wamctl.controllers.JointTracking` along :func:`ramp_through_limit`
does it the way a bad demonstration would.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .. import robot
from ..backend import Backend, JointState, Status
from ..controllers import Controller, TrajectoryReference
from ..dynamics import ArmDynamics


class Injector:
    """Runs ``inner`` and, from tick ``at`` on, alters its command (:meth:`alter`).

    Parameters
    ----------
    inner : Controller
        The healthy controller.
    at : int
        First tick of the fault.

    Attributes
    ----------
    injected_at : int or None
        The tick the fault was first applied in this run.
    """

    def __init__(self, inner: Controller, at: int) -> None:
        if at < 0:
            raise ValueError(f"injection tick must be >= 0, got {at}")
        self.inner = inner
        self.at = int(at)
        self.injected_at: int | None = None

    def reset(self, state: JointState) -> None:
        self.inner.reset(state)
        self.injected_at = None

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        self.inner.update(tick, state, tau_out)
        if tick >= self.at:
            if self.injected_at is None:
                self.injected_at = tick
            self.alter(tick, state, tau_out)

    def alter(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        raise NotImplementedError


class NonFinite(Injector):
    """``tau_j`` becomes ``value`` (NaN by default) from tick ``at`` on."""

    def __init__(self, inner: Controller, at: int, joint: int, value: float = float("nan")) -> None:
        super().__init__(inner, at)
        self.joint, self.value = int(joint), float(value)

    def alter(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        tau_out[self.joint] = self.value


class TorqueBeyond(Injector):
    """``tau_j = factor * TORQUE_LIMIT_j`` from tick ``at`` on (factor > 1 breaks the limit)."""

    def __init__(self, inner: Controller, at: int, joint: int, factor: float = 1.2) -> None:
        super().__init__(inner, at)
        self.joint, self.factor = int(joint), float(factor)

    def alter(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        tau_out[self.joint] = self.factor * robot.TORQUE_LIMIT[self.joint]


class TorqueStep(Injector):
    """A torque step of ``factor`` times the per-tick rate bound on joint ``j``.

    ``tau_j += factor * TORQUE_RATE_LIMIT_j * period`` from tick ``at`` on; with
    factor > 1 the first stepped tick breaks the rate limit, the magnitude
    stays far inside the torque limit for a resting arm.
    """

    def __init__(self, inner: Controller, at: int, joint: int, period: float,
                 factor: float = 2.0) -> None:
        super().__init__(inner, at)
        self.joint = int(joint)
        self.step = float(factor) * robot.TORQUE_RATE_LIMIT[self.joint] * float(period)

    def alter(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        tau_out[self.joint] += self.step


class TorquePush(Injector):
    """Gravity compensation plus a legal torque ramp on joint ``j`` that ends in a
    velocity violation.

    ``u_k = min(fraction * TORQUE_LIMIT_j, (k - at + 1) * rate_fraction * TORQUE_RATE_LIMIT_j * T)``:
    magnitude and rate stay inside their limits, so the first limit the arm
    can break is the joint's velocity (or, started near a stop, its position).
    """

    def __init__(self, inner: Controller, at: int, joint: int, period: float,
                 fraction: float = 0.9, rate_fraction: float = 0.4) -> None:
        super().__init__(inner, at)
        self.joint = int(joint)
        self.peak = float(fraction) * robot.TORQUE_LIMIT[self.joint]
        self.slope = float(rate_fraction) * robot.TORQUE_RATE_LIMIT[self.joint] * float(period)

    def alter(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        tau_out[self.joint] += min(self.peak, (tick - self.at + 1) * self.slope)


class Stall(Injector):
    """The controller takes ``seconds`` per tick for ticks ``at .. at + ticks - 1``.

    Parameters
    ----------
    sleep : callable (float) -> None
        How the time passes (default :func:`time.sleep`; a
        :class:`~wamctl.clock.FakeTime`'s ``advance`` in tests).
    """

    def __init__(self, inner: Controller, at: int, ticks: int, seconds: float,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(inner, at)
        self.ticks, self.seconds, self._sleep = int(ticks), float(seconds), sleep

    def alter(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        if tick < self.at + self.ticks:
            self._sleep(self.seconds)


def ramp_through_limit(q0: np.ndarray, joint: int, speed: float, n_ticks: int,
                       period: float, ramp: float = 0.5) -> TrajectoryReference:
    """A reference that moves joint ``j`` from ``q0`` at ``speed`` [rad/s] (sign = direction).

    It starts at rest and accelerates uniformly for ``ramp`` seconds (the
    feed-forward's torque step when the acceleration ends stays inside the
    rate limit), then keeps going through the stop: the monitor's position
    limit must end the run. Shape (n_ticks, 7).
    """
    t = np.arange(n_ticks) * period
    # C1 start: s(t) = v t^2 / (2 r) for t < r, then v (t - r / 2)
    s = np.where(t < ramp, speed * t ** 2 / (2 * ramp), speed * (t - ramp / 2))
    v = np.where(t < ramp, speed * t / ramp, speed)
    a = np.where(t < ramp, speed / ramp, 0.0)
    q = np.tile(np.asarray(q0, dtype=float), (n_ticks, 1))
    dq = np.zeros_like(q)
    ddq = np.zeros_like(q)
    q[:, joint] += s
    dq[:, joint] = v
    ddq[:, joint] = a
    return TrajectoryReference(q, dq, ddq)


@dataclass
class TapRecord:
    """What one backend instance saw, in call order.

    Attributes
    ----------
    states : list of JointState
        A copy of the state of every read that preceded each write (one per write).
    torques : list of ndarray, shape (7,)
        Every torque handed to ``write``.
    active : list of bool
        Whether the backend was ``ACTIVE`` when each write came in.
    statuses : list of Status
        What each write returned.
    idle_after : list of int
        For every ``idle()`` call: the number of writes before it.
    """

    states: list[JointState] = field(default_factory=list)
    torques: list[np.ndarray] = field(default_factory=list)
    active: list[bool] = field(default_factory=list)
    statuses: list[Status] = field(default_factory=list)
    idle_after: list[int] = field(default_factory=list)
    last_read: JointState | None = None


class BackendTap:
    """Records the loop's traffic with one backend instance (shadows its methods).

    The loop calls ``backend.read()``, ``backend.write(tau)`` and
    ``backend.idle()``; instance attributes shadow the class's methods, so the
    tap sees every call without a wrapper class in between (the loop still
    talks to the real backend object). :meth:`remove` restores it.
    """

    def __init__(self, backend: Backend) -> None:
        self.backend = backend
        self.record = TapRecord()
        self._read, self._write, self._idle = backend.read, backend.write, backend.idle
        backend.read = self._tapped_read      # type: ignore[method-assign]
        backend.write = self._tapped_write    # type: ignore[method-assign]
        backend.idle = self._tapped_idle      # type: ignore[method-assign]

    def _tapped_read(self) -> JointState:
        state = self._read()
        self.record.last_read = state.copy()
        return state

    def _tapped_write(self, tau: np.ndarray) -> Status:
        rec = self.record
        rec.states.append(rec.last_read.copy() if rec.last_read is not None else JointState())
        rec.torques.append(np.array(tau, dtype=float))
        rec.active.append(self.backend.is_active)
        status = self._write(tau)
        rec.statuses.append(status)
        return status

    def _tapped_idle(self) -> None:
        self.record.idle_after.append(len(self.record.torques))
        self._idle()

    def remove(self) -> None:
        for name in ("read", "write", "idle"):
            self.backend.__dict__.pop(name, None)


def damping_stop_torque(dynamics: ArmDynamics, state: JointState,
                        kd: np.ndarray = robot.KD_STOP) -> np.ndarray:
    """The damping stop the loop must send in ``state``: ``clip(g(q) - K_stop dq, ±TORQUE_LIMIT)``.

    Computed here from :mod:`wamctl.robot` and the dynamics, not by calling the
    loop's :class:`~wamctl.controllers.DampingStop`, so the campaign checks the
    loop against the design rather than against itself.
    """
    tau = dynamics.gravity(state.q) - kd * state.dq
    return np.clip(tau, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
