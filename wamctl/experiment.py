"""Learning runs as pure functions, and many of them on any ``concurrent.futures`` executor.

One *learning run* is fully described by a :class:`RunSpec` (task, method,
hyper-parameters, seed, rollout budget, evaluation points); :func:`run_learning`
turns it into a :class:`RunResult` (the learning curve and the run's
:class:`~wamctl.summary.RunSummary`) and depends on nothing else, so a run gives
the same numbers in this process, in a worker process or on a Dask worker.
:func:`run_many` fans a list of specs out to an executor and returns the
results in spec order.

A run is the loop of ``wamctl learn``: the same
:class:`~wamctl.episodes.EpisodeManager` (Kober's noise-free rollout 0 first,
one update per rollout, the learner's mean evaluated at ``eval_points`` and
every ``eval_every`` rollouts) on the task's runner
(:meth:`~wamctl.tasks.EpisodicTask.make_runner`; a simulator for Ball-in-a-Cup),
only with a :class:`~wamctl.episodes.NullStore` instead of a run directory:
nobody reads the records of a benchmark's thousands of rollouts. The curve is
the evaluated measure (:meth:`~wamctl.tasks.EpisodicTask.score`) of the mean at
``eval_points``; evaluations never feed the learner.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from wamctl.episodes import EpisodeRunner
    from wamctl.tasks import EpisodicTask

#: Default number of log-spaced evaluation points on a learning curve.
DEFAULT_N_EVAL = 25


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines one learning run.

    Attributes
    ----------
    task : str
        Registry name of the task (:data:`tasks.TASKS`).
    method : str
        Registry name of the learner (:data:`wamctl.learners.LEARNERS`).
    hyper : tuple of (str, value) pairs
        Learner hyper-parameters (a tuple so the spec is hashable and picklable).
    seed : numpy.random.SeedSequence
        The run's own seed; the learner's generator is ``default_rng(seed)`` and the
        world seeds derive from its first 32-bit word.
    rollouts : int
        Rollout budget N (learning rollouts after Kober's rollout 0).
    eval_points : tuple of int
        Numbers of rollouts (0 … N, increasing) after which the mean is evaluated
        for the curve.
    task_options : tuple of (str, value) pairs
        Keyword options of :func:`wamctl.tasks.load_task`.
    run_index : int
        Position of this run among the runs of its method (for bookkeeping only).
    eval_every : int
        Further evaluations after every this many rollouts (0: none), for the
        consistent success of a task with a success criterion.
    world_noise : bool
        Seeded world noise in every rollout (a task that simulates it).
    """

    task: str
    method: str
    hyper: tuple[tuple[str, Any], ...]
    seed: np.random.SeedSequence
    rollouts: int
    eval_points: tuple[int, ...]
    task_options: tuple[tuple[str, Any], ...] = ()
    run_index: int = 0
    eval_every: int = 0
    world_noise: bool = False


@dataclass
class RunResult:
    """The outcome of :func:`run_learning`.

    Attributes
    ----------
    spec : RunSpec
    curve : ndarray, shape (len(spec.eval_points),)
        The evaluated measure of the learner's mean at each evaluation point.
    summary : dict
        The run's :meth:`~wamctl.summary.RunSummary.to_dict` (first and consistent
        success, success rates, evaluations).
    rollout_returns : ndarray, shape (N + 1,)
        The native return of rollout 0 and of every exploratory rollout, in order.
    cpu_s : float
        Process CPU time of the run, in s.
    """

    spec: RunSpec
    curve: np.ndarray
    summary: dict[str, Any] = field(default_factory=dict)
    rollout_returns: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cpu_s: float = 0.0


def eval_points(rollouts: int, n: int = DEFAULT_N_EVAL) -> tuple[int, ...]:
    """0 and about ``n`` log-spaced rollout counts in [1, rollouts], always including ``rollouts``.

    Parameters
    ----------
    rollouts : int
        Budget N ≥ 1.
    n : int
        Target number of log-spaced points (duplicates after rounding are merged).

    Returns
    -------
    tuple of int
        Strictly increasing, starting at 0 and ending at N.
    """
    if rollouts < 1:
        raise ValueError(f"rollouts must be >= 1, got {rollouts}")
    points = np.unique(np.round(np.geomspace(1, rollouts, num=max(n, 2))).astype(int))
    return (0, *(int(p) for p in points if 1 <= p < rollouts), int(rollouts))


@lru_cache(maxsize=8)
def cached_task(name: str, options: tuple[tuple[str, Any], ...]) -> EpisodicTask:
    # One task per process: building a task can cost more than a rollout
    # (imitation, the affine rollout map), and tasks are deterministic.
    from wamctl.tasks import load_task

    return load_task(name, **_thaw(options))


