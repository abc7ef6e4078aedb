"""``wamctl bench ballcup``: how hard the shipped Ball-in-a-Cup is, as a measured figure.

Two questions a reviewer asks of a simulated Ball-in-a-Cup before believing a
learning curve on it:

1. How far does the imitated demonstration miss? (Kober & Peters' robot missed
   by several centimetres.)
2. How often does *blind sampling* succeed: N perturbations
   ``θ0 + σ ⊙ ε_k``, ``ε_k ~ N(0, I)``, at the exploration σ learning uses,
   with no learning at all? If that is often, a first success says nothing.

Prints ONE JSON object on stdout::

    {"bench": "ballcup", "imitation_miss_cm", "imitation_return", "imitation_success",
     "perturbation_success_fraction", "perturbation_return_median",
     "perturbations", "successes", "success_miss_cm": [...], "sigma": [...7 per joint],
     "seed", "world_noise", "scene": {...}, "workers", "wall_s",
     "rollout_cpu_s_median", "realtime_factor"}

``imitation_miss_cm`` is the horizontal distance between ball and rim centre
when the ball first passes the rim plane downward (null if it never does).
Draw k uses ``numpy.random.default_rng([seed, k])``, so the figure does not
depend on how the draws are spread over ``--workers``. ``realtime_factor`` is
the simulated time of all rollouts (movement and hold, string contacts on)
over the CPU time the workers spent on them, controller, safety checks and
logging included: a figure of this host under its load at the time, not a test.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..cli.common import positive_int, progress_shown

#: Draws per process task (a unit of work for the pool).
CHUNK = 20


def _sigma(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or a comma-separated list: {text!r}") from None
    if len(values) not in (1, 7) or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"give one value or 7 (J1..J7), all > 0, got {text!r}")
    return values * 7 if len(values) == 1 else values


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "ballcup", help="difficulty of the shipped Ball-in-a-Cup: the imitation's miss, blind sampling's success",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--perturbations", type=positive_int, default=400,
                        help="blind draws θ0 + σ ε (default 400)")
    parser.add_argument("--sigma", type=_sigma, default=None,
                        help="exploration std per joint in DMP-weight units, one value or 7 "
                             "(default: PoWER's, the σ learning uses)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the draws (default 0)")
    parser.add_argument("--demo", type=Path, default=None, help="demonstration (default: the built-in one)")
    parser.add_argument("--world-noise", choices=("off", "lab"), default="off",
                        help="simulate the lab's noise in every draw (default off: an exact world)")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                        help="worker processes (default: all CPUs; 1 runs in this process)")
    parser.set_defaults(func=run)


def task_options(demo: Path | None, world_noise: str) -> dict[str, Any]:
    """The ballcup task options of this benchmark (JSON-able, rebuilt in each worker)."""
    from wamctl.tasks.ballcup.task import BallCupTask
    from wamctl.tasks.ballcup.world import WorldNoise

    options = BallCupTask(demo=demo).options()
    noise = WorldNoise.profile(world_noise)
    options["world_noise"] = None if noise is None else noise.to_dict()
    return options


def _draws(job: tuple[dict[str, Any], list[float], int, list[int]]) -> list[dict[str, Any]]:
    """Run draws ``indices`` (index -1: the imitation itself, noise-free); one dict per draw."""
    from ..episodes import BLIND_STREAM, world_seed
    from ..experiment import cached_runner, cached_task, freeze_options

    options, sigma, seed, indices = job
    frozen = freeze_options(options)
    from wamctl.tasks.ballcup.episode import BallCupEpisode

    task, runner = cached_task("ballcup", frozen), cached_runner("ballcup", frozen)
    assert isinstance(runner, BallCupEpisode)   # ballcup's runner: the episode on its simulator
    period = runner.backend.period
    theta0 = task.initial_params()
    per_param = np.repeat(np.asarray(sigma, dtype=float), task.structure().n_basis)
    noisy = options.get("world_noise") is not None
    out = []
    for k in indices:
        if k < 0:
            params, seed_k = theta0, None
        else:
            params = theta0 + per_param * np.random.default_rng([seed, k]).standard_normal(theta0.size)
            seed_k = world_seed(seed, BLIND_STREAM, k) if noisy else None
        cpu = time.process_time()
        result = runner.run_episode(params, world_seed=seed_k)
        cpu = time.process_time() - cpu
        out.append({"index": k, "return": result.ret, "success": bool(result.success),
                    "failed": bool(result.failed), "miss_m": result.info.get("miss_m"), "cpu_s": cpu,
                    "simulated_s": result.info["ticks"] * period})
    return out


def measure(perturbations: int, sigma: list[float], seed: int, options: dict[str, Any],
            workers: int = 1, on_chunk: Any = None) -> dict[str, Any]:
    """The benchmark's numbers (see the module docstring), without printing."""
    started = time.perf_counter()
    jobs = [(options, sigma, seed, [-1])] + [
        (options, sigma, seed, list(range(i, min(i + CHUNK, perturbations))))
        for i in range(0, perturbations, CHUNK)]
    results: list[dict[str, Any]] = []
    if workers == 1:
        for job in jobs:
            results += _draws(job)
            if on_chunk:
                on_chunk(len(job[3]))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for chunk in pool.map(_draws, jobs):
                results += chunk
                if on_chunk:
                    on_chunk(len(chunk))
    imitation = next(r for r in results if r["index"] < 0)
    draws = sorted((r for r in results if r["index"] >= 0), key=lambda r: r["index"])
    success = [r for r in draws if r["success"]]
    miss = imitation["miss_m"]
    scene = options["scene"]
    return {
        "bench": "ballcup",
        "imitation_miss_cm": None if miss is None else round(100 * miss, 2),
        "imitation_return": round(imitation["return"], 4), "imitation_success": imitation["success"],
        "perturbation_success_fraction": len(success) / len(draws),
        "perturbation_return_median": float(np.median([r["return"] for r in draws])),
        "perturbations": len(draws), "successes": len(success),
        "failed": sum(r["failed"] for r in draws),
        "success_miss_cm": [None if r["miss_m"] is None else round(100 * r["miss_m"], 2) for r in success],
        "sigma": list(sigma), "seed": seed, "world_noise": options.get("world_noise"),
        "scene": {k: scene[k] for k in ("cup_inner_radius", "cup_depth", "ball_radius", "string_length",
                                        "physics_dt", "string_contacts")},
        "workers": workers, "wall_s": round(time.perf_counter() - started, 2),
        "rollout_cpu_s_median": round(float(np.median([r["cpu_s"] for r in results])), 4),
        "realtime_factor": round(sum(r["simulated_s"] for r in results) / sum(r["cpu_s"] for r in results), 2),
    }


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from wamctl.tasks.ballcup.task import BallCupTask

    options = task_options(args.demo, args.world_noise)
    if args.sigma is None:
        per_param = np.asarray(BallCupTask(dmp=options["dmp"], scene=options["scene"]).default_hyper("power")["sigma"],
                               dtype=float)
        n_basis = int(options["dmp"]["n_basis"])
        sigma = [float(v) for v in per_param.reshape(7, n_basis)[:, 0]]
    else:
        sigma = args.sigma
    console = Console(stderr=True)
    with Progress(TextColumn("[bold]ballcup[/] draws"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, disable=not progress_shown()) as progress:
        bar = progress.add_task("draws", total=args.perturbations + 1)
        report = measure(args.perturbations, sigma, args.seed, options, args.workers,
                         on_chunk=lambda n: progress.advance(bar, n))
    json.dump(report, sys.stdout)
    sys.stdout.write("\n")
    return 0
