"""Faults of the CAN link and the pendant, through the virtual WAM.

Each row runs :class:`~wamctl.loop.ControlLoop` on the wall clock with the
``can`` backend against ``wamctl.drivers.can.VirtualWam`` (seven motor pucks and the
safety puck, emulated in a thread) on python-can's in-process ``virtual`` bus,
holds the arm with gravity compensation, and at tick ``INJECT_AT`` (between
that tick's read and write) makes the emulator misbehave:

=======================  ===========================================  =======================
row                      injection                                    expected fault
=======================  ===========================================  =======================
``can_puck_silent``      puck 3 stops answering                       ``puck_silent``
``can_late_replies``     puck 6 answers after the reply deadline      ``late_reply``
``can_estop``            pendant E-stop (motor power cut)             ``estop``
``can_shift_idle``       pendant Shift+Idle while active              ``idle``
``can_bus_off``          the controller reports bus-off, then silence ``bus_off``
``can_garbage``          500 random frames, error frames among them   ``error_frame``
``duplicate_reply``      puck 3 sends every position reply twice      ``duplicate_reply``
``spoofed_reply``        a second bus client sends a well-formed      ``spoofed_reply``
                         reply with a random count on puck 2's ID
``torque_beyond_pucks``  software limits wider than the pucks (the    ``torque_beyond_pucks``
                         labs' 150/125/40/60): J2, J3 = 125, 40 N m
``unknown_wrist``        the arm answers POLES = 8 (the gimbals) on   refused at start-up
                         puck 7
=======================  ===========================================  =======================

Ticks to detect are counted from the injection tick, although the earliest
read that can see the fault is the next one. The backend runs with its
defaults (2 missed replies make a silent puck, the safety MODE polled every
tick) except for the start-up waits and the reply deadline. Besides the
loop-level checks (:func:`~wamctl.campaign.outcome.judge`), every puck of
the emulator must end with zero torque in IDLE mode. ``unknown_wrist`` runs
no loop: start-up must refuse, naming puck 7, POLES and its value, before it
writes anything but the wake-ups (no safety limits, no position, no torque).

The driver is imported by name (``wamctl.drivers.can``, as the backend registry
does) so the core keeps no import of a driver. It ships with wamctl and python-can
is a core dependency: a failing import is a bug, raised, never a skipped row.
"""
from __future__ import annotations

import contextlib
import importlib
import io
import sys
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np

from ..clock import WallClock
from ..controllers import Controller, GravityCompensation
from ..dynamics import ArmDynamics
from ..errors import WamError
from ..loop import ControlLoop, EpisodeLog
from ..rt import fifo_thread
from ..safety import SafetyLimits
from ..stall import StallPolicy
from .inject import BackendTap, Injector
from .outcome import FaultOutcome, judge, with_retries

#: The CAN rows run at 50 Hz with 8 ms reply deadlines: both ends are Python
#: threads of one process on a shared machine (at 4 ms, about one row in 40
#: saw every puck "silent" before the injection on a loaded host), and the
#: fault logic is counted in ticks, not milliseconds.
CAN_PERIOD = 0.02
REPLY_TIMEOUT = 0.008
#: A late reply arrives after the deadline but before the next request [s].
LATE_DELAY = 0.013
#: Tick of the injection; ticks run in all.
INJECT_AT = 30
N_TICKS = 80
#: GIL switch interval while host and emulator share the interpreter [s].
SWITCH_INTERVAL = 1e-4
#: The loop's stall policy on this rig: the injections run inside a tick (500
#: garbage frames take tens of ms from a Python thread), and both ends share one
#: interpreter, so holds of a few periods are the rig's own, not the host's; the
#: rows test the backend's faults. (The default, wamctl.stall, rides T + 20 ms.)
RIG_STALL = StallPolicy(max_stale=0.2)
#: SCHED_FIFO priority of the rig's threads (host loop and emulator), where permitted.
RIG_PRIORITY = 50
#: Start-up waits for the emulator (generous: a loaded host).
RIG_OPTIONS = dict(zeroing="home", wake_time=0.02, probe_timeout=0.2, query_timeout=0.2,
                   activate_timeout=2.0)


class Trigger(Injector):
    """Calls ``action()`` once, at tick ``at``; the command is left alone."""

    def __init__(self, inner: Controller, at: int, action: Callable[[], Any]) -> None:
        super().__init__(inner, at)
        self.action = action

    def alter(self, tick: int, state, tau_out: np.ndarray) -> None:
        if tick == self.at:
            self.action()


