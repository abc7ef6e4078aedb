"""The work of ``wamctl move`` next to the loop: plan from the measured state, then track.

:class:`MoveRunner` owns the control loop on an opened backend. ``wamctl move``
runs it in its own process on a lockstep simulator, and in the real-time child
of a :class:`~wamctl.rtsession.RealtimeRunner` on the wall clock (the CAN
backend, the paced simulation): start-up and zeroing once, the plan shown and
confirmed in the parent, the move tracked in the child, the arm held there
between the two calls of a recovery and its move (:mod:`wamctl.standby`).
Everything it returns is picklable: plans as :class:`PlanSummary`, runs as
:class:`MoveOutcome` (whose ``info`` the session fills with the host probe's
figures and the fault's cause).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import robot
from .backend import Backend
from .loop import ControlLoop
from .moves import MoveLimits, PreparedMove, plan_move, prepare_move, run_move
from .safety import Fault, FaultRecord

#: Scale of the move limits when the move starts outside the soft joint limits.
RECOVERY_SPEED = 0.2
#: The arm is at rest for a recovery move below this joint speed [rad/s] ...
REST_SPEED = 0.05
#: ... or after this long [s] (a lockstep simulation does not move while waited for).
REST_WAIT = 3.0
#: How far inside its soft limits a recovery brings a joint [rad], and how long it then holds [s].
RECOVERY_INSET = 0.02
RECOVERY_SETTLE = 0.2


@dataclass(frozen=True)
class PlanSummary:
    """A planned move, for the operator: per joint from, to, peak speed and its limit."""

    title: str
    duration: float
    q_start: list[float]
    q_goal: list[float]
    peak_velocity: list[float]
    velocity_limit: list[float]
    realtime: bool
    backend: str


@dataclass
class MoveOutcome:
    """What one tracked move did (``info`` gets ``host_probe`` and causes in a session)."""

    final_q: list[float]
    final_error: list[float]
    max_error: float
    stats: dict[str, Any]
    fault: Fault | None = None
    record: FaultRecord | None = None
    info: dict[str, Any] = field(default_factory=dict)


class MoveRunner:
    """Plans and tracks joint moves with one control loop on an opened backend.

    Parameters
    ----------
    backend : Backend
        Opened (``wamctl move`` opens it, or the session's child does).
    config : dict
        ``speed`` (scale of the move limits, (0, 1]) and ``settle`` [s].
    """

    def __init__(self, backend: Backend, config: dict[str, Any]) -> None:
        self.backend = backend
        self.loop = ControlLoop(backend)
        self.speed = float(config.get("speed", 1.0))
        self.settle = float(config.get("settle", 0.5))
        self._prepared: PreparedMove | None = None
        self._title = ""

    def outside(self) -> str:
        """A sentence naming the joints outside the soft limits and by how much ("" if none)."""
        q = self.backend.open().read().q
        limits = self.loop.limits
        lower, upper = limits.soft_lower, limits.soft_upper
        out = [j for j in range(robot.N_JOINTS) if not lower[j] <= q[j] <= upper[j]]
        if not out:
            return ""
        joints = "; ".join(f"J{j + 1} at {q[j]:+.3f} rad, {max(lower[j] - q[j], q[j] - upper[j]):.3f} rad "
                           f"outside [{lower[j]:+.3f}, {upper[j]:+.3f}]" for j in out)
        return (f"{joints} (the soft limits keep {limits.margin:g} rad from the stops; an arm "
                f"idled after a fault sinks until it rests on one, and home is folded against them). "
                f"First back inside, from rest, at {RECOVERY_SPEED:.0%} of the move limits; then the "
                f"move to the goal.")

    def prepare(self, goal: list[float] | None) -> PlanSummary:
        """Plan from the measured state to ``goal`` [rad] (None: back inside the soft limits)."""
        if goal is None:
            self._prepared, self._title = self._recovery(), "back inside the soft limits"
        else:
            limits = MoveLimits().scaled(self.speed) if self.speed != 1.0 else MoveLimits()
            self._prepared = prepare_move(self.loop, np.asarray(goal, dtype=float), limits=limits,
                                          settle=self.settle)
            self._title = "move plan"
        move = self._prepared.move
        return PlanSummary(self._title, float(move.duration), move.q_start.tolist(), move.q_goal.tolist(),
                           move.peak_velocity().tolist(), move.limits.velocity.tolist(),
                           self.loop.clock.realtime, self.backend.name)

    def execute(self) -> MoveOutcome:
        """Track the prepared move (and settle); the arm stays active and held afterwards."""
        if self._prepared is None:
            raise RuntimeError("prepare() a move first")
        prepared, self._prepared = self._prepared, None
        result = run_move(self.loop, prepared)
        loop = result.loop
        info: dict[str, Any] = {"stats": loop.stats.as_dict(),
                                "fault": None if loop.fault is None else loop.fault.as_dict()}
        return MoveOutcome(loop.final_state.q.tolist(), result.final_error.tolist(), float(result.max_error),
                           loop.stats.as_dict(), loop.fault, loop.record if loop.fault is not None else None, info)

    def _recovery(self) -> PreparedMove:
        """A slow move from rest that brings every joint outside the soft limits
        :data:`RECOVERY_INSET` inside them; the others hold where they are.

        It waits (up to :data:`REST_WAIT`) until the arm is at rest: a slow sink
        outward would make a plan from the moving state overshoot further out before
        it turns, which the planner rightly refuses.
        """
        from .controllers import JointTracking

        backend, loop = self.backend, self.loop
        deadline = time.monotonic() + REST_WAIT
        state = backend.read()
        while np.abs(state.dq).max() > REST_SPEED and time.monotonic() < deadline:
            time.sleep(loop.period)
            state = backend.read()
        lower, upper = loop.limits.soft_lower, loop.limits.soft_upper
        inside = np.clip(state.q, lower + RECOVERY_INSET, upper - RECOVERY_INSET)
        goal = np.where((state.q < lower) | (state.q > upper), inside, state.q)
        move = plan_move(state.q, goal, MoveLimits().scaled(min(self.speed, RECOVERY_SPEED)), safety=loop.limits)
        reference = move.as_reference(loop.period)
        return PreparedMove(move, JointTracking(loop.dynamics, reference),
                            len(reference) + int(math.ceil(RECOVERY_SETTLE / loop.period)))


def make_move_runner(backend: Backend, config: dict[str, Any]) -> MoveRunner:
    """:class:`~wamctl.rtsession.SessionSpec` runner factory: ``config = {"speed", "settle"}``."""
    return MoveRunner(backend, config)