@lru_cache(maxsize=8)
def cached_runner(name: str, options: tuple[tuple[str, Any], ...]) -> EpisodeRunner:
    # One runner (and, for a robot task, one simulator) per process, reused by its runs:
    # every rollout starts from a reset, so runs do not see each other.
    task = cached_task(name, options)
    if not task.needs_backend:
        return task.make_runner()
    from wamctl.backend import create_backend

    return task.make_runner(create_backend("sim", **task.backend_options()))


def _thaw(options: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    return {k: json.loads(v[len(_FROZEN):]) if isinstance(v, str) and v.startswith(_FROZEN) else v
            for k, v in options}


#: Marker of a JSON-frozen option value (dicts are not hashable).
_FROZEN = "json:"


def freeze_options(options: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    """Task options as a hashable, picklable tuple (dict values as JSON strings)."""
    return tuple(sorted((k, _FROZEN + json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v)
                        for k, v in options.items()))


def run_seed(seed: np.random.SeedSequence) -> int:
    """The integer root of a run's world seeds.

    ``SeedSequence(k)`` (not spawned) is ``wamctl learn --seed k``: its learner draws
    from ``default_rng(k)`` (the same stream) and its world seeds from ``k``, so a
    benchmark run on it repeats that command's rollouts exactly. A spawned child
    (the default benchmark seeds) uses its first 32-bit word.
    """
    if not seed.spawn_key and isinstance(seed.entropy, int) and 0 <= seed.entropy < 2**63:
        return int(seed.entropy)
    return int(seed.generate_state(1)[0])


def run_learning(spec: RunSpec) -> RunResult:
    """Run one learning run; a pure function of ``spec``.

    Returns
    -------
    RunResult
        The curve at ``spec.eval_points``, the run's summary and the returns of
        all rollouts.
    """
    from wamctl.learners import make_learner

    from .episodes import EpisodeManager, EvaluationPlan, NullStore, evaluation_points

    start = time.process_time()
    task = cached_task(spec.task, spec.task_options)
    runner = cached_runner(spec.task, spec.task_options)
    rng = np.random.default_rng(spec.seed)
    learner = make_learner(spec.method, task.initial_params(), structure=task.structure(),
                           seed=rng, **dict(spec.hyper))
    plan = EvaluationPlan(every=spec.eval_every, at=tuple(spec.eval_points))
    seed = run_seed(spec.seed)
    manager = EpisodeManager(runner, learner, NullStore(), seed, plan=plan, world_noise=spec.world_noise)
    summary = manager.run(spec.rollouts)
    curve = evaluation_points(summary.evaluations, spec.eval_points)
    return RunResult(spec=spec, curve=np.asarray(curve, dtype=float), summary=summary.to_dict(),
                     rollout_returns=np.asarray(summary.returns, dtype=float),
                     cpu_s=time.process_time() - start)


def make_specs(task: str, methods: Sequence[str], hyper: Mapping[str, Mapping[str, Any]], runs: int,
               rollouts: int, seed: int, *, n_eval: int = DEFAULT_N_EVAL,
               task_options: Mapping[str, Any] | None = None, eval_every: int = 0,
               world_noise: bool = False, seeds: Sequence[int] | None = None) -> list[RunSpec]:
    """The ``len(methods) × runs`` specs of a benchmark.

    Run r of every method gets the same child seed ``SeedSequence(seed).spawn(runs)[r]``
    (common random numbers across methods, independent across runs); with ``seeds``,
    run r gets ``SeedSequence(seeds[r])`` instead, i.e. what ``wamctl learn --seed
    seeds[r]`` runs (:func:`run_seed`).
    """
    if seeds is not None:
        if len(seeds) != runs:
            raise ValueError(f"{len(seeds)} seeds for {runs} runs")
        children = [np.random.SeedSequence(int(k)) for k in seeds]
    else:
        children = np.random.SeedSequence(seed).spawn(runs)
    points = eval_points(rollouts, n_eval)
    options = freeze_options(dict(task_options or {}))
    return [RunSpec(task=task, method=m, hyper=tuple(sorted(dict(hyper.get(m, {})).items())),
                    seed=children[r], rollouts=rollouts, eval_points=points,
                    task_options=options, run_index=r, eval_every=eval_every, world_noise=world_noise)
            for m in methods for r in range(runs)]


def run_many(specs: Sequence[RunSpec], executor: Executor | None = None,
             on_done: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Run ``specs`` on ``executor`` (in this process if ``None``), results in spec order.

    ``on_done`` is called in this process as each run finishes (progress bars).
    """
    if executor is None:
        results = []
        for spec in specs:
            results.append(run_learning(spec))
            if on_done:
                on_done(results[-1])
        return results
    futures = {executor.submit(run_learning, spec): i for i, spec in enumerate(specs)}
    ordered: list[RunResult | None] = [None] * len(specs)
    for future in as_completed(futures):
        result = future.result()
        ordered[futures[future]] = result
        if on_done:
            on_done(result)
    return [r for r in ordered if r is not None]


def rollouts_to_fraction(x: Sequence[int], curve: Sequence[float] | np.ndarray,
                         fraction: float = 0.95) -> int | None:
    """First rollout count at which ``curve`` has made ``fraction`` of its total improvement.

    The improvement is measured from ``curve[0]`` to ``curve[-1]``; ``None`` if
    the curve never improved.
    """
    values = np.asarray(curve, dtype=float)
    gain = values[-1] - values[0]
    if not gain > 0:
        return None
    reached = np.nonzero(values - values[0] >= fraction * gain)[0]
    return int(x[int(reached[0])])


def progress_measure(curve: Sequence[float], log_cost: bool) -> np.ndarray:
    """The scale on which progress is judged: the return, or −log10(cost) for reaching tasks.

    On the paper's log-log plots a unit is an order of magnitude, so "95 % of the
    improvement" is measured in log cost there (cost ≤ 0 maps to +inf).
    """
    values = np.asarray(curve, dtype=float)
    if not log_cost:
        return values
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(values < 0, -np.log10(np.maximum(-values, 1e-300)), np.inf)


def censored_quartiles(values: Sequence[int | None]) -> dict[str, Any]:
    """Median and quartiles of "rollouts until …" over runs, a run that never got there counting as ∞.

    A quantile that falls on such a run is None ("not within the budget").
    """
    x = np.array([math.inf if v is None else float(v) for v in values])
    out: dict[str, Any] = {"per_run": list(values), "reached": int(np.isfinite(x).sum()), "runs": int(x.size)}
    for name, q in (("q25", 0.25), ("median", 0.5), ("q75", 0.75)):
        value = float(np.quantile(x, q, method="inverted_cdf")) if x.size else math.inf
        out[name] = value if math.isfinite(value) else None
    return out


def success_statistics(results: Sequence[RunResult], at: Sequence[int]) -> dict[str, Any] | None:
    """Per method: first and consistent success (:func:`censored_quartiles`), and the share of
    runs whose mean succeeds after each of ``at`` rollouts; None for a task without success."""
    from .summary import RunSummary

    summaries = [RunSummary.from_dict(r.summary) for r in results]
    if not any(s.has_criterion for s in summaries):
        return None
    out: dict[str, Any] = {
        "first_success": censored_quartiles([s.first_success for s in summaries]),
        "consistent_success": censored_quartiles([s.consistent_success for s in summaries]),
        "mean_success_at": {str(n): float(np.mean([bool(s.success_after(n)) for s in summaries])) for n in at},
        "success_rate_last_10": [s.recent_success_rate() for s in summaries],
    }
    return out


def summarize_method(results: Iterable[RunResult], log_cost: bool = False,
                     success_at: Sequence[int] = ()) -> dict[str, Any]:
    """Mean, std and median curve over runs, finals, and the success statistics over runs.

    ``rollouts_to_95pct`` is judged on :func:`progress_measure` of the mean curve.
    """
    results = list(results)
    curves = np.vstack([r.curve for r in results])
    x = results[0].spec.eval_points
    mean = curves.mean(axis=0)
    out: dict[str, Any] = {
        "mean": mean.tolist(),
        "std": curves.std(axis=0).tolist(),
        "median": np.median(curves, axis=0).tolist(),
        "final_mean": float(mean[-1]),
        "final_std": float(curves[:, -1].std()),
        "rollouts_to_95pct": rollouts_to_fraction(x, progress_measure(mean, log_cost)),
        "runs_below_start": int(np.sum(curves[:, -1] < curves[:, 0])),
        "hyper": dict(results[0].spec.hyper),
        "cpu_s": float(sum(r.cpu_s for r in results)),
    }
    success = success_statistics(results, success_at)
    if success is not None:
        out["success"] = success
    return out


__all__ = ["DEFAULT_N_EVAL", "RunResult", "RunSpec", "censored_quartiles", "eval_points", "freeze_options",
           "make_specs", "progress_measure", "rollouts_to_fraction", "run_learning", "run_many", "run_seed",
           "success_statistics", "summarize_method"]
