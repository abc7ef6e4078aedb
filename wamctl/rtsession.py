"""The real-time session: the loop that moves the arm runs alone in its own process.

A busy Python thread next to a 500 Hz loop makes every wake-up wait a GIL
switch interval, and a progress bar, a learner or a plot is such a thread
(:mod:`wamctl.rt`). So on the wall clock the backend, the controllers and the
loop live in a child process that asks for SCHED_FIFO, locked memory, a
frozen and disabled collector and a short switch interval, and runs nothing
else; the parent keeps everything else (learner, episode manager, run store,
progress, plots) and exchanges **one episode at a time** with it, never one
tick::

    spec = SessionSpec("can", {"channel": "can0"}, "wamctl.tasks:make_runner", config={...})
    with RealtimeRunner(spec) as runner:          # start-up (CAN, zeroing) once
        result = runner.run_episode(params)       # an EpisodeResult, as in-process

:class:`RealtimeRunner` is an episode runner (``run_episode(params) ->
EpisodeResult``, :class:`wamctl.episodes.EpisodeRunner`): the child builds
the real runner as ``function(backend, config)`` from the picklable recipe
``("package.module:function", config)`` with the open backend, and the
parent cannot tell the difference but for what it adds to each result's
``info``: ``host_probe`` (the independent probe's figures for that episode's
window, :mod:`wamctl.probestream`) and, in every fault record of the episode,
the fault's ``cause`` (``"host"`` if the probe was held up at that moment too,
``"ours"`` if not; :func:`wamctl.attribution.attribute`). Other methods of the
runner are reached the same way (``runner.positive_rewards(r)``). A runner's
operator messages (``notify(text)``, passed to the factory if it takes
``notify``) cross the pipe at once and are shown by the parent; runners call
it between loop runs, never from a tick. :func:`episode_runner` chooses
between this and an in-process runner for a run's configuration.

One probe per session
---------------------
The host probe starts with the session and runs until it ends
(:class:`~wamctl.probestream.SessionProbe`); each call's window is cut out of
its stream, so a call costs no probe start-up (cyclictest aligns to a full
second: up to 1.1 s each time otherwise). Faults are attributed against the
probe's late wake-ups since the previous call ended, so a fault of the hold
between episodes (below) is attributed too.

Between episodes
----------------
When a call returns with the backend still active, the child does not leave
the arm on its last torque: it holds the pose (:mod:`wamctl.standby`: the
loop, gravity + PD about the pose where the episode ended, starting from the
torque in force) until the parent asks for the next call. The parent sets one
integer of shared memory (:data:`HB_REQUEST`) before it sends a request; the
hold reads it after every tick (no system call) and ends cleanly, so the next
episode starts from the hold's last command. A fault in the hold (a stall,
a CAN fault) stops the arm as in any run and is reported with the next result
(``info["standby_faults"]``, attributed) and to the operator at once.

When the child dies
-------------------
The child publishes a heartbeat in shared memory (:func:`wamctl.loop.set_heartbeat`:
"a loop is running" and the start of its last tick). A watcher thread of the
parent (SCHED_FIFO where permitted, the parent's GIL switch interval
shortened to :data:`PARENT_SWITCH_INTERVAL` while the session runs) wakes on
the child's exit at once (``Process.sentinel``) or its ``PF_EXITING`` flag,
or finds a running loop whose last tick is older than ``hang_timeout``
(twice the longest stale command the stall policy rides through) and asks the
kernel why (:mod:`wamctl.proctask`): asleep in a tick, or running our code
without ticking, is a hang, and the child is killed; runnable but not given the
CPU is the host's stall, which the child's own stall policy ends in its next
tick, so it is waited for up to :data:`STARVED_LIMIT`. Either way the parent
then engages the backend's fail-safe (:meth:`wamctl.backend.Backend.failsafe`,
opened before the child started: on the WAM a bus handle of the parent's
own that idles every puck), and the next call raises
:class:`LoopProcessError` saying what happened and what was done. If the
parent dies, the child gets SIGINT (``PR_SET_PDEATHSIG``): its loop stops the
arm as on Ctrl-C and the child closes its backend.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import importlib
import inspect
import logging
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import rt
from .attribution import annotate, attribute_faults, explain, fault_lines
from .backend import FailSafe, open_failsafe
from .errors import BackendError, SafetyFault, WamError
from .loop import HB_ARMED, HB_TICK_NS
from .probe import ProbeReport, probe_priority
from .proctask import Task
from .stall import MAX_STALE

log = logging.getLogger(__name__)

#: How long the child may take to start (imports, models, CAN start-up and zeroing) [s].
STARTUP_TIMEOUT = 300.0
#: A running loop whose last tick is older than this is suspected [s]: twice the
#: longest a command is ever let go stale (the child stops the arm itself before).
HANG_TIMEOUT = 2 * MAX_STALE
#: ... and judged after this much more of the parent's own run time [s] (a stall of
#: the whole host freezes both; the child ticks first when it ends).
HANG_CONFIRM = 0.01
#: A suspected child that ran on a CPU for at least this fraction of the time it was
#: watched is spinning (running our code without ticking).
SPIN_FRACTION = 0.5
#: A child kept from its CPU (the host's stall) is waited for up to this long after
#: its last tick [s]; beyond, the parent kills it and makes the arm safe itself.
STARVED_LIMIT = 0.25
#: The watcher's poll while a loop runs [s] (between runs: ``IDLE_POLL``).
WATCH_POLL = 0.002
IDLE_POLL = 0.02
#: How long the parent waits for the child after Ctrl-C (its damping stop) or close [s].
EXIT_TIMEOUT = 15.0
#: The parent's GIL switch interval while a session runs [s]: the watcher must not wait
#: CPython's 5 ms for the GIL while the learner computes.
PARENT_SWITCH_INTERVAL = 1e-3
#: Heartbeat slots besides the loop's (:data:`wamctl.loop.HB_ARMED`, :data:`~wamctl.loop.HB_TICK_NS`):
#: the child sets ``HB_CLOSED`` last, once its backend is closed (a clean exit); the parent
#: sets ``HB_REQUEST`` before it sends a request (the hold between episodes ends on it).
HB_CLOSED, HB_REQUEST = 2, 3
HEARTBEAT_SLOTS = 4
#: ``prctl(PR_SET_PDEATHSIG, ...)``.
_PR_SET_PDEATHSIG = 1


class LoopProcessError(BackendError):
    """The real-time loop process died or stopped ticking; the arm was made safe.

    Attributes
    ----------
    exitcode : int or None
        The child's exit code (negative: killed by that signal).
    detected_after : float or None
        From the child's last tick to the parent's notice [s] (None: no loop ran).
    failsafe : str
        What the fail-safe did.
    """

    def __init__(self, message: str, *, exitcode: int | None = None,
                 detected_after: float | None = None, failsafe: str = "") -> None:
        super().__init__(message)
        self.exitcode, self.detected_after, self.failsafe = exitcode, detected_after, failsafe


@dataclass(frozen=True)
class SessionSpec:
    """What the real-time child builds, all picklable.

    Attributes
    ----------
    backend : str
        Registry name (or ``"package.module:Class"``) for :func:`wamctl.backend.create_backend`.
    backend_options : dict
        JSON-able constructor options (also given to the parent's fail-safe).
    runner : str
        ``"package.module:function"``; called in the child as
        ``function(backend, config)`` (plus ``notify=`` if it takes it) with the
        opened backend, it returns the runner whose methods :meth:`RealtimeRunner.call`
        invokes (``run_episode(params) -> EpisodeResult`` for episodes).
    config : dict
        JSON-able configuration of the runner.
    priority : int
        SCHED_FIFO priority of the child (the host probe runs one above,
        :func:`wamctl.probe.probe_priority`).
    switch_interval : float
        GIL switch interval of the child [s].
    probe : str or None
        Host probe beside the session (:class:`wamctl.probestream.SessionProbe` ``tool``), None: none.
    hang_timeout : float
        See :data:`HANG_TIMEOUT` [s].
    standby : bool
        Hold the arm between calls (:mod:`wamctl.standby`).
    """

    backend: str
    backend_options: dict[str, Any]
    runner: str
    config: dict[str, Any] = field(default_factory=dict)
    priority: int = rt.DEFAULT_PRIORITY
    switch_interval: float = rt.SWITCH_INTERVAL
    probe: str | None = "auto"
    hang_timeout: float = HANG_TIMEOUT
    standby: bool = True

    def __post_init__(self) -> None:
        if ":" not in self.runner:
            raise ValueError(f"SessionSpec.runner must be 'package.module:function', got {self.runner!r}")
        if not 1 <= self.priority <= 99:
            raise ValueError(f"SessionSpec.priority must be in 1..99, got {self.priority!r}")
        if not self.hang_timeout > 0:
            raise ValueError(f"SessionSpec.hang_timeout must be > 0 s, got {self.hang_timeout!r}")

    @property
    def period(self) -> float:
        return float(self.backend_options.get("period", 0.002))


def resolve(recipe: str) -> Callable[..., Any]:
    """``"package.module:function"`` -> the function."""
    module_name, _, attr = recipe.partition(":")
    try:
        function: Callable[..., Any] = getattr(importlib.import_module(module_name), attr)
        return function
    except (ImportError, AttributeError) as err:
        raise BackendError(f"cannot load {recipe!r}: {err}") from err


def build_runner(recipe: str, backend: Any, config: dict[str, Any],
                 notify: Callable[[str], None] | None) -> Any:
    """``recipe(backend, config[, notify=notify])``: a runner factory called as the child calls it."""
    factory = resolve(recipe)
    takes_notify = "notify" in inspect.signature(factory).parameters
    return factory(backend, dict(config), **({"notify": notify} if takes_notify else {}))


# -- the child ------------------------------------------------------------------------------------
def _pack_error(err: BaseException) -> tuple[Any, ...]:
    """An exception as a message the parent can rebuild (a SafetyFault keeps its record)."""
    tb = traceback.format_exc()
    if isinstance(err, SafetyFault):
        return ("safety", err.fault, err.record, tb)
    try:
        import pickle

        pickle.loads(pickle.dumps(err))
        return ("error", err, tb)
    except Exception:
        return ("error", WamError(f"{type(err).__name__}: {err}"), tb)


def _die_with_parent() -> None:
    """SIGINT when the parent dies: the loop then stops the arm as on Ctrl-C (Linux only)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGINT, 0, 0, 0)