class CanRig:
    """A virtual WAM and a ``CanBackend`` on one fresh ``virtual`` channel, activated.

    Parameters
    ----------
    period : float
        Control period [s].
    **backend_options
        Extra ``CanBackend`` options (e.g. ``safety_poll_ticks``).
    """

    def __init__(self, period: float = CAN_PERIOD, *, wam_options: dict[str, Any] | None = None,
                 **backend_options: Any) -> None:
        host = importlib.import_module("wamctl.drivers.can.host")
        emulator = importlib.import_module("wamctl.drivers.can.emulator")
        self.channel = f"wamctl-faults-{uuid.uuid4().hex}"
        self.buses = [self.open_bus() for _ in range(2)]
        self.wam = emulator.VirtualWam(self.buses[0], emulator.HeldArm(period=period),
                                       **(wam_options or {})).start()
        options = {**RIG_OPTIONS, "reply_timeout": REPLY_TIMEOUT, **backend_options}
        self.backend = host.CanBackend(bus=self.buses[1], period=period,
                                       notify=lambda sentence: None, **options)
        try:
            self.backend.open()
            self.wam.press("activate")
            self.backend.activate()
        except BaseException:
            self.close()
            raise

    def open_bus(self) -> Any:
        """Another client on the rig's channel (through the guard, as every bus)."""
        host = importlib.import_module("wamctl.drivers.can.host")
        bus = host.open_bus(host.BusOptions("virtual", self.channel))
        return bus

    def torques_stopped(self, timeout: float = 1.0) -> bool:
        """Every emulated puck at zero torque in IDLE mode (waits up to ``timeout``)."""
        deadline = time.monotonic() + timeout
        while True:
            pucks = self.wam.snapshot()["pucks"].values()
            if all(puck["torque"] == 0 and puck["mode"] == "IDLE" for puck in pucks):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)

    def close(self) -> None:
        try:
            self.backend.close()
        finally:
            self.wam.stop()
            for bus in self.buses:
                bus.shutdown()


def _run(*args: Any, **kwargs: Any) -> FaultOutcome:
    """One row: :func:`_attempt`, repeated if a fault pre-empts the injection."""
    return with_retries(lambda: _attempt(*args, **kwargs))


def _attempt(name: str, expected: str, controller: Callable[[CanRig], Controller], dynamics: ArmDynamics,
             joint: int | None = None, *, limits: SafetyLimits | None = None,
             **backend_options: Any) -> FaultOutcome:
    """Run the loop against a fresh rig with ``controller(rig)`` (which injects the fault)."""
    switch = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL)
    # both ends are threads of this process: as real-time threads (where permitted) a busy
    # host cannot starve them, which is what a real host and real pucks look like
    with fifo_thread(RIG_PRIORITY):
        return _attempt_on_rig(name, expected, controller, dynamics, joint, limits, switch, backend_options)


def _attempt_on_rig(name: str, expected: str, controller: Callable[[CanRig], Controller], dynamics: ArmDynamics,
                    joint: int | None, limits: SafetyLimits | None, switch: float,
                    backend_options: dict[str, Any]) -> FaultOutcome:
    try:
        rig = CanRig(**backend_options)
        try:
            loop = ControlLoop(rig.backend, dynamics, limits=limits, clock=WallClock(rig.backend.period),
                               stall=RIG_STALL)
            tap = BackendTap(rig.backend)
            try:
                result = loop.run(controller(rig), N_TICKS, log=EpisodeLog.allocate(N_TICKS))
            finally:
                tap.remove()
            stopped_at_pucks = rig.torques_stopped()
            emulator_error = rig.wam.error
        finally:
            rig.close()
    finally:
        sys.setswitchinterval(switch)
    outcome = judge(name, expected, result, tap, INJECT_AT, dynamics, damped=False, joint=joint)
    if not stopped_at_pucks:
        outcome.stopped = False
        outcome.problems = (outcome.problems or []) + ["a puck still holds torque or is not IDLE"]
    if emulator_error is not None:
        outcome.problems = (outcome.problems or []) + [f"the emulator died: {emulator_error!r}"]
    return outcome


def _triggered(dynamics: ArmDynamics, inject: Callable[[CanRig], Any]) -> Callable[[CanRig], Controller]:
    return lambda rig: Trigger(GravityCompensation(dynamics), INJECT_AT, lambda: inject(rig))


def _row(name: str, expected: str, inject: Callable[[CanRig], Any], dynamics: ArmDynamics,
         joint: int | None = None, **options: Any) -> FaultOutcome:
    return _run(name, expected, _triggered(dynamics, inject), dynamics, joint, **options)


