"""The real-time session: a child process owns backend, runner and loop; the parent gets one
episode at a time, the probe's figures, attributed faults, operator messages, the child's
errors, and a safe arm when the child dies (kill -9) or hangs.

These run real processes on the wall clock, so they assert what happened, never how fast:
whether a 25 ms host stall happens during an episode is up to the host, and when it does
the episode must say so (a stall fault with a cause), not fail the test.
"""
from __future__ import annotations

import os
import signal
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from wamctl.attribution import annotate
from wamctl.errors import BackendError, ConfigError, SafetyFault, WamError
from wamctl.loop import HB_ARMED
from wamctl.probe import ProbeReport
from wamctl.rtsession import LoopProcessError, RealtimeRunner, SessionSpec

MS = 1_000_000
SIM = {"period": 0.002, "realtime": True}


def _swing(seconds=0.3, probe="auto"):
    return SessionSpec("sim", SIM, "wamctl.bench.loop:make_swing_runner", {"seconds": seconds},
                       priority=20, probe=probe)


def _fake(tmp_path, **spec):
    marker = tmp_path / "failsafe.txt"
    return SessionSpec("loop_fakes:FailsafeArm", {"marker": str(marker), "period": 0.002},
                       "loop_fakes:make_probe_runner", priority=20, probe=None, **spec), marker


def _check_episode(result, amplitude):
    info = result.info
    stats = info["stats"]
    assert stats["clock"] == "wall" and stats["ticks"] >= 1
    assert set(info["host_probe"]) >= {"late_events", "p99_us", "max_us", "tool", "late"}
    n = info["ticks"]
    assert result.arrays["q"].shape == (n, 7) and result.arrays["t"].shape == (n,)
    fault = info["fault"]
    if fault is None:   # a clean episode: the swing was tracked with these amplitudes
        assert n == 150 and not result.failed and info["tracking_error_rad"] < 0.05
        # q0 + A (1 - cos(2 pi f t)) up to t = 149 T: the reference's range, tracked
        swing, reference = np.ptp(result.arrays["q"], axis=0), amplitude * (1 - np.cos(np.pi * 149 * 0.002))
        np.testing.assert_allclose(swing[:4], reference[:4], atol=0.01)
        # the wrist's dry friction (0.1 N m, wamctl.robot.FRICTION) holds it against SL's small
        # wrist gains on a small swing: it moves at most as far as the reference
        assert np.all(swing[4:] <= reference[4:] + 0.01), swing
    else:               # the host stalled the loop beyond the envelope: said so, with a cause
        assert result.failed and fault["quantity"] == "overrun"
        assert fault["cause"] in ("host", "ours", "unknown") and fault["wall_ns"] > 0


def test_episodes_run_in_a_real_time_child_and_come_back_with_the_probes_figures():
    messages = []
    with RealtimeRunner(_swing(), notify=messages.append) as runner:
        ready = runner.ready
        assert ready["pid"] == runner.pid != os.getpid()
        assert ready["threads"] == 1 and ready["backend"]["backend"] == "sim"
        assert set(ready["realtime"]) >= {"sched_fifo", "mlockall", "gc_frozen", "switch_interval_s"}
        assert ready["realtime"]["switch_interval_s"] == pytest.approx(1e-4)
        small, large = np.full(7, 0.05), np.full(7, 0.25)
        first = runner.run_episode(small)
        second = runner.run_episode(large)      # the same child, the backend still open
        assert runner.pid == ready["pid"]
        assert isinstance(runner.last_probe, ProbeReport)
    _check_episode(first, small)
    _check_episode(second, large)
    assert messages == []


def test_the_child_runs_alone_with_the_settings_asked_for(tmp_path):
    spec, marker = _fake(tmp_path, switch_interval=2e-4)
    with RealtimeRunner(spec) as runner:
        out = runner.call("echo", 1, "two", three=3)
        assert out["args"] == (1, "two") and out["kwargs"] == {"three": 3}
        assert out["pid"] == runner.pid and out["threads"] == 1
        assert out["switch_interval"] == pytest.approx(2e-4) and out["backend"] == "failsafe-fake"
    # closed normally: the fail-safe was opened and closed, never engaged
    lines = marker.read_text().splitlines()
    assert lines[0] == "opened" and lines[-1] == "closed" and "engaged" not in marker.read_text()
    assert lines[1:-1] == [f"backend closed pid {out['pid']}"]    # the child closed its backend


