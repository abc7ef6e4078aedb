"""``wamctl bench loop``: the 500 Hz control loop on the wall clock, measured.

Runs the joint-tracking controller (Pinocchio inverse-dynamics feed-forward +
PD, SL gains) with the safety monitor against the MuJoCo backend paced by the
wall clock, as one episode of the real-time session every wall-clock command
uses (:mod:`wamctl.rtsession`: its own process with SCHED_FIFO, mlockall, a
frozen GC and a short switch interval where granted), with the independent
host probe beside it in the same window (:mod:`wamctl.probe`). The reference
is a smooth swing of every joint about the measured start pose,

    q_d(t) = q_0 + s * A * (1 - cos(2 pi f t)),  A = 0.25 rad, f = 0.5 Hz,

(s = +-1 per joint, towards the middle of its range), which starts at rest.
The same controller is then run on the lockstep clock in this process to give
the per-tick compute without scheduling noise.

Prints ONE JSON object on stdout (progress and a table on stderr):
``ticks``, ``overruns``, ``skipped_periods``, ``lateness_us {p50, p99, max}``,
``compute_us {p50, p99, max}`` (controller + safety), ``tick_us`` (whole tick
including the simulation step), ``sched_fifo``, ``mlockall``, ``gc_frozen``,
``tracking_error_rad`` (max |q_d - q| after the first 0.5 s), ``late_events``
(ticks released at least one period late), ``stalls`` and ``longest_hold_us``
(late torque updates ridden through, :mod:`wamctl.stall`), ``host_probe
{late_events, p99_us, max_us}`` (the probe's wake-ups in the same window;
``probe`` has which probe ran and when each late wake-up came;
``late_events_by_cause``: how many of the loop's late releases coincide with a
host stall the probe saw, :func:`wamctl.attribution.attribute`), ``fault`` (with
its ``cause``: host or ours), ``lockstep {...}`` (the same controller on the
lockstep clock in this process) and ``targets``: compute p99 <= 100 µs;
lateness p99 <= 100 µs, overruns <= 0.1 % of ticks and the loop's late events
at most the probe's + 1 (judged where SCHED_FIFO was granted).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from .. import robot
from ..attribution import match_events
from ..backend import Backend, JointState
from ..cli.common import add_backend_arguments, backend_options, number_in, positive_float
from ..controllers import JointTracking, TrajectoryReference
from ..dynamics import ArmDynamics
from ..errors import ConfigError
from ..probe import PROBES

log = logging.getLogger(__name__)

#: Swing amplitude [rad] and frequency [Hz] of the benchmark reference.
SWING_AMPLITUDE = 0.25
SWING_FREQUENCY = 0.5
#: The real-time path's targets at 500 Hz (2 ms period): compute and release lateness
#: p99 within 5 % of the period, overruns under 0.1 % (a benchmark, never a timed test).
TARGET_COMPUTE_P99_US = 100.0
TARGET_LATENESS_P99_US = 100.0
TARGET_OVERRUN_FRACTION = 0.001


def swing_reference(q0: np.ndarray, n_ticks: int, period: float,
                    amplitude: float | np.ndarray = SWING_AMPLITUDE,
                    frequency: float = SWING_FREQUENCY) -> TrajectoryReference:
    """``q_0 + s A (1 - cos(2 pi f t))`` sampled per tick, s = +-1 towards mid-range
    (``A`` [rad]: one amplitude or one per joint)."""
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

    def __init__(self, dynamics: ArmDynamics, n_ticks: int, period: float,
                 amplitude: float | np.ndarray = SWING_AMPLITUDE) -> None:
        self.n_ticks, self.period = int(n_ticks), float(period)
        self.amplitude = amplitude
        self.swing = swing_reference(robot.START, 1, period, amplitude)
        super().__init__(dynamics, self.swing)

    def reset(self, state: JointState) -> None:
        self.swing = swing_reference(state.q.copy(), self.n_ticks, self.period, self.amplitude)
        self.reference = self.swing
        super().reset(state)


#: The tracking error is judged after this transient [s]: the arm is limp
#: (and in a real-time simulation already falling) until the loop starts, while
#: the reference starts at rest.
TRANSIENT = 0.5


def tracking_error(log: Any, controller: SwingTracking) -> float:
    """Largest |q_d - q| [rad] after :data:`TRANSIENT` in a filled :class:`~wamctl.loop.EpisodeLog`,
    against the reference the controller tracked (built from the state it was reset with:
    on the wall clock the first tick comes up to a period later, on the loop's grid)."""
    if log is None or log.n == 0:
        return math.nan
    skip = min(log.n - 1, round(TRANSIENT / controller.period))
    return float(np.abs(controller.swing.q[skip:log.n] - log.q[skip:log.n]).max())


class SwingRunner:
    """The benchmark as an episode runner (:mod:`wamctl.rtsession` builds it in the
    real-time process): ``run_episode(amplitude)`` swings joint j by ``amplitude[j]``
    [rad] for ``seconds``, from ``robot.START`` on a simulator (reset first),
    from where the arm is otherwise.

    Parameters
    ----------
    backend : Backend
        Opened.
    seconds : float
        Episode length [s].
    spin : float
        Busy-wait before each deadline [s] on the wall clock.
    """

    def __init__(self, backend: Backend, seconds: float, spin: float = 200e-6) -> None:
        from ..clock import WallClock
        from ..loop import ControlLoop

        self.backend = backend
        self.dynamics = ArmDynamics()
        self.n_ticks = max(1, round(seconds / backend.period))
        clock = None if backend.lockstep else WallClock(backend.period, spin)
        self.loop = ControlLoop(backend, self.dynamics, clock=clock)

    def run_episode(self, params: np.ndarray) -> Any:
        from ..episodes import EpisodeResult
        from ..loop import EpisodeLog

        amplitude = np.asarray(params, dtype=float)
        if amplitude.shape != (robot.N_JOINTS,) or not np.isfinite(amplitude).all():
            raise ConfigError(f"one finite amplitude per joint ({robot.N_JOINTS}) needed",
                              source="SwingRunner", field="params", value=amplitude.tolist())
        reset = getattr(self.backend, "reset", None)
        if callable(reset):
            self.backend.deactivate()
            reset(robot.START)
        n, period = self.n_ticks, self.backend.period
        log = EpisodeLog.allocate(n)
        controller = SwingTracking(self.dynamics, n, period, amplitude)
        result = self.loop.run(controller, n, log=log)
        error = tracking_error(log, controller)
        per_tick = np.zeros(n)
        if result.fault is None and log.n:
            per_tick[: log.n] = -np.abs(controller.swing.q[: log.n] - log.q[: log.n]).max(axis=1)
        info = {"stats": result.stats.as_dict(), "ticks": log.n, "tracking_error_rad": error,
                "fault": None if result.fault is None else result.fault.as_dict(),
                "late": result.late.tolist(), "holds": result.holds.tolist()}
        arrays = {"t": log.t[: log.n].copy(), "q": log.q[: log.n].copy(), "dq": log.dq[: log.n].copy(),
                  "tau": log.tau[: log.n].copy()}
        return EpisodeResult(per_tick, per_tick.copy(), success=result.fault is None, arrays=arrays,
                             info=info, failed=result.fault is not None)


def make_swing_runner(backend: Backend, config: dict[str, Any]) -> SwingRunner:
    """``SessionSpec.runner`` factory: ``config = {"seconds": s, "spin": s}``."""
    return SwingRunner(backend, float(config["seconds"]), float(config.get("spin", 200e-6)))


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
                        help="SCHED_FIFO priority 1..99 of the loop (default 80; the probe runs one above)")
    parser.add_argument("--probe", choices=("auto", *PROBES, "none"), default="auto",
                        help="the host probe beside the wall-clock run (default auto: cyclictest "
                             "where installed, else a Python probe)")
    add_backend_arguments(parser, realtime_default=True)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..backend import create_backend
    from ..loop import ControlLoop, EpisodeLog
    from ..rtsession import RealtimeRunner, SessionSpec

    err = Console(stderr=True)
    period = args.period
    if not 0.0 <= args.spin < period:
        raise ConfigError(f"must be in [0, period = {period}) s", field="--spin", value=args.spin)
    n_ticks = max(1, round(args.seconds / period))
    options = backend_options(args)
    report: dict[str, Any] = {"bench": "loop", "backend": args.backend, "seconds": args.seconds,
                              "period_s": period}
    amplitude = np.full(robot.N_JOINTS, SWING_AMPLITUDE)
    if args.realtime:
        log.info("wall clock: %d ticks at %.0f Hz (%g s) in the real-time process, host probe beside it ...",
                 n_ticks, 1 / period, args.seconds)
        spec = SessionSpec(args.backend, options, f"{__name__}:make_swing_runner",
                           {"seconds": args.seconds, "spin": args.spin}, priority=args.priority,
                           probe=None if args.probe == "none" else args.probe)
        with RealtimeRunner(spec, notify=lambda text: log.warning("%s", text)) as runner:
            episode = runner.run_episode(amplitude)
            grant = runner.ready.get("realtime", {})
            seen = runner.last_probe
        info = episode.info
        report.update(_summary(info["stats"], info["fault"], info["tracking_error_rad"]))
        probe = info.get("host_probe")
        report["host_probe"] = None if probe is None else \
            {k: probe[k] for k in ("late_events", "p99_us", "max_us")}
        report["probe"] = probe
        if seen is not None and seen.tool != "none":
            # each of the loop's late releases: did the probe see the host stall then?
            report["late_events_by_cause"] = match_events(
                np.array(info["late"], dtype=np.int64).reshape(-1, 2), seen.wakeups,
                (seen.start_ns, seen.end_ns), slack_ns=round(period * 1e9))
        report["realtime_errors"] = list(grant.get("errors", []))
    if args.backend == "sim":
        log.info("lockstep: the same controller, as fast as possible ...")
        lockstep_ticks = n_ticks if not args.realtime else min(n_ticks, 5000)
        with create_backend("sim", **{**options, "realtime": False}) as sim:
            loop = ControlLoop(sim)
            ticks_log = EpisodeLog.allocate(lockstep_ticks)
            swing = SwingTracking(loop.dynamics, lockstep_ticks, period)
            lock = loop.run(swing, lockstep_ticks, log=ticks_log)
        lockstep = _summary(lock.stats.as_dict(), None if lock.fault is None else lock.fault.as_dict(),
                            tracking_error(ticks_log, swing))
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
        if report.get("host_probe") is not None:
            targets["late_events_le_probe_plus_1"] = \
                report["late_events"] <= report["host_probe"]["late_events"] + 1
        targets["judged_under_sched_fifo"] = report["sched_fifo"]
    report["targets"] = targets
    _table(err, report)
    print(json.dumps(report))
    sys.stdout.flush()
    failed = report.get("fault") or (report.get("lockstep") or {}).get("fault")
    return 1 if failed else 0


