#!/usr/bin/env python3
"""Compare `wamctl learn` runs, e.g. the same seed on ``--backend sim`` and ``--backend can``.

Usage::

    python tools/compare_runs.py runs/sim-seed0 runs/can-seed0 [--plot compare.png]

Prints one JSON object: per run its backend (and CAN settings), rollouts,
first success, successes, the success rate and mean return of the first and
last ten rollouts, failed rollouts and attempts lost to transient faults.
``--plot`` draws the return per rollout of every run (dots, successes filled,
with the running mean of ten) in one figure.

Reads only ``config.json`` and ``summary.json``; a run directory without them
is named in the error (exit 2).
"""
from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

WINDOW = 10


def load(run: Path) -> dict[str, Any]:
    """``config.json`` and ``summary.json`` of a run directory, checked."""
    out = {}
    for name in ("config.json", "summary.json"):
        path = run / name
        try:
            out[name] = json.loads(path.read_text())
        except FileNotFoundError:
            raise SystemExit(f"compare_runs: {path}: missing (not a `wamctl learn` run directory?)")
        except json.JSONDecodeError as err:
            raise SystemExit(f"compare_runs: {path}: not JSON ({err})")
    summary = out["summary.json"]
    for field in ("returns", "success"):
        if not isinstance(summary.get(field), list):
            raise SystemExit(f"compare_runs: {run / 'summary.json'}: field {field!r} missing or not a list")
    return out


def describe(run: Path, data: dict[str, Any]) -> dict[str, Any]:
    config, summary = data["config.json"], data["summary.json"]
    returns = np.asarray(summary["returns"], dtype=float)
    success = np.asarray(summary["success"], dtype=bool)
    backend = dict(config.get("backend") or {})
    n = returns.size
    head, tail = slice(0, min(WINDOW, n)), slice(max(0, n - WINDOW), n)
    return {
        "run": str(run), "backend": backend.pop("name", None), "backend_options": backend,
        "seed": config.get("seed"), "rollouts": int(n), "first_success": summary.get("first_success"),
        "successes": int(success.sum()),
        f"success_rate_first_{WINDOW}": round(float(success[head].mean()), 3) if n else None,
        f"success_rate_last_{WINDOW}": round(float(success[tail].mean()), 3) if n else None,
        f"mean_return_first_{WINDOW}": round(float(returns[head].mean()), 4) if n else None,
        f"mean_return_last_{WINDOW}": round(float(returns[tail].mean()), 4) if n else None,
        "best_return": round(float(returns.max()), 4) if n else None,
        "failed": len(summary.get("failed") or []), "lost_attempts": int(summary.get("lost_attempts") or 0),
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
        success = np.asarray(d["summary.json"]["success"], dtype=bool)
        x = np.arange(1, returns.size + 1)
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