def test_operator_messages_cross_while_the_call_runs(tmp_path):
    spec, _ = _fake(tmp_path)
    seen = []
    with RealtimeRunner(spec, notify=seen.append) as runner:
        assert runner.call("tell", "press Shift+Activate") == "told"
    assert seen == ["press Shift+Activate"]


def test_the_childs_errors_are_raised_in_the_parent_with_their_details(tmp_path):
    spec, marker = _fake(tmp_path)
    with RealtimeRunner(spec) as runner:
        with pytest.raises(SafetyFault) as info:
            runner.call("fail", "safety")
        assert info.value.fault.quantity == "velocity" and info.value.fault.joint == 3
        assert len(info.value.record) == 1 and "J4 velocity" in str(info.value)
        assert any("real-time loop process" in note for note in info.value.__notes__)
        with pytest.raises(ConfigError, match="field 'x'"):
            runner.call("fail", "config")
        with pytest.raises(ZeroDivisionError):
            runner.call("fail", "bug")
        with pytest.raises(WamError, match="cannot be sent to the parent"):
            runner.call("unpicklable")
        assert runner.call("echo")["pid"] == runner.pid   # the session survives its runner's errors
    assert "engaged" not in marker.read_text()


def _kill_when_armed(runner, sig=signal.SIGKILL):
    def kill():
        deadline = time.monotonic() + 120
        while not runner._beat[HB_ARMED] and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.05)
        os.kill(runner.pid, sig)

    thread = threading.Thread(target=kill, daemon=True)
    thread.start()
    return thread


def test_kill_9_of_the_child_during_an_episode_engages_the_fail_safe_and_says_so(tmp_path):
    spec, marker = _fake(tmp_path)
    runner = RealtimeRunner(spec).start()
    try:
        killer = _kill_when_armed(runner)
        with pytest.raises(LoopProcessError) as info:
            runner.call("hold_forever")
        killer.join()
        err = info.value
        assert err.exitcode == -signal.SIGKILL and "SIGKILL" in str(err)
        assert "while a loop ran" in str(err) and "--resume" in str(err)
        assert err.detected_after is not None and err.detected_after > 0
        assert err.failsafe == "the test arm's marker was written"
        lines = marker.read_text().split("\n")
        engaged = [line for line in lines if line.startswith("engaged")]
        assert len(engaged) == 1 and f"pid {os.getpid()}" in engaged[0]   # by the parent
        with pytest.raises(LoopProcessError):   # the session is over
            runner.call("echo")
    finally:
        runner.close()
    assert marker.read_text().count("engaged") == 1 and marker.read_text().endswith("closed\n")


def test_kill_9_on_the_sim_backend_is_a_clear_error():
    runner = RealtimeRunner(SessionSpec("sim", SIM, "loop_fakes:make_probe_runner", priority=20,
                                        probe="auto")).start()
    try:
        killer = _kill_when_armed(runner)
        with pytest.raises(LoopProcessError, match="killed by SIGKILL") as info:
            runner.call("hold_forever")
        killer.join()
        assert "the sim backend needs nothing" in str(info.value)
        assert runner.last_probe is not None    # the probe was stopped, its report kept
    finally:
        runner.close()


def test_ctrl_c_in_the_loop_process_stops_the_arm_and_the_session_goes_on(tmp_path):
    """The operator's Ctrl-C reaches the loop process: the loop stops the arm (the
    damping stop, then idle) and returns; nothing died, the fail-safe stays unused."""
    spec, marker = _fake(tmp_path)
    with RealtimeRunner(spec) as runner:
        _kill_when_armed(runner, signal.SIGINT)
        result = runner.call("hold_forever")
        assert result.fault.quantity == "interrupted" and result.fault.wall_ns is not None
        assert runner.call("echo")["active"] is False            # idled
    assert "engaged" not in marker.read_text()


