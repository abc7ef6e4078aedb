"""One row of the fault table, and how a run is judged against the design.

For every injected fault the loop promises (the safety contract of :mod:`wamctl.loop`):

1. *detected*: the loop's fault has the expected quantity/kind;
2. within ``MAX_TICKS_TO_DETECT`` ticks of the injection, counted from the
   tick whose command or control period first carried the fault (a limit on
   a measured quantity is crossed *during* a period; the next read shows it,
   so one tick is the least possible there);
3. *torques stopped as designed*: after a limit violation every torque that
   reaches the backend is the damping stop ``clip(g(q) - K_stop dq)`` until
   the backend is idled; after a backend fault nothing more is written and
   the backend is idled at once;
4. *a clear error*: the message names the joint (when there is one), the
   quantity, the value and the limit (a backend fault: its kind), the fault
   record ends with the faulty tick (a failed read: with the tick before,
   the last one whose command went out), and the command line's exit code
   is non-zero;
5. *nothing lost*: the episode log holds every executed tick up to and
   including the faulty one, row for row equal to what the backend was
   read and sent.
"""
from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..dynamics import ArmDynamics
from ..errors import SafetyFault
from ..loop import LoopResult
from ..safety import UNITS
from .inject import BackendTap, damping_stop_torque

#: The campaign's acceptance bound on detection latency [ticks].
MAX_TICKS_TO_DETECT = 2
#: Torques are compared to the recomputed damping stop to this [N m].
TORQUE_TOLERANCE = 1e-9


@dataclass
class FaultOutcome:
    """One row of ``wamctl bench faults``.

    Attributes
    ----------
    name : str
        The injected fault.
    detected : bool or None
        The expected fault tripped (None: the row was skipped).
    ticks_to_detect : int or None
        Fault tick minus injection tick.
    data_lost : bool or None
        Some executed tick is missing from (or differs in) the episode log,
        or the fault record does not end with the faulty tick.
    message : str
        What the operator was told (the command line's line on stderr).
    stopped : bool or None
        Torques after the fault were the damping stop / nothing, then idle.
    exit_code : int or None
        What ``wamctl`` would exit with.
    expected : str
        The fault quantity or backend kind the row expects.
    skipped : str or None
        Why the row could not run (never faked).
    problems : list of str
        Every check that failed, in words.
    preempted : list of str
        Faults of earlier attempts that tripped *before* the injection (the
        shared host stalled the rig: the loop rightly stopped the arm, but the
        injected fault was never tested); the row was run again
        (:func:`with_retries`).
    latency_ms : list of float or None
        A row judged in milliseconds rather than ticks (the fail-safe after a
        kill -9): each trial's time from the injection to the arm made safe [ms].
    latency_target_ms : float or None
        Its bound: the row passes when every trial is within it (instead of
        :data:`MAX_TICKS_TO_DETECT`).
    details : dict or None
        What else the row measured.
    """

    name: str
    detected: bool | None
    ticks_to_detect: int | None
    data_lost: bool | None
    message: str = ""
    stopped: bool | None = None
    exit_code: int | None = None
    expected: str = ""
    skipped: str | None = None
    problems: list[str] | None = None
    preempted: list[str] | None = None
    latency_ms: list[float] | None = None
    latency_target_ms: float | None = None
    details: dict[str, Any] | None = None

    @property
    def attempts(self) -> int:
        return 1 + len(self.preempted or [])

    @property
    def passed(self) -> bool:
        if self.latency_target_ms is not None:
            in_time = bool(self.latency_ms) and max(self.latency_ms or [math.inf]) <= self.latency_target_ms
        else:
            in_time = self.ticks_to_detect is not None and 0 <= self.ticks_to_detect <= MAX_TICKS_TO_DETECT
        return bool(self.detected and in_time and self.data_lost is False and self.stopped
                    and self.exit_code and not self.problems)

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["passed"] = None if self.skipped else self.passed
        out["attempts"] = self.attempts
        return out


#: Attempts per row when a fault trips before the injection (see ``FaultOutcome.preempted``).
MAX_ATTEMPTS = 3


def with_retries(attempt: Callable[[], FaultOutcome]) -> FaultOutcome:
    """Run ``attempt()`` again (up to :data:`MAX_ATTEMPTS` in all) while its fault came
    before the injection; the pre-empting faults are kept in ``preempted``."""
    preempted: list[str] = []
    for n in range(1, MAX_ATTEMPTS + 1):
        outcome = attempt()
        if outcome.ticks_to_detect is None or outcome.ticks_to_detect >= 0 or n == MAX_ATTEMPTS:
            break
        preempted.append(outcome.message)
    outcome.preempted = preempted
    return outcome


