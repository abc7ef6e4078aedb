"""``wamctl bench learning``: the paper's learning curves (Kober & Peters 2008, Fig. 1 and 3).

For one task, every method learns ``--runs`` times from the task's θ0 with its
tuned hyper-parameters (``tasks/tuning.json``); after log-spaced numbers of
rollouts the noise-free return of the learner's mean is measured. Prints ONE
JSON object on stdout::

    {"bench": "learning", "task": "reach", "rollouts": [0, 1, 2, …, N],
     "methods": {"power": {"mean": […], "std": […], "median": […],
                           "final_mean", "final_std", "rollouts_to_95pct",
                           "rollouts_to_target", "runs_below_start",
                           "hyper": {…}, "cpu_s", ["success": {…}]}, …},
     "reference_returns": {…}, "is_reaching": true, "target": {…}, "runs": 20, "budget": N,
     "seed": 0, "workers": 2, "scheduler": null, "wall_s": …, "cpu_s": …, "png": "…"}

``mean``/``std``/``median`` are over runs at each entry of ``rollouts``, in the
task's units (:meth:`tasks.EpisodicTask.score` of the evaluated mean; for
reaching tasks the return is −cost). Each run is the loop of ``wamctl learn``
(Kober's noise-free rollout 0 first; :mod:`wamctl.experiment`). For a task with
a success criterion (ballcup, swingup) ``success`` holds, over the runs, the
median and quartiles of the first success and of the consistent success of the
mean (:mod:`wamctl.summary`; a run that never got there counts as ∞, and a
quartile that falls there is null) and the share of runs whose mean succeeds
after 100, 200 and N rollouts; the mean is then also evaluated every
``eval_every`` rollouts (the task's). ``blind`` (σ-perturbations of θ0 with
PoWER's σ, no updates) is the baseline every method must beat. ``rollouts_to_95pct`` is the first evaluation point at
which the mean curve has made 95 % of its own improvement from θ0 to the end;
``rollouts_to_target`` the first at which it is 95 % of the way from θ0 to the
best final mean of all methods (``target``). Both are judged in log cost for
reaching tasks (a unit on the paper's log-log axes is an order of magnitude).

The PNG (``--out``, default ``bench-out/``) shows mean ± std over runs; reaching
tasks are drawn as cost = −return on log-log axes without the first 20
rollouts, as the paper's Fig. 1, with the task's reference lines (optimum).

Runs are pure functions (:func:`wamctl.experiment.run_learning`) executed on a
``concurrent.futures.ProcessPoolExecutor`` (``--workers``), or on a Dask
cluster with ``--scheduler ADDRESS`` (needs ``pip install wamctl[dask]``). The
numbers do not depend on where runs execute: run r of every method uses child
r of ``numpy.random.SeedSequence(--seed)``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from ..cli.common import positive_int, progress_shown
from ..errors import ConfigError
from ..experiment import DEFAULT_N_EVAL, RunResult, make_specs, run_many, summarize_method

#: Methods of the paper's comparison, in its legend order.
DEFAULT_METHODS = ("power", "enac", "vpg", "fdg", "rwr")
#: Rollout counts at which the success of the mean is tabulated (and the budget).
SUCCESS_AT = (100, 200)
#: Rollouts omitted on the log-log plots of reaching tasks (the paper omits the first 20).
LOGLOG_SKIP = 20


def _methods(text: str) -> list[str]:
    from ..learners import LEARNERS

    names = [m.strip().lower() for m in text.split(",") if m.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give at least one method")
    unknown = [m for m in names if m not in LEARNERS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown method {unknown[0]!r}; known: {', '.join(sorted(LEARNERS))}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a method is listed twice in {text!r}")
    return names


def _seed_range(text: str) -> list[int]:
    try:
        first, last = (int(v) for v in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"give FIRST-LAST, e.g. 1-20, got {text!r}") from None
    if not 0 <= first <= last:
        raise argparse.ArgumentTypeError(f"give 0 <= FIRST <= LAST, got {text!r}")
    return list(range(first, last + 1))


def register(subparsers: argparse._SubParsersAction) -> None:
    from wamctl.tasks import TASKS

    parser = subparsers.add_parser(
        "learning", help="learning curves of PoWER and the baselines (Fig. 1 and 3 of the paper)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True, choices=sorted(TASKS),
                        help="reach, viapoint (Peters & Schaal 2008), swingup, kober1d, ballcup")
    parser.add_argument("--methods", type=_methods, default=list(DEFAULT_METHODS),
                        help=f"comma-separated learners (default {','.join(DEFAULT_METHODS)}; "
                             "also pibb, cmaes and blind, the do-nothing baseline)")
    parser.add_argument("--runs", type=positive_int, default=20, help="learning runs per method (default 20)")
    parser.add_argument("--rollouts", type=positive_int, default=None,
                        help="rollouts per run (default: the task's budget)")
    parser.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    parser.add_argument("--seeds", type=_seed_range, default=None, metavar="FIRST-LAST",
                        help="run r uses seed FIRST + r exactly as `wamctl learn --seed` does (its runs "
                             "then repeat those commands' rollouts); --runs must be LAST - FIRST + 1")
    parser.add_argument("--eval-points", type=positive_int, default=DEFAULT_N_EVAL,
                        help=f"log-spaced evaluation points per curve (default {DEFAULT_N_EVAL})")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                        help="worker processes (default: all CPUs; 1 runs in this process)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="run on a Dask cluster instead, e.g. tcp://127.0.0.1:8786")
    parser.add_argument("--out", type=Path, default=Path("bench-out"),
                        help="directory for the PNG (default bench-out/)")
    parser.add_argument("--no-plot", dest="plot", action="store_false", help="do not write the PNG")
    parser.set_defaults(func=run)


def _executor(args: argparse.Namespace, stack: ExitStack) -> Executor | None:
    if args.scheduler:
        try:
            import distributed
        except ImportError:
            raise ConfigError("needs the Dask extra: pip install 'wamctl[dask]'",
                              field="--scheduler", value=args.scheduler) from None
        try:
            client = stack.enter_context(distributed.Client(args.scheduler, timeout=10))
        except (OSError, TimeoutError) as err:
            raise ConfigError(f"cannot connect to the Dask scheduler ({err})",
                              field="--scheduler", value=args.scheduler) from None
        return client.get_executor()
    if args.workers == 1:
        return None
    return stack.enter_context(ProcessPoolExecutor(max_workers=args.workers))


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from wamctl.tasks import load_task

    task = load_task(args.task)
    rollouts = args.rollouts or task.default_rollouts
    hyper = {m: task.default_hyper(m) for m in args.methods}
    has_success = task.name in SUCCESS_TASKS
    if args.seeds is not None and len(args.seeds) != args.runs:
        raise ConfigError(f"gives {len(args.seeds)} seeds for --runs {args.runs}", field="--seeds",
                          value=f"{args.seeds[0]}-{args.seeds[-1]}")
    specs = make_specs(args.task, args.methods, hyper, args.runs, rollouts, args.seed, n_eval=args.eval_points,
                       eval_every=task.eval_every if has_success else 0, seeds=args.seeds)
    success_at = tuple(sorted({n for n in SUCCESS_AT if n < rollouts} | {rollouts})) if has_success else ()
    console = Console(stderr=True)
    start = time.perf_counter()
    with ExitStack() as stack:
        executor = _executor(args, stack)  # before the progress thread starts (fork safety)
        with Progress(TextColumn(f"[bold]{args.task}[/]"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("runs"), TimeElapsedColumn(), console=console,
                      disable=not progress_shown()) as progress:
            bar = progress.add_task("runs", total=len(specs))
            results = run_many(specs, executor, on_done=lambda _r: progress.advance(bar))
    wall = time.perf_counter() - start
    by_method: dict[str, list[RunResult]] = {m: [] for m in args.methods}
    for result in results:
        by_method[result.spec.method].append(result)
    report: dict[str, Any] = {
        "bench": "learning", "task": args.task, "rollouts": list(specs[0].eval_points),
        "methods": {m: summarize_method(rs, log_cost=task.is_reaching, success_at=success_at)
                    for m, rs in by_method.items()},
        "reference_returns": task.reference_returns(), "is_reaching": task.is_reaching,
        "runs": args.runs, "budget": rollouts, "seed": args.seed, "success_at": list(success_at),
        "seeds": None if args.seeds is None else [args.seeds[0], args.seeds[-1]],
        "eval_every": task.eval_every if has_success else None,
        "workers": None if args.scheduler else args.workers, "scheduler": args.scheduler,
        "wall_s": round(wall, 3), "cpu_s": round(sum(r.cpu_s for r in results), 3), "png": None,
    }
    add_common_target(report)
    if args.plot:
        report["png"] = str(plot_curves(report, args.out / f"learning-{args.task}.png"))
        if has_success:
            report["success_png"] = str(plot_success(report, args.out / f"learning-{args.task}-success.png"))
    _print_table(console, report)
    if has_success:
        _print_success_table(console, report)
    json.dump(report, sys.stdout)
    sys.stdout.write("\n")
    return 0


def add_common_target(report: dict[str, Any], fraction: float = 0.95) -> None:
    """Add ``target`` and per method ``rollouts_to_target``: when the mean curve first gets
    ``fraction`` of the way (in log cost for reaching tasks) from θ0 to the best final mean
    of all methods; ``None`` if it never does. This compares methods on one level."""
    import numpy as np

    from ..experiment import progress_measure

    log_cost = bool(report["is_reaching"])
    methods = report["methods"]
    start = float(progress_measure([next(iter(methods.values()))["mean"][0]], log_cost)[0])
    best = max(float(progress_measure([m["final_mean"]], log_cost)[0]) for m in methods.values())
    level = start + fraction * (best - start)
    report["target"] = {"fraction": fraction, "measure": "-log10(cost)" if log_cost else "return",
                        "level": level}
    for m in methods.values():
        reached = np.nonzero(progress_measure(m["mean"], log_cost) >= level)[0]
        m["rollouts_to_target"] = int(report["rollouts"][reached[0]]) if reached.size else None


def _print_table(console: Any, report: dict[str, Any]) -> None:
    from rich.table import Table

    sign = -1.0 if report["is_reaching"] else 1.0
    table = Table(title=f"{report['task']}: {report['runs']} runs × {report['budget']} rollouts, "
                        f"{report['wall_s']:.1f} s", show_edge=False)
    table.add_column("method")
    table.add_column("initial cost" if sign < 0 else "initial", justify="right")
    table.add_column("final cost" if sign < 0 else "final", justify="right")
    table.add_column("± std", justify="right")
    table.add_column("own 95 % at", justify="right")
    table.add_column("target at", justify="right")
    for name, m in report["methods"].items():
        table.add_row(name, f"{sign * m['mean'][0]:.5g}", f"{sign * m['final_mean']:.5g}",
                      f"{m['final_std']:.3g}", str(m["rollouts_to_95pct"]), str(m.get("rollouts_to_target")))
    console.print(table)


#: Tasks with a success criterion: the success table and figure are reported for them.
SUCCESS_TASKS = ("ballcup", "swingup")


def _quartiles(stat: dict[str, Any]) -> str:
    def show(v: Any) -> str:
        return ">N" if v is None else f"{v:.0f}"
    return f"{show(stat['median'])} [{show(stat['q25'])}, {show(stat['q75'])}]"


def success_rows(report: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per method of the success table (also for the README)."""
    rows = []
    for name, m in report["methods"].items():
        s = m.get("success")
        if s is None:
            continue
        row = {"method": name, "first_success": _quartiles(s["first_success"]),
               "first_reached": f"{s['first_success']['reached']}/{s['first_success']['runs']}",
               "consistent_success": _quartiles(s["consistent_success"]),
               "consistent_reached": f"{s['consistent_success']['reached']}/{s['consistent_success']['runs']}"}
        for n, share in s["mean_success_at"].items():
            row[f"mean_succeeds_at_{n}"] = f"{100 * share:.0f} %"
        rows.append(row)
    return rows


