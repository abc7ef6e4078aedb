"""Idle the WAM from a fresh bus handle, with no backend and no start-up: the fail-safe.

When the process that drives the arm dies (a crash, ``kill -9``), the pucks
keep the last torques they were sent, and nothing else stops them. A
supervising process that holds no backend state can still stop the arm,
because three facts hold for every firmware the driver knows (libbarrett
``PL_Motor``/``PL_Safety``, wamctl.drivers.can.protocol):

* the motor pucks' ``MODE`` is property 8, and in ``MODE = IDLE`` a puck
  ignores torque commands and brakes (WAM User's Manual, section 7.5); the
  group SET goes to group 4 (the WAM: pucks 1-7, libbarrett ``BGRP_WAM``) and to
  group 0 (the whole bus but the safety puck), so a puck whose groups were
  changed is reached too;
* the safety puck's ``MODE`` is property 8 as well: ``MODE = IDLE`` demotes an
  active arm to Shift-idle, so it moves again only after the operator's
  Shift+Activate;
* the firmware ignores a demotion from E-stop, so the safety puck is asked
  for its mode first (a few ms at most) and left alone in E-stop or Idle.

::

    from wamctl.drivers.can.host.failsafe import idle_wam, idle_wam_on
    report = idle_wam_on({"interface": "socketcan", "channel": "can0"})   # opens, idles, closes
    bus = open_failsafe_bus(settings); ...; idle_wam(bus)                  # or on a handle kept open

The pucks' IDLE goes out first, before anything is read. Nothing here raises
for a dead bus: the report says what was sent and what failed.

A handle kept open (:class:`CanFailSafe`, the CAN backend's
:meth:`~wamctl.backend.Backend.failsafe`) must neither hold up the bus nor
fill with frames nobody reads while it waits, for hours, for a loop process
to die. Where the kernel filters (``socketcan``: ``CAN_RAW_FILTER``), it
hears only the safety puck's property replies. A ``socketcand`` server (``wamctl
hub``, or socketcand bridging a real bus) sends every frame to a client in raw
mode, so the handle is switched to socketcand's broadcast-manager mode
(``< bcmmode >``), in which it hears nothing it has not subscribed to but may
still ``< send >``; it goes back to raw mode (``< rawmode >``) only after the
pucks' IDLE is out, to read the safety puck's MODE. python-can's in-process
``virtual`` bus queues every frame for every handle without bound, and other
interfaces may filter in software only: there the fail-safe opens its handle
when it engages (on ``virtual``, a few µs).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import can

from .. import protocol as p
from .bus import open_bus
from .options import BusOptions

#: MODE's property ID on every known motor and safety firmware.
MODE_PROPERTY = 8
#: The groups the IDLE goes to: the WAM (pucks 1-7) and the whole bus (all but the safety puck).
IDLE_GROUPS = (p.Group.WAM, p.Group.WHOLE_BUS)
#: How long to wait for the safety puck's MODE before demoting anyway [s].
SAFETY_REPLY_TIMEOUT = 0.005
#: Send timeout per frame [s].
SEND_TIMEOUT = 0.002


@dataclass
class FailsafeReport:
    """What :func:`idle_wam` did, and when (monotonic seconds)."""

    started: float = 0.0
    #: when the pucks' IDLE frames had been sent
    pucks_idled: float | None = None
    #: the safety puck's MODE as read (None: no answer in time)
    safety_mode: str | None = None
    #: whether the demotion to Shift-idle was sent
    safety_demoted: bool = False
    frames_sent: int = 0
    failures: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _bus_options(settings: Mapping[str, Any] | BusOptions) -> BusOptions:
    if isinstance(settings, BusOptions):
        return settings
    return BusOptions(settings.get("interface"), settings.get("channel"), settings.get("bitrate"))


def open_failsafe_bus(settings: Mapping[str, Any] | BusOptions) -> can.BusABC:
    """Open a bus through the guard for :func:`idle_wam`, listening to the safety puck's
    property replies only (where the interface filters in the kernel, nothing else queues up).

    ``settings`` may be the CAN backend's flat options (only the bus names are used).
    """
    bus = open_bus(_bus_options(settings))
    bus.set_filters([{"can_id": p.reply_id(p.SAFETY_PUCK_ID, p.Group.PROPERTY_REPLY),
                      "can_mask": p.MAX_STANDARD_ID, "extended": False}])
    return bus


def idle_wam(bus: can.BusABC, *, safety_timeout: float = SAFETY_REPLY_TIMEOUT,
             listen: Callable[[], None] | None = None) -> FailsafeReport:
    """Put every motor puck in IDLE, then demote an active safety puck to Shift-idle.

    Parameters
    ----------
    bus : can.BusABC
        Any handle on the arm's bus (a fresh one, or :func:`open_failsafe_bus`'s).
    safety_timeout : float
        How long to wait for the safety puck's MODE [s]; without an answer the
        demotion is sent anyway (an active arm must not stay active).
    listen : callable, optional
        Called after the pucks' IDLE went out, before the MODE query (a muted
        socketcand handle goes back to raw mode here).
    """
    report = FailsafeReport(started=time.monotonic())

    def send(can_id: int, data: bytes) -> bool:
        try:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                     timeout=SEND_TIMEOUT)
        except (can.CanError, OSError) as err:
            report.failures.append(f"send {can_id:#05x}: {err}")
            return False
        report.frames_sent += 1
        return True

    for group in IDLE_GROUPS:
        send(p.encode_id(p.HOST_ID, group, to_group=True), p.encode_set(MODE_PROPERTY, p.MotorMode.IDLE))
    report.pucks_idled = time.monotonic()
    if listen is not None:
        try:
            listen()
        except (can.CanError, OSError) as err:
            report.failures.append(f"listening for the safety puck: {err}")
    send(p.encode_id(p.HOST_ID, p.SAFETY_PUCK_ID), p.encode_get(MODE_PROPERTY))
    mode = _safety_mode(bus, report.pucks_idled + safety_timeout)
    report.safety_mode = None if mode is None else mode.name
    if mode is None or mode is p.SafetyMode.ACTIVE:
        report.safety_demoted = send(p.encode_id(p.HOST_ID, p.SAFETY_PUCK_ID),
                                     p.encode_set(MODE_PROPERTY, p.SafetyMode.IDLE))
    return report


def _safety_mode(bus: can.BusABC, deadline: float) -> p.SafetyMode | None:
    reply_id = p.reply_id(p.SAFETY_PUCK_ID, p.Group.PROPERTY_REPLY)
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        try:
            msg = bus.recv(timeout=remaining)
        except (can.CanError, OSError):
            return None
        if msg is None or msg.is_error_frame or msg.arbitration_id != reply_id:
            continue
        try:
            reply = p.decode_property(msg.data)
        except p.MalformedFrameError:
            continue
        if reply.prop == MODE_PROPERTY and reply.value in tuple(int(m) for m in p.SafetyMode):
            return p.SafetyMode(reply.value)


def idle_wam_on(settings: Mapping[str, Any] | BusOptions, **kwargs: Any) -> FailsafeReport:
    """Open a fresh handle on the bus ``settings`` names (through the guard), :func:`idle_wam`,
    close it. Raises only what :func:`~wamctl.drivers.can.host.bus.open_bus` raises."""
    bus = open_failsafe_bus(settings)
    try:
        return idle_wam(bus, **kwargs)
    finally:
        bus.shutdown()


class CanFailSafe:
    """The CAN backend's fail-safe: a bus handle of the supervising process's own that
    idles the WAM when the process driving it dies (:meth:`wamctl.backend.Backend.failsafe`).

    Parameters
    ----------
    settings : mapping
        The CAN backend's flat options, as its child process got them (only the
        bus names are used; python-can's configuration fills in the rest, in the
        same precedence as for the backend).

    The handle is opened here (so :meth:`engage` is quick) and kept quiet while
    it waits (see the module docstring).
    """

    def __init__(self, settings: Mapping[str, Any]) -> None:
        from .bus import resolve

        self.options = _bus_options(settings)
        self.interface = resolve(self.options).get("interface")
        self.bus: can.BusABC | None = None
        self.report: FailsafeReport | None = None
        if self.interface in ("socketcan", "socketcand"):
            self.bus = open_failsafe_bus(self.options)
            if self.interface == "socketcand":
                self._socketcand("< bcmmode >")   # hear nothing until engaged

    def _socketcand(self, command: str) -> None:
        assert self.bus is not None
        send = getattr(self.bus, "_tcp_send", None)   # python-can's SocketCanDaemonBus
        if callable(send):
            send(command)

    def engage(self) -> str:
        """Idle every puck, then demote an active safety puck; a sentence for the operator."""
        bus = self.bus
        opened_now = bus is None
        if bus is None:
            bus = self.bus = open_failsafe_bus(self.options)
        listen = (lambda: self._socketcand("< rawmode >")) if self.interface == "socketcand" else None
        try:
            report = self.report = idle_wam(bus, listen=listen)
        finally:
            if opened_now:
                self.close()
        took = 1e3 * ((report.pucks_idled or report.started) - report.started)
        parts = [f"the parent idled every puck (MODE = IDLE to groups {', '.join(str(int(g)) for g in IDLE_GROUPS)}, "
                 f"{took:.2f} ms after it began; idle pucks brake the motors, the arm sinks slowly)"]
        if report.safety_demoted:
            seen = "active" if report.safety_mode == "ACTIVE" else "not answering"
            parts.append(f"the safety puck ({seen}) was demoted to Shift-idle: press Shift+Activate "
                         f"before the arm moves again")
        elif report.safety_mode is not None:
            parts.append(f"the safety puck was left in {report.safety_mode}")
        if report.failures:
            parts.append("FAILED: " + "; ".join(report.failures) + " - check the arm by hand")
        return "; ".join(parts)

    def close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError):
                pass
