"""The fixed-rate control loop: read -> controller -> safety -> write, every tick.

::

    loop = ControlLoop(backend)                    # clock from backend.lockstep
    result = loop.run(JointTracking(dyn, ref), n_ticks=1500)
    result.raise_for_fault()                       # the boundary: status -> exception
    print(result.stats.as_dict())

Per tick ``k`` (all buffers preallocated; nothing in the hot path allocates
beyond the small wrappers numpy and Pinocchio return)::

    lateness_k = clock.wait()
    state      = backend.read()                    # ERROR -> backend fault
    stall      = the torque held too long already (see below)
    controller.update(k, state, tau_cmd)           # compute_k starts (skipped on a stall)
    fault      = safety.check(k, state, tau_cmd)   # compute_k ends
    stall      = ... or too long by the time the command is ready
    tau_sent   = tau_cmd, or the damping stop (clipped) if fault
    record[k] = log[k] = (t, q, dq, tau_sent)
    backend.write(tau_sent)                        # ERROR -> backend fault
    on_tick(k, state)

On a safety fault the damping stop's torque replaces the command *in the same
tick*; the loop keeps running the damping stop until every joint is slower
than ``STOP_VELOCITY`` or ``STOP_DURATION`` has passed, then calls
``backend.idle()``; Ctrl-C (KeyboardInterrupt) during a run is treated the
same way (fault ``"interrupted"``), and any other exception from a controller
or hook idles the backend at once and propagates. The torque-rate limit
also holds across runs: a run on a still active backend starts from the
command it holds (:attr:`wamctl.backend.Backend.held_command`, whichever loop
sent it; a first run after activation has no previous command, so only its
magnitude is bounded). A run may also end early and cleanly when ``until()``
says so (the hold between episodes ends that way when the next episode is
asked for). A backend fault (read or write returned ERROR) means the backend
cannot be trusted to execute commands: it is idled at once. Either way
:meth:`ControlLoop.run` *returns* (errors are status values inside the loop)
and :meth:`LoopResult.raise_for_fault` turns the fault into
:class:`wamctl.errors.SafetyFault` with the :class:`~wamctl.safety.FaultRecord`.

Running late is a fault too when it goes beyond what the arm survives
(:class:`~wamctl.stall.StallPolicy`, whose docstring derives the numbers):
while the loop runs late the backend holds the previous torque (on the real
arm the pucks keep the last current), so the loop times every *hold*, the
interval between two torque updates. A hold longer than the policy's
``H(dq)`` (a period plus 20 ms at rest, plus 4.2 ms with a joint at its velocity limit)
or ten late updates in a row at 500 Hz stop the arm in the tick that sees
it; shorter holds are ridden through and counted (``stats.stalls``). The
damping stop goes out instead of the controller's command. The policy
applies to the wall clock only: on the lockstep clock simulated time waits
for a slow tick, nothing is late.

Ticks are *executed* ticks: ``tick`` counts the controller calls, so a
reference indexed by tick lags the wall clock by the periods skipped after an
overrun (``stats.skipped_periods``; none in a lockstep run).
"""
from __future__ import annotations

import gc
import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from . import robot
from .backend import Backend, JointState, Status
from .clock import Clock, LockstepClock, WallClock
from .controllers import Controller, DampingStop
from .dynamics import ArmDynamics
from .errors import SafetyFault
from .safety import Fault, FaultRecord, SafetyLimits, SafetyMonitor
from .stall import DEFAULT_POLICY, NEVER_NS, HoldMonitor, StallPolicy

#: After a fault the damping stop runs until all |dq| < this [rad/s] ...
STOP_VELOCITY = 0.05
#: ... or for at most this long [s]; then the backend is idled.
STOP_DURATION = 0.5


