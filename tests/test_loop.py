"""The control loop: tick order, same-tick fault handling, stop-then-idle, accounting."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from loop_fakes import FakeArm

from wamctl import robot
from wamctl.clock import FakeTime, LockstepClock
from wamctl.controllers import GravityCompensation
from wamctl.dynamics import ArmDynamics
from wamctl.errors import SafetyFault
from wamctl.loop import STOP_DURATION, STOP_VELOCITY, ControlLoop, EpisodeLog
from wamctl.safety import SafetyLimits

DYN = ArmDynamics()
LIMITS = SafetyLimits()


class Scripted:
    """Gravity compensation plus a scripted extra torque per tick."""

    def __init__(self, extra: np.ndarray, dynamics=DYN) -> None:
        self.extra = extra
        self.dynamics = dynamics
        self.calls = []

    def reset(self, state):
        self.calls.clear()

    def update(self, tick, state, tau_out):
        self.calls.append(tick)
        np.copyto(tau_out, self.dynamics.gravity(state.q))
        if tick < len(self.extra):
            tau_out += self.extra[tick]


def _arm(**kw):
    arm = FakeArm(dynamics=DYN, **kw)
    arm.open()
    return arm


def test_gravity_compensation_holds_the_arm_and_fills_log_and_hook():
    arm = _arm()
    log = EpisodeLog.allocate(200)
    seen = []
    result = ControlLoop(arm, DYN).run(GravityCompensation(DYN), 200, log=log,
                                      on_tick=lambda k, s: seen.append((k, s.t)))
    assert result.ok and result.ticks_run == 200 and result.stats.ticks == 200
    assert np.abs(log.q - robot.START).max() < 1e-9  # the model is the plant
    assert log.n == 200 and [k for k, _ in seen] == list(range(200))
    np.testing.assert_allclose(log.t, np.arange(200) * arm.period)
    np.testing.assert_allclose(log.tau, np.array(arm.sent))  # the log holds what was sent
    assert result.stats.clock == "lockstep" and result.stats.overruns == 0
    assert arm.is_active  # a run that ends normally leaves the backend active


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 100), st.integers(0, 6), st.floats(1.001, 50.0), st.sampled_from([-1, 1]),
       st.integers(0, 2**31))
def test_a_torque_spike_trips_in_its_own_tick_and_is_never_sent(k, j, factor, side, seed):
    rng = np.random.default_rng(seed)
    n = 120
    extra = rng.normal(0.0, 0.002, (n, 7)) * robot.TORQUE_LIMIT  # tiny, smooth enough
    extra[k, j] = side * factor * robot.TORQUE_LIMIT[j] * 2  # far beyond any gravity load
    arm = _arm()
    result = ControlLoop(arm, DYN).run(Scripted(extra), n)
    assert result.fault is not None and result.fault.tick == k
    assert result.fault.quantity == "torque" and result.fault.joint == j
    sent = np.array(arm.sent)
    assert (np.abs(sent) <= robot.TORQUE_LIMIT + 1e-12).all()
    # the faulty tick sent the damping stop g(q) - K dq instead of the command
    last = result.record.to_dict()
    assert last["tick"][-1] == k  # the record ends at the fault
    q, dq = np.array(last["q"][-1]), np.array(last["dq"][-1])
    expected = DYN.gravity(q) - robot.KD_STOP * dq
    np.testing.assert_allclose(sent[k], np.clip(expected, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT))
    np.testing.assert_allclose(last["tau_sent"][-1], sent[k])
    assert abs(last["tau_cmd"][-1][j]) > robot.TORQUE_LIMIT[j]  # the command is on record
    assert arm.idled == 1 and not arm.is_active


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.floats(1e-3, 1e4),
       st.none() | st.tuples(st.integers(0, 59), st.integers(0, 6),
                             st.sampled_from([np.nan, np.inf, -np.inf])))
def test_commands_sent_never_exceed_the_torque_limit(seed, scale, poison):
    extra = np.random.default_rng(seed).normal(0.0, scale, (60, 7))
    if poison is not None:
        extra[poison[0], poison[1]] = poison[2]
    arm = _arm()
    result = ControlLoop(arm, DYN).run(Scripted(extra), 60)
    sent = np.array(arm.sent)
    assert np.isfinite(sent).all() and (np.abs(sent) <= robot.TORQUE_LIMIT).all()
    if result.fault is None:
        assert result.ticks_run == 60


def test_velocity_fault_trips_on_the_first_tick_over_the_limit_then_stops_and_idles():
    arm = FakeArm()  # unit double integrator: a constant push accelerates J1
    arm.open()
    push = np.zeros((2000, 7))
    push[:, 0] = 100.0  # 100 rad/s^2: the 4 rad/s limit is reached after ~0.04 s
    log = EpisodeLog.allocate(2000)

    class Push:
        def reset(self, state): pass
        def update(self, tick, state, tau_out): np.copyto(tau_out, push[tick])

    result = ControlLoop(arm, DYN).run(Push(), 2000, log=log)
    fault = result.fault
    first_over = int(np.flatnonzero(np.abs(log.dq[:log.n, 0]) > robot.VELOCITY_LIMIT[0])[0])
    assert fault.quantity == "velocity" and fault.joint == 0 and fault.tick == first_over
    assert log.n == first_over + 1
    # the damping stop ran after the fault tick, then the backend was idled
    assert result.stats.ticks > result.ticks_run
    assert result.stats.ticks - result.ticks_run <= round(STOP_DURATION / arm.period)
    assert arm.idled == 1 and not arm.is_active
    with pytest.raises(SafetyFault) as info:
        result.raise_for_fault()
    assert info.value.fault is fault and len(info.value.record) == min(fault.tick + 1, 50)
    assert "J1 velocity" in str(info.value)


def test_damping_stop_brings_a_moving_arm_to_rest_before_idling():
    arm = _arm(dq0=np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 13.0])  # J7 over its limit at once
    result = ControlLoop(arm, DYN).run(GravityCompensation(DYN), 100)
    assert result.fault.quantity == "velocity" and result.fault.tick == 0
    assert np.abs(result.final_state.dq).max() < STOP_VELOCITY
    assert arm.idled == 1


@pytest.mark.parametrize("where", ["read", "write"])
def test_backend_errors_become_faults_and_idle_at_once(where):
    arm = _arm(fail_at=(30, where, "unstable"))
    result = ControlLoop(arm, DYN).run(GravityCompensation(DYN), 100)
    assert result.fault.quantity == "unstable" and result.fault.tick == 30
    assert "unstable" in str(result.fault)
    assert result.stats.ticks == result.ticks_run  # no damping stop through a broken backend
    assert arm.idled == 1 and not arm.is_active


def test_wall_clock_accounting_with_fake_time():
    """Compute time and overruns come from the clock's time base: a scripted
    compute of 0.5 ms per tick, with three ticks that take 5 ms."""
    fake = FakeTime(read_cost_ns=100)
    clock = fake.clock(0.002)
    slow = {10, 11, 40}

    class Work(GravityCompensation):
        def update(self, tick, state, tau_out):
            super().update(tick, state, tau_out)
            fake.advance(5_000_000 if tick in slow else 500_000)

    arm = _arm()
    # only counted: no stall policy (test_faults_loop covers the policy)
    result = ControlLoop(arm, DYN, clock=clock, stall=None).run(Work(DYN), 100)
    s = result.stats
    assert result.ok and s.ticks == 100 and s.clock == "wall"
    assert s.compute_us["p50"] == pytest.approx(500, abs=2)
    assert s.compute_us["max"] == pytest.approx(5000, abs=2)
    # d_k = 2k ms from tick 10 on. Tick 10 ends at 5 ms: tick 11 (due 2) is 3 ms
    # late, skips 1 period (4), next due 6. Tick 11 ends at 10: tick 12 is 4 ms
    # late, skips 2 (8, 10), next due 12; tick 12 ends at 10.5: tick 13 on time.
    # Tick 40 like tick 10: tick 41 is 3 ms late, 1 skip. Total: 3 overruns, 4 skips.
    assert s.overruns == 3 and s.skipped_periods == 4
    assert s.lateness_us["p50"] < 5 and s.lateness_us["max"] == pytest.approx(4000, abs=10)


def test_the_torque_rate_limit_holds_across_consecutive_runs():
    arm = _arm()
    loop = ControlLoop(arm, DYN)
    assert loop.run(GravityCompensation(DYN), 10).ok
    jump = np.zeros((10, 7))
    jump[:, 1] = 0.3 * robot.TORQUE_LIMIT[1]  # within the torque limit, far beyond 10 N m/tick
    result = loop.run(Scripted(jump), 10)
    assert result.fault.quantity == "torque_rate" and result.fault.tick == 0
    assert result.fault.joint == 1
    # after the fault the backend was idled: a new activation starts without history
    assert loop.run(Scripted(jump), 10).ok


def test_clock_and_backend_period_must_agree():
    with pytest.raises(ValueError, match="period"):
        ControlLoop(_arm(), DYN, clock=LockstepClock(0.001))


def test_lockstep_compute_is_timed_on_the_clocks_time_base():
    """Compute and tick times come from the clock's time base (injected here), never
    pace a lockstep run, and leave every wall-clock figure at zero."""
    fake = FakeTime(read_cost_ns=0)

    class Work(GravityCompensation):
        def update(self, tick, state, tau_out):
            super().update(tick, state, tau_out)
            fake.advance(700_000 if tick % 2 else 300_000)

    result = ControlLoop(_arm(), DYN, clock=LockstepClock(0.002, now_ns=fake.now_ns)).run(Work(DYN), 300)
    s = result.stats
    assert result.ok and s.clock == "lockstep" and fake.sleeps == []
    assert s.compute_us["max"] == 700 and s.compute_us["p50"] == 500   # half 300, half 700 µs
    assert s.lateness_us["max"] == 0 and s.late_events == 0 and s.stalls == 0 and s.longest_hold_us == 0
    assert result.late.shape == (0, 2) and result.holds.shape == (0, 2)


def test_the_heartbeat_is_armed_during_a_run_and_stamped_every_tick():
    from wamctl import loop as loop_module

    fake = FakeTime(start_ns=10**9, read_cost_ns=100)
    beat = np.zeros(3, dtype=np.int64)
    seen = []
    loop_module.set_heartbeat(beat)
    try:
        result = ControlLoop(_arm(), DYN, clock=fake.clock(0.002)).run(
            GravityCompensation(DYN), 20, on_tick=lambda k, s: seen.append((int(beat[0]), int(beat[1]))))
    finally:
        loop_module.set_heartbeat(None)
    assert result.ok and beat[0] == 0          # disarmed after the run
    assert all(armed == 1 for armed, _ in seen)
    stamps = [t for _, t in seen]
    assert stamps == sorted(stamps) and len(set(stamps)) == 20 and stamps[0] > 10**9
    with pytest.raises(ValueError):
        loop_module.set_heartbeat(np.zeros(1))


def test_ctrl_c_during_a_run_stops_the_arm_with_the_damping_stop_then_idles():
    arm = _arm(dq0=np.full(7, 0.5))

    def interrupt(tick, state):
        if tick == 20:
            raise KeyboardInterrupt

    result = ControlLoop(arm, DYN).run(GravityCompensation(DYN), 100, on_tick=interrupt)
    assert result.fault.quantity == "interrupted" and result.fault.tick == 20
    assert result.stats.ticks > result.ticks_run  # the damping stop ran
    assert arm.idled == 1 and not arm.is_active


def test_a_controller_that_raises_idles_the_backend_and_propagates():
    arm = _arm()

    class Broken(GravityCompensation):
        def update(self, tick, state, tau_out):
            if tick == 5:
                raise ZeroDivisionError("bug")
            super().update(tick, state, tau_out)

    with pytest.raises(ZeroDivisionError):
        ControlLoop(arm, DYN).run(Broken(DYN), 100)
    assert arm.idled == 1 and not arm.is_active


def test_position_fault_trips_on_the_first_tick_beyond_the_soft_limit():
    arm = FakeArm(q0=np.zeros(7), dq0=np.r_[0, 0, 0, 1.0, 0, 0, 0])  # J4 drifts at 1 rad/s
    arm.open()

    class Coast:
        def reset(self, state): pass
        def update(self, tick, state, tau_out): tau_out.fill(0.0)

    log = EpisodeLog.allocate(5000)
    result = ControlLoop(arm, DYN).run(Coast(), 5000, log=log)
    soft_upper = robot.JOINT_UPPER[3] - robot.POSITION_MARGIN
    first = int(np.flatnonzero(log.q[:log.n, 3] > soft_upper)[0])
    assert result.fault.quantity == "position" and result.fault.joint == 3
    assert result.fault.tick == first == log.n - 1
    assert result.fault.limit == pytest.approx(soft_upper)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_command_trips_in_its_tick_and_never_reaches_the_backend(bad):
    extra = np.zeros((50, 7))
    extra[17, 2] = bad
    arm = _arm()
    result = ControlLoop(arm, DYN).run(Scripted(extra), 50)
    assert result.fault.quantity == "non_finite" and result.fault.tick == 17
    assert result.fault.joint == 2
    assert np.isfinite(np.array(arm.sent)).all()


def test_realtime_request_and_restore_in_a_child_process():
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_realtime_roundtrip, args=(child,))
    proc.start()
    grant, during, after = parent.recv()
    proc.join(10)
    # whatever was granted is what the process had, and restore() undoes it
    assert during["fifo"] == grant.sched_fifo and during["gc_enabled"] is False
    assert after["fifo"] is False and after["gc_enabled"] is True and after["frozen"] == 0
    if not grant.sched_fifo:
        assert any("SCHED_FIFO" in e for e in grant.errors)


def _realtime_roundtrip(conn):
    import gc
    import os

    from wamctl.rt import request_realtime, restore

    def snapshot():
        return {"fifo": os.sched_getscheduler(0) == os.SCHED_FIFO, "gc_enabled": gc.isenabled(),
                "frozen": gc.get_freeze_count()}

    grant = request_realtime(10)
    during = snapshot()
    restore()
    conn.send((grant, during, snapshot()))


def test_rate_limit_history_is_dropped_when_the_backend_was_deactivated_between_runs():
    """A run after deactivate()/activate() starts from zero torque: a large first
    command is bounded in magnitude only, not measured against the last run's torque."""
    from loop_fakes import FakeArm

    from wamctl import robot
    from wamctl.controllers import GravityCompensation
    from wamctl.dynamics import ArmDynamics
    from wamctl.loop import ControlLoop

    dyn = ArmDynamics()
    arm = FakeArm(q0=robot.START, dynamics=dyn)
    arm.open()
    loop = ControlLoop(arm, dyn)
    assert loop.run(GravityCompensation(dyn), 5).ok
    arm.deactivate()

    class Step:  # a constant torque far (in rate terms) from the last gravity torque
        def reset(self, state):
            pass

        def update(self, tick, state, tau_out):
            tau_out[:] = 0.0
            tau_out[1] = -0.9 * robot.TORQUE_LIMIT[1]

    result = loop.run(Step(), 1)
    assert result.fault is None or result.fault.quantity != "torque_rate"


