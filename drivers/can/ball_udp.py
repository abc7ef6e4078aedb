"""Ball positions over UDP: how Ball-in-a-Cup on CAN learns where the ball is.

On the real arm a motion-capture bridge measures the ball; under emulation
the virtual WAM publishes the simulated ball. Either sends one datagram per
measurement to the host running the CAN backend::

    struct '<4sIdddd'   (40 bytes, little-endian)
        magic   4s   b"WAMB"
        seq     u32  sequence number, +1 per datagram (wraps at 2**32)
        t       f64  measurement time [s] on the sender's clock
        x, y, z f64  ball position [m] in the world frame of the arm's scene
                     (the MuJoCo scene's frame: origin at the arm's base plate)

A datagram whose length or magic differs, or whose numbers are not finite, is
counted and ignored. Both ends use 127.0.0.1 unless another host is allowed
explicitly: nothing leaves the machine by default.
"""
from __future__ import annotations

import ipaddress
import math
import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from wamctl.errors import ConfigError

BALL_FORMAT = struct.Struct("<4sIdddd")
BALL_MAGIC = b"WAMB"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 50555
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
#: A position older than this [s] (on the receiver's clock) counts as lost.
DEFAULT_MAX_AGE = 0.1
_SEQ_MODULUS = 1 << 32


def encode_ball(seq: int, t: float, position: np.ndarray) -> bytes:
    """One datagram for ball ``position`` [m], shape (3,), measured at time ``t`` [s]."""
    x, y, z = (float(v) for v in np.asarray(position, dtype=float).reshape(3))
    return BALL_FORMAT.pack(BALL_MAGIC, seq % _SEQ_MODULUS, float(t), x, y, z)


def decode_ball(datagram: bytes) -> tuple[int, float, np.ndarray] | None:
    """(seq, t, position) from a datagram, or None if it is not a valid one."""
    if len(datagram) != BALL_FORMAT.size:
        return None
    magic, seq, t, x, y, z = BALL_FORMAT.unpack(datagram)
    if magic != BALL_MAGIC or not all(math.isfinite(v) for v in (t, x, y, z)):
        return None
    return seq, t, np.array([x, y, z])


def parse_address(text: str | None, *, option: str = "--ball-udp",
                  allow_remote: bool = False) -> tuple[str, int]:
    """``"HOST:PORT"`` (or ``None`` for the default 127.0.0.1:50555) -> (host, port).

    Raises
    ------
    ConfigError
        Malformed text, a port outside 1..65535, or a host other than a loopback
        address while ``allow_remote`` is False.
    """
    if text is None:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port_text = str(text).rpartition(":")
    if not sep or not host:
        raise ConfigError("expected HOST:PORT, e.g. 127.0.0.1:50555", source=option, value=text)
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError("the port must be an integer", source=option, value=text) from None
    if not 1 <= port <= 65535:
        raise ConfigError("the port must be in 1..65535", source=option, value=text)
    if not allow_remote:
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = host == "localhost"
        if not loopback:
            raise ConfigError("ball positions travel over loopback only (127.0.0.1); another "
                              "host must be allowed explicitly", source=option, value=text)
    return host, port


@dataclass
class BallStatistics:
    received: int = 0
    invalid: int = 0
    #: Datagrams the sequence numbers say were lost (or reordered) on the way.
    gaps: int = 0


class BallPositionSender:
    """Sends ball positions as datagrams (the virtual WAM, or a motion-capture bridge).

    Parameters
    ----------
    address : str, optional
        ``HOST:PORT`` of the receiver (default 127.0.0.1:50555).
    allow_remote : bool
        Allow a non-loopback receiver.
    """

    def __init__(self, address: str | None = None, *, allow_remote: bool = False) -> None:
        self.address = parse_address(address, allow_remote=allow_remote)
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._seq = 0

    def send(self, t: float, position: np.ndarray) -> None:
        """Send one position; a receiver that is not (yet) listening is not an error."""
        try:
            self._socket.sendto(encode_ball(self._seq, t, position), self.address)
        except OSError:
            pass  # ECONNREFUSED from an earlier datagram: nobody listens yet
        self._seq += 1

    def close(self) -> None:
        self._socket.close()


class BallPositionSource:
    """Receives ball positions; :meth:`latest` is non-blocking and never raises.

    Parameters
    ----------
    address : str, optional
        ``HOST:PORT`` to bind (default 127.0.0.1:50555).
    max_age : float
        Positions older than this [s] are reported as lost (``None``).
    allow_remote : bool
        Allow binding a non-loopback address (for a motion-capture network).

    Raises
    ------
    ConfigError
        If the address is malformed or cannot be bound (e.g. in use).
    """

    def __init__(self, address: str | None = None, *, max_age: float = DEFAULT_MAX_AGE,
                 allow_remote: bool = False) -> None:
        self.address = parse_address(address, allow_remote=allow_remote)
        self.max_age = float(max_age)
        self.stats = BallStatistics()
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind(self.address)
        except OSError as err:
            self._socket.close()
            raise ConfigError(f"cannot listen for ball positions: {err.strerror}",
                              source="--ball-udp", value=f"{self.address[0]}:{self.address[1]}") from err
        self._socket.setblocking(False)
        self._position: np.ndarray | None = None
        self._received_at = -math.inf
        self._last_seq: int | None = None
        self.sender_time = math.nan

    def latest(self) -> np.ndarray | None:
        """The newest ball position [m], shape (3,), or ``None`` if none is recent."""
        while True:
            try:
                datagram = self._socket.recv(64)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            decoded = decode_ball(datagram)
            if decoded is None:
                self.stats.invalid += 1
                continue
            seq, t, position = decoded
            self.stats.received += 1
            if self._last_seq is not None and seq != (self._last_seq + 1) % _SEQ_MODULUS:
                self.stats.gaps += 1
            self._last_seq = seq
            self._position, self.sender_time = position, t
            self._received_at = time.monotonic()
        if self._position is None or time.monotonic() - self._received_at > self.max_age:
            return None
        return self._position.copy()

    def close(self) -> None:
        self._socket.close()
