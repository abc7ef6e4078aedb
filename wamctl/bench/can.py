"""``wamctl bench can``: the CAN backend's cycle against the virtual WAM, through the control loop.

Both ends run in this process: the control loop (``ControlLoop`` with its
``SafetyMonitor`` and overrun policy, as every command that moves the arm
runs it) with the CAN backend in the main thread, and the virtual WAM (pucks
+ MuJoCo physics, torque pacing) in a thread, each with its own python-can bus
on the same channel, both opened through the bus guard (``virtual`` by
default; ``-i socketcan -c vcan0`` works the same where the kernel has vcan;
a bus with CAN hardware on it is refused unless ``--no-arm-on-bus``). The
loop holds the arm at its start pose with gravity feed-forward + PD
(``PoseHold``).

The backend runs with its defaults (2 missed replies make a fault, 1 ms reply
deadline at 500 Hz) unless ``--max-missed`` / ``--reply-timeout`` say
otherwise. A fault stops the loop as it would on the arm; it is counted and
reported, the emulated operator presses Shift+Activate, and the measurement
goes on until ``--seconds`` are spent. The run uses SCHED_FIFO and locked
memory when permitted (``--no-rt`` to skip), a 100 us GIL switch interval
(both ends share one interpreter) and a frozen collector.

With ``--emulator process`` the ends are processes, as the host and the
pucks are on the real arm: the virtual WAM runs in a real-time process of its
own (clock pacing: the emulated arm moves on the wall clock, every frame
simulated at its bus timestamp; ``wamctl.drivers.can.emulator.process``), on a
bus that crosses processes (``vcan0`` where the kernel has it, else the bus
the emulator serves itself, ``wamctl emulate --serve``, or with ``--bus-server
hub`` a ``wamctl hub`` process), and the CAN backend with the loop runs in the real-time child of the
session every wall-clock command uses (:mod:`wamctl.rtsession`); ``-i``/``-c``
do not apply. Either way the independent host probe (:mod:`wamctl.probe`,
cyclictest where installed) covers the same window, one priority above the
loop, and the report carries its figures (``host_probe``) and each fault's
cause (host or ours).

Measured per tick: *cycle* = the backend's ``read()`` starts -> its ``write()``
returns (position request, 7 replies, the controller and the safety check,
both torque frames sent). Printed as one JSON object on stdout: ``cycle_us``
percentiles, frames per cycle, the faults, ``host_probe {late_events, p99_us,
max_us}``, and the bus time/load the frames would take on a 1 Mbit/s bus:
bits per frame from each DLC with worst-case stuffing (``47 + 8n + floor((34 +
8n - 1)/4)``) and without (``47 + 8n``).
"""
from __future__ import annotations

import argparse
import ctypes
import gc
import importlib
import json
import math
import os
import sys
import time
import uuid
from typing import Any

import numpy as np

from ..attribution import attribute_faults
from ..cli.common import number_in, period_seconds, positive_float, positive_int
from ..probe import HostProbe, probe_priority