def test_the_torque_rate_limit_holds_across_loops_on_one_backend():
    """The command a backend holds is the one the *last* loop sent, whichever loop that
    was (an episode's, the hold between episodes, the next episode's)."""
    arm = _arm()
    first, second = ControlLoop(arm, DYN), ControlLoop(arm, DYN)
    assert first.run(GravityCompensation(DYN), 10).ok
    np.testing.assert_array_equal(arm.held_command, arm.sent[-1])
    jump = np.zeros((10, 7))
    jump[:, 1] = 0.3 * robot.TORQUE_LIMIT[1]
    result = second.run(Scripted(jump), 10)     # another loop: it starts from the first's torque
    assert result.fault.quantity == "torque_rate" and result.fault.tick == 0
    assert arm.held_command is None             # the fault idled the arm: nothing held
    assert second.run(GravityCompensation(DYN), 5).ok and first.run(GravityCompensation(DYN), 5).ok


def test_until_ends_a_run_cleanly_after_the_tick_it_says_so():
    arm = _arm()
    loop = ControlLoop(arm, DYN)
    calls = []

    def until():
        calls.append(arm.ticks)
        return len(calls) == 7

    result = loop.run(GravityCompensation(DYN), 1000, until=until)
    assert result.ok and result.ticks_run == 7 and result.stats.ticks == 7 and len(arm.sent) == 7
    assert arm.is_active and arm.held_command is not None     # still holding the last command
    assert len(calls) == 7                                     # asked once per tick, after its write
