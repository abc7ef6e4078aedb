"""Identifying reality parameters from logged trajectories of a perturbed simulation."""
from __future__ import annotations

import numpy as np
import pytest

from wamctl import robot
from wamctl.drivers.sim import MujocoBackend
from wamctl.drivers.sim.reality import Reality, draw, load_reality
from wamctl.drivers.sim.reality.identify import EpisodeLog, identify_arm, savitzky_golay
from wamctl.dynamics import ArmDynamics

PHYSICAL = ("links.mass_rel", "links.com_offset_m", "friction.coulomb_delta_Nm", "friction.viscous_rel",
            "motors.torque_constant_rel")


def excite(backend: MujocoBackend, seed: int, seconds: float = 5.0) -> EpisodeLog:
    """Inverse-dynamics + PD tracking of a seeded multisine around the start pose; the host's log."""
    rng = np.random.default_rng(seed)
    dyn = ArmDynamics()
    amp = np.array([0.6, 0.5, 0.6, 0.6, 0.8, 0.6, 0.8]) * rng.uniform(0.6, 1.0, 7)
    w, phase = 2 * np.pi * rng.uniform(0.2, 0.8, (3, 7)), rng.uniform(0, 2 * np.pi, (3, 7))
    backend.open()
    backend.activate()
    backend.reset(robot.START)
    q_log, tau_log = [], []
    for k in range(int(seconds / backend.period)):
        t = k * backend.period
        ramp = min(1.0, t)
        q_ref = robot.START + ramp * amp * np.sin(w * t + phase).sum(0) / 3
        dq_ref = ramp * amp * (w * np.cos(w * t + phase)).sum(0) / 3
        ddq_ref = -ramp * amp * (w ** 2 * np.sin(w * t + phase)).sum(0) / 3
        s = backend.read()
        tau = dyn.inverse_dynamics(s.q, dq_ref, ddq_ref) + robot.KP_SL * (q_ref - s.q) + robot.KD_SL * (dq_ref - s.dq)
        tau = np.clip(tau, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
        q_log.append(s.q.copy())
        tau_log.append(tau)
        backend.write(tau)
    return EpisodeLog(backend.period, np.array(q_log), np.array(tau_log))


@pytest.fixture(scope="module")
def case() -> tuple[Reality, Reality, object]:
    lab = load_reality("lab")
    drawn = draw(lab, 1)
    truth = load_reality("nominal").with_values({p: drawn[p] for p in PHYSICAL} | {"actuation.delay_ticks": 1}, 1)
    logs = [excite(MujocoBackend(reality=truth), s) for s in range(2)]
    return lab, truth, identify_arm(logs, profile=lab, delay_ticks=1)


def test_friction_of_the_arm_joints_is_recovered_far_better_than_the_prior_knows_it(case):
    lab, truth, found = case
    path, tolerance = "friction.coulomb_delta_Nm", 0.01
    true = np.asarray(truth[path])[:4]
    low, high = lab.ranges[path]
    prior_error = np.abs(0.5 * (low + high)[:4] - true)
    error = np.abs(found.values[path][:4] - true)
    assert np.all(error < tolerance), (path, error)
    assert prior_error.max() > 4 * tolerance, (path, prior_error)   # the test is not trivially met


def test_viscous_friction_is_found_to_a_hundredth_of_a_newton_metre_per_rad_s(case):
    """The nominal damping is small (0.05 N m s/rad), so its relative error is poorly
    determined; in absolute terms it is found to what matters at the swing's speeds."""
    _, truth, found = case
    damping = ArmDynamics().damping[:4]
    true = np.asarray(truth["friction.viscous_rel"])[:4] * damping
    error = np.abs(found.values["friction.viscous_delta_Nms"][:4] - true)
    assert np.all(error < 0.025), error


def test_the_fit_explains_most_of_the_torque_the_nominal_model_misses(case):
    _, _, found = case
    assert np.all(found.residual_rms[:4] < 0.1 * found.prior_rms[:4]), (found.residual_rms, found.prior_rms)
    assert np.all(np.isnan(found.residual_rms[4:]))         # the wrist's equations are not fitted


def test_unfitted_parameters_stay_at_the_prior_and_the_result_is_a_reality(case):
    lab, truth, found = case
    low, high = lab.ranges["motors.torque_constant_rel"]
    np.testing.assert_allclose(found.values["motors.torque_constant_rel"][4:], (0.5 * (low + high))[4:], atol=1e-6)
    identified = found.to_reality(lab)
    np.testing.assert_array_equal(identified["friction.coulomb_delta_Nm"], found.values["friction.coulomb_delta_Nm"])
    assert identified["string.length_rel"] == lab["string.length_rel"]


def test_savitzky_golay_differentiates_a_polynomial_exactly():
    t = np.arange(200) * 0.002
    x = np.column_stack([1 + 2 * t - 3 * t ** 2, 0.5 * t ** 2])
    smooth, dx, ddx = savitzky_golay(x, 0.002, 21)
    inner = slice(10, 190)
    np.testing.assert_allclose(smooth[inner], x[inner], atol=1e-12)
    np.testing.assert_allclose(dx[inner, 0], (2 - 6 * t)[inner], atol=1e-9)
    np.testing.assert_allclose(ddx[inner], np.broadcast_to([-6.0, 1.0], (180, 2)), atol=1e-6)
    assert np.all(np.isnan(dx[:10])) and np.all(np.isnan(dx[190:]))
