"""The host probe: its statistics and the attribution of faults on synthetic data (pure
functions), and both probes as processes (what they report, never how fast the host is)."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wamctl.attribution import attribute, match_events
from wamctl.probe import (
    HostProbe,
    ProbeReport,
    held_stretches,
    lateness_percentile,
    parse_cyclictest,
    unavailable,
)
from wamctl.probestream import CyclictestStream, SessionProbe, nearest_rank_us, next_release

MS = 1_000_000
PERIOD_US = 2000


def _realtime_allowed() -> bool:
    import os
    import resource

    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0


#: The probes as processes need SCHED_FIFO (root or an RLIMIT_RTPRIO); without it they
#: report why (tool "none", or a note) and these tests would only see that.
needs_fifo = pytest.mark.skipif(not _realtime_allowed(), reason="SCHED_FIFO not permitted here")


def _split(samples_us: np.ndarray, limit: int = PERIOD_US) -> tuple[dict[int, int], np.ndarray]:
    """Samples as a probe keeps them: 1 µs bins below ``limit``, exact values beyond."""
    below = samples_us[samples_us < limit]
    values, counts = np.unique(below, return_counts=True)
    return dict(zip(values.tolist(), counts.tolist())), samples_us[samples_us >= limit]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 60_000), min_size=1, max_size=400), st.floats(0, 100))
def test_the_percentile_of_histogram_plus_tail_is_the_nearest_rank_of_the_samples(samples, q):
    samples_us = np.array(samples)
    histogram, beyond = _split(samples_us)
    got = lateness_percentile(histogram, beyond, q)
    ordered = np.sort(samples_us)
    rank = max(1, math.ceil(q / 100 * len(ordered)))
    assert got == ordered[rank - 1]
    # agrees with numpy's definition of the same thing
    assert got == np.percentile(samples_us, q, method="inverted_cdf")


def test_no_samples_give_nan():
    assert math.isnan(lateness_percentile({}, np.array([]), 99))


def test_cyclictest_output_is_parsed_over_all_threads():
    stdout = ("# /dev/cpu_dma_latency set to 0us\nT: 0 ( 9) P:80 I:2000 C:  1500 Min: 10 Act: 22 Avg: 25 "
              "Max: 4290\n\nT: 1 Spike:    8295: TS:   3768672115\nT: 0 Spike:     219: TS:   1175655772\n"
              "T: 0 Spike:    4290: TS:   1175659843\nspikes = 4\n")
    report = {"thread": {"0": {"histogram": {"10": 4, "25": 1494}, "cycles": 1500, "max": 4290},
                         "1": {"histogram": {"25": 6, "30": 1}, "cycles": 8, "max": 8295}}}
    cycles, histogram, spikes, total, worst = parse_cyclictest(stdout, report)
    assert (cycles, worst, total) == (1508, 8295, 4)
    assert histogram == {10: 4, 25: 1500, 30: 1}
    assert spikes == [(1175655772, 219, 0), (1175659843, 4290, 0), (3768672115, 8295, 1)]


def test_a_stall_seen_on_two_cpus_is_one_late_event():
    wakeups = np.array([[10 * MS, 8 * MS, 0], [10 * MS + 30_000, 8 * MS, 1],    # both CPUs: [2, 10]
                        [20 * MS, 2 * MS, 0],                                   # one CPU:  [18, 20]
                        [30 * MS, 1 * MS, 1],                                   # < a period
                        [41 * MS, 3 * MS, 1], [43 * MS, 4 * MS, 0]], dtype=np.int64)   # [38, 43]
    np.testing.assert_array_equal(held_stretches(wakeups, 2 * MS),
                                  [[10 * MS + 30_000, 8 * MS + 30_000], [20 * MS, 2 * MS], [43 * MS, 5 * MS]])
    assert _report(wakeups).late_events == 3
    assert held_stretches(np.zeros((0, 3)), 1).shape == (0, 2)


def _report(wakeups, start=0, end=10**12, period=0.002):
    w = np.array(wakeups, dtype=np.int64)
    return ProbeReport("cyclictest", period, start, end, 1000, 50.0, 5000.0, w.reshape(len(w), -1))


def test_late_events_are_wakeups_at_least_one_period_late():
    report = _report([(10 * MS, 300_000), (20 * MS, 2 * MS), (30 * MS, 5 * MS), (40 * MS, 1_999_999)])
    assert report.late_events == 2 and report.late.tolist() == [[20 * MS, 2 * MS], [30 * MS, 5 * MS]]
    assert report.summary() == {"late_events": 2, "p99_us": 50.0, "max_us": 5000.0}
    d = report.as_dict()
    assert d["late"] == [[0.02, 2000.0], [0.03, 5000.0]] and d["tool"] == "cyclictest"
    json.dumps(d)
    dropped = ProbeReport("python", 0.002, 0, 1, 10, 1.0, 1.0, report.wakeups, dropped=3)
    assert dropped.late_events == 5   # dropped ones counted as late: an upper bound
    none = unavailable(0.002, "no probe")
    assert none.tool == "none" and none.summary() == {"late_events": 0, "p99_us": None, "max_us": None}


WINDOW = (0, 10**12)


@settings(max_examples=200, deadline=None)
@given(stall_at=st.integers(100 * MS, 900 * MS), stall=st.integers(3 * MS, 60 * MS),
       probe_phase=st.integers(0, 2 * MS - 1), offset=st.integers(-10**9, 10**9))
def test_a_host_stall_the_probe_lived_through_is_the_hosts(stall_at, stall, probe_phase, offset):
    """Model: the host freezes both processes during [a, a + D]. The probe's first
    deadline inside the stall wakes at a + D; the loop notices at a + D with a hold of
    about D. Whatever the phase, that is the host's; shifting all times changes nothing."""
    a, d = stall_at, stall
    first = a + (probe_phase - a) % (2 * MS)          # the probe's first deadline in [a, a + 2 ms)
    wakeups = [(a + d, a + d - first)] if first <= a + d else []
    when, span = a + d + 50_000, d + 100_000         # the loop's read just after, its hold
    got = attribute(when + offset, span, np.array(wakeups, dtype=np.int64).reshape(-1, 2) + [offset, 0],
                    (WINDOW[0] + offset, WINDOW[1] + offset), slack_ns=2 * MS)
    assert got.cause == "host" and got.probe_late_us is not None