def test_a_child_that_stops_ticking_is_killed_and_the_arm_made_safe(tmp_path):
    spec, marker = _fake(tmp_path)
    with RealtimeRunner(spec) as runner:
        # a backstop, so that a watcher that misses the hang fails this test instead of hanging it
        backstop = threading.Timer(120, lambda: os.kill(runner.pid, signal.SIGKILL))
        backstop.start()
        try:
            with pytest.raises(LoopProcessError, match="stopped ticking") as info:
                runner.call("hang_in_a_tick", 20)
        finally:
            backstop.cancel()
        assert info.value.exitcode == -signal.SIGKILL
    assert marker.read_text().count("engaged") == 1


def test_a_child_that_dies_between_episodes_is_noticed_by_the_watcher(tmp_path):
    spec, marker = _fake(tmp_path)
    runner = RealtimeRunner(spec).start()
    try:
        os.kill(runner.pid, signal.SIGKILL)
        deadline = time.monotonic() + 60
        while "engaged" not in marker.read_text() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "engaged" in marker.read_text()          # without any call from the parent
        with pytest.raises(LoopProcessError, match="between loop runs"):
            runner.call("echo")
    finally:
        runner.close()


def test_a_child_that_cannot_build_its_runner_fails_the_start(tmp_path):
    spec, marker = _fake(tmp_path)
    bad = SessionSpec(spec.backend, spec.backend_options, "loop_fakes:no_such_runner", probe=None)
    with pytest.raises(BackendError, match="no_such_runner"):
        RealtimeRunner(bad).start()
    assert "engaged" not in marker.read_text() and marker.read_text().endswith("closed\n")
    with pytest.raises(BackendError, match="unknown backend"):
        RealtimeRunner(SessionSpec("nope", {}, "a:b")).start()


@pytest.mark.parametrize("kwargs", [dict(runner="no-colon"), dict(priority=0), dict(hang_timeout=0.0)])
def test_bad_specs_are_rejected(kwargs):
    base = {"backend": "sim", "backend_options": {}, "runner": "a:b"}
    with pytest.raises(ValueError):
        SessionSpec(**{**base, **kwargs})


def test_annotate_adds_the_probe_and_a_cause_to_every_fault_in_the_result():
    probe = ProbeReport("cyclictest", 0.002, 0, 10**12, 500, 40.0, 30_000.0,
                        np.array([[100 * MS, 30 * MS]], dtype=np.int64))   # held [70, 100] ms
    stall = {"quantity": "overrun", "message": "m", "wall_ns": 101 * MS, "value": 0.031}
    ours = {"quantity": "overrun", "message": "m", "wall_ns": 500 * MS, "value": 0.025}
    backend = {"quantity": "late_reply", "message": "m", "wall_ns": 69 * MS, "value": float("nan")}
    lockstep = {"quantity": "torque", "message": "m", "wall_ns": None, "value": 1.0}
    result = SimpleNamespace(info={"fault": stall, "lost_attempts": [{"attempt": 1, **ours}, backend],
                                   "other": lockstep})
    annotate(result, probe)
    assert result.info["host_probe"]["late_events"] == 1 and result.info["host_probe"]["max_us"] == 30000.0
    assert stall["cause"] == "host" and stall["probe_late_us"] == 30000.0
    assert result.info["lost_attempts"][0]["cause"] == "ours"
    assert backend["cause"] == "host"       # 2 periods before 69 ms + 2 ms slack reach 70 ms
    assert "cause" not in lockstep
    annotate(SimpleNamespace(), probe)      # a result without info is left alone


def test_the_bench_runner_checks_its_parameters():
    from wamctl.backend import create_backend
    from wamctl.bench.loop import make_swing_runner

    with create_backend("sim") as sim:
        runner = make_swing_runner(sim, {"seconds": 0.1})
        with pytest.raises(ConfigError, match="params"):
            runner.run_episode(np.ones(3))
        result = runner.run_episode(np.full(7, 0.1))   # lockstep here: deterministic
    assert result.info["stats"]["clock"] == "lockstep" and result.info["fault"] is None
    assert result.rewards.shape == (50,) and (result.rewards <= 0).all()


# -- between episodes: the arm held, not left on its last torque ----------------------------------
def _wall_fake(tmp_path, **spec):
    """The fake arm on its own (wall) clock, as hardware: the child holds it between calls."""
    marker = tmp_path / "failsafe.txt"
    return SessionSpec("loop_fakes:FailsafeArm", {"marker": str(marker), "period": 0.002, "lockstep": False},
                       "loop_fakes:make_probe_runner", priority=20, probe=None, **spec), marker


