#!/usr/bin/env python3
"""Tune every learner's open parameters per task on a small grid; write ``tasks/tuning.json``.

Kober & Peters (2008, §3.2): "All open parameters were manually optimized for each
algorithm in order to maximize the performance while not destabilizing the
convergence of the learning process." This script does that reproducibly: for
each task and method it runs every point of a small grid (:data:`GRIDS`) for
``--runs`` learning runs with a shorter budget (:data:`TUNE_BUDGET`) and seeds
disjoint from the benchmark's, scores it, and stores the grid, every score and
the chosen point. ``EpisodicTask.default_hyper`` reads the chosen points.

Score of a grid point (higher is better), from the mean curve over runs at the
log-spaced evaluation points after ≥ 1 rollout, so that both speed and final
level count:

* reaching tasks: mean of −log10(cost) (the paper's log-log view);
* other tasks: mean of the return.

A run that fails (a diverging step size drives θ to inf/NaN) scores −inf and
the error is recorded: such a point "destabilises the convergence".

Exploration magnitudes are grid multipliers of a per-task unit
(:data:`EXPLORATION_UNIT`, in the units of θ: DMP weights, and rad for the
swing-up goal); step sizes are log-spaced.

Usage (from the repository root, ~10 min on 2 cores)::

    PYTHONPATH=$PWD python tools/tune_learning.py [--tasks reach,viapoint] [--methods power,enac]
                                                  [--runs 5] [--workers 2]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tasks import TUNING_FILE, load_task  # noqa: E402
from wamctl.experiment import RunSpec, eval_points, run_learning  # noqa: E402
from wamctl.learners import LEARNERS, hyper_parameters  # noqa: E402

#: Tasks tuned by default (ballcup tunes itself: one learning run there costs minutes).
DEFAULT_TASKS = ("reach", "viapoint", "swingup", "kober1d")
#: Rollouts per tuning run (shorter than the benchmark's budgets).
TUNE_BUDGET = {"reach": 400, "viapoint": 400, "swingup": 200, "kober1d": 400}
#: Root seed of the tuning runs (the benchmark uses --seed 0 by default).
TUNE_SEED = 20_081_208
#: One unit of exploration in θ's units per task (grids multiply it).
EXPLORATION_UNIT: dict[str, Callable[[int], list[float]]] = {
    "reach": lambda n: [100.0] * n,
    "viapoint": lambda n: [300.0] * n,
    "kober1d": lambda n: [math.sqrt(4000.0)] * n,  # Kober's σ² = 4000
    # nine DMP weights, then the goal in rad
    "swingup": lambda n: [300.0] * (n - 1) + [0.3],
}

Grid = list[dict[str, Any]]


def _scaled(unit: list[float], k: float) -> float | list[float]:
    """k × the unit: a scalar when the unit is uniform (the learners broadcast it)."""
    values = [round(k * u, 6) for u in unit]
    return values[0] if len(set(values)) == 1 else values


def _grid_power(unit: list[float]) -> Grid:
    return [{"sigma": _scaled(unit, k)} for k in (0.1, 0.3, 1.0, 3.0)]


def _grid_rwr(unit: list[float]) -> Grid:
    return [{"sigma": _scaled(unit, k)} for k in (0.1, 0.3, 1.0, 3.0)]


def _grid_pibb(unit: list[float]) -> Grid:
    return [{"sigma": _scaled(unit, k)} for k in (0.1, 0.3, 1.0, 3.0)]


def _grid_cmaes(unit: list[float]) -> Grid:
    return [{"sigma": _scaled(unit, k)} for k in (0.1, 0.3, 1.0, 3.0)]


def _grid_gradient(unit: list[float]) -> Grid:
    return [{"sigma": _scaled(unit, k), "alpha": a} for k in (0.1, 0.3, 1.0) for a in (0.01, 0.1, 1.0)]


#: Grid builders per method; only keys the learner actually has are used.
GRIDS: dict[str, Callable[[list[float]], Grid]] = {
    "power": _grid_power, "rwr": _grid_rwr, "pibb": _grid_pibb, "cmaes": _grid_cmaes,
    "fdg": _grid_gradient, "vpg": _grid_gradient, "enac": _grid_gradient,
}


def grid_for(task: str, method: str) -> Grid:
    """The grid of ``method`` on ``task``, restricted to the learner's hyper-parameters."""
    n = load_task(task).initial_params().size
    known = hyper_parameters(method)
    points = []
    for point in GRIDS[method](EXPLORATION_UNIT[task](n)):
        kept = {k: v for k, v in point.items() if k in known}
        if kept not in points:
            points.append(kept)
    return points


