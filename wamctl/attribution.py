"""Whose fault was it: the host's, seen by the independent probe, or ours.

A probe wake-up ``L`` late at ``t`` means that probe thread was kept from
running during ``[t - L, t]`` (:mod:`wamctl.probe`). A fault of the loop has
a moment (``Fault.wall_ns``, the same ``CLOCK_MONOTONIC``) and a span before
it in which its cause lies (a stall: its hold). Where the two overlap, the
host held up an independent real-time process at that moment too: the
fault is the host's; where the probe covered the span and ran on time
throughout, it is ours.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .probe import ProbeReport


@dataclass(frozen=True)
class Attribution:
    """Who caused a fault (:func:`attribute`).

    Attributes
    ----------
    cause : str
        ``"host"``: the probe was held up at that moment too; ``"ours"``: the
        probe ran on time throughout; ``"unknown"``: no probe covered the moment.
    probe_late_us : float or None
        The probe's worst lateness overlapping the fault [µs].
    """

    cause: str
    probe_late_us: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"cause": self.cause, "probe_late_us": self.probe_late_us}


def attribute(when_ns: int, span_ns: int, wakeups: np.ndarray, window: tuple[int, int], *,
              slack_ns: int = 0, min_late_ns: int = 0) -> Attribution:
    """Attribute a fault seen at ``when_ns`` whose cause lies in ``[when - span, when]``.

    A probe wake-up at ``t`` that was ``L`` late means the probe was kept from
    running during ``[t - L, t]``. If such an interval overlaps the fault's
    (widened by ``slack_ns`` each side for the two processes' clock reads), the
    host held up an independent real-time process at that moment: ``"host"``.
    If the probe covered the fault's interval and ran on time throughout:
    ``"ours"``. If its window does not cover the interval: ``"unknown"``.

    Parameters
    ----------
    when_ns : int
        When the fault was seen (``time.monotonic_ns``) [ns].
    span_ns : int
        How long before that its cause could lie (a stall: the hold) [ns], >= 0.
    wakeups : ndarray, shape (n, 2) or (n, 3)
        The probe's late wake-ups ``(wake time, lateness[, CPU])`` [ns].
    window : (int, int)
        The probe's coverage ``(start, end)`` [ns].
    slack_ns : int
        Tolerance on each side [ns].
    min_late_ns : int
        Only a probe wake-up at least this late counts (a stall that could explain
        the fault: a 0.3 ms hiccup of the probe does not explain a 25 ms hold).
    """
    lo, hi = when_ns - max(0, span_ns) - slack_ns, when_ns + slack_ns
    w = np.asarray(wakeups, dtype=np.int64)
    w = w.reshape(len(w), -1) if w.size else np.zeros((0, 2), dtype=np.int64)
    if w.size and min_late_ns > 0:
        w = w[w[:, 1] >= min_late_ns]
    if w.size:
        held_from = w[:, 0] - w[:, 1]
        overlap = (held_from <= hi) & (w[:, 0] >= lo)
        if overlap.any():
            return Attribution("host", round(float(w[overlap, 1].max()) / 1e3, 1))
    start, end = window
    if start > when_ns - max(0, span_ns) or end < when_ns:
        return Attribution("unknown")
    return Attribution("ours")


def match_events(events: np.ndarray, wakeups: np.ndarray, window: tuple[int, int], *,
                 slack_ns: int = 0) -> dict[str, int]:
    """Attribute each of the loop's late events ``(time, lateness)`` [ns]; count the causes
    (the host's if the probe was held at least half as long at that moment)."""
    counts = {"host": 0, "ours": 0, "unknown": 0}
    for when, late in np.asarray(events, dtype=np.int64).reshape(-1, 2):
        counts[attribute(int(when), int(late), wakeups, window, slack_ns=slack_ns,
                         min_late_ns=int(late) // 2).cause] += 1
    return counts


#: Backend faults of timing (replies late or missing): the host's only if the probe was
#: held at least this fraction of a period (the reply deadline is half a period by default).
TIMING_FAULTS = frozenset({"puck_silent", "late_reply"})
TIMING_FRACTION = 0.25
#: ... judged over this many periods before them (``--max-missed`` up to 7, and the deadline).
TIMING_SPAN = 8


def significant_late_ns(fault: dict[str, Any], period: float) -> int:
    """How late a probe wake-up must be to explain ``fault`` [ns]: half of a stall's
    excess hold (quantity ``"overrun"``, ``value`` the hold [s]), a quarter period for
    late or missing replies, the probe's trigger otherwise (any late wake-up)."""
    value = fault.get("value")
    if fault.get("quantity") == "overrun" and isinstance(value, float) and math.isfinite(value):
        return max(0, round(0.5 * (value - period) * 1e9))
    if fault.get("quantity") in TIMING_FAULTS:
        return round(TIMING_FRACTION * period * 1e9)
    return 0


# -- what the real-time session adds to a result -----------------------------------------------
def faults_in(node: Any) -> list[dict[str, Any]]:
    """Every fault record (a dict with ``quantity``, ``message`` and ``wall_ns``) in ``node``."""
    found: list[dict[str, Any]] = []
    if isinstance(node, dict):
        if {"quantity", "message", "wall_ns"} <= node.keys():
            found.append(node)
        for value in node.values():
            found += faults_in(value)
    elif isinstance(node, (list, tuple)):
        for value in node:
            found += faults_in(value)
    return found


def attribute_faults(faults: list[dict[str, Any]], report: ProbeReport) -> None:
    """Add ``cause`` and ``probe_late_us`` to each fault record (a dict with ``quantity``,
    ``message`` and ``wall_ns``) against ``report``'s late wake-ups and window.

    A stall (quantity ``"overrun"``) is judged over its hold (``value`` [s]),
    late or missing replies over the :data:`TIMING_SPAN` periods before them (the
    ``--max-missed`` ticks in a row that make the fault), any other fault over the
    two periods before it; only probe wake-ups late enough to explain it count
    (:func:`significant_late_ns`).
    """
    window = (report.start_ns, report.end_ns)
    slack = round(report.period * 1e9)
    for fault in faults:
        when = fault.get("wall_ns")
        if when is None:
            continue
        value = fault.get("value")
        if fault.get("quantity") == "overrun" and isinstance(value, float) and math.isfinite(value):
            span = value
        elif fault.get("quantity") in TIMING_FAULTS:
            span = TIMING_SPAN * report.period
        else:
            span = 2 * report.period
        fault.update(attribute(int(when), round(span * 1e9), report.wakeups, window, slack_ns=slack,
                               min_late_ns=significant_late_ns(fault, report.period)).as_dict())


def annotate(result: Any, report: ProbeReport, faults_against: ProbeReport | None = None) -> None:
    """Add the probe's figures to ``result.info`` and a ``cause`` to each of its faults.

    ``report`` covers the result's window (its figures go into ``info["host_probe"]``);
    the faults are attributed against ``faults_against`` if given (e.g. the late
    wake-ups since the previous window ended: a fault of the time between two
    windows is attributed too), else against ``report``.
    """
    info = getattr(result, "info", None)
    if not isinstance(info, dict):
        return
    info["host_probe"] = report.as_dict()
    attribute_faults(faults_in({k: v for k, v in info.items() if k != "host_probe"}),
                     report if faults_against is None else faults_against)


#: What each cause means, for the operator.
CAUSES = {"host": "the host probe was held up at that moment too ({late} µs late): a stall of the host, "
                  "not of wamctl",
          "ours": "the host probe ran on time throughout: not the host's stall",
          "unknown": "no probe covered that moment"}


def explain(fault: dict[str, Any]) -> str:
    """``"cause: host (the host probe was held up ...)"`` for an attributed fault record ("" if none)."""
    cause = fault.get("cause")
    if cause not in CAUSES:
        return ""
    return f"cause: {cause} ({CAUSES[cause].format(late=fault.get('probe_late_us'))})"


def fault_lines(info: dict[str, Any]) -> list[str]:
    """One sentence per attributed fault of an episode's ``info``: its message and cause
    (the faults of the hold between episodes, told when they happen, are left out)."""
    lines = []
    for key, value in info.items():
        if key in ("host_probe", "standby_faults"):
            continue
        for fault in faults_in(value):
            why = explain(fault)
            if not why:
                continue
            where = f"attempt {fault['attempt']} " if "attempt" in fault else ""
            phase = f"in the {fault['phase']} " if "phase" in fault else ""
            lines.append(f"{where}{phase}stopped: {fault['message']}; {why}")
    return lines
