"""``wamctl bench transfer``: how many real rollouts a policy needs on an arm that differs from the model.

``N`` "real" arms are drawn from a reality profile's ranges (``--profile``,
default ``lab``; ``--realities N --seed K``) and simulated in lockstep,
in-process (``--backend sim --reality``: the learner never reads them). On
each, four conditions run the same protocol
(:func:`wamctl.drivers.sim.reality.adapt.power_protocol`: PoWER from the
condition's policy, the mean executed every 5 rollouts, consistent success =
9 of 10 executions of the mean, every execution counted, ``--cap`` real
rollouts at most, a criterion not met by then counted as a failure):

(a) ``imitation``: the demonstration's DMP, then PoWER on the real arm
    (Kober & Peters' protocol);
(b) ``nominal_sim``: the policy PoWER learned in the nominal simulation
    (``--sim-budget`` rollouts at most, the same protocol in simulation);
(c) ``randomized_sim``: the policy PoWER learned under domain randomisation
    over the profile's ranges (every simulated rollout on a new draw);
(d) ``identify_replan``: (c)'s policy executed once on the real arm, the arm
    and the string identified from that rollout's log, PoWER re-planned in the
    identified simulator (``--replan-budget`` rollouts at most), then PoWER on
    the real arm (:mod:`wamctl.drivers.sim.reality.adapt`).

Prints ONE JSON object on stdout::

    {"bench": "transfer", "realities", "seed", "cap", "profile", "conditions": {NAME: {
        "first": {"per_reality": [...], "median", "q1", "q3", "reached"},
        "consistent": {...}, "sim_rollouts": ..., "real_cpu_s", ...}}, "identification": ...,
     "policies": {...}, "wall_s", "figure"}

Medians and quartiles count a criterion not met within the cap as the cap
(``reached`` says how many met it). ``sim_rollouts`` is the simulation the
condition used before (and, for (d), between) its real rollouts; (b) and (c)
train once for all realities, (d) re-plans per reality (its median is
reported, plus (c)'s training). The two trainings, then every (reality,
condition) pair, run as separate jobs on ``--workers`` processes; each job
builds its world from its own seeds, so the result does not depend on the
number of workers. The figure (``--out``, default
``bench-out/transfer.png``) shows both criteria per condition. Progress goes to
stderr. CPU times are of this host under its load at the time.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import os
import resource
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..cli.common import positive_int

log = logging.getLogger(__name__)

CONDITIONS = ("imitation", "nominal_sim", "randomized_sim", "identify_replan")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "transfer", help="sim-to-real: real rollouts to success per transfer condition over drawn realities",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--realities", type=positive_int, default=10, help="real arms drawn (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the realities, learners, randomisation")
    parser.add_argument("--cap", type=positive_int, default=150,
                        help="real rollouts per condition and reality at most (default 150)")
    parser.add_argument("--sim-budget", type=positive_int, default=200,
                        help="simulated rollouts to learn the nominal and the randomised policy (default 200)")
    parser.add_argument("--replan-budget", type=positive_int, default=60,
                        help="simulated rollouts of (d)'s re-planning per reality (default 60)")
    parser.add_argument("--profile", default="lab", help="reality profile whose ranges are drawn (default lab)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/transfer.png"), help="the figure")
    parser.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                        help="worker processes (default: all CPUs; 1 runs in this process); the figures "
                             "do not depend on it")
    parser.set_defaults(func=run)


def quartiles(values: list[int | None], cap: int) -> dict[str, Any]:
    """Median and quartiles with a value not reached (None) counted as ``cap``."""
    counted = np.array([cap if v is None else v for v in values], dtype=float)
    q1, median, q3 = (float(x) for x in np.percentile(counted, [25, 50, 75]))
    return {"per_reality": values, "median": median, "q1": q1, "q3": q3,
            "reached": sum(v is not None for v in values)}


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError

    profiles = importlib.import_module("wamctl.drivers.sim.reality.profile")
    randomize = importlib.import_module("wamctl.drivers.sim.reality.randomize")
    profile = profiles.resolve_reality(args.profile, source="--profile")
    if not profile.ranges:
        raise ConfigError("states no ranges to draw realities from", source="--profile", value=args.profile)
    started = time.monotonic()
    seed, cap = int(args.seed), int(args.cap)
    with contextlib.ExitStack() as stack:
        pool = None if args.workers == 1 else stack.enter_context(ProcessPoolExecutor(max_workers=args.workers))
        submit = _submitter(pool)
        # the two simulation policies, side by side
        trainings = {"nominal-sim": submit(_train, args.profile, None, seed, args.sim_budget),
                     "randomised-sim": submit(_train, args.profile, randomize.RealityDraws(profile, seed).to_dict(),
                                              seed, args.sim_budget)}
        nominal, randomized = (_logged_training(name, job.result()) for name, job in trainings.items())
        # then every (reality, condition) pair as one job: each builds its own world from its own
        # seeds, so the figures do not depend on --workers
        policies = {"imitation": (None, 0), "nominal_sim": (nominal.mean, nominal.rollouts),
                    "randomized_sim": (randomized.mean, randomized.rollouts)}
        jobs = []
        for i in range(args.realities):
            for name, (theta, sim) in policies.items():
                jobs.append((i, name, sim, submit(_transfer, args.profile, seed, i, theta, cap)))
            jobs.append((i, "identify_replan", randomized.rollouts,
                         submit(_identify_replan, args.profile, seed, i, randomized.mean, nominal.first_log,
                                cap, args.replan_budget)))
        outcomes: dict[str, dict[str, list[Any]]] = {c: {"first": [], "consistent": [], "cpu_s": [], "sim": []}
                                                     for c in CONDITIONS}
        identification: list[dict[str, Any]] = []
        for i, name, sim, job in jobs:
            done = job.result()
            _record(outcomes[name], done["first"], done["consistent"], done["cpu_s"], sim + done.get("replan", 0))
            if "identification" in done:
                identification.append(done["identification"])
            log.info("transfer: reality %d/%d %s: first %s, consistent %s (%d real rollouts%s)", i + 1,
                     args.realities, name, done["first"], done["consistent"], done["rollouts"],
                     f", re-planned in {done['replan']} simulated" if "replan" in done else "")
    conditions = {}
    for name in CONDITIONS:
        o = outcomes[name]
        conditions[name] = {"first": quartiles(o["first"], cap), "consistent": quartiles(o["consistent"], cap),
                            "sim_rollouts_median": float(np.median(o["sim"])),
                            "sim_rollouts_per_reality": o["sim"],
                            "real_cpu_s_median": round(float(np.median(o["cpu_s"])), 2)}
    conditions["randomized_sim"]["sim_note"] = "one training for all realities"
    conditions["nominal_sim"]["sim_note"] = "one training for all realities"
    conditions["identify_replan"]["sim_note"] = "(c)'s training plus a re-planning per reality"
    figure = _figure(conditions, cap, args.out, args.realities)
    print(json.dumps({
        "bench": "transfer", "realities": args.realities, "seed": seed, "cap": cap, "profile": profile.name,
        "sim_budget": args.sim_budget, "replan_budget": args.replan_budget, "workers": args.workers,
        "protocol": "PoWER; mean executed every 5 rollouts; consistent = 9 of 10 executions of the mean; "
                    "every execution counted; not reached within the cap counted as the cap",
        "conditions": conditions,
        "policies": {"nominal_sim": nominal.to_dict(), "randomized_sim": randomized.to_dict()},
        "identification_abs_error_median": _median_errors(identification),
        "wall_s": round(time.monotonic() - started, 1), "cpu_s": round(_cpu_s(), 1), "figure": figure}))
    return 0


# -- the jobs (module-level: a worker process runs them) ----------------------------------------
def _submitter(pool: Executor | None) -> Callable[..., Future[Any]]:
    """``pool.submit``, or a submit that runs the job at once in this process (``--workers 1``)."""
    if pool is not None:
        return pool.submit

    def now(fn: Callable[..., Any], *args: Any) -> Future[Any]:
        done: Future[Any] = Future()
        done.set_result(fn(*args))
        return done
    return now


def _ballcup() -> tuple[Any, np.ndarray, dict[str, Any]]:
    from ..tasks import load_task

    task = load_task("ballcup")
    return task, task.initial_params(), task.default_hyper("power")


def _truth(profile_name: str, seed: int, i: int) -> Any:
    """Reality ``i`` of the bench: drawn from the profile's ranges with the seed of its index."""
    profiles = importlib.import_module("wamctl.drivers.sim.reality.profile")
    randomize = importlib.import_module("wamctl.drivers.sim.reality.randomize")
    profile = profiles.resolve_reality(profile_name, source="--profile")
    return profiles.draw(profile, randomize.draw_seed(seed + 1, i))