@settings(max_examples=100, deadline=None)
@given(when=st.integers(100 * MS, 900 * MS), span=st.integers(0, 30 * MS),
       far=st.integers(5 * MS, 50 * MS), before=st.booleans())
def test_a_stall_the_probe_did_not_see_is_ours(when, span, far, before):
    slack = 2 * MS
    other = when - span - slack - far if before else when + slack + far + 3 * MS
    wakeups = np.array([[other, 3 * MS]], dtype=np.int64)   # held [other - 3 ms, other]
    assert attribute(when, span, wakeups, WINDOW, slack_ns=slack).cause == "ours"
    assert attribute(when, span, np.zeros((0, 2), dtype=np.int64), WINDOW, slack_ns=slack).cause == "ours"


def test_no_probe_at_that_moment_is_unknown_and_overlap_bounds_are_inclusive():
    wakeups = np.array([[50 * MS, 4 * MS]], dtype=np.int64)   # held [46, 50] ms
    assert attribute(60 * MS, 5 * MS, wakeups, (58 * MS, 100 * MS)).cause == "unknown"
    assert attribute(60 * MS, 5 * MS, wakeups, (0, 59 * MS)).cause == "unknown"
    assert attribute(55 * MS, 5 * MS, wakeups, WINDOW).cause == "host"        # touches at 50 ms
    assert attribute(55 * MS, 4 * MS, wakeups, WINDOW).cause == "ours"        # [51, 55] ms
    assert attribute(55 * MS, 4 * MS, wakeups, WINDOW, slack_ns=MS).cause == "host"
    assert attribute(45 * MS, 0, wakeups, WINDOW, slack_ns=MS).cause == "host"  # starts at 46
    assert attribute(44 * MS, 0, wakeups, WINDOW, slack_ns=MS).cause == "ours"
    counts = match_events(np.array([[48 * MS, 2 * MS], [80 * MS, 2 * MS]]), wakeups, WINDOW)
    assert counts == {"host": 1, "ours": 1, "unknown": 0}