def _safe_run(spec: RunSpec) -> tuple[list[float] | None, str | None]:
    try:
        curve = run_learning(spec).curve
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
        return None, f"{type(err).__name__}: {err}"
    if not np.all(np.isfinite(curve)):
        return None, "non-finite return"
    return curve.tolist(), None


def score(curves: list[list[float]], reaching: bool) -> float:
    """Mean over evaluation points ≥ 1 rollout of the mean curve (−log10 cost if reaching)."""
    mean = np.mean(np.asarray(curves, dtype=float), axis=0)[1:]
    if reaching:
        cost = -mean
        if np.any(cost <= 0):
            return -math.inf
        return float(np.mean(-np.log10(cost)))
    return float(np.mean(mean))


def tune(tasks: list[str], methods: list[str], runs: int, workers: int) -> dict[str, Any]:
    children = np.random.SeedSequence(TUNE_SEED).spawn(runs)
    jobs: list[tuple[str, str, int, RunSpec]] = []
    grids: dict[tuple[str, str], Grid] = {}
    for task in tasks:
        points = eval_points(TUNE_BUDGET[task])
        for method in methods:
            grids[task, method] = grid_for(task, method)
            for g, hyper in enumerate(grids[task, method]):
                for r in range(runs):
                    jobs.append((task, method, g, RunSpec(task=task, method=method,
                                                          hyper=tuple(sorted(hyper.items())),
                                                          seed=children[r], rollouts=TUNE_BUDGET[task],
                                                          eval_points=points, run_index=r)))
    print(f"tuning: {len(jobs)} runs on {workers} workers", file=sys.stderr)
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        outcomes = list(pool.map(_safe_run, [job[3] for job in jobs], chunksize=4))
    wall = time.perf_counter() - start
    table: dict[str, Any] = {}
    for task in tasks:
        reaching = load_task(task).is_reaching
        table[task] = {}
        for method in methods:
            rows = []
            for g, hyper in enumerate(grids[task, method]):
                mine = [o for job, o in zip(jobs, outcomes) if job[:3] == (task, method, g)]
                errors = [e for c, e in mine if e is not None]
                curves = [c for c, e in mine if e is None]
                value = -math.inf if errors else score(curves, reaching)
                row: dict[str, Any] = {"hyper": hyper, "score": value if math.isfinite(value) else None,
                                       "final_mean": None if errors else float(np.mean([c[-1] for c in curves]))}
                if errors:
                    row["error"] = errors[0]
                rows.append(row)
            finite = [row for row in rows if row["score"] is not None]
            best = max(finite, key=lambda row: row["score"]) if finite else None
            table[task][method] = {"grid": rows, "chosen": best["hyper"] if best else {},
                                   "chosen_score": best["score"] if best else None}
            print(f"  {task:9s} {method:6s} chosen {best['hyper'] if best else None} "
                  f"score {best['score'] if best else None}", file=sys.stderr)
    table["_meta"] = {t: {"runs": runs, "seed": TUNE_SEED, "budget": TUNE_BUDGET[t],
                          "score": "mean over eval points >= 1 of the mean curve; -log10(cost) if reaching",
                          "exploration_unit": EXPLORATION_UNIT[t](load_task(t).initial_params().size),
                          "methods": methods, "wall_s": round(wall, 1), "workers": workers}
                      for t in tasks}
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--methods", default=",".join(m for m in GRIDS if m in LEARNERS))
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=TUNING_FILE)
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    methods = [m for m in args.methods.split(",") if m]
    for t in tasks:
        if t not in TUNE_BUDGET:
            parser.error(f"argument --tasks: no tuning budget for task {t!r}")
    for m in methods:
        if m not in LEARNERS or m not in GRIDS:
            parser.error(f"argument --methods: unknown method {m!r}")
    if args.runs < 1 or args.workers < 1:
        parser.error("argument --runs/--workers: must be >= 1")
    table = tune(tasks, methods, args.runs, args.workers)
    # merge into an existing file so tuning one method does not forget the others
    old = json.loads(args.out.read_text()) if args.out.exists() else {}
    for task, entries in table.items():
        old.setdefault(task, {}).update(entries)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
