"""Jerk-limited point-to-point joint moves (Ruckig), tracked by the control loop.

A move goes from the measured state ``(q_0, dq_0)`` to rest at ``q_goal``.
Ruckig (community edition, offline: ``Ruckig(7).calculate(input, Trajectory(7))``)
computes the time-optimal trajectory whose every joint satisfies

.. math::

    |\\dot q_j| \\le v_j,\\quad |\\ddot q_j| \\le a_j,\\quad |\\dddot q_j| \\le j_j,

all joints synchronised to finish together. Only a single target state is
used: never Ruckig's intermediate waypoints, which call a remote service.

The trajectory is sampled once per tick into a :class:`MoveReference` before
the loop starts (a 5 s move at 500 Hz is 2500 x 7 x 3 floats), so the loop
itself only indexes arrays, and :class:`~wamctl.controllers.JointTracking`
follows it with inverse-dynamics feed-forward and PD.

Targets are validated *before* anything moves: every joint of the goal, and
every position the trajectory passes through, must lie inside the joint stops
shrunk by ``POSITION_MARGIN``; the error names the joint and the value.
``robot.HOME`` (libbarrett's zero pose) has J4 at 3.13 rad, on the mechanical
stop (3.1 rad); :func:`named_pose` therefore returns HOME clipped into the move
target range, which is what ``wamctl move home`` goes to: J4 = 3.1 - 0.05
(``POSITION_MARGIN``) - 0.01 (``TARGET_INSET``, room for tracking error) = 3.04 rad.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from . import robot
from .backend import Backend
from .controllers import JointTracking, TrajectoryReference
from .errors import ConfigError
from .safety import SafetyLimits

log = logging.getLogger(__name__)

#: Time the loop keeps tracking the goal after the trajectory ends [s].
SETTLE_TIME = 0.5
#: A move whose arm is further than this from the plan's start once it is activated is
#: planned again from where it is [rad] (an idled WAM sinks while the operator looks).
REPLAN_TOLERANCE = 0.005
#: Move targets keep this much further inside the soft limits [rad], so the
#: tracking error around the goal cannot touch the safety position limit.
TARGET_INSET = 0.01
_SUCCESS = (Result.Working, Result.Finished)


def _vector(name: str, value: Any, source: str = "move") -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (robot.N_JOINTS,):
        raise ConfigError(f"needs {robot.N_JOINTS} joint values, got shape {arr.shape}",
                          source=source, field=name, value=np.asarray(value).tolist())
    for j, v in enumerate(arr):
        if not math.isfinite(v):
            raise ConfigError(f"{name}: J{j + 1} is not finite", source=source, field=f"J{j + 1}",
                              value=float(v))
    return arr


@dataclass(frozen=True)
class MoveLimits:
    """Per-joint kinematic limits of a move; defaults ``robot.MOVE_*``.

    Attributes
    ----------
    velocity : ndarray, shape (7,)
        [rad/s]
    acceleration : ndarray, shape (7,)
        [rad/s^2]
    jerk : ndarray, shape (7,)
        [rad/s^3]
    """

    velocity: np.ndarray = field(default_factory=lambda: robot.MOVE_VELOCITY.copy())
    acceleration: np.ndarray = field(default_factory=lambda: robot.MOVE_ACCELERATION.copy())
    jerk: np.ndarray = field(default_factory=lambda: robot.MOVE_JERK.copy())

    def __post_init__(self) -> None:
        for name in ("velocity", "acceleration", "jerk"):
            arr = _vector(name, getattr(self, name), source="MoveLimits")
            for j, v in enumerate(arr):
                if v <= 0:
                    raise ConfigError(f"J{j + 1} must be > 0", source="MoveLimits",
                                      field=name, value=float(v))
            object.__setattr__(self, name, arr)

    def scaled(self, factor: float) -> MoveLimits:
        """Limits scaled by ``factor`` in (0, 1] (velocity), factor^2 (acceleration), factor^3 (jerk),
        which slows the same path down uniformly in time."""
        if not 0 < factor <= 1:
            raise ConfigError("must be in (0, 1]", field="speed factor", value=factor)
        return MoveLimits(self.velocity * factor, self.acceleration * factor ** 2,
                          self.jerk * factor ** 3)


def named_pose(name: str, safety: SafetyLimits | None = None) -> np.ndarray:
    """``"home"`` or ``"start"`` [rad], shape (7,), clipped into the move target range."""
    poses = {"home": robot.HOME, "start": robot.START}
    try:
        pose = poses[name]
    except KeyError:
        raise ConfigError(f"unknown pose; choose one of {sorted(poses)}", field="pose",
                          value=name) from None
    lo, hi = target_range(safety or SafetyLimits())
    return np.clip(pose, lo, hi)


def target_range(safety: SafetyLimits) -> tuple[np.ndarray, np.ndarray]:
    """Where move targets may lie [rad]: the soft limits shrunk by ``TARGET_INSET``."""
    return safety.soft_lower + TARGET_INSET, safety.soft_upper - TARGET_INSET


def check_target(q_goal: np.ndarray, safety: SafetyLimits | None = None,
                 source: str = "move target") -> np.ndarray:
    """Validate a joint target against the joint limits; returns it as an array.

    Raises
    ------
    ConfigError
        Naming the first joint outside
        ``[lower + margin + inset, upper - margin - inset]`` (:func:`target_range`).
    """
    safety = safety or SafetyLimits()
    q = _vector("q", q_goal, source=source)
    lo, hi = target_range(safety)
    for j in range(robot.N_JOINTS):
        if not lo[j] <= q[j] <= hi[j]:
            raise ConfigError(
                f"J{j + 1} = {q[j]:.4f} rad is outside its move range [{lo[j]:.4f}, {hi[j]:.4f}] "
                f"rad (joint stops {safety.lower[j]}, {safety.upper[j]}, less a "
                f"{safety.margin} rad safety margin and {TARGET_INSET} rad for tracking)",
                source=source, field=f"J{j + 1}", value=float(q[j]))
    return q


class JointMove:
    """A planned jerk-limited move (wraps a Ruckig ``Trajectory``).

    Attributes
    ----------
    q_start, q_goal : ndarray, shape (7,)
        [rad]
    duration : float
        [s]
    limits : MoveLimits
    """

    def __init__(self, trajectory: Trajectory, q_start: np.ndarray, q_goal: np.ndarray,
                 limits: MoveLimits) -> None:
        self._trajectory = trajectory
        self.q_start = q_start
        self.q_goal = q_goal
        self.limits = limits
        self.duration = float(trajectory.duration)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q [rad], dq [rad/s], ddq [rad/s^2])`` at time ``t`` [s], each shape (7,).

        Before 0 the start state, after :attr:`duration` the goal at rest.
        """
        t = min(max(float(t), 0.0), self.duration)
        q, dq, ddq = self._trajectory.at_time(t)
        return np.array(q), np.array(dq), np.array(ddq)

    def sample_ticks(self, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples at ``k * period`` for k = 0..ceil(duration / period): arrays (T, 7)."""
        if not period > 0:
            raise ValueError(f"period must be > 0, got {period!r}")
        n = int(math.ceil(self.duration / period - 1e-9)) + 1
        q = np.empty((n, robot.N_JOINTS))
        dq = np.empty_like(q)
        ddq = np.empty_like(q)
        for k in range(n):
            q[k], dq[k], ddq[k] = self._trajectory.at_time(min(k * period, self.duration))
        return q, dq, ddq

    def peak_velocity(self, resolution: float = 1e-3) -> np.ndarray:
        """Largest ``|dq|`` per joint over the move [rad/s], shape (7,), sampled."""
        _, dq, _ = self.sample_ticks(resolution)
        return np.abs(dq).max(axis=0)

    def as_reference(self, period: float) -> MoveReference:
        """The move sampled once per control tick, ready for :class:`JointTracking`."""
        return MoveReference(self, period)

    def summary(self) -> dict[str, Any]:
        return {"duration_s": round(self.duration, 4), "q_start": self.q_start.round(4).tolist(),
                "q_goal": self.q_goal.round(4).tolist(),
                "peak_velocity_rad_s": self.peak_velocity().round(4).tolist()}


class MoveReference(TrajectoryReference):
    """A :class:`JointMove` sampled per tick; holds the goal after the end."""

    def __init__(self, move: JointMove, period: float) -> None:
        super().__init__(*move.sample_ticks(period))
        self.move = move
        self.period = float(period)


def plan_move(q_start: np.ndarray, q_goal: np.ndarray, limits: MoveLimits | None = None,
              dq_start: np.ndarray | None = None,
              safety: SafetyLimits | None = None) -> JointMove:
    """Plan a jerk-limited move from ``(q_start, dq_start)`` to rest at ``q_goal``.

    Parameters
    ----------
    q_start : array_like, shape (7,)
        Start position [rad] (may lie outside the soft limits, e.g. at HOME).
    q_goal : array_like, shape (7,)
        Goal [rad]; must be inside the soft limits.
    limits : MoveLimits, optional
        Velocity/acceleration/jerk bounds (default ``robot.MOVE_*``).
    dq_start : array_like, shape (7,), optional
        Start velocity [rad/s] (default rest).
    safety : SafetyLimits, optional
        The position limits to validate against.

    Raises
    ------
    ConfigError
        The goal, or a position on the way, is outside the soft limits, or
        Ruckig rejects the input.
    """
    limits = limits or MoveLimits()
    safety = safety or SafetyLimits()
    q0 = _vector("q_start", q_start, source="move start")
    goal = check_target(q_goal, safety)
    dq0 = np.zeros(robot.N_JOINTS) if dq_start is None else _vector("dq_start", dq_start,
                                                                   source="move start")
    inp = InputParameter(robot.N_JOINTS)
    inp.current_position = q0.tolist()
    inp.current_velocity = dq0.tolist()
    inp.current_acceleration = [0.0] * robot.N_JOINTS
    inp.target_position = goal.tolist()
    inp.target_velocity = [0.0] * robot.N_JOINTS
    inp.target_acceleration = [0.0] * robot.N_JOINTS
    inp.max_velocity = limits.velocity.tolist()
    inp.max_acceleration = limits.acceleration.tolist()
    inp.max_jerk = limits.jerk.tolist()
    trajectory = Trajectory(robot.N_JOINTS)
    result = Ruckig(robot.N_JOINTS).calculate(inp, trajectory)
    if result not in _SUCCESS:
        raise ConfigError(f"Ruckig could not plan the move: {result.name}", source="move",
                          field="q_goal", value=goal.tolist())
    # From rest each joint moves monotonically; from a moving start it may
    # overshoot, so check the whole path, not only the goal.
    lo, hi = safety.soft_lower, safety.soft_upper
    for j, extremum in enumerate(trajectory.position_extrema):
        # a start outside the soft limits is allowed as long as the path only comes back in
        bound_lo = min(lo[j], q0[j])
        bound_hi = max(hi[j], q0[j])
        if extremum.min < bound_lo - 1e-9 or extremum.max > bound_hi + 1e-9:
            bad = extremum.min if extremum.min < bound_lo else extremum.max
            raise ConfigError(
                f"the move would take J{j + 1} to {bad:.4f} rad, outside [{lo[j]:.4f}, {hi[j]:.4f}] "
                f"rad; start slower or closer", source="move", field=f"J{j + 1}", value=float(bad))
    return JointMove(trajectory, q0, goal, limits)


@dataclass
class MoveResult:
    """Outcome of :func:`move_to`.

    Attributes
    ----------
    move : JointMove
    loop : wamctl.loop.LoopResult
    final_error : ndarray, shape (7,)
        ``q_goal - q`` at the end [rad].
    """

    move: JointMove
    loop: Any
    final_error: np.ndarray

    @property
    def max_error(self) -> float:
        return float(np.abs(self.final_error).max())


@dataclass
class PreparedMove:
    """A move planned from the measured state, ready to run: ``loop.run(controller, n_ticks)``.

    Attributes
    ----------
    move : JointMove
    controller : JointTracking
        Tracks :attr:`move` (as a :class:`MoveReference`), then holds the goal.
    n_ticks : int
        The move plus the settling time, in ticks.
    limits, settle, gains :
        What it was planned with (a re-plan from where the arm is uses the same).
    """

    move: JointMove
    controller: JointTracking
    n_ticks: int
    limits: MoveLimits | None = None
    settle: float = SETTLE_TIME
    gains: dict[str, Any] = field(default_factory=dict)


def prepare_move(loop: Any, q_goal: np.ndarray, *, limits: MoveLimits | None = None,
                 settle: float = SETTLE_TIME, kp: np.ndarray | None = None,
                 kd: np.ndarray | None = None, from_rest: bool = False) -> PreparedMove:
    """Validate ``q_goal``, read the state through ``loop.backend`` and plan from it.

    Nothing moves yet (the backend is only opened and read), so a caller can
    show the plan and ask for confirmation first. Parameters as :func:`move_to`.

    ``from_rest`` plans from the measured pose at rest, whatever its velocity. From
    outside the soft limits the move is planned from rest too: an arm outside
    them is one sinking onto a stop (an idled WAM's motors only brake), and a
    plan from its slow outward motion would go further out before it turns,
    which the path check refuses; the tracking controller takes up the motion.
    """
    if not (math.isfinite(settle) and settle >= 0):
        raise ConfigError("must be a finite number of seconds >= 0", field="settle", value=settle)
    goal = check_target(q_goal, loop.limits)
    backend = loop.backend
    backend.open()
    state = backend.read()
    limits_ = loop.limits
    outside = bool(np.any((state.q < limits_.soft_lower) | (state.q > limits_.soft_upper)))
    move = plan_move(state.q, goal, limits, dq_start=None if outside or from_rest else state.dq,
                     safety=limits_)
    reference = move.as_reference(loop.period)
    gains: dict[str, Any] = {k: v for k, v in (("kp", kp), ("kd", kd)) if v is not None}
    controller = JointTracking(loop.dynamics, reference, **gains)
    return PreparedMove(move, controller, len(reference) + int(math.ceil(settle / loop.period)),
                        limits, settle, gains)


def run_move(loop: Any, prepared: PreparedMove) -> MoveResult:
    """Run a :class:`PreparedMove` on ``loop``; see :func:`move_to`.

    The backend is activated first (on an arm: the operator's Shift+Activate). An arm
    that was idle meanwhile may have sunk: if it is more than :data:`REPLAN_TOLERANCE`
    from where the move was planned to start, the move to the same goal is planned again
    from where it is (a plan from where it was made the first tick's tracking error the
    fall: traced over CAN, J2 -441 N m at tick 0 after a re-activation).
    """
    backend = loop.backend
    backend.activate()
    state = backend.read()
    if float(np.max(np.abs(state.q - prepared.move.q_start))) > REPLAN_TOLERANCE:
        log.info("the arm moved %.1f mrad while it was activated: move planned again from where it is",
                 1e3 * float(np.max(np.abs(state.q - prepared.move.q_start))))
        # from rest: a just-activated arm moves only by its fall, which the tracking takes
        # up; a plan that continued it could overshoot a limit (traced: J4 to 3.9 rad)
        prepared = prepare_move(loop, prepared.move.q_goal, limits=prepared.limits, settle=prepared.settle,
                                from_rest=True, **prepared.gains)
    result = loop.run(prepared.controller, prepared.n_ticks)
    return MoveResult(prepared.move, result, prepared.move.q_goal - result.final_state.q)


def move_to(backend: Backend, q_goal: np.ndarray, *, limits: MoveLimits | None = None,
            loop: Any = None, settle: float = SETTLE_TIME, kp: np.ndarray | None = None,
            kd: np.ndarray | None = None) -> MoveResult:
    """Plan from the measured state to ``q_goal`` and track it with the loop.

    Parameters
    ----------
    backend : Backend
        Opened if needed, then activated by the loop.
    q_goal : array_like, shape (7,)
        [rad], validated against the loop's safety limits before moving.
    limits : MoveLimits, optional
    loop : wamctl.loop.ControlLoop, optional
        Reuse a loop (its dynamics, limits and clock); default a new one.
    settle : float
        Keep tracking the goal this long after the trajectory ends [s].
    kp, kd : array_like, shape (7,), optional
        Tracking gains (default SL's).

    Returns
    -------
    MoveResult
        Check ``result.loop.fault`` (or call ``result.loop.raise_for_fault()``).
    """
    from .loop import ControlLoop  # the loop imports controllers; keep this module light

    if loop is None:
        loop = ControlLoop(backend)
    elif loop.backend is not backend:
        raise ValueError("move_to: the loop drives a different backend")
    prepared = prepare_move(loop, q_goal, limits=limits, settle=settle, kp=kp, kd=kd)
    return run_move(loop, prepared)
