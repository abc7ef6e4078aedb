"""Controllers: the torque laws against independent formulas, and closed-loop behaviour
on an arm integrated with the same model."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from loop_fakes import FakeArm

from wamctl import robot
from wamctl.backend import JointState
from wamctl.controllers import DampingStop, GravityCompensation, JointTracking, TrajectoryReference
from wamctl.dynamics import ArmDynamics
from wamctl.loop import ControlLoop, EpisodeLog
from wamctl.safety import SafetyLimits

DYN = ArmDynamics()
SOFT = SafetyLimits()
seeds = st.integers(0, 2**31)


def _random_state(rng, speed=0.5):
    lo, hi = SOFT.soft_lower, SOFT.soft_upper
    q = lo + (hi - lo) * rng.uniform(0.2, 0.8, 7)
    return JointState(0.0, q, speed * rng.standard_normal(7))


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_tracking_is_feedforward_plus_pd(seed):
    rng = np.random.default_rng(seed)
    des = _random_state(rng)
    ddq_d = rng.standard_normal(7)
    ref = TrajectoryReference(des.q[None], des.dq[None], ddq_d[None])
    ctrl = JointTracking(DYN, ref)
    meas = JointState(0.0, des.q + 0.05 * rng.standard_normal(7), des.dq + 0.1 * rng.standard_normal(7))
    tau = np.zeros(7)
    ctrl.update(0, meas, tau)
    # independent form: M(q_d) ddq_d + h(q_d, dq_d) + D dq_d + Kp e + Kd de
    ff = DYN.mass_matrix(des.q) @ ddq_d + DYN.bias(des.q, des.dq) + DYN.damping * des.dq
    pd = robot.KP_SL * (des.q - meas.q) + robot.KD_SL * (des.dq - meas.dq)
    np.testing.assert_allclose(tau, ff + pd, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ctrl.error, des.q - meas.q)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_gravity_and_damping_stop_laws(seed):
    rng = np.random.default_rng(seed)
    s = _random_state(rng)
    tau = np.zeros(7)
    GravityCompensation(DYN).update(0, s, tau)
    g = DYN.bias(s.q, np.zeros(7)).copy()  # h(q, 0) = g(q): a different Pinocchio path
    np.testing.assert_allclose(tau, g, atol=1e-10)
    DampingStop(DYN).update(0, s, tau)
    np.testing.assert_allclose(tau, g - robot.KD_STOP * s.dq, atol=1e-10)


@settings(max_examples=10, deadline=None)
@given(seeds)
def test_damping_stop_only_removes_energy(seed):
    """With gravity compensated, dE/dt = -dq^T (K_stop + D) dq <= 0 for E = dq^T M dq / 2."""
    rng = np.random.default_rng(seed)
    s = _random_state(rng, speed=0.3)
    arm = FakeArm(q0=s.q, dq0=s.dq, dynamics=DYN, substeps=8)
    arm.open()
    log = EpisodeLog.allocate(300)
    result = ControlLoop(arm, DYN).run(DampingStop(DYN), 300, log=log)
    assert result.ok
    energy = np.array([0.5 * dq @ DYN.mass_matrix(q) @ dq for q, dq in zip(log.q, log.dq)])
    assert (np.diff(energy) <= 1e-6 * energy[0] + 1e-12).all()
    assert energy[-1] < 0.05 * energy[0]


def test_tracking_follows_a_moving_reference_and_recovers_from_an_offset():
    period, n = 0.002, 1000
    t = np.arange(n)[:, None] * period
    amp, w = np.array([0.3, 0.2, 0.3, 0.3, 0.4, 0.4, 0.5]), 2 * np.pi * 0.5
    q = robot.START + amp * np.sin(w * t)
    dq = amp * w * np.cos(w * t)
    ddq = -amp * w ** 2 * np.sin(w * t)
    ref = TrajectoryReference(q, dq, ddq)
    # on the reference at t=0: the feed-forward alone tracks the same model
    arm = FakeArm(q0=q[0], dq0=dq[0], dynamics=DYN)
    arm.open()
    log = EpisodeLog.allocate(n)
    assert ControlLoop(arm, DYN).run(JointTracking(DYN, ref), n, log=log).ok
    assert np.abs(log.q - q).max() < 1e-3
    # 0.02 rad off at the start: the PD pulls it back
    arm = FakeArm(q0=q[0] + 0.02, dq0=dq[0], dynamics=DYN)
    arm.open()
    assert ControlLoop(arm, DYN).run(JointTracking(DYN, ref), n, log=log).ok
    err = np.abs(log.q - q)
    assert err[-100:].max() < 0.1 * err[0].max()


def test_trajectory_reference_holds_the_last_sample_at_rest():
    q = np.linspace(0, 1, 5)[:, None] * np.ones(7)
    ref = TrajectoryReference(q, np.ones_like(q), np.ones_like(q))
    q_d, dq_d, ddq_d = ref.at(2)
    np.testing.assert_array_equal(q_d, q[2]) and np.testing.assert_array_equal(dq_d, 1.0)
    q_d, dq_d, ddq_d = ref.at(100)
    np.testing.assert_array_equal(q_d, q[-1])
    assert not dq_d.any() and not ddq_d.any()


@pytest.mark.parametrize("q, match", [(np.zeros((3, 6)), "shape"), (np.zeros((0, 7)), "shape"),
                                      (np.full((2, 7), np.nan), "not finite")])
def test_trajectory_reference_rejects_bad_arrays(q, match):
    with pytest.raises(ValueError, match=match):
        TrajectoryReference(q)


def test_negative_gains_are_rejected():
    ref = TrajectoryReference(np.zeros((1, 7)))
    with pytest.raises(ValueError, match="kp"):
        JointTracking(DYN, ref, kp=-robot.KP_SL)
    with pytest.raises(ValueError, match="kd"):
        DampingStop(DYN, kd=np.r_[1.0, 1, 1, 1, 1, 1, np.nan])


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


def test_tracking_follows_a_reference_in_sim(sim):
    from wamctl.bench.loop import SwingTracking, swing_reference

    n = 1500
    loop = ControlLoop(sim)
    log = EpisodeLog.allocate(n)
    assert loop.run(SwingTracking(loop.dynamics, n, sim.period), n, log=log).ok
    ref = swing_reference(log.q[0], n, sim.period)
    assert np.abs(ref.q - log.q).max() < 2e-3
    assert np.abs(log.q[:, 0] - log.q[0, 0]).max() > 0.4  # it really swung (2 A = 0.5 rad)


def test_gravity_compensation_holds_the_sim_arm(sim):
    sim.open()
    loop = ControlLoop(sim)
    assert move_to_start(loop)
    q0 = sim.read().q.copy()
    result = loop.run(GravityCompensation(loop.dynamics), 1000)
    assert result.ok and np.abs(result.final_state.q - q0).max() < 1e-3


def move_to_start(loop):
    from wamctl.moves import move_to
    return move_to(loop.backend, robot.START, loop=loop).loop.ok


def test_a_runaway_wrist_trips_the_velocity_limit_then_stops_and_idles_in_sim(sim):
    loop = ControlLoop(sim)
    assert move_to_start(loop)

    class Runaway(GravityCompensation):
        def update(self, tick, state, tau_out):
            super().update(tick, state, tau_out)
            # ramp J7 (the lightest joint) to nearly full torque within the rate limit
            step = 0.9 * robot.TORQUE_RATE_LIMIT[6] * sim.period
            tau_out[6] = min(0.95 * robot.TORQUE_LIMIT[6], tau_out[6] + step * (tick + 1))

    result = loop.run(Runaway(loop.dynamics), 500)
    assert result.fault is not None and result.fault.quantity == "velocity"
    assert result.fault.joint == 6 and result.fault.tick < 100
    assert not sim.is_active  # idled after the damping stop
    assert abs(result.final_state.dq[6]) < robot.VELOCITY_LIMIT[6]
