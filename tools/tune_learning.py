#!/usr/bin/env python3
r"""Tune every learner's open parameters per task on a small grid; write ``tasks/tuning.json``.

Kober & Peters (2008, §3.2): "All open parameters were manually optimized for each
algorithm in order to maximize the performance while not destabilizing the
convergence of the learning process." This script does that reproducibly: for
each task and method it runs every point of a small grid (:func:`grid_for`, then
the best point's neighbours, :func:`refine`) for
``--runs`` learning runs with the benchmark's budget (:data:`TUNE_BUDGET`) and seeds
disjoint from the benchmark's, scores it, and stores the grid, every score and
the chosen point. ``EpisodicTask.default_hyper`` reads the chosen points.

Score of a grid point (higher is better), ONE criterion for every method and task:
the area under the learning curve on the paper's axes, per run, averaged over runs,

.. math::
    S = \frac{1}{R}\sum_{r=1}^{R} \frac{1}{\log N - \log n_0}
        \int_{\log n_0}^{\log N} y_r(n)\, d\log n,

with :math:`y = -\log_{10}(\text{cost})` on the reaching tasks (Kober's Fig. 1 is
log-log) and y = the return elsewhere (the swing-up's exp-transformed return, Fig. 3),
:math:`n_0` = :data:`SCORE_FROM` = 20 rollouts (Fig. 1 omits the first 20) and N the
budget; y is interpolated linearly in log n between the evaluation points. Every decade
of rollouts weighs the same, so a method scores well only if it reaches a good level
early *and* keeps improving to the end: "reaches the final level in fewer rollouts"
and the final level itself, as the acceptance reads. (The previous score averaged the
mean curve over the evaluation points from rollout 1 on, which weighed the first
decade — where batch methods have not updated yet — as much as the last.)

A point scores −inf (and the reason is recorded) if any of its runs fails (a
diverging step size drives θ to inf/NaN) or ends with a lower return than θ0:
such a point "destabilises the convergence". The best point must then also
survive :data:`CHECK_RUNS` fresh runs, else the next best is checked.

Exploration magnitudes are grid multipliers of a per-task unit
(:data:`EXPLORATION_UNIT`, in the units of θ: DMP weights, and rad for the
swing-up goal); step sizes are log-spaced.

Ball-in-a-Cup (``--tasks ballcup``) is judged by what its table reports, success,
with ONE criterion for every method: the mean over runs of the share of the
learner's mean's evaluations (after rollouts 0, 5, …, 200) in which the ball ends
in the cup — the area under the mean's success curve, so "consistent early"
scores best — ties broken by the area of the return curve above. A run there
costs minutes, so each method gets one small grid (:func:`ballcup_grid`) on
:data:`BALLCUP_TUNE_RUNS` runs, no refinement and no stability stage, and the
seeds (``TUNE_SEED``'s children) are disjoint from the benchmark's
(``--seed 0``'s children) and from ``wamctl learn --seed 1 … 20``.

Usage (from the repository root; reach, viapoint and swingup × the paper's five methods
take ≈ 20–25 min on 2 cores shared with other work, PoWER's rollouts being the dearest)::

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
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from wamctl.errors import LearningError  # noqa: E402
from wamctl.experiment import RunSpec, eval_points, run_learning  # noqa: E402
from wamctl.learners import LEARNERS  # noqa: E402
from wamctl.tasks import TUNING_FILE, load_task  # noqa: E402

#: Tasks tuned by default (ballcup tunes itself: one learning run there costs minutes).
DEFAULT_TASKS = ("reach", "viapoint", "swingup", "kober1d")
#: Rollouts per tuning run: the benchmark's own budgets. (Half budgets chose eNAC and
#: FDG step sizes that were stable for 1000 rollouts and diverged in some runs by 2000.)
TUNE_BUDGET = {"reach": 2000, "viapoint": 2000, "swingup": 500, "kober1d": 1000, "ballcup": 200}
#: Runs per grid point on Ball-in-a-Cup, and how often its mean is evaluated there.
BALLCUP_TUNE_RUNS = 3
BALLCUP_EVAL_EVERY = 5
#: Root seed of the tuning runs (the benchmark uses --seed 0 by default).
TUNE_SEED = 20_081_208
#: One unit of parameter-space exploration per task, in θ's units (DMP weights; the
#: swing-up's last parameter is its goal, in rad). Grids multiply it.
EXPLORATION_UNIT: dict[str, Callable[[int], list[float]]] = {
    "reach": lambda n: [100.0] * n,
    "viapoint": lambda n: [300.0] * n,
    "kober1d": lambda n: [math.sqrt(4000.0)] * n,  # Kober's σ² = 4000
    "swingup": lambda n: [300.0] * (n - 1) + [0.3],
}
#: The score integrates the curve from this many rollouts on (Kober's Fig. 1 omits the first 20).
SCORE_FROM = 20
#: The criterion, as stored in tasks/tuning.json.
CRITERION = (f"mean over runs of the area under the run's curve on log10(rollouts) from {SCORE_FROM} to the "
             "budget, normalised by the log range; curve = -log10(cost) on reaching tasks, the return "
             "otherwise; points with a failed run or a run ending below theta0 are excluded")
BALLCUP_CRITERION = ("mean over runs of the share of the learner's mean's evaluations (after 0, 5, ..., 200 "
                     "rollouts) in which the ball ends in the cup, ties broken by the mean evaluated return; "
                     "points with a failed run are excluded")
#: Samples of the uniform log-rollout grid on which the area is taken.
AREA_SAMPLES = 400
#: Half-decade grids of exploration multipliers, decade grids of step sizes.
SIGMA_FACTORS = (0.03, 0.1, 0.3, 1.0, 3.0)
ACTION_NOISE_FACTORS = (0.001, 0.01, 0.1, 1.0)  # white noise per step on the forcing term
STEP_SIZES = tuple(10.0 ** k for k in range(-3, 9))  # Kober: FD 1e5, eNAC 1e8
#: Sizes of PoWER's and RWR's importance samplers (Kober: 10).
POWER_N_BEST = (3, 5, 10, 20)
#: A run "ends below θ0" if its final return is lower by more than this fraction of |R(θ0)|.
STABILITY_TOLERANCE = 1e-3
#: Stage 3: fresh runs that the chosen point must survive, and how many fall-backs to try.
CHECK_RUNS = 20
CHECK_TRIES = 10
#: Stage 2 refines the best stage-1 point by these factors on its refined key.
REFINE = {"step_size": (10 ** -0.5, 10 ** 0.5), "sigma": (10 ** -0.25, 10 ** 0.25)}

Grid = list[dict[str, Any]]


def _scaled(unit: list[float], k: float) -> float | list[float]:
    """k × the unit: a scalar when the unit is uniform (the learners broadcast it)."""
    values = [float(f"{k * u:.6g}") for u in unit]
    return values[0] if len(set(values)) == 1 else values


def grid_for(method: str, unit: list[float]) -> Grid:
    """Stage-1 grid of ``method`` for a task whose exploration unit is ``unit``.

    Parameter-space explorers (PoWER, PI^BB, CMA-ES) get σ = k·unit, PoWER and PI^BB
    with and without their own exploration adaptation (PoWER also per-step Q or
    return weighting and the importance sampler's size); action-noise learners (VPG,
    eNAC, RWR) explore one scalar σ per step on the forcing term, in units of the
    weights' unit (eNAC with 2n or 4n rollouts per update, RWR with 3/5/10/20 best);
    FDG perturbs parameter k by U(−δ_k, δ_k), δ = k·unit, with n + 1 or 2n rollouts.
    """
    weight_unit = unit[0]
    n = len(unit)
    if method == "power":  # Kober's samples 1 (Q, constant σ) and 2 (return, adapted σ) and their mixes
        return [{"sigma": _scaled(unit, k), "adapt_variance": adapt, "weighting": weighting, "n_best": best}
                for adapt in (False, True) for weighting in ("q", "return") for best in POWER_N_BEST
                for k in SIGMA_FACTORS]
    if method == "pibb":
        return [{"sigma": _scaled(unit, k), "adapt_covariance": adapt}
                for adapt in (False, True) for k in SIGMA_FACTORS]
    if method == "cmaes":
        uniform = len(set(unit)) == 1
        return [{"sigma": float(f"{k * weight_unit:.6g}")}
                | ({} if uniform else {"options": {"CMA_stds": [u / weight_unit for u in unit]}})
                for k in SIGMA_FACTORS]
    if method == "rwr":
        return [{"sigma": float(f"{k * weight_unit:.6g}"), "n_best": best}
                for best in POWER_N_BEST for k in (0.01, 0.03) + SIGMA_FACTORS]
    if method == "vpg":
        return [{"sigma": float(f"{k * weight_unit:.6g}"), "step_size": a}
                for k in ACTION_NOISE_FACTORS for a in STEP_SIZES]
    if method == "enac":
        # 2n rollouts per update as Kober's eNAC sample: with the minimal n + 1 the
        # regression is exactly determined and an occasional near-singular batch
        # throws θ far off for any step size (1 of 20 reach runs at every α).
        return [{"sigma": float(f"{k * weight_unit:.6g}"), "step_size": a, "batch_size": m * n}
                for m in (2, 4) for k in ACTION_NOISE_FACTORS for a in STEP_SIZES]
    if method == "fdg":  # δ per parameter in the task's unit (the swing-up goal is in rad)
        return [{"perturbation": _scaled(unit, k), "step_size": a, "batch_size": m}
                for m in (n + 1, 2 * n) for k in (0.001, 0.01, 0.1, 1.0) for a in STEP_SIZES]
    raise KeyError(method)


def ballcup_grid(method: str) -> Grid:
    """The one Ball-in-a-Cup grid per method (DMP weights in forcing units, 7 × 31 of them).

    Parameter-space σ (PoWER, PI^BB, CMA-ES) around the scale at which blind
    sampling starts to succeed (``wamctl bench ballcup``: ~0.5 % at σ = 4, ~12 % at
    10); per-step action noise (eNAC, RWR) a few times larger, since a basis
    function averages it over its ~40 steps.
    """
    n = 7 * 31
    if method == "power":
        return [{"sigma": [k] * n, "n_best": best, "adapt_variance": adapt, "weighting": "q",
                 "w_form": "diagonal", "exploration": "episode"}
                for k in (5.0, 7.0, 10.0) for best in (3, 10) for adapt in (False, True)]
    if method == "pibb":
        return [{"sigma": k, "adapt_covariance": adapt} for k in (5.0, 10.0) for adapt in (False, True)]
    if method == "cmaes":
        return [{"sigma": k} for k in (5.0, 10.0, 20.0)]
    if method == "rwr":
        return [{"sigma": k, "n_best": 10} for k in (30.0, 100.0, 300.0)]
    if method == "enac":
        return [{"sigma": k, "step_size": a, "batch_size": 50} for k in (30.0, 100.0) for a in (10.0, 100.0, 1000.0)]
    raise KeyError(f"no Ball-in-a-Cup grid for {method!r}")


def ballcup_score(summaries: list[dict[str, Any]]) -> tuple[float, float]:
    """:data:`BALLCUP_CRITERION` of a point's runs (their ``RunSummary`` documents)."""
    shares = [np.mean([bool(e["success"]) for e in s["evaluations"]]) for s in summaries]
    values = [np.mean([float(e["value"]) for e in s["evaluations"]]) for s in summaries]
    return float(np.mean(shares)), float(np.mean(values))


