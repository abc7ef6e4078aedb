"""The one success summary of a learning run (``summary.json``), as pure functions of what happened.

A run is rollout 0 (the noise-free imitation, Kober & Peters' first trial),
learning rollouts 1 … N, evaluations of the learner's mean after some of them,
and optionally the blind baseline: M σ-perturbations of θ0 that learn nothing.
From those the run is judged by

``first_success``
    The first rollout n ≥ 0 whose ball ended in the cup (0: the imitation itself).
``consistent_success``
    The first evaluation point n from which the mean policy succeeded in at least
    :data:`CONSISTENT_NEEDED` of :data:`CONSISTENT_WINDOW` consecutive (noise-free)
    evaluations, i.e. the evaluations after n, n + k, …, n + 9k rollouts (every
    k-th rollout, k = the run's ``eval_every``; evaluations off that schedule,
    a benchmark's curve points, are not counted). A window must be complete: with
    N rollouts, points after N − 9k cannot be judged yet (None).
``success_rate_last_10``
    The share of successes among the last 10 learning rollouts (exploration on).
``blind_first_success``
    The first blind draw that succeeded (1-based; 0 if the imitation did).

Every consumer (``wamctl learn``, the benchmarks, ``tools/compare_runs.py``)
reads this one :class:`RunSummary`; nothing else recomputes these numbers.
Tasks without a success criterion (the reaching benchmarks) report ``None``.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Window of the recent success rate.
RECENT_WINDOW = 10
#: "Consistent success": at least this many successes of the mean …
CONSISTENT_NEEDED = 9
#: … in this many consecutive evaluations.
CONSISTENT_WINDOW = 10


def first_index(flags: Sequence[bool | None], offset: int = 0) -> int | None:
    """``offset`` + the position of the first True in ``flags``, or None."""
    for k, flag in enumerate(flags):
        if flag:
            return offset + k
    return None


def consistent_point(points: Sequence[int], success: Sequence[bool | None],
                     needed: int = CONSISTENT_NEEDED, window: int = CONSISTENT_WINDOW) -> int | None:
    """The first ``points[i]`` with at least ``needed`` successes in ``success[i:i + window]``.

    Parameters
    ----------
    points : sequence of int
        Rollout counts of the evaluations, increasing.
    success : sequence of bool or None
        Their outcomes (None: the task has no success criterion, counted as not a success).
    needed, window : int

    Returns
    -------
    int or None
        None if no complete window qualifies.
    """
    if len(points) != len(success):
        raise ValueError(f"{len(points)} evaluation points but {len(success)} outcomes")
    hits = np.array([bool(s) for s in success], dtype=int)
    for i in range(len(points) - window + 1):
        if hits[i:i + window].sum() >= needed:
            return int(points[i])
    return None


@dataclass
class RunSummary:
    """What a learning run has done so far; see the module docstring.

    Attributes
    ----------
    seed : int or None
    returns : list of float
        Return of rollout 0, 1, 2, … (the index is the rollout number).
    success : list of bool or None
        Per rollout (None: no success criterion).
    failed : list of int
        Rollout numbers stopped by a fault (zero reward, never data).
    lost_attempts : int
        Attempts stopped by transient faults and run again (not data).
    evaluations : list of dict
        ``{"after": n, "value": v, "return": R, "success": s, "noisy": [...]}`` per
        evaluation of the mean, in order (``value`` is the task's curve measure).
    blind_returns, blind_success : list
        Blind draws 1, 2, … (index 0 is draw 1).
    """

    seed: int | None
    returns: list[float] = field(default_factory=list)
    success: list[bool | None] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    lost_attempts: int = 0
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    blind_returns: list[float] = field(default_factory=list)
    blind_success: list[bool | None] = field(default_factory=list)

    # -- filling ---------------------------------------------------------------------------
    def add(self, ret: float, success: bool | None, failed: bool, lost_attempts: int = 0) -> int:
        """Append the next rollout; returns its number."""
        index = len(self.returns)
        self.returns.append(float(ret))
        self.success.append(None if success is None else bool(success))
        self.lost_attempts += int(lost_attempts)
        if failed:
            self.failed.append(index)
        return index

    def add_evaluation(self, evaluation: dict[str, Any]) -> None:
        if self.evaluations and evaluation["after"] <= self.evaluations[-1]["after"]:
            raise ValueError(f"evaluation after {evaluation['after']} rollouts follows one after "
                             f"{self.evaluations[-1]['after']}")
        self.evaluations.append(dict(evaluation))

    def add_blind(self, ret: float, success: bool | None) -> int:
        """Append the next blind draw; returns its (1-based) number."""
        self.blind_returns.append(float(ret))
        self.blind_success.append(None if success is None else bool(success))
        return len(self.blind_returns)

    # -- judging ----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Rollouts stored, rollout 0 included."""
        return len(self.returns)

    @property
    def n_learning(self) -> int:
        """Learning rollouts 1 … N done (rollout 0 not counted)."""
        return max(0, self.n - 1)

    @property
    def has_criterion(self) -> bool:
        return any(s is not None for s in self.success)

    @property
    def first_success(self) -> int | None:
        return first_index(self.success)

    @property
    def consistent_success(self) -> int | None:
        """Judged on the evaluations of the regular schedule only (a benchmark adds others)."""
        regular = [e for e in self.evaluations if e.get("scheduled", True)]
        return consistent_point([e["after"] for e in regular], [e.get("success") for e in regular])

    @property
    def blind_first_success(self) -> int | None:
        if self.success and self.success[0]:
            return 0
        return first_index(self.blind_success, offset=1)

    @property
    def best(self) -> int | None:
        """Number of the rollout with the highest return (first of ties)."""
        return int(np.argmax(self.returns)) if self.returns else None

    def recent_success_rate(self, window: int = RECENT_WINDOW) -> float | None:
        """Share of successes in the last ``window`` learning rollouts (None: none yet)."""
        learning = self.success[1:] if len(self.success) > 1 else []
        if not learning or not self.has_criterion:
            return None
        tail = learning[-window:]
        return sum(bool(s) for s in tail) / len(tail)

    def success_after(self, n: int) -> bool | None:
        """Did the evaluated mean succeed after ``n`` rollouts (the last evaluation at or before n)?"""
        before = [e for e in self.evaluations if e["after"] <= n]
        return before[-1].get("success") if before else None

    # -- documents --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``summary.json``."""
        successes = sum(bool(s) for s in self.success)
        return {"seed": self.seed, "n_rollouts": self.n_learning, "returns": self.returns,
                "success": self.success, "first_success": self.first_success,
                "consistent_success": self.consistent_success,
                "blind_first_success": self.blind_first_success,
                "successes": successes if self.has_criterion else None,
                f"success_rate_last_{RECENT_WINDOW}": self.recent_success_rate(),
                "failed": self.failed, "lost_attempts": self.lost_attempts,
                "best_rollout": self.best, "best_return": max(self.returns) if self.returns else None,
                "evaluations": self.evaluations,
                "blind": {"returns": self.blind_returns, "success": self.blind_success,
                          "successes": sum(bool(s) for s in self.blind_success)}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunSummary:
        """Read ``summary.json`` back (the judged numbers are recomputed, never trusted)."""
        blind = d.get("blind") or {}
        return cls(seed=d.get("seed"), returns=[float(r) for r in d.get("returns", [])],
                   success=list(d.get("success", [])), failed=[int(i) for i in d.get("failed", [])],
                   lost_attempts=int(d.get("lost_attempts") or 0), evaluations=list(d.get("evaluations", [])),
                   blind_returns=[float(r) for r in blind.get("returns", [])],
                   blind_success=list(blind.get("success", [])))

    def final_line(self) -> str:
        """One sentence for the operator."""
        if not self.has_criterion:
            if not self.evaluations:
                return f"{self.n_learning} rollouts"
            last = self.evaluations[-1]
            return f"{self.n_learning} rollouts; the mean's return after {last['after']}: {last['value']:.5g}"
        first = (f"first success at rollout {self.first_success}" if self.first_success is not None
                 else f"no success in {self.n_learning} rollouts")
        parts = [first]
        if self.evaluations:
            consistent = self.consistent_success
            parts.append(f"consistent success of the mean from rollout {consistent}" if consistent is not None
                         else "no consistent success of the mean yet")
        rate = self.recent_success_rate()
        if rate is not None:
            parts.append(f"success rate of the last {min(RECENT_WINDOW, self.n_learning)}: {100 * rate:.0f} %")
        if self.blind_returns:
            blind = self.blind_first_success
            parts.append(f"blind sampling: {sum(bool(s) for s in self.blind_success)} of {len(self.blind_returns)}"
                         + (f", first at {blind}" if blind is not None else ""))
        if self.failed:
            parts.append(f"{len(self.failed)} failed (faults)")
        if self.lost_attempts:
            parts.append(f"{self.lost_attempts} attempt(s) lost to transient faults and repeated")
        return "; ".join(parts)


__all__ = ["CONSISTENT_NEEDED", "CONSISTENT_WINDOW", "RECENT_WINDOW", "RunSummary", "consistent_point",
           "first_index"]
