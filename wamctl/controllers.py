"""Joint torque controllers run by the control loop, and the references they track.

A controller has two methods (:class:`Controller`): ``reset(state)`` before the
first tick (re-seed everything from the *measured* state, so a re-activated
arm never jumps, cf. ros2_control #674) and ``update(tick, state, tau_out)``,
which writes the torque command [N m] into the preallocated ``tau_out``.

Controllers (n = 7 joints, all vectors shape (7,), gains diagonal):

* :class:`GravityCompensation` (teach mode): ``tau = g(q)``.
* :class:`JointTracking`: inverse-dynamics feed-forward along the reference
  plus PD feedback,

  .. math::

      \\tau = M(q_d)\\ddot q_d + C(q_d, \\dot q_d)\\dot q_d + g(q_d) + D\\dot q_d
              + K_p (q_d - q) + K_d (\\dot q_d - \\dot q)

  The feed-forward is evaluated on the *desired* trajectory (as SL does): it
  is noise-free and, with the model equal to the plant, exact along the
  reference; the PD only corrects deviations. Default gains are SL's
  ``KP_SL``/``KD_SL`` (the ball-in-a-cup work); libbarrett's stiffer
  ``KP_LIBBARRETT``/``KD_LIBBARRETT`` are in :mod:`wamctl.robot`.
* :class:`DampingStop`: ``tau = g(q) - K_stop dq`` (what the loop switches to
  on a fault).
* :class:`PoseHold`: holds one pose with PD plus integral action,

  .. math::

      \\tau = g(q_0) + K_p e + K_d (-\\dot q) + \\mathrm{clip}\\Big(\\sum_k K_i e_k \\Delta t,
              \\pm \\tau_{i,\\max}\\Big), \\qquad e = q_0 - q,

  so a load the model does not know (a cup, a string and a ball) is
  compensated and the arm sits *at* ``q_0``, not a few mrad below it: the
  start of a rollout on the real arm then matches a simulator's exact reset.

A reference has ``reset()`` and ``at(tick) -> (q_d, dq_d, ddq_d)``, returning
arrays it owns (read, do not keep). :class:`TrajectoryReference` plays back
precomputed samples; Ruckig moves (:mod:`wamctl.moves`) and DMP rollouts are
references too.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from . import robot
from .backend import JointState
from .dynamics import ArmDynamics


class Controller(Protocol):
    """A joint-torque controller."""

    def reset(self, state: JointState) -> None:
        """Prepare for tick 0 from the measured ``state``."""

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        """Write the command for ``tick`` [N m] into ``tau_out``, shape (7,)."""


class Reference(Protocol):
    """A desired joint trajectory sampled per tick."""

    def reset(self) -> object:
        """Rewind to tick 0 (what it returns, if anything, is ignored)."""

    def at(self, tick: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_d [rad], dq_d [rad/s], ddq_d [rad/s^2])`` for ``tick``, each shape (7,)."""


def _gain(name: str, value: np.ndarray | float) -> np.ndarray:
    gain = np.broadcast_to(np.asarray(value, dtype=float), (robot.N_JOINTS,)).copy()
    if not (np.isfinite(gain).all() and (gain >= 0).all()):
        raise ValueError(f"{name} must be finite and >= 0 per joint, got {gain.tolist()}")
    gain.setflags(write=False)
    return gain