# -- the probes as processes ------------------------------------------------------------------------
def _check(report, tool, seconds):
    assert report.tool == tool and not report.errors, report.errors
    assert report.samples >= 1 and report.end_ns > report.start_ns
    # the window is the time between start and stop: at least what we slept
    assert (report.end_ns - report.start_ns) / 1e9 >= seconds
    assert math.isfinite(report.p99_us) and report.p99_us <= report.max_us
    assert report.wakeups.shape[1] == 3 and (report.wakeups[:, 1] > 200_000).all()
    assert ((report.wakeups[:, 0] >= report.start_ns - 10 * MS)
            & (report.wakeups[:, 0] <= report.end_ns + 10 * MS)).all()
    json.dumps(report.as_dict())


@needs_fifo
@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="cyclictest (rt-tests) not installed")
def test_cyclictest_probe_reports_its_window_with_a_thread_per_cpu():
    import os

    cpus = sorted(os.sched_getaffinity(0))
    with HostProbe(0.002, priority=10, tool="cyclictest") as probe:
        time.sleep(0.3)
    _check(probe.report, "cyclictest", 0.3)
    assert probe.report.cpus == tuple(cpus) and set(probe.report.wakeups[:, 2]) <= set(cpus)
    assert probe.report.start_ns % 1_000_000_000 == 0      # on the loop's grid from a full second
    # release points 250 µs before the loop's, which are at k 2 ms + 500 µs
    assert set(((probe.report.wakeups[:, 0] - probe.report.wakeups[:, 1]) // 1000) % 2000) <= {250}
    # each thread sleeps on 2 ms deadlines: about 150 wake-ups each in 0.3 s (skips only lower it)
    assert probe.report.samples <= len(cpus) * (0.3 + 1.0) / 0.002
    with HostProbe(0.002, priority=10, tool="cyclictest", cpus=[cpus[0]]) as one:
        time.sleep(0.1)
    assert one.report.cpus == (cpus[0],) and set(one.report.wakeups[:, 2]) <= {cpus[0]}


@needs_fifo
def test_python_probe_reports_its_window():
    with HostProbe(0.002, priority=10, tool="python") as probe:
        time.sleep(0.3)
    _check(probe.report, "python", 0.3)


def test_auto_takes_cyclictest_where_installed(monkeypatch):
    assert HostProbe().tool == ("cyclictest" if shutil.which("cyclictest") else "python")
    monkeypatch.setenv("PATH", "/nonexistent")
    assert HostProbe().tool == "python"


def test_a_probe_that_cannot_start_is_reported_not_fatal(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    probe = HostProbe(tool="cyclictest").start()
    report = probe.stop()
    assert report.tool == "none" and "could not start" in report.errors[0]
    assert report.summary()["late_events"] == 0


def test_the_python_probe_alone_speaks_its_protocol_on_the_loops_grid():
    proc = subprocess.Popen([sys.executable, "-m", "wamctl.pyprobe", "--period-us", "1000", "--priority", "5",
                             "--trigger-us", "0", "--offset-us", "125"], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().startswith("ready ")
    time.sleep(0.1)
    proc.send_signal(2)
    out, _ = proc.communicate(timeout=10)
    data = json.loads(out.strip().splitlines()[-1])
    assert data["cycles"] >= 1 and data["spikes_total"] == len(data["spikes"]) == data["cycles"]
    assert sum(data["histogram"].values()) + sum(1 for _, late in data["spikes"] if late >= 10**6) \
        == data["cycles"]
    # every release point is 125 µs after a multiple of the 1 ms period
    assert {(wake - late) % 1_000_000 for wake, late in data["spikes"]} == {125_000}


def test_cyclictest_starts_at_the_next_full_second_with_a_tenth_to_spare():
    from wamctl.probe import _next_full_second

    s = 1_000_000_000
    assert _next_full_second(5 * s) == 6 * s and _next_full_second(5 * s + 899_999_999) == 6 * s
    assert _next_full_second(5 * s + 900_000_001) == 7 * s


@pytest.mark.parametrize("kwargs", [dict(tool="perf"), dict(period=1.0), dict(period=0.0)])
def test_bad_probe_settings_are_rejected(kwargs):
    with pytest.raises(ValueError):
        HostProbe(**kwargs)


# -- the session's probe, read as it runs --------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 9 * MS), min_size=1, max_size=60), st.integers(0, 2 * MS - 1))
def test_cyclictest_lines_give_each_wake_up_its_time_skips_included(latenesses, offset):
    """A simulated cyclictest thread (absolute deadlines, missed release points skipped)
    prints only n:c:lateness; the stream rebuilds every wake-up's time exactly."""
    period = 2 * MS
    first = 7 * 10**9 + offset + period
    stream = CyclictestStream(first, period, (0, 1))
    release = first
    for c, late in enumerate(latenesses):
        wake = release + late
        assert stream.parse(f"{0:8d}:{c:8d}:{late:8d}\n") == (wake, late, 0)
        release += period
        while wake > release:          # cyclictest: while (now > next) next += interval
            release += period
    assert stream.passed(1) == release and not stream.broken
    assert next_release(0, 2 * period, period) == 2 * period and next_release(0, 0, period) == period


def test_a_stream_that_skips_a_cycle_says_so_and_other_lines_are_ignored():
    stream = CyclictestStream(0, 2 * MS, (0,))
    assert stream.parse("Thread 0 Interval: 2000\n") is None and stream.parse("# junk\n") is None
    stream.parse("0:0:100\n")
    stream.parse("0:2:100\n")
    assert "skipped from cycle 1 to 2" in stream.broken


def test_the_nearest_rank_matches_the_histogram_percentile():
    rng = np.random.default_rng(1)
    ns = rng.integers(0, 3 * MS, 1000)
    histogram, beyond = _split(ns // 1000)
    assert nearest_rank_us(ns, 99.0) == lateness_percentile(histogram, beyond, 99.0)
    assert math.isnan(nearest_rank_us(np.zeros(0, dtype=np.int64), 99.0))


@needs_fifo
@pytest.mark.parametrize("tool", ["cyclictest", "python"])
def test_a_session_probe_cuts_windows_out_of_one_stream(tool):
    if tool == "cyclictest" and shutil.which("cyclictest") is None:
        pytest.skip("cyclictest (rt-tests) not installed")
    with SessionProbe(0.002, priority=10, tool=tool) as probe:
        time.sleep(1.2)                       # cyclictest starts on the next full second
        reports = []
        for _ in range(2):
            start = time.monotonic_ns()
            probe.open(start)
            time.sleep(0.2)
            end = time.monotonic_ns()
            reports.append((start, end, probe.window(end)))
            time.sleep(0.1)                   # between windows: nothing kept but late wake-ups
        since = probe.since(reports[0][0], reports[-1][1])
    for start, end, report in reports:
        assert report.tool == tool and not report.errors, report.errors
        assert report.start_ns == start and report.end_ns == end
        # one wake-up per thread per period in the window (release points skipped only lower it)
        threads = len(probe.cpus) if tool == "cyclictest" else 1
        assert 0 < report.samples <= threads * (0.2 / 0.002 + 1)
        assert math.isfinite(report.p99_us) and report.p99_us <= report.max_us
        w = report.wakeups
        assert ((w[:, 0] >= start) & (w[:, 0] <= end)).all() and (w[:, 1] > 200_000).all()
        # on the loop's grid, 250 µs ahead of its k T + 500 µs
        assert set(((w[:, 0] - w[:, 1]) // 1000 % 2000).tolist()) <= {250}
    assert since.start_ns == reports[0][0] and since.end_ns == reports[-1][1]
    assert len(since.wakeups) >= sum(len(r.wakeups) for _, _, r in reports)


def test_a_session_probe_that_cannot_start_reports_every_window_as_uncovered(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    probe = SessionProbe(tool="cyclictest").start()
    probe.open(time.monotonic_ns())
    report = probe.window(time.monotonic_ns())
    assert report.tool == "none" and "could not start" in report.errors[0]
    probe.stop()