def _train(profile_name: str, reality: Any, seed: int, budget: int) -> Any:
    """A simulation policy: PoWER's protocol in the nominal (``reality`` None) or a randomised sim."""
    adapt = importlib.import_module("wamctl.drivers.sim.reality.adapt")
    task, theta_demo, hyper = _ballcup()
    world = adapt.World(task, reality)
    try:
        return adapt.power_protocol(world, theta_demo, hyper, seed, budget)
    finally:
        world.close()


def _logged_training(name: str, result: Any) -> Any:
    log.info("transfer: %s policy: %d simulated rollouts, first success %s, consistent %s",
             name, result.rollouts, result.first, result.consistent)
    return result


def _transfer(profile_name: str, seed: int, i: int, theta: np.ndarray | None, cap: int) -> dict[str, Any]:
    """Conditions (a)-(c) on reality ``i``: PoWER on the arm from ``theta`` (None: the demo)."""
    adapt = importlib.import_module("wamctl.drivers.sim.reality.adapt")
    task, theta_demo, hyper = _ballcup()
    world = adapt.World(task, _truth(profile_name, seed, i).to_dict(record=True))
    try:
        result = adapt.power_protocol(world, theta_demo if theta is None else theta, hyper, seed + 1 + i, cap)
    finally:
        world.close()
    return {"first": result.first, "consistent": result.consistent, "rollouts": result.rollouts,
            "cpu_s": result.cpu_s}