#: Heartbeat of the loop in a real-time child process (:mod:`wamctl.rtsession`):
#: when set, every run writes ``beat[HB_ARMED] = 1`` while it runs and
#: ``beat[HB_TICK_NS]`` = the start of every tick on the clock's time base
#: (``time.monotonic_ns`` on the wall clock), so the parent can tell a loop that
#: stopped ticking from one between runs.
HB_ARMED, HB_TICK_NS = 0, 1
_heartbeat: np.ndarray | None = None


def set_heartbeat(beat: np.ndarray | None) -> None:
    """Publish every loop run of this process in ``beat`` (int64, shape >= (2,)), or stop (None)."""
    global _heartbeat
    if beat is not None and (beat.dtype != np.int64 or beat.shape[0] < 2):
        raise ValueError("the heartbeat must be an int64 array of at least 2 elements")
    _heartbeat = beat


@dataclass
class EpisodeLog:
    """Preallocated per-tick log the loop fills in place.

    Attributes
    ----------
    t : ndarray, shape (n_ticks,)
        Backend time of each state [s].
    q, dq : ndarray, shape (n_ticks, 7)
        Measured joint positions [rad] and velocities [rad/s].
    tau : ndarray, shape (n_ticks, 7)
        Torque sent [N m].
    n : int
        Rows filled (less than ``n_ticks`` after a fault).
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    n: int = 0

    @classmethod
    def allocate(cls, n_ticks: int) -> EpisodeLog:
        shape = (int(n_ticks), robot.N_JOINTS)
        return cls(np.zeros(int(n_ticks)), np.zeros(shape), np.zeros(shape), np.zeros(shape))

    def __len__(self) -> int:
        return len(self.t)

    def trimmed(self) -> EpisodeLog:
        """A copy holding only the filled rows."""
        n = self.n
        return EpisodeLog(self.t[:n].copy(), self.q[:n].copy(), self.dq[:n].copy(),
                          self.tau[:n].copy(), n)


@dataclass(frozen=True)
class LoopStats:
    """Timing of one run. Percentiles over all executed ticks (stop phase included).

    Attributes
    ----------
    ticks : int
        Ticks executed.
    overruns : int
        Ticks released more than half a period late.
    skipped_periods : int
        Release points dropped because the loop was a whole period late.
    lateness_us : dict
        Release lateness ``p50``, ``p99``, ``max`` [µs] (0 on the lockstep clock).
    compute_us : dict
        Controller + safety time per tick, ``p50``, ``p99``, ``max`` [µs].
    tick_us : dict
        Whole tick (read + compute + write + log), ``p50``, ``p99``, ``max`` [µs].
    period : float
        Control period [s].
    clock : str
        ``"lockstep"`` or ``"wall"``.
    sched_fifo, mlockall, gc_frozen : bool
        What the process actually had while running: SCHED_FIFO policy, locked
        memory (``VmLck`` > 0), start-up objects frozen out of the collector
        (:func:`gc.freeze`). The collector itself is always disabled during a run.
    late_events : int
        Ticks released at least one period late (a release point missed; the
        host probe's :attr:`wamctl.probe.ProbeReport.late_events` counts the same).
    stalls : int
        Late torque updates (holds longer than ``StallPolicy.late_hold``) ridden
        through; wall clock only.
    longest_hold_us : float
        Longest time between two torque updates, among the late ones [µs]
        (0: none was late; always 0 in lockstep).
    """

    ticks: int
    overruns: int
    skipped_periods: int
    lateness_us: dict[str, float]
    compute_us: dict[str, float]
    tick_us: dict[str, float]
    period: float
    clock: str
    sched_fifo: bool
    mlockall: bool
    gc_frozen: bool
    late_events: int = 0
    stalls: int = 0
    longest_hold_us: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class LoopResult:
    """What :meth:`ControlLoop.run` returns.

    Attributes
    ----------
    stats : LoopStats
    fault : Fault or None
        Why the run stopped early (None: all ticks ran).
    record : FaultRecord
        The last ticks before the end (or the fault).
    log : EpisodeLog or None
        The log passed to :meth:`ControlLoop.run`, filled.
    ticks_run : int
        Controller ticks executed (== n_ticks without a fault).
    final_state : JointState
        Measured after the run (and the damping stop).
    late : ndarray, shape (n, 2), int64
        Wall clock: every tick released at least one period late, as
        ``(release time, lateness)`` [ns] on the clock's time base
        (``time.monotonic_ns``: the host probe's).
    holds : ndarray, shape (m, 2), int64
        Wall clock: every late torque update, as ``(write time, hold)`` [ns].
    """

    stats: LoopStats
    fault: Fault | None
    record: FaultRecord
    log: EpisodeLog | None = None
    ticks_run: int = 0
    final_state: JointState = field(default_factory=JointState)
    late: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    holds: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))

    @property
    def ok(self) -> bool:
        return self.fault is None

    def raise_for_fault(self) -> LoopResult:
        """Raise :class:`~wamctl.errors.SafetyFault` if the run faulted; else return self."""
        if self.fault is not None:
            raise SafetyFault(self.fault, self.record)
        return self


def _percentiles(ns: np.ndarray) -> dict[str, float]:
    if ns.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    p50, p99 = np.percentile(ns, [50, 99])
    return {"p50": round(float(p50) / 1e3, 3), "p99": round(float(p99) / 1e3, 3),
            "max": round(float(ns.max()) / 1e3, 3)}


def _memory_locked() -> bool:
    """True if this process has locked pages (``VmLck`` in /proc/self/status)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmLck:"):
                    return int(line.split()[1]) > 0
    except OSError:
        pass
    return False


def _sched_fifo() -> bool:
    try:
        return os.sched_getscheduler(0) == os.SCHED_FIFO
    except (AttributeError, OSError):
        return False


class ControlLoop:
    """Runs controllers against a backend at a fixed rate, with safety in between.

    Parameters
    ----------
    backend : Backend
        Opened (``run`` activates it if needed).
    dynamics : ArmDynamics, optional
        For the damping stop (default: the packaged WAM model).
    limits : SafetyLimits, optional
        Default limits from :mod:`wamctl.robot`.
    clock : Clock, optional
        Default: :class:`LockstepClock` for a lockstep backend, else
        :class:`WallClock` at ``backend.period``.
    record_ticks : int
        Length of the fault record.
    stall : StallPolicy or None
        When running late stops the arm (fault ``"overrun"``); ``None`` only
        counts (a benchmark of an overloaded host, never a run that moves a
        real arm).
    """

    def __init__(self, backend: Backend, dynamics: ArmDynamics | None = None,
                 limits: SafetyLimits | None = None, clock: Clock | None = None,
                 record_ticks: int = 50, stall: StallPolicy | None = DEFAULT_POLICY) -> None:
        self.backend = backend
        self.dynamics = dynamics if dynamics is not None else ArmDynamics()
        self.limits = limits if limits is not None else SafetyLimits()
        if clock is None:
            clock = LockstepClock(backend.period) if backend.lockstep else WallClock(backend.period)
        if not math.isclose(clock.period, backend.period, rel_tol=1e-9):
            raise ValueError(f"clock period {clock.period} s differs from the backend's "
                             f"{backend.period} s")
        self.clock = clock
        self.period = backend.period
        self.safety = SafetyMonitor(self.limits, self.period)
        self.stop = DampingStop(self.dynamics)
        self.record_ticks = int(record_ticks)
        self.stall = stall
        self._tau_cmd = np.zeros(robot.N_JOINTS)
        self._tau_sent = np.zeros(robot.N_JOINTS)

    def run(self, controller: Controller, n_ticks: int, *,
            on_tick: Callable[[int, JointState], None] | None = None,
            log: EpisodeLog | None = None, until: Callable[[], bool] | None = None) -> LoopResult:
        """Run ``controller`` for ``n_ticks`` ticks (fewer if a fault stops it).

        Parameters
        ----------
        controller : Controller
        n_ticks : int
            Ticks to run (duration ``n_ticks * period`` s).
        on_tick : callable (tick, state) -> None, optional
            Called after each write (tasks record the ball here). Must not
            raise; keep it allocation-free.
        log : EpisodeLog, optional
            Filled with up to ``len(log)`` rows.
        until : callable () -> bool, optional
            Asked after every tick; the run ends cleanly (no fault, the backend
            still active and holding the last command) after the first tick for
            which it returns True. Keep it cheap (a flag in shared memory).

        Returns
        -------
        LoopResult
            Never raises for faults; call :meth:`LoopResult.raise_for_fault`.
        """
        n_ticks = int(n_ticks)
        if n_ticks < 1:
            raise ValueError(f"n_ticks must be >= 1, got {n_ticks}")
        backend, clock, safety = self.backend, self.clock, self.safety
        record = FaultRecord(self.record_ticks)  # per run: results keep their own
        backend.open()
        backend.activate()
        # a backend still active holds the last command a loop sent it (this one's or
        # another's); one (re)activated since holds none and starts from zero torque
        previous = backend.held_command
        stop_ticks = max(1, math.ceil(STOP_DURATION / self.period))
        capacity = n_ticks + stop_ticks
        lateness = np.zeros(capacity, dtype=np.int64)
        started = np.zeros(capacity, dtype=np.int64)
        compute = np.zeros(capacity, dtype=np.int64)
        whole = np.zeros(capacity, dtype=np.int64)
        tau_cmd, tau_sent = self._tau_cmd, self._tau_sent
        rows = log if log is not None else EpisodeLog.allocate(0)
        rows.n = 0
        log_rows = len(rows)

        state = backend.read()
        fault: Fault | None = None
        if backend.read_status() is Status.ERROR:
            fault = self._backend_fault(0, state)
        else:
            controller.reset(state)
            self.stop.reset(state)
            # the first new command must not jump away from the one the backend holds
            safety.reset(state, previous)

        gc_was_enabled = gc.isenabled()
        gc.disable()  # a gen-1 collection is ~1 ms: never inside a tick
        now_ns = clock.now_ns
        # only wall time can run late: a lockstep tick that takes long (a loaded
        # host) delays nothing, simulated time waits for it
        policy = self.stall if clock.realtime else None
        hold = HoldMonitor(policy, self.period, capacity)
        late_ns = hold.late_ns
        # the hold of the last torque starts when it is handed to the backend (none
        # yet: never late); on the lockstep clock late_ns is NEVER_NS, so nothing is
        written = NEVER_NS
        beat = _heartbeat
        executed = 0
        k = 0
        try:
            if beat is not None:
                beat[HB_ARMED] = 1
            clock.start()
            try:
                while fault is None and k < n_ticks:
                    lateness[k] = clock.wait()
                    t0 = now_ns()
                    started[k] = t0
                    if beat is not None:
                        beat[HB_TICK_NS] = t0
                    state = backend.read()
                    if backend.read_status() is Status.ERROR:
                        fault = self._backend_fault(k, state)
                        break
                    t1 = now_ns()
                    if t1 - written > late_ns:   # released late: held too long already?
                        fault = hold.before(k, state, record, t1 - written)
                    if fault is None:
                        controller.update(k, state, tau_cmd)
                        fault = safety.check(k, state, tau_cmd)
                    t2 = now_ns()
                    if t2 - written > late_ns:   # this update is late: within the policy?
                        fault = hold.after(k, state, record, safety, tau_cmd, t2, t2 - written, fault)
                    else:
                        hold.in_a_row = 0
                    written = t2
                    if fault is None:
                        np.copyto(tau_sent, tau_cmd)
                    else:  # same tick: the damping stop goes out instead
                        self.stop.update(k, state, tau_sent)
                        safety.clip(tau_sent)
                    # record before writing: a lockstep write may advance the state
                    record.push(k, state, tau_cmd, tau_sent)
                    if k < log_rows:
                        rows.t[k] = state.t
                        rows.q[k] = state.q
                        rows.dq[k] = state.dq
                        rows.tau[k] = tau_sent
                        rows.n = k + 1
                    status = backend.write(tau_sent)
                    backend.held_command = tau_sent
                    safety.sent(tau_sent)
                    if on_tick is not None:
                        on_tick(k, state)
                    compute[k] = t2 - t1
                    whole[k] = now_ns() - t0
                    k += 1
                    if fault is None and status is Status.ERROR:
                        fault = self._backend_fault(k - 1, state)
                    elif until is not None and fault is None and until():
                        break
            except KeyboardInterrupt:  # the operator stops the arm: a fault, damped
                fault = Fault.interrupted(k, state.t)
            except BaseException:
                backend.idle()  # a bug in a controller or hook: never leave torques on
                raise
            ticks_run = k
            executed = k
            if fault is not None:
                if fault.quantity in _DAMPED_FAULTS:
                    executed = self._damping_stop(k, stop_ticks, lateness, started, compute, whole)
                backend.idle()
            final = backend.read().copy()
        finally:
            if beat is not None:
                beat[HB_ARMED] = 0
            if gc_was_enabled:
                gc.enable()
        if fault is not None and clock.realtime:   # when, on the host probe's time base
            at = int(started[fault.tick]) if fault.tick < capacity else 0
            fault = replace(fault, wall_ns=at or now_ns())
        period_ns = round(self.period * 1e9)
        late_ticks = np.flatnonzero(lateness[:executed] >= period_ns) if clock.realtime else np.zeros(0, int)
        stats = LoopStats(
            ticks=executed, overruns=clock.overruns, skipped_periods=clock.skipped_periods,
            lateness_us=_percentiles(lateness[:executed]),
            compute_us=_percentiles(compute[:executed]),
            tick_us=_percentiles(whole[:executed]),
            period=self.period, clock="wall" if clock.realtime else "lockstep",
            sched_fifo=_sched_fifo(), mlockall=_memory_locked(),
            gc_frozen=gc.get_freeze_count() > 0,
            late_events=int(late_ticks.size), stalls=hold.ridden,
            longest_hold_us=round(hold.longest / 1e3, 3),
        )
        late = np.stack([started[late_ticks], lateness[late_ticks]], axis=1).astype(np.int64)
        return LoopResult(stats, fault, record, log, ticks_run, final, late, hold.events())

    def _damping_stop(self, k: int, stop_ticks: int, lateness: np.ndarray, started: np.ndarray,
                      compute: np.ndarray, whole: np.ndarray) -> int:
        """Run the damping stop after a safety fault; return the total ticks executed."""
        backend, clock, tau = self.backend, self.clock, self._tau_sent
        now_ns = clock.now_ns
        beat = _heartbeat
        for _ in range(stop_ticks):
            lateness[k] = clock.wait()
            t0 = now_ns()
            started[k] = t0
            if beat is not None:
                beat[HB_TICK_NS] = t0
            state = backend.read()
            if backend.read_status() is Status.ERROR:
                break
            if not (np.isfinite(state.q).all() and np.isfinite(state.dq).all()):
                break  # cannot stop what we cannot measure: idle
            if np.abs(state.dq).max() < STOP_VELOCITY:
                break
            t1 = now_ns()
            self.stop.update(k, state, tau)
            self.safety.clip(tau)
            t2 = now_ns()
            status = backend.write(tau)
            backend.held_command = tau
            compute[k] = t2 - t1
            whole[k] = now_ns() - t0
            k += 1
            if status is Status.ERROR:
                break
        return k

    def _backend_fault(self, tick: int, state: JointState) -> Fault:
        bf = self.backend.fault
        if bf is None:
            return Fault.from_backend(tick, state.t, "error", "backend returned ERROR without a reason")
        return Fault.from_backend(tick, state.t, bf.kind, bf.message, bf.joint)


#: Faults after which the damping stop runs (the backend still works).
_DAMPED_FAULTS = frozenset({"position", "velocity", "torque", "torque_rate", "non_finite",
                            "interrupted", "overrun"})
