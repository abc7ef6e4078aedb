"""A software CAN bus over loopback TCP that speaks socketcand's protocol.

Where the kernel has no SocketCAN (no ``vcan0``), two programs still share one
CAN bus through this hub: each connects with python-can's ``socketcand``
interface, exactly as it would to a socketcand daemon bridging a real bus, and
every frame one client sends reaches every *other* client on the same channel,
in order, as frames on a CAN bus reach every other node::

    wamctl hub                                                # terminal A
    export CAN_CONFIG='{"host": "127.0.0.1", "port": 29536, "tcp_tune": true}'
    wamctl emulate -i socketcand -c can0 --activate            # terminal B
    wamctl status --backend can -i socketcand -c can0          # terminal C

python-can reads ``host``/``port``/``tcp_tune`` from ``CAN_CONFIG`` (a JSON
object, :func:`can.util.load_config`), so no command needs its own option.

The protocol (socketcand's ASCII protocol, the subset python-can 4.6 speaks)
---------------------------------------------------------------------------
::

    hub -> client   < hi >                          on connect
    client -> hub   < open CHANNEL >                -> < ok >   (a bus, made on first use)
    client -> hub   < rawmode >                     -> < ok >   (now on the bus)
    client -> hub   < bcmmode >                     -> < ok >   (hears nothing again, may still send)
    client -> hub   < send ID DLC B0 B1 ... >       ID 3 hex digits (standard) or
                                                    8 (extended); DLC and bytes hex
    hub -> others   < frame ID SECS.USECS DATA >    DATA contiguous upper-case hex,
                                                    the kernel's receive time (wall clock)
    hub -> all      < error CLASS SECS.USECS >      an error frame (:meth:`CanHub.inject_error`)
    client -> hub   < echo >                        -> < echo >
    client -> hub   < wamctl_hub >                  -> < wamctl_hub PROTOCOL >  (not socketcand's:
                                                    this names a software bus, no hardware behind it)

A client is on the bus from its ``rawmode`` on, but the frames for it are
held back until it sends its first frame or :data:`JOIN_GRACE` has passed,
whichever comes first: python-can expects the ``< ok >`` alone in one read, so
a frame sent right behind it would break the client's handshake. Held frames
are delivered late, never lost; a client that has only opened a channel (not
yet in raw mode) hears nothing, as socketcand's broadcast manager mode.

What the protocol cannot carry: error frames, remote frames and CAN FD from
a client (python-can's client sends an error frame as an ordinary data frame
with the error class as its ID, and a remote frame as a data frame without
data). Error frames can still be put on a channel by the hub itself
(:meth:`CanHub.inject_error`, or ``error CHANNEL CLASS`` on the hub's stdin).

Timestamps: a frame is stamped with the time the *kernel* received its bytes
(``SO_TIMESTAMP`` on the client's socket, read with ``recvmsg``), which on
loopback is the sender's send call, not the time this process got round to
it: a hub delayed by the scheduler does not shift the stamps, so a receiver
that simulates frames at their timestamps (``wamctl emulate``'s clock
pacing) sees the bus as the sender drove it. The hub reads at most
:data:`RECV_SIZE` bytes (a few frames) per call, as the stamp is the last
segment's; without kernel stamps it falls back to its own clock.

A node may also live inside the hub's own process (:meth:`CanHub.attach`, one per
hub): it hears the channel's frames as calls in the hub's thread as soon as they are
read, and what it sends (:meth:`CanHub.emit`) reaches every client. That is how
``wamctl emulate --serve`` makes the virtual WAM the bus itself
(:mod:`wamctl.drivers.can.emulator.on_hub`): one process to wake per frame, not two.

The hub binds 127.0.0.1 only: nothing it relays leaves the machine. One
thread multiplexes every client with :mod:`selectors`; sockets have
``TCP_NODELAY`` and re-armed ``TCP_QUICKACK``, so neither end's Nagle
algorithm waits for a delayed acknowledgement.
"""
from __future__ import annotations

import re
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Protocol

import can

from .hub_wire import (
    DEFAULT_PORT,
    HUB_COMMAND,
    HUB_PROTOCOL,
    LOOPBACK,
    MAX_COMMAND,
    format_error,
    format_frame,
    parse_send,
)

#: A client that has not sent a frame is on the bus this long after its
#: rawmode ``< ok >`` [s] (see the module docstring).
JOIN_GRACE = 0.05
#: Bytes read per ``recv``.
RECV_SIZE = 160
#: ``SO_TIMESTAMP`` (Linux asm-generic value where the socket module lacks it).
SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29)
_TIMEVAL = struct.Struct("@qq")
#: Bytes queued for one slow client before its frames are dropped (an overrun,
#: as a CAN controller whose receive buffer is full loses frames) [bytes].
MAX_BACKLOG = 4 << 20
CHANNEL_NAME = re.compile(r"[A-Za-z0-9_.:-]{1,32}\Z")