#: The WAM's bus speed [bit/s].
BUS_BITRATE = 1_000_000
#: GIL switch interval while host and emulator threads share the process [s].
GIL_SWITCH_INTERVAL = 1e-4
#: SCHED_FIFO priority of the benchmark's threads (libbarrett's loop runs at 50).
RT_PRIORITY = 50
MCL_CURRENT, MCL_FUTURE = 1, 2


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "can", help="CAN cycle time against the virtual WAM, through the control loop (JSON)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-i", "--interface", default="virtual",
                        help="python-can interface for both ends (default virtual)")
    parser.add_argument("-c", "--channel", default=None,
                        help="channel (default: a fresh virtual channel; e.g. vcan0 for socketcan)")
    parser.add_argument("--seconds", type=positive_float, default=5.0,
                        help="measurement time [s] (default 5)")
    parser.add_argument("--period", type=period_seconds, default=0.002,
                        help="control period [s] (default 0.002 = 500 Hz)")
    parser.add_argument("--safety-poll-ticks", type=positive_int, default=1, metavar="K",
                        help="GET MODE to the safety puck every K ticks (default 1, the backend's)")
    parser.add_argument("--max-missed", type=positive_int, default=None, metavar="N",
                        help="consecutive missed replies that make a fault (default: the backend's, 2)")
    parser.add_argument("--reply-timeout", type=number_in(float, 0.0, low_open=True, unit="s"),
                        default=None, metavar="SECONDS",
                        help="reply deadline (default: the backend's, half the period)")
    parser.add_argument("--no-arm-on-bus", action="store_true",
                        help="allow the emulated WAM on a bus with CAN hardware (only if no arm is on it)")
    parser.add_argument("--no-rt", dest="rt", action="store_false",
                        help="do not try SCHED_FIFO + mlockall (default: try, as the control loop does)")
    parser.add_argument("--emulator", choices=("thread", "process"), default="thread",
                        help="thread (default): both ends in this process; process: the virtual WAM in "
                             "its own real-time process and the loop in the session's, over vcan0 or "
                             "a bus that crosses processes (--bus-server)")
    parser.add_argument("--bus-server", choices=("emulator", "hub"), default="emulator",
                        help="with --emulator process where the kernel has no vcan0: who serves the bus "
                             "between the processes: the emulator itself (default; wamctl emulate "
                             "--serve: the pucks one hop from the host, as on a real bus) or a wamctl "
                             "hub process (three processes: every cycle crosses the relay twice)")
    parser.add_argument("--probe", choices=("auto", "cyclictest", "python", "none"), default="auto",
                        help="the host probe beside the measurement (default auto: cyclictest where installed)")
    parser.set_defaults(func=run)


def _real_time(enable: bool) -> str:
    """SCHED_FIFO (priority RT_PRIORITY) for this thread and the threads it starts,
    and locked memory, when permitted; returns the policy in effect."""
    if not enable or not hasattr(os, "sched_setscheduler"):
        return "other"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
    except (PermissionError, OSError):
        return "other"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError):
        pass
    return "fifo"


def _normal_scheduling() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError):
        pass


def frame_bits(dlcs: dict[int, float]) -> tuple[float, float]:
    """(worst-case, nominal) bits for frames given as {dlc: frames per cycle}."""
    protocol = importlib.import_module("wamctl.drivers.can.protocol")
    worst = sum(n * protocol.worst_case_frame_bits(dlc) for dlc, n in dlcs.items())
    nominal = sum(n * protocol.nominal_frame_bits(dlc) for dlc, n in dlcs.items())
    return worst, nominal


class CycleTimer:
    """Times each tick from the backend's ``read()`` start to its ``write()`` return
    (shadows the two methods on the instance; preallocated, no allocation per tick)."""

    def __init__(self, backend: Any, capacity: int) -> None:
        self.backend = backend
        self.ns = np.zeros(capacity, dtype=np.int64)
        self.n = 0
        self._start = 0
        self._read, self._write = backend.read, backend.write
        backend.read, backend.write = self._timed_read, self._timed_write

    def _timed_read(self) -> Any:
        self._start = time.perf_counter_ns()
        return self._read()

    def _timed_write(self, tau: np.ndarray) -> Any:
        status = self._write(tau)
        if self.n < self.ns.size:
            self.ns[self.n] = time.perf_counter_ns() - self._start
            self.n += 1
        return status

    def remove(self) -> None:
        for name in ("read", "write"):
            self.backend.__dict__.pop(name, None)


def _fault(fault: Any, cycle: int) -> dict[str, Any]:
    """A fault as a JSON record: its fields (NaN as null), and the cycle it came at."""
    record = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in fault.as_dict().items()}
    return {**record, "cycle": cycle}


def _cycle_summary(ns: np.ndarray) -> dict[str, float] | None:
    if not ns.size:
        return None
    us = ns / 1e3
    return {"p50": round(float(np.percentile(us, 50)), 1), "p99": round(float(np.percentile(us, 99)), 1),
            "max": round(float(us.max()), 1)}