def _summary(stats: dict[str, Any], fault: dict[str, Any] | None, tracking: float) -> dict[str, Any]:
    keys = ("clock", "ticks", "overruns", "skipped_periods", "late_events", "stalls",
            "longest_hold_us", "lateness_us", "compute_us", "tick_us", "sched_fifo", "mlockall",
            "gc_frozen")
    return {**{k: stats[k] for k in keys},
            "overrun_fraction": stats["overruns"] / max(1, stats["ticks"]),
            "tracking_error_rad": tracking, "fault": fault}


def _table(console: Console, report: dict[str, Any]) -> None:
    table = Table(title="bench loop (µs)")
    for col in ("clock", "ticks", "lateness p50/p99/max", "compute p50/p99", "tick p50/p99",
                "overruns", "late (probe)", "FIFO/mlock/gc"):
        table.add_column(col, justify="right")
    if report["clock"] == "wall":
        la, co, ti = report["lateness_us"], report["compute_us"], report["tick_us"]
        probe = report.get("host_probe")
        late = f"{report['late_events']} ({'-' if probe is None else probe['late_events']})"
        table.add_row("wall", str(report["ticks"]), f"{la['p50']:.1f}/{la['p99']:.1f}/{la['max']:.0f}",
                      f"{co['p50']:.1f}/{co['p99']:.1f}", f"{ti['p50']:.1f}/{ti['p99']:.1f}",
                      str(report["overruns"]), late,
                      "/".join("y" if report[k] else "n" for k in ("sched_fifo", "mlockall", "gc_frozen")))
    lockstep = report.get("lockstep", report if report["clock"] == "lockstep" else None)
    if lockstep is not None:
        lo = lockstep
        co, ti = lo["compute_us"], lo["tick_us"]
        table.add_row("lockstep", str(lo["ticks"]), "-", f"{co['p50']:.1f}/{co['p99']:.1f}",
                      f"{ti['p50']:.1f}/{ti['p99']:.1f}", "-", "-", "-")
    console.print(table)
