"""What a learning run shows a person: a progress display on stderr and the run's plot.

Both read the run's one :class:`~wamctl.summary.RunSummary`; nothing here
computes a success figure of its own.
"""
from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import numpy as np

from .episodes import EpisodeResult
from .store import atomic_write_bytes
from .summary import RECENT_WINDOW, RunSummary

log = logging.getLogger(__name__)


def plot_run(summary: RunSummary, path: str | Path, title: str = "Ball-in-a-Cup",
             value_label: str = "return") -> Path:
    """The learning plot of one run (a one-run Fig. 5, with the baseline), written atomically.

    Top: the return of every rollout (filled: success), the blind baseline's draws
    (grey), the evaluated return of the learner's mean (line; filled markers:
    the mean succeeded), and first / consistent success. Bottom (tasks with a
    success criterion): cumulative successes of learning and of blind sampling.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    returns = np.asarray(summary.returns, dtype=float)
    rollouts = np.arange(returns.size)
    success = np.array([bool(s) for s in summary.success], dtype=bool)
    criterion = summary.has_criterion
    fig = Figure(figsize=(7.2, 5.4 if criterion else 3.8), dpi=100)
    axes = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1)) if criterion else [fig.add_subplot()]
    ax = axes[0]
    blind = np.asarray(summary.blind_returns, dtype=float)
    if blind.size:
        blind_ok = np.array([bool(s) for s in summary.blind_success], dtype=bool)
        x = np.arange(1, blind.size + 1)
        ax.plot(x[~blind_ok], blind[~blind_ok], ".", ms=3, color="0.7", label="blind draw θ0 + σε")
        ax.plot(x[blind_ok], blind[blind_ok], "x", ms=5, color="0.3", label="blind draw, ball in cup")
    ax.plot(rollouts[~success], returns[~success], "o", ms=3, mfc="none", color="tab:blue", label="rollout")
    if criterion:
        ax.plot(rollouts[success], returns[success], "o", ms=4, color="tab:green", label="rollout, ball in cup")
    if summary.evaluations:
        after = np.array([e["after"] for e in summary.evaluations])
        values = np.array([e["value"] for e in summary.evaluations], dtype=float)
        ax.plot(after, values, "-", color="tab:orange", lw=1.4, label="learned mean (noise-free)")
        ok = np.array([bool(e.get("success")) for e in summary.evaluations], dtype=bool)
        if criterion and ok.any():
            ax.plot(after[ok], values[ok], "s", ms=4, color="tab:orange")
    for n, style, label in ((summary.first_success, "--", "first success"),
                            (summary.consistent_success, "-", "consistent success")):
        if n is not None:
            ax.axvline(n, color="tab:green", lw=0.9, ls=style, label=f"{label} ({n})")
    ax.set_ylabel(value_label)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="x-small", ncol=2)
    if criterion:
        ax.set_ylim(-0.02, 1.02)
        low = axes[1]
        low.step(rollouts, np.cumsum(success), where="post", color="tab:green", label="learning")
        if blind.size:
            low.step(np.arange(0, blind.size + 1),
                     np.concatenate([[int(success[:1].sum())],
                                     int(success[:1].sum()) + np.cumsum(summary_blind_ok(summary))]),
                     where="post", color="0.4", ls="--", label="blind sampling")
        low.set_ylabel("successes so far")
        low.set_xlabel("rollout")
        low.grid(alpha=0.3)
        low.legend(loc="upper left", fontsize="x-small")
    else:
        ax.set_xlabel("rollout")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return atomic_write_bytes(path, buffer.getvalue())


def summary_blind_ok(summary: RunSummary) -> np.ndarray:
    """The blind draws' successes as 0/1 integers."""
    return np.array([int(bool(s)) for s in summary.blind_success], dtype=int)


class RichProgress:
    """A rich progress display on stderr: rollouts, last and best return, successes, the mean.

    Use as a context manager; pass :meth:`update` as the manager's ``on_rollout``,
    :meth:`evaluated` as ``on_evaluation`` and :meth:`blind` for the baseline.
    """

    def __init__(self, total: int, done: int = 0, description: str = "learning", blind: int = 0,
                 blind_done: int = 0) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        from .cli.common import progress_shown

        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                                 console=self.console, transient=False, disable=not progress_shown())
        self.task = self.progress.add_task(description, total=total, completed=done, status="")
        self.blind_task = (self.progress.add_task("blind baseline", total=blind, completed=blind_done, status="")
                           if blind else None)
        self._mean = ""

    def __enter__(self) -> RichProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def notify(self, message: str) -> None:
        """An operator message: a warning of this module's logger.

        While the bars are live, rich catches what is written to ``sys.stderr`` (the
        command line's log handler writes there at each record) and prints it above them.
        """
        log.warning("%s", message)

    def update(self, index: int, episode: EpisodeResult, summary: RunSummary) -> None:
        best = np.nanmax(summary.returns)
        successes = sum(bool(s) for s in summary.success)
        status = f"return {episode.ret:.3f}  best {best:.3f}"
        if summary.has_criterion:
            status += f"  successes {successes}"
        status += self._mean + ("  [red]FAILED[/red]" if episode.failed else "")
        self.progress.update(self.task, completed=max(0, index), status=status)
        if episode.failed:   # the bar's next update overwrites FAILED: the reason stays above it
            fault = episode.info.get("fault") or {}
            reason = fault.get("message") or fault.get("quantity") or "no reason recorded"
            log.warning("rollout %d failed (reward 0, kept in the run): %s", index, reason)

    def evaluated(self, evaluation: dict[str, Any], summary: RunSummary) -> None:
        ok = evaluation.get("success")
        self._mean = f"  mean {evaluation['value']:.3f}" + ("" if ok is None else (" ✓" if ok else " ✗"))

    def blind(self, index: int, episode: EpisodeResult, summary: RunSummary | None = None) -> None:
        if self.blind_task is not None:
            hits = "" if summary is None else f"successes {sum(bool(s) for s in summary.blind_success)}"
            self.progress.update(self.blind_task, completed=index, status=hits)

    def final(self, summary: RunSummary) -> None:
        self.console.print(summary.final_line())


__all__ = ["RECENT_WINDOW", "RichProgress", "plot_run"]