@dataclass
class HubStatistics:
    """Counters since the hub started."""

    clients_connected: int = 0
    frames_received: int = 0
    #: Frame deliveries (one received frame reaches every other client).
    frames_delivered: int = 0
    #: Deliveries dropped: the receiver had opened the channel but not yet
    #: switched to raw mode.
    dropped_not_raw: int = 0
    #: Deliveries dropped: the receiver's backlog exceeded MAX_BACKLOG.
    dropped_overrun: int = 0
    #: Commands that did not parse (ignored once on the bus; answered with
    #: ``< error ... >`` before).
    malformed: int = 0
    error_frames_injected: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: str
    channel: str | None = None
    raw: bool = False
    joined: bool = False
    join_deadline: float = 0.0
    inbox: bytearray = field(default_factory=bytearray)
    #: frames for a client in raw mode that has not joined yet
    held: bytearray = field(default_factory=bytearray)
    outbox: bytearray = field(default_factory=bytearray)
    writing: bool = False


class LocalNode(Protocol):
    """A node that lives in the hub's own process and thread (:meth:`CanHub.attach`):
    frames reach it as calls, its frames go out with :meth:`CanHub.emit`."""

    def on_frame(self, msg: can.Message) -> None:
        """A frame another node sent on the channel (``msg.timestamp``: the kernel's
        receive time, wall clock)."""

    def poll(self) -> float:
        """Timed work (called after every wake-up of the hub); seconds until it is due
        again."""


