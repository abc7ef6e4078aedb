"""Real-time settings for the process that runs the wall-clock loop.

Measured for this project on a 2-vCPU VM: the scheduler class set the median
wake-up lateness (SCHED_OTHER ~90 µs, SCHED_FIFO ~40 µs, FIFO + spin ~0.2 µs),
a gen-1 garbage collection cost up to ~2 ms, and *one* busy Python thread in
the same process made every wake-up wait a GIL switch interval (CPython's
default 5 ms: a 500 Hz loop ran at 167 Hz; 0.1 ms left it at 500 Hz). Hence
:func:`request_realtime` asks for SCHED_FIFO, ``mlockall``, a frozen and
disabled collector and a short switch interval. Each request may be refused
(no privilege, container limits); that is reported in the
:class:`RealtimeGrant`, never fatal. The process that runs the loop is
:mod:`wamctl.rtsession`'s child, which has no other Python thread.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

#: Default SCHED_FIFO priority (libbarrett uses 50, the measurements used 80).
DEFAULT_PRIORITY = 80
_MCL_CURRENT = 1
_MCL_FUTURE = 2
#: GIL switch interval of the loop process [s]: how long a stray thread can
#: keep the loop from running (CPython's default is 5 ms).
SWITCH_INTERVAL = 1e-4


@dataclass(frozen=True)
class RealtimeGrant:
    """What :func:`request_realtime` obtained.

    Attributes
    ----------
    sched_fifo : bool
        The process runs SCHED_FIFO.
    mlockall : bool
        All current and future pages are locked in RAM.
    gc_frozen : bool
        Objects alive at start-up were frozen (``gc.freeze``) and the collector
        is disabled.
    priority : int
        The SCHED_FIFO priority asked for.
    errors : tuple of str
        Why a request was refused.
    switch_interval : float or None
        The GIL switch interval set [s] (None: left alone).
    """

    sched_fifo: bool
    mlockall: bool
    gc_frozen: bool
    priority: int = DEFAULT_PRIORITY
    errors: tuple[str, ...] = ()
    switch_interval: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"sched_fifo": self.sched_fifo, "mlockall": self.mlockall,
                "gc_frozen": self.gc_frozen, "priority": self.priority, "errors": list(self.errors),
                "switch_interval_s": self.switch_interval}


_saved: dict[str, Any] = {}


def request_realtime(priority: int = DEFAULT_PRIORITY, *, lock_memory: bool = True,
                     freeze_gc: bool = True, switch_interval: float | None = None) -> RealtimeGrant:
    """Ask for SCHED_FIFO at ``priority``, ``mlockall``, a frozen, disabled GC and
    (if given) a GIL switch interval.

    Call it after start-up (imports, model loading, buffer allocation), so the
    frozen and locked set is the working set. Undo with :func:`restore`.

    Parameters
    ----------
    priority : int
        SCHED_FIFO priority, 1..99.
    lock_memory : bool
        Call ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (no page faults in a tick).
    freeze_gc : bool
        ``gc.collect(); gc.freeze(); gc.disable()``.
    switch_interval : float, optional
        :func:`sys.setswitchinterval` [s] (e.g. :data:`SWITCH_INTERVAL`).
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"SCHED_FIFO priority must be in 1..99, got {priority}")
    errors: list[str] = []
    fifo = False
    try:
        _saved.setdefault("policy", (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        fifo = True
    except (AttributeError, OSError) as err:
        errors.append(f"SCHED_FIFO refused: {err}")
    locked = False
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
                locked = True
                _saved["mlock"] = libc
            else:
                errors.append(f"mlockall refused: {os.strerror(ctypes.get_errno())}")
        except OSError as err:
            errors.append(f"mlockall unavailable: {err}")
    frozen = False
    if freeze_gc:
        _saved.setdefault("gc_enabled", gc.isenabled())
        gc.collect()
        gc.freeze()
        gc.disable()
        frozen = True
    if switch_interval is not None:
        _saved.setdefault("switch_interval", sys.getswitchinterval())
        sys.setswitchinterval(switch_interval)
    return RealtimeGrant(fifo, locked, frozen, priority, tuple(errors), switch_interval)


def restore() -> None:
    """Undo :func:`request_realtime`: old policy, memory unlocked, GC back on, old switch interval."""
    policy = _saved.pop("policy", None)
    if policy is not None:
        try:
            os.sched_setscheduler(0, policy[0], os.sched_param(policy[1]))
        except OSError:
            pass
    libc = _saved.pop("mlock", None)
    if libc is not None:
        libc.munlockall()
    if "gc_enabled" in _saved:
        gc.unfreeze()
        if _saved.pop("gc_enabled"):
            gc.enable()
    if "switch_interval" in _saved:
        sys.setswitchinterval(_saved.pop("switch_interval"))


@contextlib.contextmanager
def fifo_thread(priority: int) -> Iterator[bool]:
    """SCHED_FIFO at ``priority`` for the calling thread inside the block (threads it starts
    there inherit it), the old policy restored after; yields whether it was granted.

    For test rigs and benchmarks that run both ends of a real-time exchange as threads of
    one process: a busy host (``stress-ng --cpu``) then cannot starve them.
    """
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        yield False
        return
    try:
        yield True
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, old[0], os.sched_param(old[1]))