def _ballcup_run(spec: RunSpec) -> tuple[dict[str, Any] | None, str | None]:
    try:
        return run_learning(spec).summary, None
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, LearningError) as err:
        return None, f"{type(err).__name__}: {err}"[:200]


def tune_ballcup(methods: list[str], runs: int, workers: int) -> dict[str, Any]:
    """Every method's :func:`ballcup_grid` on ``runs`` tuning seeds, scored by :data:`BALLCUP_CRITERION`."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    start = time.perf_counter()
    budget = TUNE_BUDGET["ballcup"]
    children = np.random.SeedSequence(TUNE_SEED).spawn(runs)
    points = [(m, h) for m in methods for h in ballcup_grid(m)]
    specs = [RunSpec(task="ballcup", method=m, hyper=tuple(sorted(h.items())), seed=children[r], rollouts=budget,
                     eval_points=(0, budget), run_index=r, eval_every=BALLCUP_EVAL_EVERY)
             for m, h in points for r in range(runs)]
    print(f"tuning ballcup: {len(points)} points × {runs} runs on {workers} workers", file=sys.stderr)
    outcomes: list[Any] = [None] * len(specs)
    with ProcessPoolExecutor(max_workers=workers) as pool, Progress(
            TextColumn("tuning ballcup"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            console=Console(stderr=True)) as progress:
        bar = progress.add_task("runs", total=len(specs))
        futures = {pool.submit(_ballcup_run, spec): i for i, spec in enumerate(specs)}
        for future in as_completed(futures):
            outcomes[futures[future]] = future.result()
            progress.advance(bar)
    table: dict[str, Any] = {}
    for method in methods:
        rows = []
        for p, (m, hyper) in enumerate(points):
            if m != method:
                continue
            mine = outcomes[p * runs:(p + 1) * runs]
            errors = [e for _, e in mine if e is not None]
            summaries = [s for s, e in mine if e is None]
            share, value = ballcup_score(summaries) if not errors else (None, None)
            rows.append({"hyper": _compact(hyper), "score": share, "tie_break": value,
                         "consistent_success": [s["consistent_success"] for s in summaries],
                         "first_success": [s["first_success"] for s in summaries],
                         **({"error": errors[0]} if errors else {})})
        scored = [r for r in rows if r["score"] is not None]
        best = max(scored, key=lambda r: (r["score"], r["tie_break"])) if scored else None
        chosen = next(h for m, h in points if m == method and _compact(h) == best["hyper"]) if best else {}
        table[method] = {"grid": rows, "chosen": chosen, "chosen_score": best["score"] if best else None,
                         "criterion": BALLCUP_CRITERION}
        print(f"  ballcup   {method:6s} score {table[method]['chosen_score']!s:>8} chosen "
              f"{best['hyper'] if best else None}", file=sys.stderr)
    wall = time.perf_counter() - start
    meta = {"runs": runs, "seed": TUNE_SEED, "budget": budget, "score": BALLCUP_CRITERION,
            "eval_every": BALLCUP_EVAL_EVERY, "last_tuning_wall_s": round(wall, 1), "workers": workers}
    return {"ballcup": table, "_meta": {"ballcup": meta}}


def _compact(hyper: dict[str, Any]) -> dict[str, Any]:
    """A grid point as stored in the table: a uniform σ list written as its one value."""
    out = dict(hyper)
    sigma = out.get("sigma")
    if isinstance(sigma, list) and len(set(sigma)) == 1:
        out["sigma"] = f"{sigma[0]:g} x {len(sigma)}"
    return out


def refine(point: dict[str, Any]) -> Grid:
    """Stage-2 neighbours of the best stage-1 point (step size if it has one, else σ)."""
    key = "step_size" if "step_size" in point else "sigma"
    out = []
    for factor in REFINE[key]:
        value = point[key]
        scaled = [float(f"{factor * v:.6g}") for v in value] if isinstance(value, list) \
            else float(f"{factor * value:.6g}")
        out.append(point | {key: scaled})
    return out


#: Methods this script can tune.
METHODS = ("power", "enac", "vpg", "fdg", "rwr", "pibb", "cmaes")
#: Methods with a Ball-in-a-Cup grid (FDG and VPG need ≥ 218 rollouts per update there).
BALLCUP_METHODS = ("power", "enac", "rwr", "pibb", "cmaes")


def _safe_run(spec: RunSpec) -> tuple[list[float] | None, str | None]:
    with np.errstate(all="ignore"):  # a diverging step size overflows; that is its score
        try:
            curve = run_learning(spec).curve
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, LearningError) as err:
            return None, f"{type(err).__name__}: {err}"[:200]
    if not np.all(np.isfinite(curve)):
        return None, "non-finite return"
    return curve.tolist(), None


def score(curves: list[list[float]], points: tuple[int, ...], reaching: bool,
          start: int = SCORE_FROM) -> float:
    """The tuning criterion (module docstring): mean over runs of the normalised area
    under y(log n) from ``start`` to the budget.

    Parameters
    ----------
    curves : list of list of float, shape (runs, len(points))
        Returns of the mean policy at ``points``.
    points : tuple of int
        Rollout counts, increasing, ending at the budget N > ``start``.
    reaching : bool
        y = −log10(−return) if True (a cost ≤ 0 scores −inf), else the return.
    """
    values = np.asarray(curves, dtype=float)
    if reaching:
        if np.any(values >= 0):
            return -math.inf
        values = -np.log10(-values)
    x = np.asarray(points, dtype=float)
    log_n = np.linspace(math.log10(start), math.log10(x[-1]), AREA_SAMPLES)
    log_x = np.log10(np.maximum(x, 0.5))                 # point 0 (θ0) sits left of rollout 1
    areas = [np.mean(np.interp(log_n, log_x, y)) for y in values]   # uniform grid: area / range
    return float(np.mean(areas))


def _map_with_progress(pool: ProcessPoolExecutor, specs: list[RunSpec]) -> list[tuple[list[float] | None, str | None]]:
    """``_safe_run`` over ``specs`` on ``pool``, in order, with a progress bar on stderr."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    futures = {pool.submit(_safe_run, spec): i for i, spec in enumerate(specs)}
    out: list[Any] = [None] * len(specs)
    with Progress(TextColumn("tuning"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True)) as progress:
        bar = progress.add_task("runs", total=len(specs))
        for future in as_completed(futures):
            out[futures[future]] = future.result()
            progress.advance(bar)
    return out


