"""The hold between episodes (wamctl.standby): bumpless from the torque in force, holds the
pose, ends on the request flag, stops on a fault; never on a lockstep backend. On injected
time (FakeTime), so the host's timing cannot decide anything."""
from __future__ import annotations

import numpy as np
import pytest
from loop_fakes import FakeArm

from wamctl import robot
from wamctl.clock import FakeTime
from wamctl.controllers import GravityCompensation, JointTracking, TrajectoryReference
from wamctl.dynamics import ArmDynamics
from wamctl.loop import ControlLoop
from wamctl.standby import StillHold, hold

DYN = ArmDynamics()


def _wall_arm() -> tuple[FakeArm, ControlLoop, FakeTime]:
    """The fake arm on its own clock (not lockstep), its loop on injected wall time."""
    arm = FakeArm(q0=robot.START, dynamics=DYN, lockstep=False)
    arm.open()
    fake = FakeTime(start_ns=10**12)
    return arm, ControlLoop(arm, DYN, clock=fake.clock(arm.period)), fake


def test_the_hold_starts_from_the_torque_in_force_and_holds_the_pose():
    arm, loop, _ = _wall_arm()
    # an episode that ends at rest off the gravity-only pose: PD + an offset hold it there
    q_goal = robot.START + 0.05
    reference = TrajectoryReference(np.tile(q_goal, (1500, 1)))
    assert loop.run(JointTracking(DYN, reference), 1500).ok
    in_force, q_end = arm.sent[-1].copy(), arm.read().q.copy()
    n_before = len(arm.sent)
    assert hold(loop, lambda: len(arm.sent) >= n_before + 600) is None
    held = np.array(arm.sent[n_before:])
    assert len(held) == 600
    # bumpless: the first command of the hold is the one in force but for the damping of
    # what is left of the arm's motion (mN m, against a torque-rate budget of N m per tick)
    np.testing.assert_allclose(held[0], in_force, atol=1e-2)
    assert (np.abs(held[0] - in_force) / (robot.TORQUE_RATE_LIMIT * arm.period)).max() < 1e-3
    # and the arm stays where the episode left it
    assert np.abs(arm.read().q - q_end).max() < 1e-4
    np.testing.assert_array_equal(arm.held_command, held[-1])


def test_without_a_previous_command_the_hold_is_gravity_plus_pd():
    arm, loop, _ = _wall_arm()
    arm.activate()                      # active, nothing sent since
    controller = StillHold(DYN, arm)
    state = arm.read()
    controller.reset(state)
    tau = np.zeros(robot.N_JOINTS)
    controller.update(0, state, tau)
    np.testing.assert_allclose(tau, DYN.gravity(state.q), atol=1e-12)


def test_the_hold_ends_at_once_when_asked_already_and_never_runs_on_lockstep_or_inactive():
    arm, loop, _ = _wall_arm()
    assert loop.run(GravityCompensation(DYN), 5).ok
    sent = len(arm.sent)
    assert hold(loop, lambda: True) is None and len(arm.sent) == sent
    lockstep = FakeArm(q0=robot.START, dynamics=DYN)
    lockstep.open()
    lock_loop = ControlLoop(lockstep, DYN)
    assert lock_loop.run(GravityCompensation(DYN), 5).ok
    assert hold(lock_loop, lambda: False) is None and len(lockstep.sent) == 5
    arm.deactivate()
    assert hold(loop, lambda: False) is None and len(arm.sent) == sent


@pytest.mark.parametrize("kind", ["puck_silent", "bus_off"])
def test_a_fault_in_the_hold_stops_the_arm_and_is_returned(kind):
    arm, loop, _ = _wall_arm()
    assert loop.run(GravityCompensation(DYN), 5).ok
    arm.fail_at = (arm.ticks + 40, "read", kind)
    fault = hold(loop, lambda: False)
    assert fault is not None and fault.quantity == kind
    assert not arm.is_active and arm.idled >= 1


def test_the_hold_runs_in_chunks_and_carries_the_command_across_them(monkeypatch):
    import wamctl.standby as standby

    monkeypatch.setattr(standby, "CHUNK", 0.02)        # 10 ticks per run at 500 Hz
    arm, loop, _ = _wall_arm()
    assert loop.run(GravityCompensation(DYN), 5).ok
    assert hold(loop, lambda: len(arm.sent) >= 5 + 35) is None
    assert len(arm.sent) == 5 + 35
    steps = np.abs(np.diff(np.array(arm.sent), axis=0)).max()
    assert steps < 0.05                                 # no jump at any chunk boundary