class CanHub:
    """A software CAN bus: socketcand clients on one channel hear each other.

    Parameters
    ----------
    port : int
        TCP port on 127.0.0.1 (0: any free port; see :attr:`port`).
    log : callable, optional
        Receives one sentence per connect/disconnect (default: nothing).

    Use :meth:`serve_forever` in the foreground or :meth:`start` for a
    background thread; :meth:`close` stops either. The hub is also a context
    manager (``with CanHub(0) as hub:`` starts it in a thread).
    """

    def __init__(self, port: int = DEFAULT_PORT, *, log: Callable[[str], None] | None = None) -> None:
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((LOOPBACK, int(port)))
        except OSError:
            self._listener.close()
            raise
        self._listener.listen(16)
        self._listener.setblocking(False)
        self.port: int = self._listener.getsockname()[1]
        self.stats = HubStatistics()
        self._log = log or (lambda message: None)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        # a socketpair wakes the selector for close() and injected error frames
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._clients: dict[socket.socket, _Client] = {}
        self._injected: list[tuple[str, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._serving: threading.Thread | None = None
        self._closed = False
        #: a node in this process (:meth:`attach`) and its channel
        self._node: LocalNode | None = None
        self._node_channel = ""
        #: clients the node's frames were queued for, to be flushed
        self._node_touched: set[_Client] = set()
        self._emitted: list[can.Message] = []     # from other threads, for the hub's thread

    # ------------------------------------------------------------- lifecycle
    @property
    def address(self) -> tuple[str, int]:
        return LOOPBACK, self.port

    def python_can_config(self, channel: str = "can0") -> dict[str, object]:
        """The python-can bus configuration that reaches this hub."""
        return {"interface": "socketcand", "channel": channel, "host": LOOPBACK,
                "port": self.port, "tcp_tune": True}

    def start(self) -> CanHub:
        """Serve from a daemon thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.serve_forever, name="canhub", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and disconnect every client (idempotent)."""
        if self._closed:
            return
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._closed = True
        for client in list(self._clients.values()):
            self._drop(client, "hub closed")
        self._selector.close()
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> CanHub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def inject_error(self, channel: str, error_class: int) -> None:
        """Put an error frame of SocketCAN class ``error_class`` (e.g. 0x040 bus-off)
        on ``channel``: every joined client receives ``< error ... >`` (thread-safe)."""
        with self._lock:
            self._injected.append((channel, int(error_class)))
        self._wake()

    def attach(self, node: LocalNode, channel: str = "can0") -> None:
        """Put ``node`` on ``channel`` inside this process: it hears every frame a client
        sends there, in the hub's thread, as soon as the hub has read it (no second
        process to wake: the pucks of a real WAM sit on the bus, not behind a relay),
        and its :meth:`emit` frames reach every client. One node per hub."""
        if self._node is not None:
            raise RuntimeError("the hub already has a node in its process")
        if not CHANNEL_NAME.match(channel):
            raise ValueError(f"not a channel name: {channel!r}")
        self._node, self._node_channel = node, channel
        self._wake()

    def emit(self, msg: can.Message) -> None:
        """The attached node puts ``msg`` on its channel (from any thread; from the hub's
        own, the frames go out together when the node's call returns). An error frame
        reaches every client as ``< error >``."""
        if threading.current_thread() is not self._serving:
            with self._lock:
                self._emitted.append(msg)
            self._wake()
            return
        if msg.is_error_frame:
            message = format_error(msg.arbitration_id, time.time())
        else:
            message = format_frame(msg.arbitration_id, msg.is_extended_id, bytes(msg.data), time.time())
        for client in self._clients.values():
            if client.channel == self._node_channel and client.raw:
                self._deliver(client, message)
                self._node_touched.add(client)

    def _to_node(self, can_id: int, extended: bool, data: bytes, now: float) -> None:
        node = self._node
        if node is not None:
            node.on_frame(can.Message(timestamp=now, arbitration_id=can_id, is_extended_id=extended,
                                      data=data, is_rx=True, channel=self._node_channel))

    def _poll_node(self) -> float | None:
        """The node's timed work, then its frames out; seconds until it is due again."""
        node = self._node
        if node is None:
            return None
        with self._lock:
            emitted, self._emitted = self._emitted, []
        for msg in emitted:
            self.emit(msg)
        due = node.poll()
        self.flush_node()
        return due

    def flush_node(self) -> None:
        """Write the frames the node queued, now (the node is waiting on nothing else)."""
        touched, self._node_touched = self._node_touched, set()
        for client in touched:
            if client.sock in self._clients:
                self._flush(client)

    def clients(self) -> list[dict[str, object]]:
        """Who is connected: peer address, channel, joined."""
        return [{"peer": c.peer, "channel": c.channel, "joined": c.joined}
                for c in list(self._clients.values())]

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    # ------------------------------------------------------------- the loop
    def serve_forever(self) -> None:
        """Relay frames until :meth:`close` (or KeyboardInterrupt in the caller)."""
        selector = self._selector
        self._serving = threading.current_thread()
        node_due = self._poll_node()
        while not self._stop.is_set():
            timeout = self._select_timeout()
            if node_due is not None:
                timeout = node_due if timeout is None else min(timeout, node_due)
            events = selector.select(timeout=timeout)
            for key, mask in events:
                if key.data is None:
                    self._accept()
                elif key.data == "wake":
                    self._on_wake()
                else:
                    client: _Client = key.data
                    if mask & selectors.EVENT_READ:
                        self._on_readable(client)
                    if mask & selectors.EVENT_WRITE and client.sock in self._clients:
                        self._flush(client)
            self._join_due(time.monotonic())
            node_due = self._poll_node()

    def _select_timeout(self) -> float | None:
        pending = [c.join_deadline for c in self._clients.values() if c.raw and not c.joined]
        if not pending:
            return None
        return max(0.0, min(pending) - time.monotonic())

    def _join_due(self, now: float) -> None:
        for client in list(self._clients.values()):
            if client.raw and not client.joined and now >= client.join_deadline:
                self._join(client)

    def _join(self, client: _Client) -> None:
        client.joined = True
        client.outbox += client.held
        client.held.clear()
        self._flush(client)

    def _accept(self) -> None:
        while True:
            try:
                sock, (host, port) = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:   # e.g. EMFILE: keep serving the others
                self._log(f"accept failed: {err}")
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMP, 1)
            except OSError:
                pass      # no kernel stamps here: the hub's clock is used
            sock.setblocking(False)
            client = _Client(sock, f"{host}:{port}")
            self._clients[sock] = client
            self._selector.register(sock, selectors.EVENT_READ, client)
            self.stats.clients_connected += 1
            self._queue(client, b"< hi >")
            self._flush(client)

    def _on_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        with self._lock:
            injected, self._injected = self._injected, []
        now = time.time()
        for channel, error_class in injected:
            self.stats.error_frames_injected += 1
            message = format_error(error_class, now)
            for client in list(self._clients.values()):
                if client.channel == channel and client.raw:
                    self._deliver(client, message)
            self._flush_all()

    def _on_readable(self, client: _Client) -> None:
        try:
            chunk, ancillary, _, _ = client.sock.recvmsg(RECV_SIZE, _ANCILLARY_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._drop(client, f"receive failed: {err}")
            return
        if not chunk:
            self._drop(client, "disconnected")
            return
        _quickack(client.sock)
        client.inbox += chunk
        now = _kernel_time(ancillary)
        touched: set[_Client] = {client}
        inbox = client.inbox
        start = 0
        while True:
            end = inbox.find(b">", start)
            if end < 0:
                break
            body = bytes(inbox[start:end]).strip()
            start = end + 1
            if not body.startswith(b"<"):
                self.stats.malformed += 1
                continue
            self._command(client, body[1:].decode("ascii", "replace").split(), now, touched)
            if client.sock not in self._clients:
                return
        del inbox[:start]
        if len(inbox) > MAX_COMMAND:
            self._drop(client, f"a command longer than {MAX_COMMAND} bytes")
            return
        for other in touched:
            if other.sock in self._clients:
                self._flush(other)
        self.flush_node()

    def _command(self, client: _Client, tokens: list[str], now: float, touched: set[_Client]) -> None:
        verb = tokens[0] if tokens else ""
        if verb == "send" and client.channel is not None:
            try:
                can_id, extended, data = parse_send(tokens)
            except ValueError as err:
                self._refuse(client, f"malformed send: {err}")
                return
            self.stats.frames_received += 1
            if not client.joined:   # it has finished its handshake: it may hear the bus
                self._join(client)
            message = format_frame(can_id, extended, data, now)
            for other in self._clients.values():
                if other is not client and other.channel == client.channel:
                    if other.raw:
                        self._deliver(other, message)
                        touched.add(other)
                    else:
                        self.stats.dropped_not_raw += 1
            if client.channel == self._node_channel:
                self._to_node(can_id, extended, data, now)
        elif verb == "open" and client.channel is None and len(tokens) == 2 \
                and CHANNEL_NAME.match(tokens[1]):
            client.channel = tokens[1]
            self._queue(client, b"< ok >")
            self._log(f"{client.peer} opened {client.channel}")
        elif verb == "rawmode" and client.channel is not None and not client.raw:
            client.raw = True
            client.join_deadline = time.monotonic() + JOIN_GRACE
            self._queue(client, b"< ok >")
        elif verb == "bcmmode" and client.channel is not None:
            # back to the broadcast manager's mode: it hears nothing (no subscriptions here)
            # but may still send, as socketcand's BCM mode allows
            client.raw = client.joined = False
            client.held.clear()
            self._queue(client, b"< ok >")
        elif verb == "echo":
            self._queue(client, b"< echo >")
        elif verb == HUB_COMMAND and client.channel is None:
            self._queue(client, f"< {HUB_COMMAND} {HUB_PROTOCOL} >".encode("ascii"))
        else:
            self._refuse(client, f"unexpected command {' '.join(tokens)[:40]!r}")

    def _refuse(self, client: _Client, reason: str) -> None:
        self.stats.malformed += 1
        if client.raw:   # python-can would read "< error ... >" as an error frame
            return
        text = reason.replace("<", "(").replace(">", ")")
        self._queue(client, f"< error {text} >".encode("ascii", "replace"))

    # ------------------------------------------------------------- sending
    def _deliver(self, client: _Client, message: bytes) -> None:
        box = client.outbox if client.joined else client.held
        if len(box) > MAX_BACKLOG:
            self.stats.dropped_overrun += 1
            return
        box += message
        self.stats.frames_delivered += 1

    @staticmethod
    def _queue(client: _Client, message: bytes) -> None:
        client.outbox += message

    def _flush_all(self) -> None:
        for client in list(self._clients.values()):
            if client.outbox:
                self._flush(client)

    def _flush(self, client: _Client) -> None:
        """Send what is queued; keep the rest and wait for writability."""
        if client.outbox:
            try:
                sent = client.sock.send(client.outbox)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as err:
                self._drop(client, f"send failed: {err}")
                return
            del client.outbox[:sent]
        want_write = bool(client.outbox)
        if want_write != client.writing:
            client.writing = want_write
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self._selector.modify(client.sock, events, client)

    def _drop(self, client: _Client, reason: str) -> None:
        if self._clients.pop(client.sock, None) is None:
            return
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        if client.channel is not None:   # a probe (never on a channel) comes and goes unlogged
            self._log(f"{client.peer} left {client.channel}: {reason}")


_ANCILLARY_SIZE = socket.CMSG_SPACE(_TIMEVAL.size)


def _kernel_time(ancillary: list[tuple[int, int, bytes]]) -> float:
    """The kernel's receive time of the bytes just read (wall clock), else now."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMP and len(data) >= _TIMEVAL.size:
            seconds, microseconds = _TIMEVAL.unpack_from(data)
            return seconds + 1e-6 * microseconds
    return time.time()


def _quickack(sock: socket.socket) -> None:
    """Acknowledge at once (Linux re-enters delayed-ACK mode, so re-arm it per read):
    a client without TCP_NODELAY then never waits ~40 ms for our delayed ACK."""
    quickack = getattr(socket, "TCP_QUICKACK", None)
    if quickack is not None:
        try:
            sock.setsockopt(socket.IPPROTO_TCP, quickack, 1)
        except OSError:
            pass
