"""The work of ``wamctl teach`` on the real arm, next to the loop: to the start pose, then record.

:class:`TeachRunner` runs in the real-time child of a
:class:`~wamctl.rtsession.RealtimeRunner` (the CAN backend): ``to_start()``
moves the arm to ``robot.START`` (a jerk-limited move tracked by the loop),
the child then holds it there (:mod:`wamctl.standby`) while the parent tells
the person what comes, and ``record(seconds)`` runs gravity compensation for
``seconds`` while the person moves the arm, returning the recording
(``times``, ``q``, ``dq``, ``ball``; or the fault that stopped it) for the parent to fit
(``wamctl.cli.teach.fit``). Nothing in a tick prints or waits for the parent:
a countdown, if any, is the parent's.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import robot
from .backend import Backend
from .loop import ControlLoop
from .movesession import MoveOutcome
from .safety import Fault, FaultRecord


@dataclass
class TeachRecording:
    """A kinesthetic recording (``info`` gets the host probe's figures in a session and
    the fault, if one stopped it, its cause). ``fault``/``record``: the stop, if any
    (the recording is then empty)."""

    recording: dict[str, np.ndarray]
    info: dict[str, Any] = field(default_factory=dict)
    fault: Fault | None = None
    record: FaultRecord | None = None


class TeachRunner:
    """Start pose and recording with one control loop on an opened backend."""

    def __init__(self, backend: Backend, config: dict[str, Any]) -> None:
        self.backend = backend
        self.loop = ControlLoop(backend)

    def to_start(self) -> MoveOutcome:
        """Move to ``robot.START``; the arm stays active and held there afterwards."""
        from .moves import move_to

        result = move_to(self.backend, robot.START, loop=self.loop)
        loop = result.loop
        return MoveOutcome(loop.final_state.q.tolist(), result.final_error.tolist(), float(result.max_error),
                           loop.stats.as_dict(), loop.fault, loop.record if loop.fault is not None else None,
                           {"stats": loop.stats.as_dict(),
                            "fault": None if loop.fault is None else loop.fault.as_dict()})

    def record(self, seconds: float) -> TeachRecording:
        """Gravity compensation for ``seconds`` while the person moves the arm. A fault
        is returned (``fault``, ``record``, ``info["fault"]``), not raised, so that the
        session can say whose it was; the parent raises it."""
        from .cli.teach import record_run

        result, recording = record_run(self.backend, float(seconds), loop=self.loop)
        fault = result.fault
        info = {"stats": result.stats.as_dict(), "fault": None if fault is None else fault.as_dict()}
        if fault is not None:
            return TeachRecording({}, info, fault, result.record)
        return TeachRecording({k: np.asarray(v) for k, v in recording.items()}, info)


def make_teach_runner(backend: Backend, config: dict[str, Any]) -> TeachRunner:
    """:class:`~wamctl.rtsession.SessionSpec` runner factory (``config`` unused)."""
    return TeachRunner(backend, config)
