"""``wamctl bench loop``: the 500 Hz control loop on the wall clock, measured.

Runs the joint-tracking controller (Pinocchio inverse-dynamics feed-forward +
PD, SL gains) with the safety monitor against the MuJoCo backend paced by the
wall clock, in its own process with SCHED_FIFO, mlockall and a frozen GC where
granted (:func:`wamctl.rt.run_in_process`). The reference is a smooth swing of
every joint about the measured start pose,

    q_d(t) = q_0 + s * A * (1 - cos(2 pi f t)),  A = 0.25 rad, f = 0.5 Hz,

(s = +-1 per joint, towards the middle of its range), which starts at rest.
The same controller is then run on the lockstep clock in this process to give
the per-tick compute without scheduling noise.

Prints ONE JSON object on stdout (progress and a table on stderr):
``ticks``, ``overruns``, ``skipped_periods``, ``lateness_us {p50, p99, max}``,
``compute_us {p50, p99, max}`` (controller + safety), ``tick_us`` (whole tick
including the simulation step), ``sched_fifo``, ``mlockall``, ``gc_frozen``,
``tracking_error_rad`` (max |q_d - q| after the first 0.5 s), ``lockstep {...}``
(the same numbers on the lockstep clock) and ``targets``: compute p99 <= 100 µs;
lateness p99 <= 100 µs and overruns <= 0.1 % of ticks (judged where SCHED_FIFO
was granted).
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from .. import robot
from ..backend import JointState
from ..cli.common import add_backend_arguments, backend_options, number_in, positive_float
from ..controllers import JointTracking, TrajectoryReference
from ..dynamics import ArmDynamics
from ..errors import ConfigError

#: Swing amplitude [rad] and frequency [Hz] of the benchmark reference.
SWING_AMPLITUDE = 0.25
SWING_FREQUENCY = 0.5
#: Targets from the issue (benchmark, not timed tests).
TARGET_COMPUTE_P99_US = 100.0
TARGET_LATENESS_P99_US = 100.0
TARGET_OVERRUN_FRACTION = 0.001


def swing_reference(q0: np.ndarray, n_ticks: int, period: float,
                    amplitude: float = SWING_AMPLITUDE,
                    frequency: float = SWING_FREQUENCY) -> TrajectoryReference:
    """``q_0 + s A (1 - cos(2 pi f t))`` sampled per tick, s = +-1 towards mid-range."""
    mid = (robot.JOINT_LOWER + robot.JOINT_UPPER) / 2
    sign = np.where(q0 <= mid, 1.0, -1.0)
    w = 2 * math.pi * frequency
    t = np.arange(n_ticks)[:, None] * period
    a = sign * amplitude
    return TrajectoryReference(q0 + a * (1 - np.cos(w * t)), a * w * np.sin(w * t),
                               a * w ** 2 * np.cos(w * t))


class SwingTracking(JointTracking):
    """:class:`JointTracking` of :func:`swing_reference`, rebuilt about the state
    measured at tick 0 (so time between set-up and start cannot open an error)."""

    def __init__(self, dynamics: ArmDynamics, n_ticks: int, period: float) -> None:
        self.n_ticks, self.period = int(n_ticks), float(period)
        super().__init__(dynamics, swing_reference(robot.START, 1, period))

    def reset(self, state: JointState) -> None:
        self.reference = swing_reference(state.q.copy(), self.n_ticks, self.period)
        super().reset(state)


def swing_controller(dynamics: ArmDynamics, state: JointState, *, n_ticks: int,
                     period: float) -> SwingTracking:
    """Picklable controller factory for :func:`wamctl.rt.run_in_process`."""
    return SwingTracking(dynamics, n_ticks, period)


#: The tracking error is judged after this transient [s]: the arm is limp
#: (and in a real-time simulation already falling) until the loop starts, while
#: the reference starts at rest.
TRANSIENT = 0.5


def tracking_error(log: Any, period: float) -> float:
    """Largest |q_d - q| [rad] after :data:`TRANSIENT` in a filled :class:`~wamctl.loop.EpisodeLog`."""
    if log is None or log.n == 0:
        return math.nan
    ref = swing_reference(log.q[0], log.n, period)
    skip = min(log.n - 1, round(TRANSIENT / period))
    return float(np.abs(ref.q[skip:] - log.q[skip:log.n]).max())


#: ``--priority``: a SCHED_FIFO priority in 1..99.
fifo_priority = number_in(int, 1, 99)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "loop", help="wall-clock control loop timing (tracking + safety on the sim backend)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=positive_float, default=10.0,
                        help="how long the wall-clock loop runs [s] (default 10)")
    parser.add_argument("--spin", type=float, default=200e-6,
                        help="busy-wait before each deadline [s] (default 0.0002; 0 = sleep only)")
    parser.add_argument("--priority", type=fifo_priority, default=80,
                        help="SCHED_FIFO priority 1..99 (default 80)")
    add_backend_arguments(parser, realtime_default=True)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..backend import create_backend
    from ..loop import ControlLoop, EpisodeLog
    from ..rt import LoopJob, run_in_process

    err = Console(stderr=True)
    period = args.period
    if not 0.0 <= args.spin < period:
        raise ConfigError(f"must be in [0, period = {period}) s", field="--spin", value=args.spin)
    n_ticks = max(1, round(args.seconds / period))
    factory = functools.partial(swing_controller, n_ticks=n_ticks, period=period)
    options = backend_options(args)
    report: dict[str, Any] = {"bench": "loop", "backend": args.backend, "seconds": args.seconds,
                              "period_s": period}
    if args.realtime:
        err.print(f"wall clock: {n_ticks} ticks at {1 / period:.0f} Hz ({args.seconds:g} s) "
                  f"in a separate process ...")
        job = LoopJob(args.backend, options, factory, n_ticks, period=period, spin=args.spin,
                      priority=args.priority, log=True)
        result, grant = run_in_process(job)
        report.update(_summary(result, period))
        report["realtime_errors"] = list(grant.errors)
    if args.backend == "sim":
        err.print("lockstep: the same controller, as fast as possible ...")
        lockstep_ticks = n_ticks if not args.realtime else min(n_ticks, 5000)
        with create_backend("sim", **{**options, "realtime": False}) as sim:
            loop = ControlLoop(sim)
            lock = loop.run(SwingTracking(loop.dynamics, lockstep_ticks, period), lockstep_ticks,
                            log=EpisodeLog.allocate(lockstep_ticks))
        lockstep = _summary(lock, period)
        if args.realtime:
            report["lockstep"] = {k: lockstep[k] for k in ("ticks", "compute_us", "tick_us",
                                                          "tracking_error_rad", "fault")}
        else:
            report.update(lockstep)
    targets: dict[str, Any] = {
        "compute_p99_le_100us": report["compute_us"]["p99"] <= TARGET_COMPUTE_P99_US}
    if report["clock"] == "wall":
        targets["lateness_p99_le_100us"] = report["lateness_us"]["p99"] <= TARGET_LATENESS_P99_US
        targets["overruns_le_0.1pct"] = report["overrun_fraction"] <= TARGET_OVERRUN_FRACTION
        targets["judged_under_sched_fifo"] = report["sched_fifo"]
    report["targets"] = targets
    _table(err, report)
    print(json.dumps(report))
    sys.stdout.flush()
    failed = report.get("fault") or (report.get("lockstep") or {}).get("fault")
    return 1 if failed else 0


def _summary(result: Any, period: float) -> dict[str, Any]:
    stats = result.stats
    return {"clock": stats.clock, "ticks": stats.ticks, "overruns": stats.overruns,
            "overrun_fraction": stats.overruns / max(1, stats.ticks),
            "skipped_periods": stats.skipped_periods, "lateness_us": stats.lateness_us,
            "compute_us": stats.compute_us, "tick_us": stats.tick_us,
            "sched_fifo": stats.sched_fifo, "mlockall": stats.mlockall, "gc_frozen": stats.gc_frozen,
            "tracking_error_rad": tracking_error(result.log, period),
            "fault": None if result.fault is None else result.fault.as_dict()}


def _table(console: Console, report: dict[str, Any]) -> None:
    table = Table(title="bench loop (µs)")
    for col in ("clock", "ticks", "lateness p50/p99/max", "compute p50/p99", "tick p50/p99",
                "overruns", "FIFO/mlock/gc"):
        table.add_column(col, justify="right")
    if report["clock"] == "wall":
        la, co, ti = report["lateness_us"], report["compute_us"], report["tick_us"]
        table.add_row("wall", str(report["ticks"]), f"{la['p50']:.1f}/{la['p99']:.1f}/{la['max']:.0f}",
                      f"{co['p50']:.1f}/{co['p99']:.1f}", f"{ti['p50']:.1f}/{ti['p99']:.1f}",
                      str(report["overruns"]),
                      "/".join("y" if report[k] else "n" for k in ("sched_fifo", "mlockall", "gc_frozen")))
    lockstep = report.get("lockstep", report if report["clock"] == "lockstep" else None)
    if lockstep is not None:
        lo = lockstep
        co, ti = lo["compute_us"], lo["tick_us"]
        table.add_row("lockstep", str(lo["ticks"]), "-", f"{co['p50']:.1f}/{co['p99']:.1f}",
                      f"{ti['p50']:.1f}/{ti['p99']:.1f}", "-", "-")
    console.print(table)
