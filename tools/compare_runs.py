#!/usr/bin/env python3
"""Compare `wamctl learn` runs, e.g. the same seed on ``--backend sim`` and ``--backend can``.

Usage::

    python tools/compare_runs.py runs/sim-seed0 runs/can-seed0 [--plot compare.png]

Prints one JSON object: per run its task, method, backend (and CAN settings),
rollouts, first success, consistent success of the mean, the blind
baseline's first success, successes, the success rate and mean return of the
first and last ten rollouts, failed rollouts and attempts lost to transient
faults. ``--plot`` draws the return per rollout of every run (dots, successes
filled, with the running mean of ten) in one figure.

Reads only ``config.json`` and ``summary.json`` (through the one success
summary, :class:`wamctl.summary.RunSummary`: nothing is judged twice); a run
directory without them is named in the error (exit 2).
"""
from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

WINDOW = 10


def load(run: Path) -> dict[str, Any]:
    """``config.json`` and ``summary.json`` of a run directory, checked."""
    out = {}
    for name in ("config.json", "summary.json"):
        path = run / name
        try:
            out[name] = json.loads(path.read_text())
        except FileNotFoundError:
            raise SystemExit(f"compare_runs: {path}: missing (not a `wamctl learn` run directory?)") from None
        except json.JSONDecodeError as err:
            raise SystemExit(f"compare_runs: {path}: not JSON ({err})") from None
    summary = out["summary.json"]
    for field in ("returns", "success"):
        if not isinstance(summary.get(field), list):
            raise SystemExit(f"compare_runs: {run / 'summary.json'}: field {field!r} missing or not a list")
    return out


def describe(run: Path, data: dict[str, Any]) -> dict[str, Any]:
    from wamctl.summary import RunSummary

    config = data["config.json"]
    summary = RunSummary.from_dict(data["summary.json"])
    returns = np.asarray(summary.returns[1:], dtype=float)          # the learning rollouts 1 … N
    success = np.asarray([bool(s) for s in summary.success[1:]], dtype=bool)
    backend = dict(config.get("backend") or {})
    backend.pop("scene", None)
    n = returns.size
    head, tail = slice(0, min(WINDOW, n)), slice(max(0, n - WINDOW), n)
    return {
        "run": str(run), "task": config.get("task"), "method": config.get("method"),
        "backend": backend.pop("name", None), "backend_options": backend,
        "seed": config.get("seed"), "rollouts": int(n), "first_success": summary.first_success,
        "consistent_success": summary.consistent_success, "blind_first_success": summary.blind_first_success,
        "successes": int(success.sum()),
        f"success_rate_first_{WINDOW}": round(float(success[head].mean()), 3) if n else None,
        f"success_rate_last_{WINDOW}": summary.recent_success_rate(WINDOW),
        f"mean_return_first_{WINDOW}": round(float(returns[head].mean()), 4) if n else None,
        f"mean_return_last_{WINDOW}": round(float(returns[tail].mean()), 4) if n else None,
        "best_return": round(float(returns.max()), 4) if n else None,
        "failed": len(summary.failed), "lost_attempts": summary.lost_attempts,
    }


def plot(rows: list[dict[str, Any]], data: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from wamctl.store import atomic_write_bytes

    fig = Figure(figsize=(7.0, 3.8), dpi=100)
    ax = fig.add_subplot()
    for i, (row, d) in enumerate(zip(rows, data)):
        color = f"C{i}"
        returns = np.asarray(d["summary.json"]["returns"], dtype=float)
        success = np.asarray([bool(s) for s in d["summary.json"]["success"]], dtype=bool)
        x = np.arange(returns.size)          # rollout 0 is the noise-free imitation
        label = f"{row['backend']} (seed {row['seed']}): {row['successes']} successes"
        ax.plot(x[~success], returns[~success], "o", ms=3, mfc="none", color=color, alpha=0.6)
        ax.plot(x[success], returns[success], "o", ms=4, color=color, alpha=0.8)
        if returns.size:
            running = np.array([returns[max(0, k - WINDOW + 1):k + 1].mean() for k in range(returns.size)])
            ax.plot(x, running, "-", color=color, label=label)
    ax.set_xlabel("rollout")
    ax.set_ylabel("return (filled: ball in cup)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Ball-in-a-Cup: return per rollout, mean of the last {WINDOW}")
    ax.legend(loc="lower right", fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return atomic_write_bytes(path, buffer.getvalue())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run directories of `wamctl learn`")
    parser.add_argument("--plot", type=Path, default=None, help="write the comparison figure here (PNG)")
    args = parser.parse_args(argv)
    try:
        data = [load(run) for run in args.runs]
    except SystemExit as err:
        print(err, file=sys.stderr)
        return 2
    rows = [describe(run, d) for run, d in zip(args.runs, data)]
    result: dict[str, Any] = {"runs": rows}
    if args.plot is not None:
        result["plot"] = str(plot(rows, data, args.plot))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
