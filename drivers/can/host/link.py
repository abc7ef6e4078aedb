"""Frames to and from the pucks on one bus: sending, receiving, classifying, property I/O.

Nothing here raises inside the cycle: a bus that refuses a send or a receive,
an error frame, a reply that cannot be accounted for - each *trips* the
:class:`FaultLatch` with a kind and a sentence, and the backend acts on it
(torques stopped, pucks idled) at its next check. Every received frame is
counted in exactly one receive category of :class:`CanStatistics`, whatever
it contains.
"""
from __future__ import annotations

import errno
import functools
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import can

from wamctl.backend import BackendFault
from wamctl.errors import CommunicationError

from .. import protocol as p
from ..stream import burst_writer

#: Most frames taken from the receive queue without waiting, per drain or after
#: a deadline: a full 1 Mbit/s bus carries ~15 frames per 2 ms tick, so this
#: only bites when something floods the bus (which must not stall the loop).
FRAME_BUDGET = 256
#: Tries of a property GET before a puck counts as not answering (start-up,
#: activation; never the cyclic GET P).
QUERY_ATTEMPTS = 3
#: The values the safety puck's MODE can take.
SAFETY_MODES = frozenset(int(m) for m in p.SafetyMode)


@dataclass
class CanStatistics:
    """Counters of the receive path: each received frame lands in exactly one of
    the first eight (``frames_received`` is their sum)."""

    #: Position replies that arrived within their cycle.
    position_replies: int = 0
    #: Position replies that answered an earlier request, or arrived after the deadline.
    late_replies: int = 0
    #: Position replies that answer no request (duplicates, replays, strangers): never used.
    duplicate_replies: int = 0
    #: Position replies that move further than the motor can turn: never used.
    implausible_replies: int = 0
    #: Property replies (group 6), solicited or not.
    property_replies: int = 0
    #: Frames with an ID, type or sender this host never expects.
    unexpected: int = 0
    #: Frames with an expected ID but a payload that does not decode.
    malformed: int = 0
    #: Error frames (SocketCAN ``CAN_ERR_FLAG``).
    error_frames: int = 0
    frames_received: int = 0
    frames_sent: int = 0
    send_failures: int = 0
    #: Position cycles run, and position replies missing at their deadline.
    cycles: int = 0
    missed_replies: int = 0
    #: Set when the receive path's last-resort guard caught a bug (never expected).
    last_receive_error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class FaultLatch:
    """The first fault since the last :meth:`take`; later ones are ignored (the first says why)."""

    def __init__(self) -> None:
        self.pending: BackendFault | None = None
        #: False while a fault is already in force: nothing more is latched.
        self.armed = True

    def trip(self, kind: str, message: str, joint: int | None = None) -> None:
        if self.armed and self.pending is None:
            self.pending = BackendFault(kind, message, joint)

    def take(self) -> BackendFault | None:
        fault, self.pending = self.pending, None
        return fault

    def raise_if_tripped(self) -> None:
        """Outside the cycle (start-up, activation): a latched fault is an exception."""
        fault = self.take()
        if fault is not None:
            raise CommunicationError(fault.message)


def classify_bus_failure(what: str, err: BaseException, where: str) -> tuple[str, str]:
    """(fault kind, sentence) for a send or receive the bus refused."""
    code = getattr(err, "error_code", None) or getattr(err, "errno", None)
    if code == errno.ENETDOWN:
        return "bus_off", (f"can: the CAN interface is down ({what} failed on {where}: {err}); "
                           f"torques stopped. Check the cable and power, then bring the interface up")
    return "bus_error", (f"can: the bus refused a {what} on {where} ({err}); torques stopped. A full "
                         f"transmit queue usually means nobody acknowledges (is the WAM powered?); a "
                         f"lost connection, that the bus server (wamctl hub) stopped")