def test_between_calls_the_child_holds_the_arm_where_the_episode_left_it(tmp_path):
    spec, _ = _wall_fake(tmp_path)
    with RealtimeRunner(spec) as runner:
        assert runner.call("run_briefly", 50) == {"fault": None, "active": True}
        first = runner.commands()
        time.sleep(0.3)
        later = runner.commands()
        # the hold's loop runs again after that reply, watched like any loop (it arms a
        # moment after the reply went out: wait for it, never how long it takes)
        deadline = time.monotonic() + 10
        while not runner._beat[HB_ARMED] and time.monotonic() < deadline:
            time.sleep(0.001)
        assert runner._beat[HB_ARMED] == 1
    # 0.3 s at 500 Hz: ~150 commands went out between the two calls (without the hold: none)
    assert later["count"] - first["count"] >= 50 and later["active"]
    np.testing.assert_allclose(later["q"], first["q"], atol=1e-6)          # held still
    np.testing.assert_allclose(later["last"], first["last"], atol=1e-6)    # with the torque in force


def test_without_standby_the_child_leaves_the_arm_alone_between_calls(tmp_path):
    spec, _ = _wall_fake(tmp_path, standby=False)
    with RealtimeRunner(spec) as runner:
        runner.call("run_briefly", 50)
        first = runner.commands()
        time.sleep(0.1)
        assert runner.commands()["count"] == first["count"]


def test_a_fault_of_the_hold_between_calls_stops_the_arm_and_is_reported(tmp_path):
    spec, marker = _wall_fake(tmp_path)
    seen = []
    with RealtimeRunner(spec, notify=seen.append) as runner:
        runner.call("run_briefly", 20)
        runner.call("fail_in", 30)              # 30 ticks into the hold that follows
        # the fault crosses with the next call; ask until it has (each call ends a hold and the
        # next one goes on counting ticks), never how long the hold took to get there
        deadline = time.monotonic() + 20
        while True:
            time.sleep(0.1)
            after = runner.commands()
            if runner.standby_faults or time.monotonic() > deadline:
                break
        faults = runner.standby_faults
    assert not after["active"]                  # the loop idled the arm
    assert [f["quantity"] for f in faults] == ["puck_silent"] and faults[0]["wall_ns"] > 0
    assert any("between episodes, the hold of the arm stopped" in text for text in seen)
    assert "engaged" not in marker.read_text()  # nothing died: the child handled it


def test_a_child_spinning_in_a_tick_is_killed_and_the_arm_made_safe(tmp_path):
    spec, marker = _fake(tmp_path)
    with RealtimeRunner(spec) as runner:
        backstop = threading.Timer(120, lambda: os.kill(runner.pid, signal.SIGKILL))
        backstop.start()
        try:
            with pytest.raises(LoopProcessError, match="running without ticking"):
                runner.call("spin_in_a_tick", 20)
        finally:
            backstop.cancel()
    assert marker.read_text().count("engaged") == 1


class _Task:
    """What the watcher reads of the child, scripted."""

    def __init__(self, state, cpu):
        self._state, self._cpu = state, cpu

    def state(self):
        return self._state

    def cpu_ns(self):
        return self._cpu


@pytest.mark.parametrize("state, ran, stale, verdict", [
    ("S", 0, 50, "asleep in a tick, state S"),           # blocked: a hang
    ("D", 0, 50, "asleep in a tick, state D"),
    ("R", 9, 50, "running without ticking"),             # on the CPU 9 of the 10 ms watched
    ("R", 1, 50, ""),                                     # runnable, not given the CPU: wait
    ("R", 1, 260, "kept off its CPU by the host"),        # ... but not for ever
])
def test_the_watcher_tells_a_hang_from_a_host_that_keeps_the_child_off_its_cpu(state, ran, stale, verdict):
    runner = RealtimeRunner(SessionSpec("sim", SIM, "a:b"))
    now = 10**12
    last = now - stale * MS
    suspect = (last, now - 10 * MS, 5 * MS)             # watched for 10 ms
    got = runner._judge(_Task(state, 5 * MS + ran * MS), suspect, now)
    assert (verdict in got) if verdict else got == ""


