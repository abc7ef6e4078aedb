"""socketcand's ASCII protocol as ``wamctl hub`` speaks it: frames to and from text, and
a probe that tells the hub from a socketcand daemon.

The protocol (the subset python-can 4.6 speaks) is tabled in
:mod:`wamctl.drivers.can.hub`, the server; these are the pure pieces a server and
the bus guard of a host (:mod:`wamctl.drivers.can.host.bus`) both need.
"""
from __future__ import annotations

import enum
import ipaddress
import socket
import time

#: Loopback only, by design: the hub is a test bench, not a network service.
LOOPBACK = "127.0.0.1"
#: The default TCP port (socketcand's own default is 29536).
DEFAULT_PORT = 29536
#: Longest command accepted; python-can drops incomplete messages over 200 chars.
MAX_COMMAND = 256
#: Largest classic CAN payload [bytes].
MAX_DLC = 8
STANDARD_ID_MAX = 0x7FF
EXTENDED_ID_MAX = 0x1FFFFFFF
#: The command by which a client asks "are you wamctl's hub?" before opening a channel
#: (a socketcand daemon, which may bridge real hardware, refuses it), and the answer's version.
HUB_COMMAND = "wamctl_hub"
HUB_PROTOCOL = 1
#: How long :func:`probe` waits for the greeting and the answer [s].
PROBE_TIMEOUT = 1.0
#: Bytes read per ``recv`` while probing.
PROBE_RECV_SIZE = 160


def format_frame(can_id: int, extended: bool, data: bytes, timestamp: float) -> bytes:
    """``< frame ID SECS.USECS DATA >`` as socketcand's raw mode sends it.

    ``ID`` has 3 hex digits for a standard and 8 for an extended identifier
    (python-can tells them apart by that length).
    """
    secs = int(timestamp)
    usecs = min(int(round((timestamp - secs) * 1e6)), 999_999)
    ident = f"{can_id:08X}" if extended else f"{can_id:03X}"
    return f"< frame {ident} {secs}.{usecs:06d} {data.hex().upper()} >".encode("ascii")


def format_error(error_class: int, timestamp: float) -> bytes:
    """``< error CLASS SECS.USECS >``: an error frame (SocketCAN error class bits)."""
    secs = int(timestamp)
    usecs = min(int(round((timestamp - secs) * 1e6)), 999_999)
    return f"< error {error_class & EXTENDED_ID_MAX:03X} {secs}.{usecs:06d} >".encode("ascii")


def parse_send(tokens: list[str]) -> tuple[int, bool, bytes]:
    """``["send", ID, DLC, B0, ...]`` -> (ID, extended, data).

    Raises
    ------
    ValueError
        Naming what is wrong: the ID's length or range, the DLC, or a byte.
    """
    if len(tokens) < 3:
        raise ValueError("send needs an ID and a DLC")
    ident, dlc_text, byte_texts = tokens[1], tokens[2], tokens[3:]
    extended = len(ident) > 3     # socketcand: 8 digits mean an extended ID
    can_id = int(ident, 16)
    if not 0 <= can_id <= (EXTENDED_ID_MAX if extended else STANDARD_ID_MAX):
        raise ValueError(f"ID {ident} out of range")
    dlc = int(dlc_text, 16)
    if not 0 <= dlc <= MAX_DLC:
        raise ValueError(f"DLC {dlc_text} is not 0..{MAX_DLC}")
    if len(byte_texts) != dlc:
        raise ValueError(f"DLC {dlc} but {len(byte_texts)} data bytes")
    data = bytes(int(b, 16) for b in byte_texts)    # int() range-checked by bytes()
    return can_id, extended, data


class Server(enum.Enum):
    """What listens at a socketcand address (:func:`probe`)."""

    #: This module's hub: a software bus, no CAN hardware behind it.
    HUB = "wamctl hub"
    #: A socketcand server that is not the hub: it may bridge a real bus.
    SOCKETCAND = "socketcand"
    #: Something answers, but not with socketcand's greeting.
    OTHER = "not a socketcand server"
    #: Nothing listens (connection refused).
    REFUSED = "nothing listening"
    #: Connected, but no greeting in time.
    SILENT = "no greeting"


def is_loopback_host(host: str) -> bool:
    """``host`` names this machine only (127.0.0.0/8, ::1, ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def probe(host: str, port: int, timeout: float = PROBE_TIMEOUT) -> Server:
    """Connect to ``host:port`` (loopback only), read the greeting, ask :data:`HUB_COMMAND`.

    Opens no channel: the server's bus never sees this connection.

    Raises
    ------
    ValueError
        ``host`` is not a loopback address (this module never talks beyond the machine).
    """
    if not is_loopback_host(host):
        raise ValueError(f"the hub probe talks to loopback addresses only, not {host!r}")
    try:
        sock = socket.create_connection((host, int(port)), timeout=timeout)
    except ConnectionRefusedError:
        return Server.REFUSED
    except TimeoutError:
        return Server.SILENT
    except OSError:
        return Server.REFUSED
    with sock:
        deadline = time.monotonic() + timeout
        greeting = _read_message(sock, deadline)
        if greeting is None:
            return Server.SILENT
        if greeting.split() != ["<", "hi", ">"]:
            return Server.OTHER
        try:
            sock.sendall(f"< {HUB_COMMAND} >".encode("ascii"))
        except OSError:
            return Server.SOCKETCAND
        answer = _read_message(sock, deadline)
        words = answer.split() if answer else []
        return Server.HUB if words[:2] == ["<", HUB_COMMAND] else Server.SOCKETCAND


def _read_message(sock: socket.socket, deadline: float) -> str | None:
    """One ``< ... >`` message, or None at the deadline, on EOF or an error."""
    data = b""
    while b">" not in data:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or len(data) > MAX_COMMAND:
            return None
        sock.settimeout(remaining)
        try:
            chunk = sock.recv(PROBE_RECV_SIZE)
        except OSError:
            return None
        if not chunk:
            return None
        data += chunk
    return data[: data.index(b">") + 1].decode("ascii", "replace")