class PuckLink:
    """One bus to the pucks.

    Parameters
    ----------
    bus : can.BusABC
    period : float
        Send timeout [s] (a send that cannot go out within a period is a fault).
    latch : FaultLatch
    on_position : callable (motor, data) -> None, or None
        Every position reply (group 3) of puck ``motor + 1``, in arrival order
        (None: no cycle runs yet, and a position reply answers nothing of ours).
    error_frames_tolerated : int
        Non-informational error frames accepted before a fault.
    """

    def __init__(self, bus: can.BusABC, *, period: float, latch: FaultLatch,
                 on_position: Callable[[int, bytes | bytearray], None] | None,
                 error_frames_tolerated: int = 0) -> None:
        self.bus = bus
        self.period = float(period)
        self.latch = latch
        self.stats = CanStatistics()
        self.on_position = on_position
        self.error_frames_tolerated = int(error_frames_tolerated)
        self.error_frames_seen = 0
        #: position reply ID (puck j+1 -> group 3) -> motor j
        self._position_motor = {p.reply_id(node, p.Group.POSITION_REPLY): node - 1
                                for node in p.WAM_PUCK_IDS}
        #: property replies awaited: (node, prop) -> value (None until it arrives)
        self.pending: dict[tuple[int, int], int | None] = {}
        #: the safety puck's MODE property, once known; its replies go to :attr:`on_safety_mode`
        self.safety_mode_prop: int | None = None
        self.on_safety_mode: Callable[[p.SafetyMode], None] = lambda mode: None
        self._burst = burst_writer(bus)

    def where(self) -> str:
        info = getattr(self.bus, "channel_info", None)
        return str(info or "the bus")

    # ---------------------------------------------------------------- sending
    def send(self, can_id: int, data: bytes) -> bool:
        """Send one standard frame; on failure trip a fault (never raises)."""
        return self.send_message(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def send_message(self, message: can.Message) -> bool:
        try:
            self.bus.send(message, timeout=self.period)
        except (can.CanError, OSError) as err:
            self.stats.send_failures += 1
            self.latch.trip(*classify_bus_failure("send", err, self.where()))
            return False
        self.stats.frames_sent += 1
        return True

    def send_messages(self, messages: Sequence[can.Message]) -> bool:
        """Send frames back to back (one write where the bus is a socketcand stream,
        :mod:`wamctl.drivers.can.stream`); on failure trip a fault (never raises)."""
        if self._burst is None or len(messages) < 2:
            return all(self.send_message(m) for m in messages)
        try:
            self._burst(messages)
        except (can.CanError, OSError) as err:
            self.stats.send_failures += len(messages)
            self.latch.trip(*classify_bus_failure("send", err, self.where()))
            return False
        self.stats.frames_sent += len(messages)
        return True

    def send_quietly(self, can_id: int, data: bytes) -> None:
        """Best effort, for stopping the arm after a fault: counted, never tripping."""
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False),
                          timeout=self.period)
            self.stats.frames_sent += 1
        except (can.CanError, OSError):
            self.stats.send_failures += 1

    # -------------------------------------------------------------- receiving
    def receive(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError) as err:
            self.latch.trip(*classify_bus_failure("receive", err, self.where()))
            return None

    def drain(self) -> None:
        """Dispatch what has already arrived (non-blocking), at most :data:`FRAME_BUDGET`
        frames: a flooded bus cannot stall the tick; the rest waits for the next one."""
        for _ in range(FRAME_BUDGET):
            msg = self.receive(0.0)
            if msg is None:
                return
            self.dispatch(msg)

    def wait(self, done: Callable[[], bool], deadline: float) -> bool:
        """Dispatch frames until ``done()`` or ``deadline`` (monotonic) is passed; up to
        :data:`FRAME_BUDGET` frames already queued at the deadline are still taken."""
        after_deadline = 0
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                if after_deadline >= FRAME_BUDGET:
                    return False
                after_deadline += 1
            msg = self.receive(max(remaining, 0.0))
            if msg is None:
                if remaining <= 0.0 or self.latch.pending is not None:
                    return done()
                continue
            self.dispatch(msg)
        return True

    def dispatch(self, msg: can.Message) -> None:
        """Classify and use one received frame. Never raises; counts every frame."""
        stats = self.stats
        stats.frames_received += 1
        try:
            motor = self._position_motor.get(msg.arbitration_id)
            if motor is not None and not (msg.is_error_frame or msg.is_extended_id
                                          or msg.is_remote_frame or msg.is_fd):
                self._position(motor, msg.data)   # the hot path: 7 per tick
                return
            if msg.is_error_frame:
                stats.error_frames += 1
                self._on_error_frame(msg)
                return
            can_id = msg.arbitration_id
            if (msg.is_extended_id or msg.is_remote_frame or getattr(msg, "is_fd", False)
                    or not 0 <= can_id <= p.MAX_STANDARD_ID or not can_id & p.GROUP_BIT):
                stats.unexpected += 1     # pucks talk to the host only through groups
                return
            source = (can_id & p.FROM_MASK) >> p.FROM_SHIFT
            group = can_id & p.NODE_MASK
            data = msg.data if msg.data is not None else b""
            if group == p.Group.POSITION_REPLY and source in p.WAM_PUCK_IDS:
                self._position(source - 1, data)
            elif group == p.Group.PROPERTY_REPLY and p.MIN_NODE_ID <= source <= p.MAX_NODE_ID:
                self._on_property(source, data)
            else:
                stats.unexpected += 1
        except Exception as err:  # noqa: BLE001 - last resort: garbage must never escape
            stats.malformed += 1
            stats.last_receive_error = f"{type(err).__name__}: {err}"

    def _position(self, motor: int, data: bytes | bytearray) -> None:
        if self.on_position is None:
            self.stats.duplicate_replies += 1
        else:
            self.on_position(motor, data)

    def _on_property(self, source: int, data: bytes | bytearray) -> None:
        try:
            message = p.decode_property(data)
        except p.MalformedFrameError:
            self.stats.malformed += 1
            return
        if message.value is None:  # a GET sent to a group: another host's request
            self.stats.unexpected += 1
            return
        safety_mode = source == p.SAFETY_PUCK_ID and message.prop == self.safety_mode_prop
        if safety_mode and message.value not in SAFETY_MODES:
            self.stats.malformed += 1
            return
        self.stats.property_replies += 1
        key = (source, message.prop)
        if key in self.pending:
            self.pending[key] = message.value
        if safety_mode:
            self.on_safety_mode(p.SafetyMode(message.value))

    def _on_error_frame(self, msg: can.Message) -> None:
        error_class = msg.arbitration_id & p.CAN_ERR_MASK
        data = bytes(msg.data or b"")
        kind = p.classify_error_frame(error_class, data)
        if kind is p.ErrorFrame.BUS_OFF:
            self.latch.trip("bus_off", "can: the CAN controller went BUS-OFF (too many transmit "
                                       "errors); torques stopped. Check termination and cabling; the "
                                       "interface restarts itself with restart-ms (tools/setup-can.sh)")
        elif kind is p.ErrorFrame.ERROR:
            self.error_frames_seen += 1
            if self.error_frames_seen > self.error_frames_tolerated:
                names = ", ".join(p.error_class_names(error_class))
                self.latch.trip("error_frame", f"can: error frame on the bus ({names}; class "
                                               f"{error_class:#x}, data {data.hex() or '-'}); torques stopped")

    # ----------------------------------------------------------- property I/O
    def query(self, nodes: Iterable[int], prop: Callable[[int], int], name: str, timeout: float,
              *, require: bool = True, attempts: int = QUERY_ATTEMPTS) -> dict[int, int]:
        """GET property ``name`` (ID ``prop(node)``) from each node -> {node: value}.

        One outstanding request per puck. A node that has not answered within
        ``timeout`` [s] is asked again, up to ``attempts`` times in all (a GET
        changes nothing, and one lost to a stalled host must not pass for a
        missing puck); the STAT scan of empty node IDs passes ``attempts=1``.

        Raises
        ------
        CommunicationError
            A latched fault, or (``require``) a node that never answered.
        """
        values: dict[int, int | None] = {node: None for node in nodes}
        for _ in range(max(1, attempts)):
            missing = [node for node, value in values.items() if value is None]
            if not missing:
                break
            keys = {node: (node, prop(node)) for node in missing}
            for key in keys.values():
                self.pending[key] = None
            try:
                for node, (_, prop_id) in keys.items():
                    self.send(p.encode_id(p.HOST_ID, node), p.encode_get(prop_id))
                self.wait(functools.partial(self._answered, list(keys.values())),
                          time.monotonic() + timeout)
                self.latch.raise_if_tripped()
                values.update({node: self.pending[key] for node, key in keys.items()})
            finally:
                for key in keys.values():
                    self.pending.pop(key, None)
        missing = [node for node, value in values.items() if value is None]
        if require and missing:
            raise CommunicationError(
                f"can: puck(s) {', '.join(map(str, missing))} did not answer GET {name} within "
                f"{1e3 * timeout:.0f} ms ({max(1, attempts)} tries)")
        return {node: value for node, value in values.items() if value is not None}

    def _answered(self, keys: list[tuple[int, int]]) -> bool:
        return all(self.pending[key] is not None for key in keys)

    def set(self, node: int, prop: int, value: int, stat_prop: int, timeout: float) -> None:
        """SET, then GET STAT as a handshake (libbarrett's blocking SET: the puck has
        processed the SET when it answers, and its receive buffer cannot overflow)."""
        self.send(p.encode_id(p.HOST_ID, node), p.encode_set(prop, int(value)))
        self.query([node], lambda _node: stat_prop, "STAT", timeout)

    def set_group(self, group: int, prop: int, value: int) -> None:
        self.send(p.encode_id(p.HOST_ID, group, to_group=True), p.encode_set(prop, int(value)))