def _bus_figures(period: float, safety_poll_ticks: int, cycles: int, sent: int, received: int) -> dict[str, Any]:
    """Frames per cycle as counted, and the time and load they take on a 1 Mbit/s bus."""
    n = max(1, cycles)
    polls = 1.0 / safety_poll_ticks
    # per cycle: GET P (1 B), 7 replies (3 B), 2 packed torques (8 B), GET MODE (1 B) + reply (4 B) / k
    dlcs = {1: 1 + polls, 3: 7.0, 8: 2.0, 4: polls}
    worst, nominal = frame_bits(dlcs)
    rate = 1.0 / period
    return {
        "frames_per_cycle": {"sent": round(sent / n, 3), "received": round(received / n, 3),
                             "total": round((sent + received) / n, 3)},
        "bus_bits_per_cycle": {"worst_case": round(worst, 1), "nominal": round(nominal, 1)},
        "bus_time_per_cycle_us_at_1Mbit": {"worst_case": round(worst / BUS_BITRATE * 1e6, 1),
                                           "nominal": round(nominal / BUS_BITRATE * 1e6, 1)},
        "bus_load_at_1Mbit": {"worst_case": round(worst * rate / BUS_BITRATE, 4),
                              "nominal": round(nominal * rate / BUS_BITRATE, 4)},
        "max_rate_hz_at_1Mbit_worst_case": round(BUS_BITRATE / worst, 1),
    }


class CycleResult:
    """What :meth:`CycleRunner.measure` returns; the session fills ``info`` with the probe's figures."""

    def __init__(self, info: dict[str, Any]) -> None:
        self.info = info


class CycleRunner:
    """The measurement's host side as a session runner (the loop process of ``--emulator
    process``): :class:`PoseHold` through the control loop, every cycle timed, faults
    counted and ridden through until ``seconds`` are spent (the emulated operator
    re-activates at once)."""

    def __init__(self, backend: Any, config: dict[str, Any]) -> None:
        self.backend = backend
        self.seconds = float(config["seconds"])
        self.safety_poll_ticks = int(config.get("safety_poll_ticks", 1))

    def measure(self) -> CycleResult:
        from ..controllers import PoseHold
        from ..dynamics import ArmDynamics
        from ..loop import ControlLoop

        backend, period = self.backend, self.backend.period
        dynamics = ArmDynamics()
        loop = ControlLoop(backend, dynamics)
        backend.activate()
        hold = PoseHold(dynamics, backend.read().q.copy())
        n_cycles = max(1, int(self.seconds / period))
        stats0 = dict(backend.stats.as_dict())
        timer = CycleTimer(backend, n_cycles + 1000)
        faults: list[dict[str, Any]] = []
        late = 0
        started = time.monotonic()
        try:
            while timer.n < n_cycles and time.monotonic() - started < 3 * self.seconds + 10:
                result = loop.run(hold, n_cycles - timer.n)
                late += result.stats.late_events
                if result.fault is not None:
                    faults.append(_fault(result.fault, timer.n))
        finally:
            timer.remove()
        stats = backend.stats.as_dict()
        cycles = stats["cycles"] - stats0["cycles"]
        info = {"cycles": int(timer.n), "cycle_us": _cycle_summary(timer.ns[:timer.n]),
                **_bus_figures(period, self.safety_poll_ticks, cycles, stats["frames_sent"] - stats0["frames_sent"],
                               stats["frames_received"] - stats0["frames_received"]),
                "missed_replies": stats["missed_replies"] - stats0["missed_replies"],
                "late_replies": stats["late_replies"] - stats0["late_replies"],
                "late_events": late, "faults": faults,
                "backend": {"max_missed": backend.max_missed, "reply_timeout_s": backend.reply_timeout}}
        return CycleResult(info)


def make_cycle_runner(backend: Any, config: dict[str, Any]) -> CycleRunner:
    """:class:`~wamctl.rtsession.SessionSpec` runner factory: ``{"seconds", "safety_poll_ticks"}``."""
    return CycleRunner(backend, config)


