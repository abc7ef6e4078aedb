"""Tasks of the learning benchmark: rewards on hand-made trajectories, exact optima, physics."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wamctl import tasks
from wamctl.errors import ConfigError
from wamctl.learners.base import Sample
from wamctl.tasks import EpisodicTask, load_task
from wamctl.tasks import reach as reach_mod
from wamctl.tasks import swingup as swing_mod
from wamctl.tasks import viapoint as via_mod

H = 200  # the horizon of reach/viapoint (1 s at 5 ms)


@pytest.fixture(scope="module")
def reach():
    return load_task("reach")


@pytest.fixture(scope="module")
def viapoint():
    return load_task("viapoint")


@pytest.fixture(scope="module")
def kober():
    return load_task("kober1d")


@pytest.fixture(scope="module")
def swing():
    return load_task("swingup")


def _stack(traj):
    return np.vstack([traj.q[:, 0], traj.dq[:, 0], traj.ddq[:, 0]])


# -- registry -----------------------------------------------------------------------
def test_unknown_task_names_the_value():
    with pytest.raises(ConfigError, match="nosuchtask"):
        load_task("nosuchtask")


@pytest.mark.parametrize("name", ["reach", "viapoint", "kober1d", "swingup"])
def test_tasks_follow_the_protocol(name):
    task = load_task(name)
    assert isinstance(task, EpisodicTask) and task.name == name
    theta = task.initial_params()
    structure = task.structure()
    assert structure.n_params == theta.size == 10
    steps = structure.features.shape[0]
    rewards = task.rollout(Sample(params=theta)).rewards
    assert rewards.shape == (steps,)
    # deterministic, and the noise-free return is the plain rollout's return measure
    assert np.array_equal(rewards, task.rollout(Sample(params=theta)).rewards)


def test_default_hyper_reads_the_tuning_file(reach):
    table = tasks._tuning()
    for method, entry in table.get("reach", {}).items():
        assert reach.default_hyper(method) == entry["chosen"]
    assert reach.default_hyper("no-such-method") == {}


# -- the affine DMP rollout is the DMP --------------------------------------------------
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), per_step=st.booleans())
def test_affine_rollout_equals_the_dmp(reach, seed, per_step):
    rng = np.random.default_rng(seed)
    theta = rng.normal(scale=200.0, size=10)
    noise = rng.normal(scale=30.0, size=(H, 1))
    eps_t = rng.normal(scale=50.0, size=(H, 10)) if per_step else None
    fast = reach.affine(theta, noise, eps_t)
    slow = _stack(reach.dmp.rollout(params=theta, noise=noise, eps_t=eps_t))
    np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-8)
    assert reach.affine.per_step_exact


# -- reach and via-point rewards by hand ---------------------------------------------------
def test_constant_trajectory_costs_by_hand(reach, viapoint):
    still = np.zeros(H + 1)
    # q ≡ 0: only (q − g)² = 1 on the H/2 steps after the half, weighted by c2
    assert reach.cost(still, still, still) == pytest.approx(reach_mod.C2 * (H // 2))
    assert viapoint.cost(still, still, still) == pytest.approx(
        via_mod.C2_VIA * (H // 2) + via_mod.C3_VIA * via_mod.VIA_POSITION ** 2)
    at_goal = np.ones(H + 1)
    assert reach.cost(at_goal, still, still) == 0.0
    # a constant acceleration a in the first half only costs c1 a² (H/2 + 1) there
    acc = np.where(np.arange(H + 1) <= H // 2, 3.0, 0.0)
    assert reach.cost(at_goal, still, acc) == pytest.approx(reach_mod.C1 * 9.0 * (H // 2 + 1))


def test_step_rewards_sum_to_the_cost_and_are_causal(reach):
    rng = np.random.default_rng(3)
    theta = reach.best_dmp_params()
    noise = rng.normal(scale=20.0, size=(H, 1))
    base = reach.rollout(Sample(params=theta, noise=noise)).rewards
    z = reach.affine(theta, noise)
    assert base.sum() == pytest.approx(-reach.cost(*z))
    # changing the exploration from step k on leaves the rewards of steps < k alone
    k = 120
    later = noise.copy()
    later[k:] += rng.normal(scale=20.0, size=(H - k, 1))
    changed = reach.rollout(Sample(params=theta, noise=later)).rewards
    np.testing.assert_array_equal(changed[:k], base[:k])
    assert not np.allclose(changed[k:], base[k:])


def _cubic(horizon: int, dt: float):
    """The continuous analytic optimum sampled: a cubic from 0 to 1 in H/2, then holding."""
    t = np.arange(horizon + 1) * dt
    half = horizon // 2 * dt
    s = np.clip(t / half, 0.0, 1.0)
    inside = t <= half
    q = 3 * s ** 2 - 2 * s ** 3
    dq = np.where(inside, 6 * (s - s ** 2) / half, 0.0)
    ddq = np.where(inside, (6 - 12 * s) / half ** 2, 0.0)
    return q, dq, ddq


def test_reach_optimum_is_the_discrete_cubic(reach):
    z = reach.optimal_trajectory()
    assert reach.cost(*z) == pytest.approx(-reach.optimum(), rel=1e-9)
    # it arrives at the goal, at rest, at H/2 (the boundary conditions of the analytic solution)
    assert abs(z[0, H // 2 + 1] - reach_mod.GOAL) < 5e-3
    assert np.abs(z[0, H // 2 + 1:] - reach_mod.GOAL).max() < 5e-3
    # the sampled continuous cubic is a little worse (it ignores Euler), and close
    cubic = reach.cost(*_cubic(H, reach_mod.DT))
    assert -reach.optimum() < cubic < 1.1 * -reach.optimum()
    # and the cubic's first-half acceleration is the optimum's, up to discretisation
    np.testing.assert_allclose(z[2, : H // 2], _cubic(H, reach_mod.DT)[2][: H // 2], atol=2.5)


@pytest.mark.parametrize("fixture", ["reach", "viapoint"])
def test_optima_are_minima(fixture, request):
    task = request.getfixturevalue(fixture)
    best = task.optimum()
    best_dmp = task.reference_returns()[f"best {task.dmp.n_params()}-weight DMP"]
    assert best_dmp < best  # 10 weights cannot represent the optimum exactly
    rng = np.random.default_rng(11)
    eps_opt = np.linalg.lstsq(task.affine.G[2, :H], task.optimal_trajectory()[2, :H] - task.affine.z0[2, :H],
                              rcond=None)[0]
    theta_opt = task.best_dmp_params()
    assert task.noise_free_return(theta_opt) == pytest.approx(best_dmp, rel=1e-9)
    for _ in range(20):
        d = rng.normal(size=H)
        z = task.affine(np.zeros(10), eps_opt + 1e-2 * d)
        assert task.cost(*z) >= -best - 1e-9
        assert task.noise_free_return(theta_opt + rng.normal(scale=1.0, size=10)) <= best_dmp


@pytest.mark.parametrize("name", ["reach", "viapoint", "swingup"])
def test_positive_transform_is_positive_and_monotone(name):
    task = load_task(name)
    rng = np.random.default_rng(5)
    theta0 = task.initial_params()
    scale = 0.3 * np.abs(theta0) + 1.0
    pairs = []
    for _ in range(30):
        sample = Sample(params=theta0 + rng.normal(scale=scale, size=theta0.size))
        native = task.rollout(sample).rewards
        positive = task.positive_rewards(native)
        assert positive.shape == native.shape and np.all(positive >= 0) and positive.sum() > 0
        pairs.append((native.sum(), positive.sum()))
    pairs.sort()
    assert len({native for native, _ in pairs}) == len(pairs)  # the rollouts differ
    transformed = [p for _, p in pairs]
    assert all(a < b for a, b in zip(transformed, transformed[1:]))


def test_via_point_is_at_seven_twentieths(viapoint):
    via = [t for t in viapoint.terms if t.weight == via_mod.C3_VIA][0]
    assert via.indices.tolist() == [round(7 * H / 20)] and via.channel == reach_mod.Q


# -- Kober's demo --------------------------------------------------------------------
def test_kober1d_zero_weight_return(kober):
    # Kober's script: 0.766 with 201 steps; the same DMP over its T = 200 steps gives 0.765
    assert kober.noise_free_return(np.zeros(10)) == pytest.approx(0.766, abs=2e-3)
    assert kober.positive_rewards(np.array([0.5, 0.2])).tolist() == [0.5, 0.2]


def test_kober1d_reward_by_hand(kober):
    y = np.linspace(0.0, 1.0, 201)
    r = kober.step_rewards(y)
    assert r.shape == (200,) and r[-1] == 1.0 and r[0] == pytest.approx(math.exp(-1 + 1 / 200))


# -- swing-up ---------------------------------------------------------------------------
def test_swingup_cannot_lift_directly(swing):
    assert swing_mod.TORQUE_LIMIT < swing_mod.MASS * swing_mod.GRAVITY * swing_mod.LENGTH
    direct = np.zeros(10)
    direct[-1] = math.pi  # zero shape: the DMP's spring-damper straight to the top
    signals = swing.simulate_params(direct)
    assert np.abs(signals["torque"]).max() <= swing_mod.TORQUE_LIMIT + 1e-12
    assert signals["theta"].max() < math.pi / 2  # stalls below horizontal
    # the same reference with an unlimited motor does reach the top: the limit is what stops it
    strong = swing_mod.simulate(signals["q_ref"], np.gradient(signals["q_ref"], swing_mod.DT),
                                np.gradient(np.gradient(signals["q_ref"], swing_mod.DT), swing_mod.DT),
                                torque_limit=100.0)
    assert abs(strong[0][-1] - math.pi) < 0.05


def test_swingup_demo_swings_away_first_and_falls_short(swing):
    times, angles = swing_mod.demonstration()
    assert angles.min() < -0.5 and angles[-1] == pytest.approx(math.pi)
    assert np.argmin(angles) < np.argmax(angles)
    signals = swing.simulate_params(swing.initial_params())
    assert abs(signals["theta"][-1] - math.pi) > 0.1  # imitation alone does not balance it
    result = swing.rollout(Sample(params=swing.initial_params()))
    assert result.info == {"upright_at_end": False}


def test_swingup_reward_by_hand():
    steps = 4
    upright = np.full(steps + 1, math.pi)
    rest = np.zeros(steps + 1)
    assert np.all(swing_mod.step_rewards(upright, rest, np.zeros(steps)) == 0.0)
    hanging = swing_mod.step_rewards(np.zeros(steps + 1), rest, np.full(steps, swing_mod.TORQUE_LIMIT))
    np.testing.assert_allclose(hanging, -(math.pi ** 2 + swing_mod.TORQUE_WEIGHT) / steps)
    # the angle error is wrapped: 3π is upright, −π too
    assert swing_mod.step_rewards(np.array([0, 3 * math.pi]), np.zeros(2), np.zeros(1))[0] == pytest.approx(0.0)


def test_swingup_success_is_ending_upright(swing):
    result = swing.rollout(Sample(swing.initial_params()))
    final = swing.simulate_params(swing.initial_params())["theta"][-1]
    upright = abs(float(np.angle(np.exp(1j * (final - math.pi))))) < swing_mod.UPRIGHT_TOLERANCE
    assert result.success is upright and result.info["upright_at_end"] is upright
    assert swing.score(result.rewards) == pytest.approx(math.exp(float(np.sum(result.rewards))))