def _child_main(conn: Any, spec: SessionSpec, beat_buffer: Any) -> None:
    # imported here: the parent's import of this module stays light
    from . import loop, standby
    from .backend import create_backend

    _die_with_parent()
    beat = np.frombuffer(beat_buffer, dtype=np.int64)
    loop.set_heartbeat(beat)

    def notify(text: str) -> None:
        conn.send(("notify", str(text)))

    def requested() -> bool:
        return bool(beat[HB_REQUEST])

    backend = runner = hold_loop = None
    try:
        try:
            backend = create_backend(spec.backend, **spec.backend_options)
            backend.open()
            runner = build_runner(spec.runner, backend, spec.config, notify)
            if spec.standby and not backend.lockstep:
                hold_loop = loop.ControlLoop(backend)
            gc.collect()
            grant = rt.request_realtime(spec.priority, switch_interval=spec.switch_interval)
            info = {"pid": mp.current_process().pid, "realtime": grant.as_dict(),
                    "threads": threading.active_count(), "backend": backend.describe()}
        except BaseException as err:
            conn.send(_pack_error(err))
            return
        conn.send(("ready", info))
        while True:
            if hold_loop is not None:
                fault = standby.hold(hold_loop, requested)
                if fault is not None:
                    conn.send(("standby", fault.as_dict()))
            message = conn.recv()
            beat[HB_REQUEST] = 0
            if message[0] == "close":
                break
            _, method, args, kwargs = message
            try:
                reply: tuple[Any, ...] = ("result", getattr(runner, method)(*args, **kwargs))
            except BaseException as err:   # every failure goes to the parent
                reply = _pack_error(err)
            try:
                conn.send(reply)
            except (TypeError, AttributeError, ValueError) as err:   # pickling failed
                conn.send(("error", WamError(f"the result of {method}() cannot be sent to the parent: "
                                             f"{type(err).__name__}: {err}"), traceback.format_exc()))
            del reply, message, args, kwargs
            gc.collect()   # between episodes, never in a tick (the collector is off otherwise)
    except (EOFError, OSError, KeyboardInterrupt):
        pass   # the parent is gone (EOF, a reset pipe) or the operator stopped: close the backend below
    finally:
        # closing idles the arm: neither a second Ctrl-C nor the parent's death (SIGINT) may cut it short
        with contextlib.suppress(ValueError, OSError):
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        loop.set_heartbeat(None)
        try:
            close = getattr(runner, "close", None)
            if callable(close):
                close()
        finally:
            if backend is not None:
                backend.close()
            beat[HB_CLOSED] = 1
            conn.close()