class TrajectoryReference:
    """Precomputed samples, one per tick; holds the last sample after the end.

    Parameters
    ----------
    q, dq, ddq : array_like, shape (T, 7)
        Positions [rad], velocities [rad/s], accelerations [rad/s^2] at ticks
        0..T-1. After tick T-1 the reference holds ``q[-1]`` with zero
        velocity and acceleration (a trajectory that ends at rest stays there;
        one that does not is not extrapolated).
    """

    def __init__(self, q: np.ndarray, dq: np.ndarray | None = None,
                 ddq: np.ndarray | None = None) -> None:
        q = np.ascontiguousarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != robot.N_JOINTS or len(q) < 1:
            raise ValueError(f"q must have shape (T >= 1, {robot.N_JOINTS}), got {q.shape}")
        self.q = q
        self.dq = np.zeros_like(q) if dq is None else np.ascontiguousarray(dq, dtype=float)
        self.ddq = np.zeros_like(q) if ddq is None else np.ascontiguousarray(ddq, dtype=float)
        for name, arr in (("dq", self.dq), ("ddq", self.ddq)):
            if arr.shape != q.shape:
                raise ValueError(f"{name} must have the shape of q {q.shape}, got {arr.shape}")
        for name, arr in (("q", self.q), ("dq", self.dq), ("ddq", self.ddq)):
            if not np.isfinite(arr).all():
                row = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
                raise ValueError(f"{name} is not finite at sample {row}")
        self._hold_q = self.q[-1]
        self._zero = np.zeros(robot.N_JOINTS)

    def __len__(self) -> int:
        return len(self.q)

    def reset(self) -> None:
        pass

    def at(self, tick: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if tick < len(self.q):
            return self.q[tick], self.dq[tick], self.ddq[tick]
        return self._hold_q, self._zero, self._zero


class GravityCompensation:
    """``tau = g(q)``: the arm floats and can be guided by hand (teach mode).

    Parameters
    ----------
    dynamics : ArmDynamics
    """

    def __init__(self, dynamics: ArmDynamics) -> None:
        self.dynamics = dynamics

    def reset(self, state: JointState) -> None:
        pass

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        np.copyto(tau_out, self.dynamics.gravity(state.q))


class DampingStop:
    """``tau = g(q) - K_stop dq``: brings the arm to rest without a target.

    Parameters
    ----------
    dynamics : ArmDynamics
    kd : array_like, shape (7,), optional
        Damping [N m s/rad] (default ``robot.KD_STOP``).
    """

    def __init__(self, dynamics: ArmDynamics, kd: np.ndarray | float = robot.KD_STOP) -> None:
        self.dynamics = dynamics
        self.kd = _gain("kd", kd)
        self._damp = np.zeros(robot.N_JOINTS)

    def reset(self, state: JointState) -> None:
        pass

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        np.multiply(self.kd, state.dq, out=self._damp)
        np.subtract(self.dynamics.gravity(state.q), self._damp, out=tau_out)


class JointTracking:
    """Inverse-dynamics feed-forward plus PD along a joint reference.

    Parameters
    ----------
    dynamics : ArmDynamics
    reference : Reference
        Sampled per tick with ``reference.at(tick)``.
    kp : array_like, shape (7,), optional
        Stiffness [N m/rad] (default ``robot.KP_SL``).
    kd : array_like, shape (7,), optional
        Damping [N m s/rad] (default ``robot.KD_SL``).
    feedforward : bool
        Include the inverse-dynamics term (False: PD + gravity at q_d only).

    Attributes
    ----------
    error : ndarray, shape (7,)
        Last position error ``q_d - q`` [rad].
    """

    def __init__(self, dynamics: ArmDynamics, reference: Reference,
                 kp: np.ndarray | float = robot.KP_SL, kd: np.ndarray | float = robot.KD_SL,
                 feedforward: bool = True) -> None:
        self.dynamics = dynamics
        self.reference = reference
        self.kp = _gain("kp", kp)
        self.kd = _gain("kd", kd)
        self.feedforward = bool(feedforward)
        self.error = np.zeros(robot.N_JOINTS)
        self._derror = np.zeros(robot.N_JOINTS)
        self._zero = np.zeros(robot.N_JOINTS)

    def reset(self, state: JointState) -> None:
        self.reference.reset()

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        q_d, dq_d, ddq_d = self.reference.at(tick)
        if self.feedforward:
            self.dynamics.inverse_dynamics(q_d, dq_d, ddq_d, out=tau_out)
        else:
            np.copyto(tau_out, self.dynamics.gravity(q_d))
        e, de = self.error, self._derror
        np.subtract(q_d, state.q, out=e)
        np.subtract(dq_d, state.dq, out=de)
        np.multiply(self.kd, de, out=de)
        tau_out += de
        np.multiply(self.kp, e, out=de)
        tau_out += de


class PoseHold:
    """Hold ``q0`` with gravity feed-forward, PD and a clamped integral (see module doc).

    Parameters
    ----------
    dynamics : ArmDynamics
    q0 : array_like, shape (7,)
        The pose [rad].
    kp, kd : array_like, shape (7,), optional
        [N m/rad], [N m s/rad] (default SL's).
    integral_time : float
        T_i [s]: ``K_i = K_p / T_i`` [N m/(rad s)]; the error decays in a few T_i.
    integral_limit : array_like, shape (7,)
        Clamp of the integral torque [N m] (anti-windup; default 5 % of the
        joint's torque limit plus the joint's dry friction
        :data:`wamctl.robot.FRICTION`, which the hold has no feed-forward for:
        enough to break the wrist's stiction under an unmodelled tool, never a
        fight; the wrist pucks' 2-5 N m limits made 5 % alone smaller than the
        friction it has to overcome).
    friction_compensation : float
        Fraction of the model's dry friction (:data:`wamctl.robot.FRICTION`)
        pushed in the direction of the error, ``c F tanh(e / e_f)`` [N m]
        (default 0.8: under-compensation, the safe side when the real friction
        is lower; Armstrong-Hélouvry, Dupont & Canudas de Wit, Automatica
        30(7), 1994, §5). Without it the wrist, whose SL gain (2.5 N m/rad at
        J7) is small beside its 0.1 N m friction, creeps under the integral in
        a 20 s oscillation of ±4 mrad (damping ratio ~0.04) and never settles
        within a 1 mrad start tolerance. 0 turns it off.
    friction_band : float
        ``e_f`` [rad]: the error over which the compensation fades in (a
        smooth sign, so the hold does not chatter at the target).

    Attributes
    ----------
    error : ndarray, shape (7,)
        Last ``q0 - q`` [rad].
    integral : ndarray, shape (7,)
        The integral torque now [N m].
    keep_integral : bool
        If True, :meth:`reset` keeps the integral (a hold continued over
        several loop runs); it is always cleared the first time.
    """

    def __init__(self, dynamics: ArmDynamics, q0: np.ndarray, kp: np.ndarray | float = robot.KP_SL,
                 kd: np.ndarray | float = robot.KD_SL, integral_time: float = 0.3,
                 integral_limit: np.ndarray | float | None = None, friction_compensation: float = 0.8,
                 friction_band: float = 1e-3) -> None:
        if not integral_time > 0:
            raise ValueError(f"integral_time must be > 0 s, got {integral_time!r}")
        if not 0.0 <= friction_compensation <= 1.0:
            raise ValueError(f"friction_compensation must be in [0, 1], got {friction_compensation!r}")
        if not friction_band > 0:
            raise ValueError(f"friction_band must be > 0 rad, got {friction_band!r}")
        self._friction = float(friction_compensation) * robot.FRICTION
        self._friction_band = float(friction_band)
        self.q0 = np.array(q0, dtype=float).reshape(robot.N_JOINTS)
        self.kp = _gain("kp", kp)
        self.kd = _gain("kd", kd)
        self.ki = self.kp / float(integral_time)
        self.integral_limit = _gain("integral_limit", 0.05 * robot.TORQUE_LIMIT + robot.FRICTION
                                    if integral_limit is None else integral_limit)
        self._gravity = np.array(dynamics.gravity(self.q0))
        self.error = np.zeros(robot.N_JOINTS)
        self.integral = np.zeros(robot.N_JOINTS)
        self._work = np.zeros(robot.N_JOINTS)
        self._t_last: float | None = None
        self.keep_integral = False

    def reset(self, state: JointState) -> None:
        if not self.keep_integral:
            self.integral[:] = 0.0
        self._t_last = None

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        e, work = self.error, self._work
        np.subtract(self.q0, state.q, out=e)
        # integrate over the measured time step (a skipped period counts double)
        dt = 0.0 if self._t_last is None else min(max(state.t - self._t_last, 0.0), 0.05)
        self._t_last = state.t
        np.multiply(self.ki, e, out=work)
        work *= dt
        self.integral += work
        np.clip(self.integral, -self.integral_limit, self.integral_limit, out=self.integral)
        np.copyto(tau_out, self._gravity)
        np.multiply(self.kp, e, out=work)
        tau_out += work
        np.multiply(self.kd, state.dq, out=work)
        tau_out -= work
        tau_out += self.integral
        np.divide(e, self._friction_band, out=work)
        np.tanh(work, out=work)
        work *= self._friction
        tau_out += work