@pytest.mark.wallclock
def test_the_child_stops_the_arm_and_closes_its_backend_when_the_parent_dies(tmp_path):
    """PR_SET_PDEATHSIG: the parent killed with -9 (no chance to clean up) -> SIGINT in the
    child -> its hold's loop stops the arm (the damping stop, idle) -> the backend is closed."""
    import subprocess
    import sys

    marker = tmp_path / "failsafe.txt"
    spec = {"marker": str(marker), "period": 0.002, "lockstep": False}
    script = "\n".join([
        "import sys, time",
        f"sys.path.insert(0, {os.path.dirname(__file__)!r})",
        "from wamctl.rtsession import RealtimeRunner, SessionSpec",
        f"spec = SessionSpec('loop_fakes:FailsafeArm', {spec!r}, 'loop_fakes:make_probe_runner',",
        "                   priority=20, probe=None)",
        "runner = RealtimeRunner(spec).start()",
        "runner.call('run_briefly', 20)",
        "print(runner.pid, flush=True)",
        "time.sleep(600)"])
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        time.sleep(0.1)                          # the child holds the arm now
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 30
        while "backend closed" not in marker.read_text() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert f"backend closed pid {child}" in marker.read_text()
        deadline = time.monotonic() + 10
        while os.path.exists(f"/proc/{child}") and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_any_other_method_of_the_runner_is_called_in_the_child(tmp_path):
    spec, _ = _fake(tmp_path)
    with RealtimeRunner(spec) as runner:
        assert runner.echo(1, two=2)["args"] == (1,) and runner.echo(1, two=2)["kwargs"] == {"two": 2}
        with pytest.raises(AttributeError):
            runner.no_such_method()
        with pytest.raises(AttributeError):
            getattr(runner, "_private")  # noqa: B009 - the lookup itself is what is tested


# -- which runner for a run --------------------------------------------------------------------------
def test_episode_runner_runs_lockstep_in_process_and_the_wall_clock_in_a_child(tmp_path):
    from wamctl.rtsession import episode_runner

    factory = "loop_fakes:make_probe_runner"
    with episode_runner({"backend": {"name": "sim", "period": 0.002, "realtime": False}}, factory=factory) as runner:
        assert not isinstance(runner, RealtimeRunner) and runner.echo()["pid"] == os.getpid()
    opened = []
    with episode_runner({"backend": {"name": "sim", "realtime": False}}, factory=factory,
                        on_backend=opened.append) as runner:
        assert opened == [runner.backend] and runner.backend.is_active is False
    assert opened[0].lifecycle.value == "closed"
    config = {"backend": {"name": "loop_fakes:FailsafeArm", "marker": str(tmp_path / "m.txt"), "period": 0.002}}
    with episode_runner(config, factory=factory, priority=20, probe=None) as runner:
        assert isinstance(runner, RealtimeRunner) and runner.echo()["pid"] == runner.pid != os.getpid()
    with episode_runner({"backend": None}, factory="loop_fakes:make_probe_runner") as runner:
        assert runner.backend is None


@pytest.mark.wallclock
def test_the_teach_runner_moves_to_the_start_and_records_in_the_child():
    """What `wamctl teach --backend can` runs in its loop process, here on the real-time sim:
    the move to the start pose, the arm held while the parent speaks, then the recording."""

    spec = SessionSpec("sim", SIM, "wamctl.teachsession:make_teach_runner", priority=20)
    with RealtimeRunner(spec) as runner:
        moved = runner.call("to_start")
        if moved.fault is not None:     # only a stall the probe saw as the host's is acceptable
            assert moved.info["fault"]["cause"] == "host", moved.info["fault"]
            return
        # J1-J4 end where they were sent; the wrist's dry friction (0.1 N m, wamctl.robot.FRICTION)
        # holds J6/J7 a few centi-radians short against SL's small wrist gains (0.039 rad for J7
        # in lockstep too)
        error = np.abs(moved.final_error)
        assert error[:4].max() < 0.01 and error.max() < 0.05 and "host_probe" in moved.info
        taken = runner.call("record", 0.2)
    q = taken.recording["q"]
    assert q.shape == (100, 7) and taken.recording["times"].shape == (100,)
    np.testing.assert_allclose(q[0], moved.final_q, atol=0.005)   # it started where the move ended (held)
