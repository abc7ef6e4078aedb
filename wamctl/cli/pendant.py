"""The emulator's pendant and its scheduled faults: ``wamctl emulate``'s foreground.

While the virtual WAM answers on the bus from its own thread, the command's main
thread is the pendant: on a terminal single keys (``e`` E-stop, ``i``
Shift+Idle, ``a`` Shift+Activate, ``s`` status, ``q`` quit); otherwise one command
per line on stdin (``estop``, ``idle``, ``activate``, ``status``, ``quit`` or a fault
spec). ``--fault KIND[:ARG[:ARG]][@SECONDS]`` entries are applied at their time
(see :mod:`wamctl.cli.emulate` for the kinds). Messages go to the command's own
logger, one line each.
"""
from __future__ import annotations

import argparse
import io
import json
import logging
import os
import select
import sys
import time
from dataclasses import dataclass
from typing import Any

#: Keys of the pendant on a terminal.
PENDANT_KEYS = {"e": "estop", "i": "idle", "a": "activate", "s": "status", "q": "quit"}
BUTTONS = ("estop", "idle", "activate")
#: ``--fault`` kinds and how many arguments each takes.
FAULT_ARITY = {"silent": 1, "answer": 1, "late": 2, "duplicate": 1, "spoof": 2, "garbage": 1,
               "error_frame": 0, "bus_off": 0, "estop": 0, "idle": 0, "activate": 0}


#: The command's messages (``wamctl emulate``'s logger: one stream on stderr).
log = logging.getLogger("wamctl.cli.emulate")


def _say(message: str) -> None:
    log.info("%s", message)


@dataclass(frozen=True)
class FaultSpec:
    """One ``--fault`` entry: what, on which puck, with which argument, when."""

    kind: str
    puck: int | None = None
    value: float | None = None
    at: float = 0.0


def parse_fault(text: str) -> FaultSpec:
    """Parse ``KIND[:ARG[:ARG]][@SECONDS]`` (see the module docstring).

    Raises
    ------
    argparse.ArgumentTypeError
        Naming the spec and what is wrong with it.
    """
    spec, _, at_text = text.partition("@")
    try:
        at = float(at_text) if at_text else 0.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fault {text!r}: the time after @ must be seconds") from None
    kind, *args = spec.split(":")
    if kind not in FAULT_ARITY:
        raise argparse.ArgumentTypeError(f"--fault {text!r}: unknown kind {kind!r}; choose one of "
                                         f"{', '.join(FAULT_ARITY)}")
    if len(args) != FAULT_ARITY[kind]:
        raise argparse.ArgumentTypeError(f"--fault {text!r}: {kind} takes {FAULT_ARITY[kind]} argument(s)")
    try:
        numbers = [float(a) for a in args]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fault {text!r}: arguments must be numbers") from None
    if kind in ("silent", "answer", "late", "duplicate", "spoof"):
        puck = int(numbers[0])
        motor_only = kind in ("late", "duplicate", "spoof")
        if puck not in (*range(1, 8), 10) or (motor_only and puck == 10):
            raise argparse.ArgumentTypeError(f"--fault {text!r}: puck must be 1..7" +
                                             ("" if motor_only else " or 10"))
        if kind == "spoof" and numbers[1] <= 0:
            raise argparse.ArgumentTypeError(f"--fault {text!r}: the rate must be > 0 frames/s")
        value = numbers[1] / 1e3 if kind == "late" else numbers[1] if kind == "spoof" else None
        return FaultSpec(kind, puck, value, at)
    if kind == "garbage":
        if numbers[0] <= 0:
            raise argparse.ArgumentTypeError(f"--fault {text!r}: the rate must be > 0 frames/s")
        return FaultSpec(kind, None, numbers[0], at)
    return FaultSpec(kind, at=at)


