"""The host probe of a whole session, read as it runs and sliced into windows.

:class:`~wamctl.probe.HostProbe` covers one window: it starts a probe, waits
for cyclictest's full-second alignment (up to 1.1 s) and reads the result when
the probe exits. A real-time session (:mod:`wamctl.rtsession`) runs many
episodes, so it starts **one** probe for its whole life and cuts each episode's
window out of the stream:

``cyclictest -v -N`` (rt-tests)
    prints every wake-up as ``thread:cycle:lateness_ns`` from its main thread
    every 10 ms (``-u``: unbuffered). A line carries no time stamp, but the
    schedule is known: thread *n*'s first release point is the full second
    ``S`` it aligned to plus ``--secaligned``'s offset plus one period, and after
    a wake-up ``L`` late the next release point is the first one not before the
    wake-up, ``T max(1, ceil(L / T))`` later (cyclictest's ``while (now > next)
    next += interval``). So wake time = release point + lateness, exactly, in
    nanoseconds. ``S`` is what :func:`wamctl.probe._next_full_second` predicts
    from the moment the threads went SCHED_FIFO, checked against the arrival
    of the first lines (a line cannot arrive before its wake-up, nor ~1 s after).
``python -m wamctl.pyprobe --stream``
    prints ``wake_ns lateness_ns`` per wake-up (:mod:`wamctl.pyprobe`).

A reader thread of the parent parses the stream (about 1,000 lines a second,
a few ms of CPU per second). It keeps every wake-up later than
:data:`~wamctl.probe.TRIGGER_FRACTION` of a period (sparse: these attribute
faults at any moment, :func:`wamctl.attribution.attribute`) and, while a
window is open, every sample of it (16 bytes each: the window's exact p99 and
maximum). Between windows nothing else accumulates, so a session that waits for
an hour between episodes holds only its late wake-ups.
"""
from __future__ import annotations

import logging
import math
import os
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from array import array
from typing import IO

import numpy as np

from .clock import GRID_OFFSET
from .probe import (
    LEAD_FRACTION,
    PROBES,
    SPIKE_CAPACITY,
    START_TIMEOUT,
    STOP_TIMEOUT,
    TRIGGER_FRACTION,
    ProbeReport,
    _fifo_threads,
    _next_full_second,
    unavailable,
)

log = logging.getLogger(__name__)

#: How long :meth:`SessionProbe.window` waits for the stream to pass a window's end [s]
#: (cyclictest prints every 10 ms; beyond this the window ends where the stream did).
CATCH_UP_TIMEOUT = 1.0