def _process_mode(args: argparse.Namespace) -> int:
    """``--emulator process``: the pucks, the bus and the loop each in a process of their own."""
    from rich.console import Console

    from ..rtsession import RealtimeRunner, SessionSpec

    process = importlib.import_module("wamctl.drivers.can.emulator.process")
    console = Console(stderr=True)
    options: dict[str, Any] = {k: v for k, v in (("max_missed", args.max_missed),
                                                 ("reply_timeout", args.reply_timeout)) if v is not None}
    with process.emulator_on_a_shared_bus(via=args.bus_server, period=args.period, activate=True,
                                          auto_activate=0.0) as (bus, wam):
        via = ("vcan0" if bus["interface"] == "socketcan" else
               "the bus the emulator serves (one hop)" if wam.bus else "a wamctl hub process (two hops)")
        backend = {**bus, "period": args.period, "zeroing": "home", "safety_poll_ticks": args.safety_poll_ticks,
                   "wake_time": 0.05, "query_timeout": 0.2, **options}
        spec = SessionSpec("can", backend, f"{__name__}:make_cycle_runner",
                           {"seconds": args.seconds, "safety_poll_ticks": args.safety_poll_ticks},
                           probe=None if args.probe == "none" else args.probe)
        console.print(f"[bold]bench can[/]: {args.seconds:g} s at {1 / args.period:.0f} Hz, the virtual WAM "
                      f"in its own process (FIFO {wam.ready['realtime']['priority']}: "
                      f"{'granted' if wam.ready['realtime']['sched_fifo'] else 'refused'}) over "
                      f"{via}, the loop in the session's child")
        with RealtimeRunner(spec, notify=lambda text: console.print(f"wamctl: {text}", markup=False)) as runner:
            with console.status("measuring"):
                measured = runner.call("measure")
            grant = runner.ready.get("realtime", {})
        emulator = wam.snapshot()["stats"]
    info = measured.info
    report: dict[str, Any] = {"bench": "can", "emulator": "process", "interface": bus["interface"], "bus": via,
                              "period_s": args.period, **{k: v for k, v in info.items() if k != "host_probe"}}
    probe = info.get("host_probe")
    report["host_probe"] = None if probe is None else {k: probe[k] for k in ("late_events", "p99_us", "max_us")}
    report["probe"] = probe
    report["emulator_late_events"] = emulator.get("late_events")
    report["loop"] = "ControlLoop + SafetyMonitor (PoseHold), in the real-time session's child"
    report["scheduling"] = "fifo" if grant.get("sched_fifo") else "other"
    report["realtime_errors"] = list(grant.get("errors", []))
    cycle = report.get("cycle_us")
    if cycle and probe is not None and probe.get("p99_us") is not None:
        report["targets"] = {"cycle_p99_le_1ms_when_probe_p99_le_100us":
                             None if probe["p99_us"] > 100 else cycle["p99"] <= 1000.0}
    _say(console, report)
    json.dump(report, sys.stdout)
    sys.stdout.write("\n")
    return 0 if not report["faults"] and report["cycles"] else 1


def _say(console: Any, report: dict[str, Any]) -> None:
    for fault in report["faults"]:
        cause = f" (cause: {fault['cause']})" if "cause" in fault else ""
        console.print(f"fault at cycle {fault.get('cycle')}: {fault['message']}{cause}", markup=False)
    cycle = report.get("cycle_us")
    if cycle:
        probe = report.get("host_probe") or {}
        console.print(f"cycle p50 {cycle['p50']} us, p99 {cycle['p99']} us; {len(report['faults'])} fault(s); "
                      f"host probe p99 {probe.get('p99_us')} us, late events {probe.get('late_events')}; bus load "
                      f"{100 * report['bus_load_at_1Mbit']['worst_case']:.1f} % worst case", markup=False)


