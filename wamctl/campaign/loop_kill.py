"""kill -9 of the loop process in the middle of a CAN motion: how soon are the pucks IDLE?

The row ``loop_killed_can`` of ``wamctl bench faults``. Four processes, as on
the real arm: a bus that crosses processes (``vcan0`` where the kernel has it,
else ``wamctl hub``), the virtual WAM in its own real-time process
(:class:`~wamctl.drivers.can.emulator.process.EmulatorProcess`: the pucks
with the MuJoCo arm, clock pacing), the real-time session's child driving the
CAN backend through the control loop (the swing of ``wamctl bench loop``), and
this process, the session's parent, which holds the fail-safe's own bus
handle (:meth:`wamctl.drivers.can.CanBackend.failsafe`). Half a second into
the swing the parent sends SIGKILL to the child; the emulator stamps the
moment its pucks went to IDLE (``time.monotonic()``, shared by every process
on the machine; :meth:`~wamctl.drivers.can.emulator.VirtualWam.events`). The
row passes when every trial's pucks were IDLE within
:data:`TARGET_MS` of the kill, the safety puck was demoted to Shift-idle, and
the parent was told so in a clear error (exit code 1, ``--resume``). The
emulated operator presses Shift+Activate between trials.

Each trial's ``kill_to_idle_ms`` is in the row (``latency_ms``), with the
parent's own view (``engaged_ms``: kill to the fail-safe's return).
"""
from __future__ import annotations

import contextlib
import importlib
import io
import math
import os
import signal
import threading
import time
from typing import Any

import numpy as np

from ..dynamics import ArmDynamics
from .outcome import FaultOutcome

#: The bound: pucks IDLE within 10 ms of the kill (five control periods at 500 Hz).
TARGET_MS = 10.0
#: Trials per row, and when in the swing the kill comes [s].
TRIALS = 5
KILL_AFTER = 0.5
#: The swing runs this long, longer than any kill needs [s].
SWING_SECONDS = 4.0
#: The host loop's options over a software bus on a noisy machine (the README's).
HOST_OPTIONS: dict[str, Any] = {"reply_timeout": 0.0014, "max_missed": 5, "zeroing": "home",
                                "wake_time": 0.05, "activate_timeout": 20.0}


def _kill_when_moving(runner: Any, killed: list[int]) -> threading.Thread:
    """A thread that kills the loop process :data:`KILL_AFTER` after its loop started."""
    from ..loop import HB_ARMED

    def kill() -> None:
        deadline = time.monotonic() + 60
        while not runner._beat[HB_ARMED] and time.monotonic() < deadline:
            time.sleep(0.002)
        time.sleep(KILL_AFTER)
        if runner._beat[HB_ARMED]:   # the swing still runs
            killed.append(time.monotonic_ns())
            os.kill(runner.pid, signal.SIGKILL)

    thread = threading.Thread(target=kill, name="killer", daemon=True)
    thread.start()
    return thread


def trial(bus: dict[str, Any], wam: Any, period: float = 0.002) -> dict[str, Any]:
    """One kill: start a session, swing, kill its child; what the emulator and the parent saw."""
    from ..cli import report_error
    from ..rtsession import LoopProcessError, RealtimeRunner, SessionSpec

    options = {**bus, "period": period, **HOST_OPTIONS}
    spec = SessionSpec("can", options, "wamctl.bench.loop:make_swing_runner", {"seconds": SWING_SECONDS},
                       probe=None)
    killed: list[int] = []
    error: LoopProcessError | None = None
    episode = None
    with RealtimeRunner(spec, notify=lambda text: None) as runner:
        killer = _kill_when_moving(runner, killed)
        try:
            episode = runner.run_episode(np.full(7, 0.1))
        except LoopProcessError as err:
            error = err
        killer.join(60)
        engaged = runner.failsafe_engaged_ns
    out: dict[str, Any] = {"killed": bool(killed), "error": None if error is None else str(error)}
    if error is None or not killed:
        fault = None if episode is None else (episode.info.get("fault") or {}).get("message")
        out["problem"] = (f"the swing stopped before the kill: {fault}" if fault else
                          "the swing ended before the kill") if error is None else "no kill was sent"
        return out
    buffer = io.StringIO()
    with contextlib.redirect_stderr(buffer):
        out["exit_code"] = report_error(error)
    deadline = time.monotonic() + 2.0
    idle: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        idle = [e for e in wam.events("pucks_idle") if e["t"] * 1e9 >= killed[0]]
        if idle:
            break
        time.sleep(0.01)
    snapshot = wam.snapshot()
    out["kill_to_idle_ms"] = round((idle[0]["t"] * 1e9 - killed[0]) / 1e6, 3) if idle else None
    out["engaged_ms"] = None if engaged is None else round((engaged - killed[0]) / 1e6, 3)
    out["pucks"] = sorted({p["mode"] for p in snapshot["pucks"].values()})
    out["safety_mode"] = snapshot["safety_mode"]
    return out


def loop_killed_can(dynamics: ArmDynamics | None = None, trials: int = TRIALS) -> FaultOutcome:
    """The row (see the module docstring)."""
    name, expected = "loop_killed_can", "pucks_idle"
    process = importlib.import_module("wamctl.drivers.can.emulator.process")   # a driver: by name
    results: list[dict[str, Any]] = []
    problems: list[str] = []
    with process.shared_bus() as bus, \
            process.EmulatorProcess(bus, activate=True, auto_activate=0.3) as wam:
        for n in range(trials):
            if n:   # the fail-safe demoted the safety puck: the operator re-activates
                deadline = time.monotonic() + 10
                while wam.snapshot()["safety_mode"] != "ACTIVE" and time.monotonic() < deadline:
                    time.sleep(0.05)
            results.append(trial(bus, wam))
    latencies = [r["kill_to_idle_ms"] for r in results if r.get("kill_to_idle_ms") is not None]
    for n, r in enumerate(results, 1):
        if r.get("problem"):
            problems.append(f"trial {n}: {r['problem']}")
        elif r.get("kill_to_idle_ms") is None:
            problems.append(f"trial {n}: the pucks were not seen going IDLE after the kill")
        elif r["pucks"] != ["IDLE"] or r["safety_mode"] != "IDLE":
            problems.append(f"trial {n}: pucks {r['pucks']}, safety puck {r['safety_mode']} after the fail-safe")
        if r.get("error") and "--resume" not in r["error"]:
            problems.append(f"trial {n}: the error does not say how to continue: {r['error']}")
    worst = max(latencies) if latencies else None
    if worst is not None and worst > TARGET_MS:
        problems.append(f"kill -> IDLE took up to {worst:.2f} ms (target {TARGET_MS:g} ms)")
    message = next((r["error"] for r in results if r.get("error")), "")
    detected = len(latencies) == trials
    stopped = detected and all(r["pucks"] == ["IDLE"] and r["safety_mode"] == "IDLE" for r in results)
    codes = {r.get("exit_code") for r in results}
    period = 0.002
    return FaultOutcome(name, detected, None if worst is None else math.ceil(worst / 1e3 / period),
                        False, message, stopped, max((c for c in codes if c is not None), default=None),
                        expected, problems=problems, latency_ms=latencies, latency_target_ms=TARGET_MS,
                        details={"bus": bus["interface"], "trials": results})


#: The rows of this module, in table order.
SCENARIOS = (loop_killed_can,)