# -- the parent ------------------------------------------------------------------------------------
def _wait_exiting(proc: Any, timeout: float = 1.0) -> None:
    """Until the killed ``proc`` can no longer run user code (or ``timeout``)."""
    deadline = time.monotonic() + timeout
    with Task(proc.pid) as task:
        while proc.is_alive() and not task.exiting() and time.monotonic() < deadline:
            time.sleep(0.0002)


def _watcher_realtime(priority: int) -> None:
    """Let the calling (watcher) thread run SCHED_FIFO just below the loop, where permitted."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))


class RealtimeRunner:
    """The parent's handle on a real-time child: an episode runner, a context manager.

    Parameters
    ----------
    spec : SessionSpec
    notify : callable (str) -> None, optional
        Shows the child's operator messages (default: a warning through :mod:`logging`).
    context : {"spawn", "forkserver", "fork"}
        Start method; spawn gives the child a small, clean heap (default).
    explain : bool
        After each windowed call, tell ``notify`` every fault of its result with
        its cause (:func:`wamctl.attribution.fault_lines`): the runner's own
        messages were sent before the fault could be attributed.

    Attributes
    ----------
    ready : dict
        What the child reported at start-up: ``pid``, ``realtime`` (the
        :class:`~wamctl.rt.RealtimeGrant`), ``threads``, ``backend``.
    last_probe : ProbeReport or None
        The host probe's report of the last call.
    standby_faults : list of dict
        Faults of the hold between calls (attributed), oldest first.
    failsafe_engaged_ns : int or None
        When the fail-safe finished engaging (``time.monotonic_ns``), if it did.
    """

    def __init__(self, spec: SessionSpec, *, notify: Callable[[str], None] | None = None,
                 context: str = "spawn", explain: bool = False) -> None:
        self.spec = spec
        self.explain = explain
        self.notify = notify if notify is not None else (lambda text: log.warning("%s", text))
        self._ctx: Any = mp.get_context(context)
        self._beat_buffer = self._ctx.RawArray("q", HEARTBEAT_SLOTS)
        self._beat = np.frombuffer(self._beat_buffer, dtype=np.int64)
        self._proc: Any = None
        self._conn: Any = None
        self._failsafe: FailSafe | None = None
        self._probe: Any = None
        self._probe_since = 0
        self._lock = threading.Lock()
        self._death: LoopProcessError | None = None
        self._dead = threading.Event()
        self._closing = False
        self._watcher: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()   # the watcher wakes a waiting caller
        self._switch_interval: float | None = None
        self.ready: dict[str, Any] = {}
        self.last_probe: ProbeReport | None = None
        self.standby_faults: list[dict[str, Any]] = []
        self._pending_standby: list[dict[str, Any]] = []
        self.failsafe_engaged_ns: int | None = None

    # -- life cycle --------------------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        return None if self._proc is None else int(self._proc.pid)

    def start(self) -> RealtimeRunner:
        """Open the fail-safe and the host probe, start the child and wait until its runner is built."""
        if self._proc is not None:
            return self
        self._failsafe = open_failsafe(self.spec.backend, **self.spec.backend_options)
        if self.spec.probe is not None:
            from .probestream import SessionProbe

            self._probe = SessionProbe(self.spec.period, probe_priority(self.spec.priority),
                                       self.spec.probe).start()
        self._probe_since = time.monotonic_ns()
        parent, child = self._ctx.Pipe(duplex=True)
        self._proc = self._ctx.Process(target=_child_main, args=(child, self.spec, self._beat_buffer),
                                       name="wamctl-loop", daemon=True)
        try:
            self._proc.start()
        except BaseException:
            self._failsafe.close()
            if self._probe is not None:
                self._probe.stop()
            raise
        child.close()
        self._conn = parent
        if sys.getswitchinterval() > PARENT_SWITCH_INTERVAL:
            self._switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(PARENT_SWITCH_INTERVAL)
        self._watcher = threading.Thread(target=self._watch, name="wamctl-loop-watcher", daemon=True)
        self._watcher.start()
        try:
            self.ready = self._wait("ready", STARTUP_TIMEOUT)
        except BaseException:
            self.close()
            raise
        grant = self.ready.get("realtime", {})
        if grant.get("errors"):
            log.warning("real-time loop process: %s", "; ".join(grant["errors"]))
        if self.ready.get("threads", 1) != 1:
            log.warning("real-time loop process runs %d Python threads (the backend or runner "
                        "started some): each can delay a tick by a switch interval", self.ready["threads"])
        return self

    def close(self) -> None:
        """Let the child close its backend and exit; kill it (fail-safe engaged) if it does not."""
        if self._proc is None:
            return
        self._closing = True
        proc = self._proc
        try:
            if not self._dead.is_set():
                self._beat[HB_REQUEST] = 1   # ends the hold between episodes
                with contextlib.suppress(OSError, ValueError):
                    self._conn.send(("close",))
                proc.join(EXIT_TIMEOUT)
                if proc.is_alive():
                    log.error("the real-time loop process did not exit within %.0f s: killing it",
                              EXIT_TIMEOUT)
                    self._on_death("did not exit when asked", kill=True)
                elif not self._beat[HB_CLOSED]:
                    self._on_death("exited without closing its backend")
        finally:
            if proc.is_alive():
                proc.kill()
            proc.join(5)
            self._dead.set()   # the watcher stops
            if self._watcher is not None:
                self._watcher.join(5)
            if self._conn is not None:
                self._conn.close()
            if self._failsafe is not None:
                self._failsafe.close()
            if self._probe is not None:
                self._probe.stop()
            if self._switch_interval is not None:
                sys.setswitchinterval(self._switch_interval)
                self._switch_interval = None
            self._proc = None
            for fd in (self._wake_r, self._wake_w):
                with contextlib.suppress(OSError):
                    os.close(fd)

    def __enter__(self) -> RealtimeRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- calls --------------------------------------------------------------------------------------
    def run_episode(self, params: np.ndarray, **kwargs: Any) -> Any:
        """One episode in the child: ``runner.run_episode(params, **kwargs)``, with the
        host probe's figures for its window and every fault in the result's ``info`` attributed."""
        return self.call("run_episode", np.asarray(params, dtype=float), **kwargs)

    def __getattr__(self, name: str) -> Callable[..., Any]:
        """Any other public method of the child's runner, called there (no probe window)."""
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *args, **kwargs: self.call(name, *args, probe=False, **kwargs)

    def call(self, method: str, *args: Any, probe: bool = True, **kwargs: Any) -> Any:
        """``runner.method(*args, **kwargs)`` in the child (picklable in and out).

        With ``probe`` the call is a window of the host probe: its figures go into
        the result's ``info`` (if it has one), with a cause for every fault there.

        Raises
        ------
        LoopProcessError
            The child died or hung (the fail-safe was engaged).
        Exception
            Whatever the runner raised in the child (with the child's traceback as a note).
        """
        if self._proc is None:
            raise BackendError("the real-time session is not started (use it as a context manager)")
        self._raise_if_dead()
        windowed = probe and self._probe is not None
        start = time.monotonic_ns()
        if windowed:
            self._probe.open(start)
        report = None
        stopped: SafetyFault | None = None
        try:
            self._beat[HB_REQUEST] = 1
            try:
                self._conn.send(("call", method, args, kwargs))
            except (OSError, ValueError):
                self._on_death("is gone (the pipe to it is closed)")
                self._raise_if_dead()
            try:
                result = self._wait("result", None)
            except SafetyFault as err:   # a stop the runner raised: say whose it was, then raise it
                stopped = err
        finally:
            end = time.monotonic_ns()
            if windowed:
                report = self._probe.window(end)
                self.last_probe = report
        if stopped is not None:
            self._explain_stop(stopped, end)
            raise stopped
        standby, self._pending_standby = self._pending_standby, []
        if report is not None:
            gap = self._probe.since(self._probe_since, end)
            annotate(result, report, gap)
            self._probe_since = end
            self._probe.forget(end - round(2 * self.spec.period * 1e9))
        info = getattr(result, "info", None)
        if report is not None and self.explain and isinstance(info, dict):
            for line in fault_lines(info):
                self.notify(line)
        if standby and isinstance(info, dict):
            info["standby_faults"] = standby
        return result

    def _explain_stop(self, err: SafetyFault, end: int) -> None:
        """Attribute the fault of a :class:`SafetyFault` the child raised (a call that
        returned no result) and, with ``explain``, tell its cause; it is kept on the error
        as ``err.attribution`` (the fault record's dict with ``cause``) and in a note."""
        if self._probe is None:
            return
        fault = err.fault.as_dict()
        attribute_faults([fault], self._probe.since(self._probe_since, end))
        self._probe_since = end
        err.attribution = fault   # type: ignore[attr-defined]
        why = explain(fault)
        if why:
            err.add_note(why)
            if self.explain:
                self.notify(f"stopped: {fault['message']}; {why}")

    def _on_standby(self, fault: dict[str, Any]) -> None:
        """A fault of the hold between calls: attribute it, keep it, tell the operator."""
        if self._probe is not None:
            attribute_faults([fault], self._probe.since(self._probe_since, time.monotonic_ns()))
        self.standby_faults.append(fault)
        self._pending_standby.append(fault)
        cause = f" (cause: {fault['cause']})" if "cause" in fault else ""
        self.notify(f"between episodes, the hold of the arm stopped: {fault['message']}{cause}")

    # -- waiting, watching ---------------------------------------------------------------------------
    def _wait(self, kind: str, timeout: float | None) -> Any:
        deadline = None if timeout is None else time.monotonic() + timeout
        interrupted: KeyboardInterrupt | None = None
        while True:
            try:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                if interrupted is not None:
                    left = EXIT_TIMEOUT if left is None else min(left, EXIT_TIMEOUT)
                ready = mpc.wait([self._conn, self._proc.sentinel, self._wake_r], left)
                if self._wake_r in ready:
                    self._raise_if_dead()
                if not ready:
                    if interrupted is not None:
                        raise interrupted
                    self._on_death(f"gave no {kind} within {timeout:.0f} s", kill=True)
                    self._raise_if_dead()
                if self._conn in ready:
                    try:
                        message = self._conn.recv()
                    except (EOFError, OSError):
                        self._on_death("died")
                        self._raise_if_dead()
                    if message[0] == "notify":
                        self.notify(message[1])
                        continue
                    if message[0] == "standby":
                        self._on_standby(message[1])
                        continue
                    if message[0] == kind:
                        if interrupted is not None:
                            raise interrupted
                        return message[1]
                    self._raise_child_error(message)
                else:   # the sentinel: the child exited with nothing left to read
                    self._on_death("died")
                    self._raise_if_dead()
            except KeyboardInterrupt as err:
                # the child got the same Ctrl-C and is stopping the arm: wait for its answer
                if interrupted is not None:
                    raise
                interrupted = err

    @staticmethod
    def _raise_child_error(message: tuple[Any, ...]) -> None:
        if message[0] == "safety":
            err: BaseException = SafetyFault(message[1], message[2])
            tb = message[3]
        else:
            err, tb = message[1], message[2]
        if not isinstance(err, BaseException):
            err = WamError(str(err))
        if not isinstance(err, KeyboardInterrupt):
            err.add_note("raised in the real-time loop process:\n" + tb)
        raise err

    def _watch(self) -> None:
        """The watcher thread: the child's exit, or a running loop that stopped ticking.

        A process with locked memory takes long to die: the kernel frees its
        pages before it closes its files, so ``Process.sentinel`` fires 100-190 ms
        after ``kill -9`` (measured here for a 260-560 MB child). The watcher
        therefore also polls the child's ``PF_EXITING`` flag, set as soon as the
        kill is delivered, when user code can no longer run.
        """
        _watcher_realtime(self.spec.priority)
        proc, beat = self._proc, self._beat
        hang_ns = round(self.spec.hang_timeout * 1e9)
        suspect: tuple[int, int, int | None] | None = None   # (last tick, first seen stale, CPU time then)
        with Task(proc.pid) as task:
            while not self._dead.is_set():
                armed = bool(beat[HB_ARMED])
                gone = bool(mpc.wait([proc.sentinel], WATCH_POLL if armed else IDLE_POLL))
                if gone or task.exiting():
                    if not self._closing:
                        self._on_death("died")
                    return
                if not armed:
                    suspect = None
                    continue
                last, now = int(beat[HB_TICK_NS]), time.monotonic_ns()
                if now - last <= hang_ns:
                    suspect = None
                elif suspect is None or suspect[0] != last:
                    suspect = (last, now, task.cpu_ns())
                elif now - suspect[1] >= HANG_CONFIRM * 1e9:
                    verdict = self._judge(task, suspect, now)
                    if verdict:
                        self._on_death(f"stopped ticking for {(now - last) / 1e6:.1f} ms while its loop ran "
                                       f"({verdict})", kill=True)
                        return

    def _judge(self, task: Task, suspect: tuple[int, int, int | None], now: int) -> str:
        """Why a loop stopped ticking, or "" if the host keeps it off its CPU (wait on)."""
        state = task.state()
        limit = f"limit {self.spec.hang_timeout * 1e3:.0f} ms"
        if state != "R":
            return f"asleep in a tick, state {state}; {limit}"
        cpu = task.cpu_ns()
        watched = now - suspect[1]
        if cpu is None or suspect[2] is None or cpu - suspect[2] >= SPIN_FRACTION * watched:
            return f"running without ticking; {limit}"
        if now - suspect[0] >= STARVED_LIMIT * 1e9:
            return (f"runnable but kept off its CPU by the host for longer than {STARVED_LIMIT * 1e3:.0f} ms, "
                    f"the arm on a stale torque all that time")
        return ""

    def _on_death(self, how: str, *, kill: bool = False) -> None:
        """Once: kill the child if asked, engage the fail-safe as soon as it can no longer
        run, keep the error for the caller and wake it."""
        with self._lock:
            if self._death is not None:
                return
            noticed = time.monotonic_ns()
            proc = self._proc
            if kill and proc.is_alive():
                proc.kill()
                _wait_exiting(proc)   # it cannot send a torque after that
            armed, last = bool(self._beat[HB_ARMED]), int(self._beat[HB_TICK_NS])
            clean = bool(self._beat[HB_CLOSED])   # set last, after its backend was closed
            if clean:
                done = "it had closed its backend itself (nothing left to make safe)"
            else:
                try:
                    done = self._failsafe.engage() if self._failsafe is not None else "no fail-safe"
                except Exception as err:   # say so loudly: the arm may not be safe
                    done = f"THE FAIL-SAFE FAILED ({type(err).__name__}: {err}): make the arm safe by hand"
                    log.critical("%s", done)
            self.failsafe_engaged_ns = None if clean else time.monotonic_ns()
            proc.join(1.0)
            code = proc.exitcode
            after = (noticed - last) / 1e9 if armed and last else None
            if code is not None and code < 0:
                with contextlib.suppress(ValueError):
                    how += f" (killed by {signal.Signals(-code).name})"
            elif code is not None:
                how += f" (exit code {code})"
            when = "while a loop ran" if armed else "between loop runs"
            noticed_text = f", noticed {after * 1e3:.1f} ms after its last tick" if after is not None else ""
            if clean:
                how = "exited" + how[len("died"):] if how.startswith("died") else how
            self._death = LoopProcessError(
                f"the real-time loop process {how} {when}{noticed_text}; {done}. The session is over: "
                f"start the command again (a learning run continues with --resume)",
                exitcode=code, detected_after=after, failsafe=done)
            (log.info if clean else log.error)("%s", self._death)
            self._dead.set()
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")   # the caller waiting in _wait

    def _raise_if_dead(self) -> None:
        if self._death is not None:
            raise self._death