def exit_code_and_message(result: LoopResult) -> tuple[int, str]:
    """The exit code and stderr line ``wamctl`` produces for ``result``'s fault."""
    from ..cli import report_error

    try:
        result.raise_for_fault()
    except SafetyFault as err:
        buffer = io.StringIO()
        with contextlib.redirect_stderr(buffer):
            code = report_error(err)
        return code, buffer.getvalue().strip()
    return 0, ""


#: How each fault quantity is named in the operator's message.
_LABELS = {"non_finite": "not finite", "overrun": "control loop overrun"}


def judge(name: str, expected: str, result: LoopResult, tap: BackendTap, injected: int,
          dynamics: ArmDynamics, *, damped: bool, joint: int | None = None) -> FaultOutcome:
    """Check one faulted run against points 1-5 of the module docstring."""
    problems: list[str] = []
    fault = result.fault
    code, message = exit_code_and_message(result)
    if fault is None:
        return FaultOutcome(name, False, None, None, "no fault: the run completed",
                            expected=expected, exit_code=code, problems=["not detected"])
    detected = fault.quantity == expected
    if not detected:
        problems.append(f"expected {expected!r}, got {fault.quantity!r}: {fault}")
    ticks = fault.tick - injected
    f = fault.tick
    rec = tap.record
    n_writes = len(rec.torques)

    # 3. what reached the arm after the fault
    stopped = True
    if damped:
        for i in range(f, n_writes):
            want = damping_stop_torque(dynamics, rec.states[i])
            if not np.allclose(rec.torques[i], want, rtol=0, atol=TORQUE_TOLERANCE):
                stopped = False
                problems.append(f"tick {i}: sent {rec.torques[i].round(4).tolist()}, "
                                f"damping stop is {want.round(4).tolist()}")
                break
        if n_writes <= f:
            stopped = False
            problems.append(f"the damping stop was not sent on the faulty tick {f}")
    elif n_writes > f + 1:
        stopped = False
        problems.append(f"{n_writes - f - 1} writes after the backend fault at tick {f}")
    if not rec.idle_after or rec.idle_after[-1] != n_writes:
        stopped = False
        problems.append("the backend was not idled after the last torque")
    if tap.backend.is_active:
        stopped = False
        problems.append("the backend is still active")

    # 4. the error names what happened
    if joint is not None and fault.joint != joint:
        named = "no joint" if fault.joint is None else f"J{fault.joint + 1}"
        problems.append(f"the fault names {named}, the injection was on J{joint + 1}")
    if expected in UNITS:
        needles = [expected.replace("_", " ")]
    else:   # a monitor fault by its words, a backend fault by its kind
        needles = [_LABELS.get(expected, f"backend fault {expected!r}")]
    if fault.joint is not None:
        needles.append(f"J{fault.joint + 1}")
    if expected in UNITS and math.isfinite(fault.value) and math.isfinite(fault.limit):
        # the value and the limit, each printed to the same precision
        digits = len(message.split(f" {UNITS[expected]} ")[0].rsplit(".", 1)[-1])
        needles += [f"{fault.value:.{digits}f}", f"{fault.limit:.{digits}f}"]
    if expected in ("overrun",):
        needles += [f"{fault.value * 1e3:.3f} ms", f"{fault.limit * 1e3:.3f} ms"]
    for needle in needles:
        if needle not in message:
            problems.append(f"message lacks {needle!r}: {message}")
    # a backend that failed its read at tick f never got tick f's command: f rows
    rows = f + 1 if damped else min(f + 1, n_writes)
    record = result.record
    if len(record) == 0 or record.to_dict()["tick"][-1] != rows - 1:
        problems.append(f"the fault record does not end with the last tick sent ({rows - 1})")
    if code == 0:
        problems.append("exit code 0 for a fault")

    # 5. nothing lost: log == what the backend saw, every tick up to the fault
    log = result.log
    data_lost = False
    if log is None or log.n != rows:
        data_lost = True
        problems.append(f"log has {None if log is None else log.n} rows, {rows} expected")
    else:
        for i in range(rows):
            if not (np.array_equal(log.q[i], rec.states[i].q) and np.array_equal(log.tau[i], rec.torques[i])):
                data_lost = True
                problems.append(f"log row {i} differs from what the backend saw")
                break
        kept = record.to_dict()
        for r, tick in enumerate(kept["tick"]):
            if tick < rows and not np.array_equal(kept["q"][r], rec.states[tick].q):
                data_lost = True
                problems.append(f"fault record row for tick {tick} differs from the backend's read")
                break
    return FaultOutcome(name, detected, ticks, data_lost, message, stopped, code, expected,
                        problems=problems)