def _evaluate(points: list[tuple[str, str, dict[str, Any]]], runs: int,
              pool: ProcessPoolExecutor, seed: int = TUNE_SEED) -> list[dict[str, Any]]:
    """Score every (task, method, hyper) point over ``runs`` seeded runs; one row per point."""
    children = np.random.SeedSequence(seed).spawn(runs)
    specs = [RunSpec(task=task, method=method, hyper=tuple(sorted(hyper.items())), seed=children[r],
                     rollouts=TUNE_BUDGET[task], eval_points=eval_points(TUNE_BUDGET[task]), run_index=r)
             for task, method, hyper in points for r in range(runs)]
    outcomes = _map_with_progress(pool, specs)
    rows = []
    for p, (task, _method, hyper) in enumerate(points):
        mine = outcomes[p * runs:(p + 1) * runs]
        errors = [e for c, e in mine if e is not None]
        curves = [c for c, e in mine if e is None]
        if not errors:
            worse = [c for c in curves if c[-1] < c[0] - STABILITY_TOLERANCE * abs(c[0])]
            if worse:  # a run that ends below θ0's return: the step "destabilises the convergence"
                errors = [f"unstable: {len(worse)} of {runs} runs ended below the initial return"]
        value = -math.inf if errors else score(curves, eval_points(TUNE_BUDGET[task]), load_task(task).is_reaching)
        row: dict[str, Any] = {"hyper": hyper, "score": value if math.isfinite(value) else None,
                               "final_mean": None if errors else float(np.mean([c[-1] for c in curves]))}
        if errors:
            row["error"] = errors[0]
        rows.append(row)
    return rows