# -- which runner for a run ---------------------------------------------------------------------------
def in_lockstep(backend: str, options: dict[str, Any]) -> bool:
    """True for a backend that runs in lockstep (the simulation without ``realtime``):
    its episodes run in the caller's process, as fast as the CPU allows."""
    return backend == "sim" and not options.get("realtime", False)


@contextlib.contextmanager
def episode_runner(config: dict[str, Any], notify: Callable[[str], None] | None = None, *,
                   factory: str = "wamctl.tasks:make_runner", realtime: bool | None = None,
                   on_backend: Callable[[Any], None] | None = None, **session: Any) -> Iterator[Any]:
    """The episode runner of a run's configuration, opened and closed around the ``with`` body.

    ``config["backend"]`` (``{"name": ..., **options}``, or None for a task that
    needs no robot) names the backend and ``factory(backend, config[, notify])``
    builds the runner (the task's, :func:`wamctl.tasks.make_runner`). A lockstep
    backend (:func:`in_lockstep`) or none runs in this process (``on_backend`` is
    then called with the opened backend, e.g. to open the simulator's viewer);
    any wall-clock backend runs in a :class:`RealtimeRunner` child (CAN start-up
    once), with ``session`` as further :class:`SessionSpec` fields (``priority``,
    ``probe``); the child's faults are told to ``notify`` with their cause as each
    episode returns. ``realtime`` forces the choice (True: a child even for lockstep).
    """
    spec = config.get("backend")
    if spec is None:
        yield build_runner(factory, None, config, notify)
        return
    options = dict(spec)
    name = options.pop("name")
    child = realtime if realtime is not None else not in_lockstep(name, options)
    if child:
        with RealtimeRunner(SessionSpec(name, options, factory, dict(config), **session), notify=notify,
                            explain=True) as runner:
            yield runner
        return
    from .backend import create_backend

    backend = create_backend(name, **options)
    with backend:
        if on_backend is not None:
            on_backend(backend)
        yield build_runner(factory, backend, config, notify)