def puck_silent(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("can_puck_silent", "puck_silent", lambda r: r.wam.silence(3), dynamics, joint=2)


def late_replies(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("can_late_replies", "late_reply", lambda r: r.wam.delay_replies(6, LATE_DELAY),
                dynamics, joint=5)


def estop(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("can_estop", "estop", lambda r: r.wam.press("estop"), dynamics)


def shift_idle(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("can_shift_idle", "idle", lambda r: r.wam.press("idle"), dynamics)


def bus_off(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("can_bus_off", "bus_off", lambda r: r.wam.bus_off(), dynamics)


def garbage_burst(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("can_garbage", "error_frame",
                lambda r: r.wam.send_garbage(500, seed=6, error_frames=True), dynamics)


def duplicate_reply(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("duplicate_reply", "duplicate_reply", lambda r: r.wam.duplicate_replies(3),
                dynamics, joint=2)


def _spoof(rig: CanRig) -> None:
    """A second client on the bus sends one well-formed reply on puck 2's ID, random count."""
    faults = importlib.import_module("wamctl.drivers.can.emulator.faults")
    bus = rig.open_bus()
    try:
        bus.send(faults.spoofed_reply(np.random.default_rng(11), 2))
    finally:
        bus.shutdown()


def spoofed_reply(dynamics: ArmDynamics) -> FaultOutcome:
    return _row("spoofed_reply", "spoofed_reply", _spoof, dynamics, joint=1)


#: The joint torque limits the IAS/ALR labs use [N m]: wider than the WAM's pucks deliver.
LABS_TORQUE_LIMIT = np.array([150.0, 125.0, 40.0, 60.0, 5.0, 5.0, 2.0])


class _Corner(Injector):
    """From tick ``at``: J2, J3 at the labs' limits (125, 40) N m, the rest gravity."""

    def alter(self, tick: int, state: Any, tau_out: np.ndarray) -> None:
        tau_out[1], tau_out[2] = LABS_TORQUE_LIMIT[1], LABS_TORQUE_LIMIT[2]


def torque_beyond_pucks(dynamics: ArmDynamics) -> FaultOutcome:
    """The loop's limits are the labs' (a lab that kept them), the backend's are the arm's:
    the command passes the loop and the backend refuses it (motor 3 would need 8715 units)."""
    limits = SafetyLimits(torque=LABS_TORQUE_LIMIT.copy(),
                          torque_rate=np.full(len(LABS_TORQUE_LIMIT), 1e6))
    return _run("torque_beyond_pucks", "torque_beyond_pucks",
                lambda rig: _Corner(GravityCompensation(dynamics), INJECT_AT), dynamics, joint=2,
                limits=limits)


def unknown_wrist(dynamics: ArmDynamics) -> FaultOutcome:
    """An arm whose puck 7 answers POLES = 8 (the gimbals): start-up refuses it, naming the
    puck, the property and the value, having written nothing but the wake-ups."""
    name, expected = "unknown_wrist", "unknown_wrist"
    from ..cli import report_error

    host = importlib.import_module("wamctl.drivers.can.host")
    emulator = importlib.import_module("wamctl.drivers.can.emulator")
    channel = f"wamctl-faults-{uuid.uuid4().hex}"
    buses = [host.open_bus(host.BusOptions("virtual", channel)) for _ in range(2)]
    wam = emulator.VirtualWam(buses[0], emulator.HeldArm(period=CAN_PERIOD), poles=8).start()
    backend = host.CanBackend(bus=buses[1], period=CAN_PERIOD, notify=lambda sentence: None,
                              reply_timeout=REPLY_TIMEOUT, **RIG_OPTIONS)
    refused: WamError | None = None
    try:
        backend.open()
    except WamError as err:
        refused = err
    finally:
        backend.close()
        snapshot = wam.snapshot()
        safety = dict(wam.safety.props)
        wam.stop()
        for bus in buses:
            bus.shutdown()
    if refused is None:
        return FaultOutcome(name, False, None, None, "the gimbals WAM was driven as a wrist",
                            expected=expected, problems=["not detected"])
    buffer = io.StringIO()
    with contextlib.redirect_stderr(buffer):
        code = report_error(refused)
    message = buffer.getvalue().strip()
    problems = [f"message lacks {needle!r}: {message}" for needle in ("puck 7", "POLES = 8")
                if needle not in message]
    pucks = snapshot["pucks"].values()
    stopped = all(puck["torque"] == 0 and puck["mode"] == "IDLE" for puck in pucks)
    # the wake-ups (SET STAT on pucks 1-7) are all it may have written
    written = snapshot["stats"]["property_sets"] - len(snapshot["pucks"])
    untouched = written == 0 and safety == emulator.pucks.SAFETY_DEFAULTS
    if not stopped:
        problems.append("a puck holds torque or left IDLE")
    if not untouched:
        problems.append(f"start-up wrote {written} settings before refusing (safety puck: {safety})")
    return FaultOutcome(name, True, 0, not untouched, message, stopped, code, expected, problems=problems)


#: The CAN rows, in table order.
SCENARIOS: tuple[Callable[[ArmDynamics], FaultOutcome], ...] = (
    puck_silent, late_replies, estop, shift_idle, bus_off, garbage_burst, duplicate_reply,
    spoofed_reply, torque_beyond_pucks, unknown_wrist)


def run_all(dynamics: ArmDynamics | None = None) -> list[FaultOutcome]:
    dynamics = dynamics if dynamics is not None else ArmDynamics()
    return [scenario(dynamics) for scenario in SCENARIOS]