def _print_success_table(console: Any, report: dict[str, Any]) -> None:
    from rich.table import Table

    rows = success_rows(report)
    if not rows:
        return
    table = Table(title=f"{report['task']}: success over {report['runs']} runs, median [quartiles] "
                        f"of rollouts (>N: not within {report['budget']})", show_edge=False)
    for key in rows[0]:
        table.add_column(key.replace("_", " "), justify="left" if key == "method" else "right")
    for row in rows:
        table.add_row(*(str(v) for v in row.values()))
    console.print(table)


def plot_success(report: dict[str, Any], path: Path) -> Path:
    """The share of runs that have had a first success / a consistent success of the mean,
    against rollouts, per method (an empirical distribution over runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    budget = int(report["budget"])
    x = np.arange(0, budget + 1)
    fig, axes = plt.subplots(1, 2, figsize=(9.6, 3.8), dpi=120, sharey=True)
    for key, ax, title in (("first_success", axes[0], "first success (any rollout)"),
                           ("consistent_success", axes[1], "consistent success of the mean (9 of 10)")):
        for name, m in report["methods"].items():
            s = m.get("success")
            if s is None:
                continue
            values = [np.inf if v is None else v for v in s[key]["per_run"]]
            share = [np.mean([v <= n for v in values]) for n in x]
            ax.step(x, share, where="post", label=name if name == "blind" else name.upper(), lw=1.6,
                    color="0.35" if name == "blind" else None, ls="--" if name == "blind" else "-")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("rollouts")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"share of {report['runs']} runs")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{report['task']}: when the runs succeed", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def plot_curves(report: dict[str, Any], path: Path) -> Path:
    """Draw mean ± std over runs per method, like the paper's Fig. 1 (log-log cost) or Fig. 3."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    reaching = bool(report["is_reaching"])
    x = np.asarray(report["rollouts"], dtype=float)
    keep = x >= (LOGLOG_SKIP if reaching else 1)
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120)
    for name, m in report["methods"].items():
        mean, std = np.asarray(m["mean"]), np.asarray(m["std"])
        y = -mean if reaching else mean
        low, high = y - std, y + std
        if reaching:
            low = np.maximum(low, y * 1e-2)  # a log axis cannot show a band reaching 0
        line, = ax.plot(x[keep], y[keep], label=name.upper() if len(name) <= 5 else name, lw=1.6)
        ax.fill_between(x[keep], low[keep], high[keep], color=line.get_color(), alpha=0.18, lw=0)
    for label, value in report.get("reference_returns", {}).items():
        ax.axhline(-value if reaching else value, color="k", lw=0.9,
                   ls="--" if "optimum" in label else ":", label=label)
    ax.set_xscale("log")
    if reaching:
        ax.set_yscale("log")
        ax.set_ylabel("cost = −return (mean ± std)")
    else:
        ax.set_ylabel("return (mean ± std)")
    ax.set_xlabel("rollouts")
    ax.set_title(f"{report['task']}: mean over {report['runs']} runs")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)  # never a half-written PNG under the final name
    return path