def _best(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    finite = [row for row in rows if row["score"] is not None]
    return max(finite, key=lambda row: row["score"]) if finite else None


def _check_stability(results: dict[tuple[str, str], list[dict[str, Any]]],
                     pool: ProcessPoolExecutor) -> dict[tuple[str, str], dict[str, Any] | None]:
    """Stage 3: re-run each best point with :data:`CHECK_RUNS` fresh seeds; if one of them
    fails or ends below θ0, mark the row and fall back to the next best, up to
    :data:`CHECK_TRIES` times (rare divergences of a fixed step size hide in 5 runs).
    If none survives, the best-scoring point is kept; its row's ``check`` says why."""
    chosen: dict[tuple[str, str], dict[str, Any] | None] = {}
    pending = {pair: sorted((r for r in rows if r["score"] is not None), key=lambda r: -r["score"])
               for pair, rows in results.items()}
    for _ in range(CHECK_TRIES):
        todo = [pair for pair in pending if pair not in chosen and pending[pair]]
        if not todo:
            break
        print(f"tuning stage 3: stability check of {len(todo)} points × {CHECK_RUNS} runs", file=sys.stderr)
        checks = _evaluate([(*pair, pending[pair][0]["hyper"]) for pair in todo], CHECK_RUNS, pool,
                           seed=TUNE_SEED + 1)
        for pair, check in zip(todo, checks):
            row = pending[pair].pop(0)
            row["check"] = "stable" if check["score"] is not None else check.get("error", "unstable")
            if check["score"] is not None:
                chosen[pair] = row
    for pair, rows in results.items():
        if pair not in chosen:  # nothing survived: the best-scoring point, flagged by its "check"
            chosen[pair] = _best(rows)
    return chosen


def tune(tasks: list[str], methods: list[str], runs: int, workers: int) -> dict[str, Any]:
    """Three stages per (task, method): the grid, the best point's neighbours, a stability check."""
    start = time.perf_counter()
    units = {t: EXPLORATION_UNIT[t](load_task(t).initial_params().size) for t in tasks}
    pairs = [(t, m) for t in tasks for m in methods]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        stage1 = {pair: [(*pair, h) for h in grid_for(pair[1], units[pair[0]])] for pair in pairs}
        flat = [p for pair in pairs for p in stage1[pair]]
        print(f"tuning stage 1: {len(flat)} points × {runs} runs on {workers} workers", file=sys.stderr)
        rows1 = iter(_evaluate(flat, runs, pool))
        results = {pair: [next(rows1) for _ in stage1[pair]] for pair in pairs}
        stage2 = {pair: [(*pair, h) for h in refine(_best(results[pair])["hyper"])] if _best(results[pair])
                  else [] for pair in pairs}
        flat = [p for pair in pairs for p in stage2[pair]]
        print(f"tuning stage 2: {len(flat)} points", file=sys.stderr)
        rows2 = iter(_evaluate(flat, runs, pool))
        for pair in pairs:
            results[pair] += [next(rows2) | {"stage": 2} for _ in stage2[pair]]
        chosen = _check_stability(results, pool)
    wall = time.perf_counter() - start
    table: dict[str, Any] = {t: {} for t in tasks}
    for (task, method), rows in results.items():
        best = chosen[task, method]
        table[task][method] = {"grid": rows, "chosen": best["hyper"] if best else {},
                               "chosen_score": best["score"] if best else None, "criterion": CRITERION}
        print(f"  {task:9s} {method:6s} score {best['score'] if best else None!s:>22} "
              f"chosen {best['hyper'] if best else None}", file=sys.stderr)
    table["_meta"] = {t: {"runs": runs, "seed": TUNE_SEED, "budget": TUNE_BUDGET[t],
                          "score": CRITERION,
                          "exploration_unit": units[t], "check_runs": CHECK_RUNS,
                          "last_tuning_wall_s": round(wall, 1), "workers": workers}
                      for t in tasks}
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    parser.add_argument("--methods", default=",".join(m for m in METHODS if m in LEARNERS))
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--ballcup-runs", type=int, default=BALLCUP_TUNE_RUNS,
                        help=f"runs per grid point on ballcup (default {BALLCUP_TUNE_RUNS})")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=Path, default=TUNING_FILE)
    args = parser.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    methods = [m for m in args.methods.split(",") if m]
    for t in tasks:
        if t not in TUNE_BUDGET:
            parser.error(f"argument --tasks: no tuning budget for task {t!r}")
    for m in methods:
        if m not in LEARNERS or m not in METHODS:
            parser.error(f"argument --methods: unknown method {m!r}")
    if args.runs < 1 or args.workers < 1:
        parser.error("argument --runs/--workers: must be >= 1")
    table: dict[str, Any] = {}
    closed_form = [t for t in tasks if t != "ballcup"]
    if closed_form:
        table = tune(closed_form, methods, args.runs, args.workers)
    if "ballcup" in tasks:
        ballcup = tune_ballcup([m for m in methods if m in BALLCUP_METHODS], args.ballcup_runs, args.workers)
        table.setdefault("_meta", {}).update(ballcup.pop("_meta"))
        table.update(ballcup)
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