def next_release(release_ns: int, lateness_ns: int, period_ns: int) -> int:
    """The release point after a wake-up ``lateness_ns`` late at ``release_ns``: the first
    one on the grid not before the wake-up (cyclictest and :class:`~wamctl.clock.WallClock`
    skip the ones they missed)."""
    return release_ns + period_ns * max(1, -(-lateness_ns // period_ns))


def nearest_rank_us(lateness_ns: np.ndarray, q: float) -> float:
    """The ``q``-th percentile [µs, whole] of lateness samples [ns], nearest rank (as
    :func:`wamctl.probe.lateness_percentile` of 1 µs bins); NaN without samples."""
    if lateness_ns.size == 0:
        return math.nan
    values = np.sort(lateness_ns // 1000)
    rank = max(1, math.ceil(q / 100.0 * values.size))
    return float(values[rank - 1])


class CyclictestStream:
    """cyclictest's verbose lines -> ``(wake_ns, lateness_ns, cpu)``, given the anchor.

    Parameters
    ----------
    first_release_ns : int
        Thread 0's (and every thread's, ``-d 0``) first release point [ns].
    period_ns : int
    cpus : tuple of int
        Thread *n* runs on ``cpus[n % len(cpus)]`` (``-a``, round robin).
    """

    def __init__(self, first_release_ns: int, period_ns: int, cpus: tuple[int, ...]) -> None:
        self.period_ns = int(period_ns)
        self.cpus = cpus
        self.release: dict[int, int] = {}
        self.cycle: dict[int, int] = {}
        self.first_release_ns = int(first_release_ns)
        #: a cycle came out of order (cyclictest's buffer overran): times are lost from there
        self.broken = ""

    def shift(self, ns: int) -> None:
        """Move the anchor (and every thread's schedule) by ``ns`` (a corrected full second)."""
        self.first_release_ns += ns
        for n in self.release:
            self.release[n] += ns

    def parse(self, line: str) -> tuple[int, int, int] | None:
        """One ``thread:cycle:lateness`` line -> ``(wake_ns, lateness_ns, cpu)`` (None: not a sample)."""
        parts = line.split(":")
        if len(parts) != 3:
            return None
        try:
            n, c, late = int(parts[0]), int(parts[1]), int(parts[2])
        except ValueError:
            return None
        expected = self.cycle.get(n, 0)
        if c != expected and not self.broken:
            self.broken = f"cyclictest thread {n} skipped from cycle {expected} to {c}"
        self.cycle[n] = c + 1
        release = self.release.get(n, self.first_release_ns)
        late = max(0, late)
        self.release[n] = next_release(release, late, self.period_ns)
        return release + late, late, self.cpus[n % len(self.cpus)]

    def passed(self, threads: int) -> int:
        """Up to when every thread's wake-ups are known [ns] (its next release point)."""
        if len(self.release) < threads:
            return self.first_release_ns
        return min(self.release.values())


class SessionProbe:
    """One independent probe for a session's whole life, cut into windows.

    ::

        probe = SessionProbe(0.002, priority=81).start()
        probe.open(t0)                       # an episode begins
        ...
        report = probe.window(t1)            # its ProbeReport [t0, t1]
        gap = probe.since(t_prev, t1)        # late wake-ups since t_prev (attribution)
        probe.stop()

    Parameters are those of :class:`~wamctl.probe.HostProbe`.
    """

    def __init__(self, period: float = 0.002, priority: int = 80, tool: str = "auto",
                 cpus: object = None) -> None:
        if tool not in ("auto", *PROBES):
            raise ValueError(f"probe must be one of auto, {', '.join(PROBES)}; got {tool!r}")
        if not 1e-4 <= period <= 0.1:
            raise ValueError(f"probe period must be in [0.0001, 0.1] s, got {period!r}")
        self.period = float(period)
        self.period_ns = round(self.period * 1e9)
        self.priority = int(priority)
        self.tool = ("cyclictest" if shutil.which("cyclictest") else "python") if tool == "auto" else tool
        chosen = os.sched_getaffinity(0) if cpus is None else cpus
        self.cpus = tuple(sorted(int(c) for c in chosen))   # type: ignore[attr-defined]
        if not self.cpus:
            raise ValueError("the probe needs at least one CPU")
        self.trigger_ns = max(1000, round(TRIGGER_FRACTION * self.period_ns))
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Condition()
        self._stream: CyclictestStream | None = None
        self._threads = 1
        self._start_ns = 0
        self._passed = 0            # the stream's samples are complete up to here [ns]
        self._ended: int | None = None   # the probe stopped delivering at [ns]
        self._errors: list[str] = []
        self._fifo = True
        #: late wake-ups (wake, lateness, cpu) of the whole session [ns]
        self._late = array("q")
        self._late_dropped = 0
        #: the open window: its start, and its samples (wake, lateness) [ns]
        self._open: int | None = None
        self._samples = array("q")
        self._cpu = array("q")

    @property
    def period_us(self) -> int:
        return round(self.period * 1e6)

    @property
    def offset_us(self) -> int:
        """Release points at ``k T + offset`` (the loop's grid, ``LEAD_FRACTION`` ahead)."""
        return round((GRID_OFFSET - LEAD_FRACTION) * self.period * 1e6) % self.period_us

    @property
    def aligned(self) -> bool:
        return 1_000_000 % self.period_us == 0

    @property
    def running(self) -> bool:
        return self._proc is not None and self._ended is None

    # -- life cycle --------------------------------------------------------------------------
    def _command(self) -> list[str]:
        if self.tool == "cyclictest":
            aligned = [f"--secaligned={self.offset_us}"] if self.aligned else []
            return ["cyclictest", "-m", "-p", str(self.priority), "-i", str(self.period_us), "-d", "0",
                    "-t", str(len(self.cpus)), f"-a{','.join(map(str, self.cpus))}", *aligned, "-q",
                    "-v", "-u", "-N"]
        return [sys.executable, "-m", "wamctl.pyprobe", "--stream", "--period-us", str(self.period_us),
                "--priority", str(self.priority), "--offset-us", str(self.offset_us)]

    def start(self) -> SessionProbe:
        """Start the probe and its reader; a probe that cannot start is reported, not fatal."""
        if self._proc is not None or self._ended is not None:
            raise RuntimeError("session probe already started")
        try:
            self._proc = subprocess.Popen(self._command(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True, bufsize=1)
        except OSError as err:
            return self._fail(f"{self.tool} could not start: {err}")
        proc = self._proc
        assert proc.stdout is not None
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            if proc.poll() is not None:
                err_text = proc.stderr.read() if proc.stderr else ""
                return self._fail(f"{self.tool} exited at start (code {proc.returncode}): {err_text.strip()[-300:]}")
            if self.tool == "cyclictest":
                if _fifo_threads(proc.pid) >= len(self.cpus):
                    seen = time.monotonic_ns()
                    second = _next_full_second(seen) if self.aligned else seen
                    if not self.aligned:
                        self._errors.append(f"the probe's grid is not the loop's: cyclictest aligns to full "
                                            f"seconds, which a {self.period_us} µs period does not divide")
                    first = second + self.offset_us * 1000 + self.period_ns
                    self._stream = CyclictestStream(first, self.period_ns, self.cpus)
                    self._threads = len(self.cpus)
                    self._start_ns = second
                    self._passed = second
                    break
                time.sleep(0.001)
            else:
                ready, _, _ = select.select([proc.stdout], [], [], 0.05)
                if ready:
                    line = proc.stdout.readline()
                    if line.startswith("ready"):
                        fields = line.split()
                        self._start_ns = self._passed = int(fields[1])
                        self._fifo = len(fields) < 3 or fields[2] == "fifo"
                        if not self._fifo:
                            self._errors.append("the python probe was refused SCHED_FIFO: it measures "
                                                "SCHED_OTHER")
                        break
            if time.monotonic() > deadline:
                self._kill()
                return self._fail(f"{self.tool} did not start measuring within {START_TIMEOUT:.0f} s")
        self._reader = threading.Thread(target=self._read, args=(proc.stdout,), name="wamctl-probe-reader",
                                        daemon=True)
        self._reader.start()
        return self

    def _fail(self, why: str) -> SessionProbe:
        log.warning("host probe: %s", why)
        self._errors.append(why)
        self._ended = self._start_ns = self._passed = time.monotonic_ns()
        self.tool = "none"
        self._proc = None
        return self

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    def stop(self) -> None:
        """Stop the probe (idempotent)."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self._reader is not None:
            self._reader.join(STOP_TIMEOUT)
        with self._lock:
            if self._ended is None:
                self._ended = time.monotonic_ns()
            self._lock.notify_all()
        for stream in (proc.stdout, proc.stderr) if proc is not None else ():
            if stream is not None:
                stream.close()

    def __enter__(self) -> SessionProbe:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the reader thread -------------------------------------------------------------------
    def _read(self, out: IO[str]) -> None:
        stream = self._stream
        trigger = self.trigger_ns
        checked = stream is None
        for line in out:
            if stream is not None:
                sample = stream.parse(line)
                if sample is None:
                    continue
                if not checked:   # the anchor: a line cannot come before its wake-up, nor a second late
                    checked = True
                    arrived = time.monotonic_ns()
                    while sample[0] > arrived:
                        stream.shift(-1_000_000_000)
                        sample = (sample[0] - 1_000_000_000, sample[1], sample[2])
                    while arrived - sample[0] > 500_000_000:
                        stream.shift(1_000_000_000)
                        sample = (sample[0] + 1_000_000_000, sample[1], sample[2])
                wake, late, cpu = sample
                passed = stream.passed(self._threads)
            else:
                fields = line.split()
                if len(fields) != 2:
                    continue
                try:
                    wake, late = int(fields[0]), int(fields[1])
                except ValueError:
                    continue
                cpu = -1
                passed = wake
            with self._lock:
                if late > trigger:
                    if len(self._late) < 3 * SPIKE_CAPACITY:
                        self._late.extend((wake, late, cpu))
                    else:
                        self._late_dropped += 1
                if self._open is not None and wake >= self._open:
                    self._samples.extend((wake, late))
                    self._cpu.append(cpu)
                self._passed = max(self._passed, passed)
                self._lock.notify_all()
        with self._lock:
            if stream is not None and stream.broken:
                self._errors.append(stream.broken)
            if self._ended is None:
                self._ended = time.monotonic_ns()
                if self._proc is not None:
                    self._errors.append(f"{self.tool} stopped during the session; windows after that are "
                                        f"not covered")
            self._lock.notify_all()

    # -- windows ------------------------------------------------------------------------------
    def open(self, start_ns: int) -> None:
        """A window begins at ``start_ns`` [ns, monotonic]: keep its samples."""
        with self._lock:
            self._open = int(start_ns)
            self._samples = array("q")
            self._cpu = array("q")

    def _wait_past(self, end_ns: int) -> int:
        """Until the stream is complete up to ``end_ns``; returns how far it is."""
        deadline = time.monotonic() + CATCH_UP_TIMEOUT
        with self._lock:
            while self._passed < end_ns and self._ended is None and time.monotonic() < deadline:
                self._lock.wait(0.01)
            return min(end_ns, self._passed) if self._ended is None else min(end_ns, self._ended, self._passed)

    def window(self, end_ns: int) -> ProbeReport:
        """The report of the open window, from :meth:`open`'s start to ``end_ns``; closes it."""
        start = self._open if self._open is not None else end_ns
        if self.tool == "none":
            self._open = None
            return unavailable(self.period, "; ".join(self._errors) or "no probe")
        covered = self._wait_past(end_ns)
        with self._lock:
            samples = np.frombuffer(self._samples, dtype=np.int64).reshape(-1, 2).copy()
            cpus = np.frombuffer(self._cpu, dtype=np.int64).copy()
            self._open = None
            self._samples, self._cpu = array("q"), array("q")
            errors = list(self._errors)
        inside = samples[:, 0] <= end_ns
        samples, cpus = samples[inside], cpus[inside]
        if covered < end_ns:
            errors.append(f"the probe's stream ends {(end_ns - covered) / 1e6:.1f} ms before the window")
        late = samples[:, 1]
        keep = late > self.trigger_ns
        wakeups = np.column_stack([samples[keep], cpus[keep]]).astype(np.int64).reshape(-1, 3)
        return ProbeReport(self.tool, self.period, int(max(start, self._start_ns)), int(covered), int(late.size),
                           nearest_rank_us(late, 99.0), float(late.max() // 1000) if late.size else math.nan,
                           wakeups, 0, self._fifo, tuple(errors),
                           self.cpus if self.tool == "cyclictest" else ())

    def since(self, start_ns: int, end_ns: int) -> ProbeReport:
        """The late wake-ups from ``start_ns`` to ``end_ns`` (for attribution; no percentiles)."""
        if self.tool == "none":
            return unavailable(self.period, "; ".join(self._errors) or "no probe")
        covered = self._wait_past(end_ns)
        with self._lock:
            late = np.frombuffer(self._late, dtype=np.int64).reshape(-1, 3).copy()
            dropped = self._late_dropped
        late = late[(late[:, 0] >= start_ns) & (late[:, 0] <= end_ns)]
        begin = max(int(start_ns), self._start_ns)
        return ProbeReport(self.tool, self.period, begin, int(covered), 0, math.nan, math.nan, late, dropped,
                           self._fifo, tuple(self._errors), self.cpus if self.tool == "cyclictest" else ())

    def forget(self, before_ns: int) -> None:
        """Drop the late wake-ups before ``before_ns`` (nothing will be attributed there)."""
        with self._lock:
            late = np.frombuffer(self._late, dtype=np.int64).reshape(-1, 3)
            keep = late[late[:, 0] >= before_ns]
            self._late = array("q", keep.ravel().tolist())