def _identify_replan(profile_name: str, seed: int, i: int, theta: np.ndarray, nominal_first: Any, cap: int,
                     replan_budget: int) -> dict[str, Any]:
    """Condition (d) on reality ``i``: ``theta`` once on the arm, identify, re-plan, PoWER on the arm."""
    adapt = importlib.import_module("wamctl.drivers.sim.reality.adapt")
    profiles = importlib.import_module("wamctl.drivers.sim.reality.profile")
    task, _, hyper = _ballcup()
    profile = profiles.resolve_reality(profile_name, source="--profile")
    truth = _truth(profile_name, seed, i)
    world = adapt.World(task, truth.to_dict(record=True))
    try:
        transferred = world.run(theta)
        adapted = adapt.identify_then_replan(task, transferred, nominal_first, theta, profile, hyper,
                                             seed + 1 + i, replan_budget)
        result = adapt.power_protocol(world, adapted.theta, hyper, seed + 1 + i, cap - 1)
    finally:
        world.close()
    first = 1 if transferred.success else (None if result.first is None else result.first + 1)
    consistent = None if result.consistent is None else result.consistent + 1
    return {"first": first, "consistent": consistent, "rollouts": result.rollouts + 1, "cpu_s": result.cpu_s,
            "replan": adapted.sim.rollouts, "identification": _identification_error(truth, adapted.reality)}


def _cpu_s() -> float:
    """CPU time of this process and its finished children [s]."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _record(o: dict[str, list[Any]], first: int | None, consistent: int | None, cpu: float, sim: int) -> None:
    o["first"].append(first)
    o["consistent"].append(consistent)
    o["cpu_s"].append(cpu)
    o["sim"].append(sim)


#: Fields whose identification error the bench reports (true vs identified).
IDENTIFIED = ("links.mass_rel", "friction.coulomb_delta_Nm", "friction.viscous_rel", "motors.torque_constant_rel",
              "string.length_rel")


def _identification_error(truth: Any, identified: Any) -> dict[str, float]:
    return {path: float(np.mean(np.abs(np.asarray(truth[path], dtype=float)
                                       - np.asarray(identified[path], dtype=float)))) for path in IDENTIFIED}


def _median_errors(rows: list[dict[str, float]]) -> dict[str, float]:
    return {path: round(float(np.median([r[path] for r in rows])), 4) for path in IDENTIFIED} if rows else {}


def _figure(conditions: dict[str, Any], cap: int, out: Path, n: int) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the figure is optional; the JSON is the result
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    labels = ["(a) imitation", "(b) nominal sim", "(c) randomised sim", "(d) identify + re-plan"]
    for ax, key, title in zip(axes, ("first", "consistent"), ("first success", "consistent success (9 of 10)"),
                              strict=True):
        data = [[cap if v is None else v for v in conditions[c][key]["per_reality"]] for c in CONDITIONS]
        ax.boxplot(data, tick_labels=labels, showmeans=False)
        for k, values in enumerate(data):
            ax.scatter(np.full(len(values), k + 1) + np.linspace(-0.1, 0.1, len(values)), values, s=12, alpha=0.6)
        ax.axhline(cap, color="grey", linestyle=":", label=f"cap {cap} (not reached)")
        ax.set_title(f"real rollouts to {title}, {n} realities")
        ax.tick_params(axis="x", rotation=20)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_ylabel("real rollouts")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return str(out)


__all__ = ["CONDITIONS", "quartiles", "register", "run"]
