"""Ruckig moves: limits respected, goal reached, targets validated before moving."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from loop_fakes import FakeArm

from wamctl import robot
from wamctl.dynamics import ArmDynamics
from wamctl.errors import ConfigError
from wamctl.loop import ControlLoop
from wamctl.moves import TARGET_INSET, MoveLimits, check_target, move_to, named_pose, plan_move, target_range
from wamctl.safety import SafetyLimits

DYN = ArmDynamics()
LO, HI = target_range(SafetyLimits())
LIM = MoveLimits()
poses = st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7).map(lambda u: LO + np.array(u) * (HI - LO))


@settings(max_examples=40, deadline=None)
@given(poses, poses)
def test_moves_respect_the_kinematic_limits_and_end_at_rest_on_the_goal(q0, q1):
    move = plan_move(q0, q1)
    dt = 1e-3
    q, dq, ddq = move.sample_ticks(dt)
    np.testing.assert_allclose(q[0], q0, atol=1e-9)
    np.testing.assert_allclose(q[-1], q1, atol=1e-9)
    assert np.abs(dq[-1]).max() < 1e-9 and np.abs(ddq[-1]).max() < 1e-9
    assert (np.abs(dq) <= LIM.velocity * (1 + 1e-6)).all()
    assert (np.abs(ddq) <= LIM.acceleration * (1 + 1e-6)).all()
    jerk = np.diff(ddq, axis=0) / dt  # finite differences smear a jerk switch over one step
    assert (np.abs(jerk) <= LIM.jerk * (1 + 1e-3)).all()
    # no joint can be faster than its own velocity-limited lower bound
    assert move.duration >= (np.abs(q1 - q0) / LIM.velocity).max() - 1e-9
    # the sampled derivatives are consistent with the positions
    np.testing.assert_allclose(np.diff(q, axis=0) / dt, (dq[1:] + dq[:-1]) / 2, atol=2e-4)


@settings(max_examples=20, deadline=None)
@given(poses, poses, st.floats(0.1, 1.0))
def test_scaling_the_limits_stretches_the_move_in_time(q0, q1, f):
    base = plan_move(q0, q1)
    slow = plan_move(q0, q1, LIM.scaled(f))
    assert slow.duration == pytest.approx(base.duration / f, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("j, value", [(0, 2.6), (3, 3.13), (5, -1.6), (6, np.nan)])
def test_targets_outside_the_limits_are_rejected_naming_joint_and_value(j, value):
    goal = robot.START.copy()
    goal[j] = value
    with pytest.raises(ConfigError, match=f"J{j + 1}") as info:
        plan_move(robot.START, goal)
    assert info.value.field == f"J{j + 1}"
    assert np.isnan(info.value.value) if np.isnan(value) else info.value.value == value


def test_targets_need_seven_joints():
    with pytest.raises(ConfigError, match="7 joint values"):
        check_target(np.zeros(6))


def test_home_is_clipped_inside_the_soft_limits_and_start_is_unchanged():
    home = named_pose("home")
    assert home[3] == pytest.approx(robot.JOINT_UPPER[3] - robot.POSITION_MARGIN - TARGET_INSET)
    np.testing.assert_array_equal(np.delete(home, [1, 3]), np.delete(robot.HOME, [1, 3]))
    np.testing.assert_array_equal(named_pose("start"), robot.START)
    check_target(home)
    with pytest.raises(ConfigError, match="unknown pose"):
        named_pose("nowhere")


def test_a_start_beyond_the_soft_limit_can_move_back_in():
    move = plan_move(robot.HOME, robot.START)  # the WAM at rest on the J4 stop
    assert move.duration > 0


def test_a_moving_start_that_would_overshoot_a_limit_is_rejected():
    q0 = HI - 0.05
    with pytest.raises(ConfigError, match="would take J"):
        plan_move(q0, q0, dq_start=LIM.velocity * 0.9)


def test_move_to_reaches_the_goal_within_limits_on_a_model_arm():
    arm = FakeArm(q0=robot.START, dynamics=DYN)
    arm.open()
    loop = ControlLoop(arm, DYN)
    result = move_to(arm, named_pose("home"), loop=loop)
    assert result.loop.ok, result.loop.fault
    assert result.max_error < 1e-3
    sent = np.array(arm.sent)
    assert (np.abs(sent) <= robot.TORQUE_LIMIT).all()
    summary = result.move.summary()
    assert (np.array(summary["peak_velocity_rad_s"]) <= LIM.velocity * (1 + 1e-6)).all()


def test_a_move_is_planned_again_from_where_the_arm_sank_while_it_was_activated():
    """Planned from the pose read while the arm was idle, then the arm sinks 0.2 rad on J2
    before the operator activates it: the move starts from where the arm is (tracking from
    the old plan would have begun with the whole fall as its error)."""
    from wamctl.moves import prepare_move, run_move

    arm = FakeArm(q0=robot.START, dynamics=DYN)
    arm.open()
    loop = ControlLoop(arm, DYN)
    prepared = prepare_move(loop, named_pose("home"))
    sunk = arm._plant.q.copy()
    sunk[1] += 0.2
    arm._plant.q[:] = sunk
    arm._plant.dq[1] = 0.3            # still sinking when activated: planned from rest all the same
    result = run_move(loop, prepared)
    assert result.loop.ok, result.loop.fault
    np.testing.assert_allclose(result.move.q_start, sunk)
    assert result.max_error < 1e-3
    first = np.abs(arm.sent[0] - DYN.gravity(sunk))
    assert first.max() < 20.0, first       # N m: the damping of 0.3 rad/s, no position error


# -- against the MuJoCo backend -------------------------------------------------------------
@pytest.fixture
def sim(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo may write MUJOCO_LOG.TXT into the cwd
    import mujoco

    from wamctl.backend import create_backend

    with create_backend("sim") as backend:
        # the arm without its joints' dry friction (wamctl.robot.FRICTION): these tests hold
        # the arm to a reference within a few mrad, which SL's soft wrist gains do not
        # against 0.1 N m of stiction (J7: 0.1 / 2.5 = 40 mrad)
        backend.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS
        yield backend


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_move_reaches_its_target_within_limits_in_sim(sim, seed):
    from wamctl.loop import EpisodeLog

    loop = ControlLoop(sim)
    assert move_to(sim, robot.START, loop=loop).loop.ok  # from the stand's zero pose
    goal = robot.START + np.random.default_rng(seed).uniform(-0.3, 0.3, 7)
    log = EpisodeLog.allocate(4000)
    from wamctl.moves import prepare_move
    prepared = prepare_move(loop, goal)
    result = loop.run(prepared.controller, prepared.n_ticks, log=log)
    assert result.ok, result.fault
    assert np.abs(goal - result.final_state.q).max() < 1e-3
    # the arm itself stayed within the move's velocity limits (tracking adds little)
    assert (np.abs(log.dq[:log.n]).max(axis=0) <= LIM.velocity * 1.05).all()
    assert (np.abs(log.tau[:log.n]) <= robot.TORQUE_LIMIT).all()