def run(args: argparse.Namespace) -> int:
    if args.emulator == "process":
        return _process_mode(args)
    host = importlib.import_module("wamctl.drivers.can.host")
    emulator = importlib.import_module("wamctl.drivers.can.emulator")
    arms = importlib.import_module("wamctl.drivers.sim.arm")
    robot = importlib.import_module("wamctl.robot")
    from rich.console import Console

    from ..controllers import PoseHold
    from ..dynamics import ArmDynamics
    from ..loop import ControlLoop

    dynamics = ArmDynamics()
    console = Console(stderr=True)
    channel = args.channel or (f"bench-{uuid.uuid4().hex}" if args.interface == "virtual" else None)
    where = host.BusOptions(args.interface, channel)
    sched = _real_time(args.rt)       # before the emulator thread starts: it inherits the policy
    wam_bus = host.open_bus(where, emulator=True, no_arm_on_bus=args.no_arm_on_bus)
    host_bus = host.open_bus(where)
    physics = arms.MujocoArm(period=args.period, q0=robot.START)
    # the emulated operator re-activates at once after a fault, so the measurement goes on
    wam = emulator.VirtualWam(wam_bus, physics, zeroed=True, awake=True, auto_activate=0.0).start()
    options: dict[str, Any] = {k: v for k, v in (("max_missed", args.max_missed),
                                                 ("reply_timeout", args.reply_timeout)) if v is not None}
    backend = host.CanBackend(bus=host_bus, period=args.period, zeroing="home",
                              safety_poll_ticks=args.safety_poll_ticks, wake_time=0.05,
                              query_timeout=0.2, notify=lambda sentence: None, **options)
    n_cycles = max(1, int(args.seconds / args.period))
    faults: list[dict[str, Any]] = []
    # Both ends share one interpreter here: without a short GIL switch interval
    # a reply waits up to 5 ms (Python's default sys.getswitchinterval()) for the emulator thread to yield.
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL)
    timer = None
    try:
        backend.open()
        wam.press("activate")
        backend.activate()
        loop = ControlLoop(backend, dynamics)
        hold = PoseHold(dynamics, backend.read().q.copy())
        stats0 = dict(backend.stats.as_dict())
        console.print(f"[bold]bench can[/]: {n_cycles} cycles at {1 / args.period:.0f} Hz on "
                      f"{args.interface}/{channel}, through the control loop")
        gc.collect()
        gc.freeze()
        timer = CycleTimer(backend, n_cycles + 1000)
        started = time.monotonic()
        probe = None if args.probe == "none" else \
            HostProbe(args.period, probe_priority(RT_PRIORITY), args.probe).start()
        try:
            with console.status("measuring"):
                while timer.n < n_cycles and time.monotonic() - started < 3 * args.seconds + 10:
                    result = loop.run(hold, n_cycles - timer.n)
                    if result.fault is not None:
                        faults.append(_fault(result.fault, timer.n))
        finally:
            seen = probe.stop() if probe is not None else None
        gc.unfreeze()
        stats = backend.stats
        cycles_run = stats.cycles - stats0["cycles"]
    finally:
        if timer is not None:
            timer.remove()
        sys.setswitchinterval(switch_interval)
        _normal_scheduling()
        backend.close()
        wam.stop()
        physics.close()
        wam_bus.shutdown()
        host_bus.shutdown()
    sent = stats.frames_sent - stats0["frames_sent"]
    received = stats.frames_received - stats0["frames_received"]
    if seen is not None:
        attribute_faults(faults, seen)
    result_json: dict[str, Any] = {
        "bench": "can",
        "emulator": "thread",
        "interface": args.interface,
        "period_s": args.period,
        "cycles": int(timer.n),
        "cycle_us": _cycle_summary(timer.ns[:timer.n]),
        **_bus_figures(args.period, args.safety_poll_ticks, cycles_run, sent, received),
        "missed_replies": stats.missed_replies - stats0["missed_replies"],
        "late_replies": stats.late_replies - stats0["late_replies"],
        "faults": faults,
        "host_probe": None if seen is None else seen.summary(),
        "probe": None if seen is None else seen.as_dict(),
        "loop": "ControlLoop + SafetyMonitor (PoseHold at the start pose)",
        "backend": {"max_missed": backend.max_missed, "reply_timeout_s": backend.reply_timeout},
        "gc": "frozen, disabled during each run",
        "gil_switch_interval_s": GIL_SWITCH_INTERVAL,
        "scheduling": sched,
    }
    _say(console, result_json)
    json.dump(result_json, sys.stdout)
    sys.stdout.write("\n")
    return 0 if not faults and timer.n else 1