class PendantSession:
    """The foreground: pendant input, timed faults, garbage injection, status."""

    def __init__(self, wam: Any, faults: list[FaultSpec], seconds: float | None) -> None:
        self.wam = wam
        self.pending = sorted(faults, key=lambda f: f.at)
        self.seconds = seconds
        self.garbage_rate = 0.0
        self._garbage_credit = 0.0
        #: (puck, frames per second) of spoofed position replies, if any
        self.spoof: tuple[int, float] | None = None
        self._spoof_credit = 0.0
        self._quit = False

    def run(self) -> None:
        stdin = _stdin_fd()
        tty = stdin is not None and os.isatty(stdin)
        if tty:
            _say("pendant keys: e = E-stop, i = Shift+Idle, a = Shift+Activate, s = status, q = quit")
            with _cbreak(sys.stdin):
                self._loop(stdin, tty=True)
        else:
            self._loop(stdin, tty=False)

    def _loop(self, stdin: int | None, tty: bool) -> None:
        start = last = time.monotonic()
        stdin_open = stdin is not None
        buffer = ""
        while not self._quit:
            now = time.monotonic()
            elapsed = now - start
            if self.seconds is not None and elapsed >= self.seconds:
                return
            while self.pending and self.pending[0].at <= elapsed:
                self.apply(self.pending.pop(0))
            if self.garbage_rate > 0:
                self._garbage_credit += self.garbage_rate * (now - last)
                burst = int(self._garbage_credit)
                if burst:
                    self.wam.send_garbage(burst)
                    self._garbage_credit -= burst
            if self.spoof is not None:
                self._spoof_credit += self.spoof[1] * (now - last)
                burst = int(self._spoof_credit)
                if burst:
                    self.wam.send_spoof(self.spoof[0], burst)
                    self._spoof_credit -= burst
            last = now
            if self.wam.error is not None:
                return
            if not stdin_open or stdin is None:
                time.sleep(0.01)
                continue
            ready, _, _ = select.select([stdin], [], [], 0.01)
            if not ready:
                continue
            chunk = os.read(stdin, 256).decode(errors="replace")
            if not chunk:
                stdin_open = False    # EOF: keep emulating until --seconds or a signal
                continue
            if tty:
                for key in chunk:
                    command = PENDANT_KEYS.get(key.lower())
                    if command:
                        self.command(command)
            else:
                buffer += chunk
                *lines, buffer = buffer.split("\n")
                for line in lines:
                    if line.strip():
                        self.command(line.strip())

    def command(self, text: str) -> None:
        if text == "quit":
            self._quit = True
        elif text == "status":
            snap = self.wam.snapshot()
            _say(json.dumps({k: snap[k] for k in ("safety_mode", "zeroed", "t", "q")}))
        else:
            try:
                self.apply(parse_fault(text))
            except argparse.ArgumentTypeError as err:
                _say(f"ignored: {err}")

    def apply(self, fault: FaultSpec) -> None:
        """Apply one fault or pendant button (the emulator logs what it does)."""
        wam = self.wam
        if fault.kind in BUTTONS:
            wam.press(fault.kind, by="pendant")
        elif fault.kind in ("silent", "answer"):
            wam.silence(fault.puck, fault.kind == "silent")
        elif fault.kind == "late":
            wam.delay_replies(fault.puck, fault.value)
        elif fault.kind == "duplicate":
            wam.duplicate_replies(fault.puck)
        elif fault.kind == "spoof" and fault.puck is not None and fault.value is not None:
            self.spoof = (fault.puck, fault.value)
            _say(f"fault: {fault.value:g} position replies/s with random counts on puck {fault.puck}'s ID")
        elif fault.kind == "garbage" and fault.value is not None:
            self.garbage_rate = fault.value
            _say(f"fault: sending {fault.value:g} garbage frames/s")
        elif fault.kind == "error_frame":
            wam.send_error_frame()
        elif fault.kind == "bus_off":
            wam.bus_off()


def _stdin_fd() -> int | None:
    """The file descriptor of stdin, or None when there is none to read
    (closed, or replaced by an object without one, as under a test runner)."""
    try:
        return sys.stdin.fileno() if sys.stdin is not None and not sys.stdin.closed else None
    except (OSError, ValueError, io.UnsupportedOperation):
        return None


class _cbreak:
    """Single-key input on a terminal (restored on exit)."""

    def __init__(self, stream: Any) -> None:
        self.fd = stream.fileno()
        self.saved: Any = None

    def __enter__(self) -> _cbreak:
        import termios
        import tty
        self.saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        return self

    def __exit__(self, *exc: object) -> None:
        import termios
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)
