"""Real-time settings for the wall-clock loop, and running it in its own process.

On the test VM (``/work/shared/reference/control-loop.md``) the scheduler class
set the median lateness (SCHED_OTHER ~90 µs, SCHED_FIFO ~40 µs, FIFO + spin
~0.2 µs), a gen-1 garbage collection cost up to ~2 ms, and *one* busy Python
thread in the same process made every wake-up wait a GIL switch interval
(5 ms: a 500 Hz loop ran at 167 Hz). Hence:

* :func:`request_realtime` asks for SCHED_FIFO, ``mlockall`` and a frozen,
  disabled collector. Each request may be refused (no privilege, container
  limits); that is reported in the :class:`RealtimeGrant`, never fatal.
* :func:`run_in_process` runs a wall-clock loop alone in a fresh process, built
  from picklable factories, and returns its :class:`~wamctl.loop.LoopResult`.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .errors import BackendError, WamError

#: Default SCHED_FIFO priority (libbarrett uses 50, the measurements used 80).
DEFAULT_PRIORITY = 80
_MCL_CURRENT = 1
_MCL_FUTURE = 2
#: Extra time the parent waits for the child beyond the run itself [s]
#: (spawn, imports, model loading).
STARTUP_ALLOWANCE = 120.0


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
    """

    sched_fifo: bool
    mlockall: bool
    gc_frozen: bool
    priority: int = DEFAULT_PRIORITY
    errors: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"sched_fifo": self.sched_fifo, "mlockall": self.mlockall,
                "gc_frozen": self.gc_frozen, "priority": self.priority, "errors": list(self.errors)}


_saved: dict[str, Any] = {}


def request_realtime(priority: int = DEFAULT_PRIORITY, *, lock_memory: bool = True,
                     freeze_gc: bool = True) -> RealtimeGrant:
    """Ask for SCHED_FIFO at ``priority``, ``mlockall`` and a frozen, disabled GC.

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
    return RealtimeGrant(fifo, locked, frozen, priority, tuple(errors))


def restore() -> None:
    """Undo :func:`request_realtime`: old policy, memory unlocked, GC back on."""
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


# -- the loop in its own process ---------------------------------------------------------
#: ``controller_factory(dynamics, state) -> Controller``; must be picklable
#: (a module-level function or a functools.partial of one).
ControllerFactory = Callable[..., Any]


@dataclass(frozen=True)
class LoopJob:
    """Everything the child process needs, all picklable.

    Attributes
    ----------
    backend : str
        Registry name for :func:`wamctl.backend.create_backend`.
    backend_options : dict
        Constructor options (``period`` is set from :attr:`period`).
    controller_factory : callable (ArmDynamics, JointState) -> Controller
        Builds the controller from the measured start state.
    n_ticks : int
    period : float
        [s]
    spin : float
        Busy-wait before each deadline [s].
    priority : int
        SCHED_FIFO priority.
    log : bool
        Return an :class:`~wamctl.loop.EpisodeLog`.
    backend_factory : callable () -> Backend, optional
        Instead of the registry (picklable; tests use it).
    """

    backend: str
    backend_options: dict[str, Any]
    controller_factory: ControllerFactory
    n_ticks: int
    period: float = 0.002
    spin: float = 200e-6
    priority: int = DEFAULT_PRIORITY
    log: bool = False
    backend_factory: Callable[[], Any] | None = None


def _child_main(conn: Any, job: LoopJob) -> None:
    # imported here so the parent's import of rt stays light
    from .backend import create_backend
    from .clock import WallClock
    from .dynamics import ArmDynamics
    from .loop import ControlLoop, EpisodeLog

    try:
        if job.backend_factory is not None:
            backend = job.backend_factory()
        else:
            backend = create_backend(job.backend, **{**job.backend_options, "period": job.period})
        with backend:
            dynamics = ArmDynamics()
            backend.activate()
            state = backend.read().copy()
            controller = job.controller_factory(dynamics, state)
            loop = ControlLoop(backend, dynamics, clock=WallClock(job.period, job.spin))
            log = EpisodeLog.allocate(job.n_ticks) if job.log else None
            grant = request_realtime(job.priority)
            try:
                result = loop.run(controller, job.n_ticks, log=log)
            finally:
                restore()
        conn.send(("ok", result, grant))
    except BaseException as err:  # report everything to the parent, then exit
        try:
            conn.send(("error", err, traceback.format_exc()))
        except Exception:
            conn.send(("error", WamError(f"{type(err).__name__}: {err}"), traceback.format_exc()))
    finally:
        conn.close()


def run_in_process(job: LoopJob, *, context: str = "spawn",
                   timeout: float | None = None) -> tuple[Any, RealtimeGrant]:
    """Run ``job`` on the wall clock in a fresh process; return ``(LoopResult, grant)``.

    The child requests real time (:func:`request_realtime`) after building the
    backend and the controller, runs the loop alone (no other threads, no GIL
    contention), and sends back the result with its log and fault record.

    Parameters
    ----------
    job : LoopJob
    context : {"spawn", "fork", "forkserver"}
        Multiprocessing start method; spawn gives the child a small, clean heap.
    timeout : float, optional
        Give up after this long [s] (default: the run's duration plus
        ``STARTUP_ALLOWANCE``).

    Raises
    ------
    BackendError
        The child died or timed out; exceptions raised in the child are
        re-raised here.
    """
    ctx = mp.get_context(context)
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(child, job), name="wamctl-loop", daemon=True)
    proc.start()
    child.close()
    limit = timeout if timeout is not None else job.n_ticks * job.period * 2 + STARTUP_ALLOWANCE
    try:
        if not parent.poll(limit):
            raise BackendError(f"control-loop process gave no result within {limit:.0f} s")
        message = parent.recv()
    except EOFError:
        proc.join(5)
        raise BackendError(f"control-loop process died (exit code {proc.exitcode})") from None
    finally:
        parent.close()
        proc.join(5)
        if proc.is_alive():
            proc.kill()
            proc.join()
    if message[0] == "error":
        err = message[1]
        if isinstance(err, BaseException):
            err.add_note("raised in the control-loop process:\n" + message[2])
            raise err
        raise WamError(str(err))
    return message[1], message[2]
