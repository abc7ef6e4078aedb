"""The learners: estimators against hand computations, improvement, errors, resume."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from wamctl.errors import LearningError
from wamctl.learners import LEARNERS, PolicyStructure, Sample, hyper_parameters, make_learner
from wamctl.learners.power import DENOMINATOR_EPS

# ----------------------------------------------------------------------------- a task
# A linear policy over local basis functions, as a DMP's forcing term: the action of
# dimension d at step t is s_d φ_tᵀ(θ_d + ε_{t,d}) + c_t,d, and the per-step reward
# exp(-(a_t - a*_t)²) is largest when θ = θ* (a smooth, positive, per-step quadratic).
N_DIMS, N_BASIS, N_STEPS = 2, 3, 30
_t = np.linspace(0, 1, N_STEPS)[:, None]
_c = np.linspace(0, 1, N_BASIS)
_psi = np.exp(-0.5 * (_t - _c) ** 2 / 0.2**2)
FEATURES = _psi / _psi.sum(axis=1, keepdims=True)
SCALE = np.array([1.0, 0.5])
STRUCTURE = PolicyStructure(n_params=N_DIMS * N_BASIS, n_dims=N_DIMS, features=FEATURES,
                            feature_scale=SCALE)
THETA_STAR = np.array([0.8, -0.5, 0.3, 1.0, 0.6, -0.4])


def actions(params, eps_t=None, noise=None):
    theta = np.broadcast_to(params, (N_STEPS, params.size)).copy()
    if eps_t is not None:
        theta += eps_t
    a = np.einsum("tb,tdb->td", FEATURES, theta.reshape(N_STEPS, N_DIMS, N_BASIS)) * SCALE
    return a if noise is None else a + noise


TARGET = actions(THETA_STAR)


def task_rewards(sample: Sample) -> np.ndarray:
    a = actions(np.asarray(sample.params), sample.eps_t, sample.noise)
    return np.exp(-np.sum((a - TARGET) ** 2, axis=1))


def mean_return(theta) -> float:
    return float(task_rewards(Sample(np.asarray(theta))).mean())


# ----------------------------------------------------------------------------- registry
def test_registry_lists_all_methods():
    assert set(LEARNERS) == {"power", "fdg", "vpg", "enac", "rwr", "pibb", "cmaes"}


def test_unknown_learner_lists_valid_names():
    with pytest.raises(ValueError, match="unknown learner 'nope'.*cmaes.*power"):
        make_learner("nope", np.zeros(3))


@pytest.mark.parametrize("name", sorted(LEARNERS))
def test_unknown_hyper_parameter_is_named(name):
    with pytest.raises(TypeError, match="'bogus'"):
        make_learner(name, np.zeros(6), STRUCTURE, bogus=1)
    assert hyper_parameters(name)        # every learner has at least one hyper-parameter


# ----------------------------------------------------------------------------- PoWER by hand
def test_power_return_form_is_the_return_weighted_average_of_the_best():
    learner = make_learner("power", np.zeros(2), seed=0, sigma=1.0, n_best=2,
                           weighting="return", w_form="simple")
    params = [np.array([1.0, 2.0]), np.array([3.0, -1.0]), np.array([-2.0, 0.5])]
    rewards = [np.array([0.2, 0.4]), np.array([0.9, 0.7]), np.array([0.5, 0.5])]   # R = 0.3, 0.8, 0.5
    for i, (p, r) in enumerate(zip(params, rewards)):
        learner.tell(Sample(p, index=i), r)
    # the two best are rollouts 1 (R 0.8) and 2 (R 0.5): θ = (0.8 θ1 + 0.5 θ2)/(0.8 + 0.5)
    expected = (0.8 * params[1] + 0.5 * params[2]) / 1.3
    np.testing.assert_allclose(learner.mean, expected, rtol=1e-9)


def test_power_discards_rollouts_of_negligible_importance():
    learner = make_learner("power", np.zeros(1), sigma=1.0, weighting="return", w_form="simple",
                           min_importance=0.1)
    learner.tell(Sample(np.array([1.0])), np.array([1.0]))
    learner.tell(Sample(np.array([5.0])), np.array([0.05]))     # < 0.1 of the best: dropped
    np.testing.assert_allclose(learner.mean, [1.0], rtol=1e-9)


def test_power_diagonal_q_form_by_hand():
    # 1 dimension, 2 basis functions, 2 steps, σ = (1, 2)
    phi = np.array([[1.0, 0.0], [0.5, 0.5]])
    sigma = np.array([1.0, 2.0])
    structure = PolicyStructure(n_params=2, features=phi)
    learner = make_learner("power", np.zeros(2), structure, sigma=sigma)   # defaults: q, diagonal
    thetas = [np.array([1.0, -1.0]), np.array([2.0, 3.0]), np.array([0.0, 1.0])]
    rewards = [np.array([0.5, 1.0]), np.array([0.2, 0.1]), np.array([1.0, 0.0])]
    for p, r in zip(thetas, rewards):
        learner.tell(Sample(p, info={"sigma": sigma.tolist()}), r)
    num, den = np.zeros(2), np.zeros(2)
    for p, r in zip(thetas, rewards):
        q = [(r[0] + r[1]) / 2, r[1] / 2]                     # reward-to-go / T
        for t in range(2):
            norm = phi[t, 0] ** 2 * sigma[0] ** 2 + phi[t, 1] ** 2 * sigma[1] ** 2
            for i in range(2):
                w = phi[t, i] ** 2 / norm
                num[i] += w * q[t] * p[i]
                den[i] += w * q[t]
    # θ' = θ + Σ W Q (θ_j - θ) / (Σ W Q + 1e-10) = (Σ W Q θ_j + 1e-10 θ)/(Σ W Q + 1e-10)
    np.testing.assert_allclose(learner.mean, num / den, rtol=1e-8)


def test_power_general_form_by_hand():
    phi = np.array([[1.0, 0.0], [0.5, 0.5], [0.2, 0.8]])
    structure = PolicyStructure(n_params=2, features=phi)
    learner = make_learner("power", np.zeros(2), structure, sigma=1.0, w_form="general")
    thetas = [np.array([1.0, -1.0]), np.array([2.0, 3.0])]
    rewards = [np.array([0.5, 1.0, 0.2]), np.array([0.2, 0.1, 0.9])]
    for p, r in zip(thetas, rewards):
        learner.tell(Sample(p), r)
    A, c = np.zeros((2, 2)), np.zeros(2)
    for p, r in zip(thetas, rewards):
        for t in range(3):
            q = r[t:].sum() / 3
            W = np.outer(phi[t], phi[t]) / (phi[t] @ phi[t])   # Σ = I
            A += q * W
            c += q * W @ p
    np.testing.assert_allclose(learner.mean, np.linalg.solve(A, c), rtol=1e-9)


def test_power_per_step_exploration_by_hand():
    phi = np.array([[1.0, 0.0], [0.0, 1.0]])
    structure = PolicyStructure(n_params=2, features=phi)
    learner = make_learner("power", np.zeros(2), structure, seed=0, sigma=1.0, exploration="step")
    sample = learner.ask()
    assert sample.eps_t.shape == (2, 2) and np.all(sample.params == 0)
    r = np.array([0.3, 0.6])
    learner.tell(sample, r)
    # one basis active per step: θ_i = Σ_t Q_t W_ii ε_t,i / Σ_t Q_t W_ii, W_ii = 1 at its step
    np.testing.assert_allclose(learner.mean, sample.eps_t.diagonal(), rtol=1e-8)


def test_power_variance_adaptation_is_clipped():
    learner = make_learner("power", np.zeros(2), seed=0, sigma=2.0, adapt_variance=True,
                           weighting="return", w_form="simple")
    for _ in range(30):
        s = learner.ask()
        learner.tell(s, np.array([np.exp(-np.sum((s.params - 100.0) ** 2))]) + 1e-3)
    assert np.all(learner.sigma ** 2 >= 0.1 * 4.0 - 1e-12) and np.all(learner.sigma ** 2 <= 10 * 4.0 + 1e-12)
    assert not np.allclose(learner.sigma, 2.0)


@pytest.mark.parametrize("bad", [-0.5, np.nan])
def test_power_rejects_negative_or_nan_rewards_naming_step_and_value(bad):
    learner = make_learner("power", np.zeros(6), STRUCTURE, sigma=0.1)
    rewards = np.full(N_STEPS, 0.5)
    rewards[7] = bad
    with pytest.raises(LearningError, match=r"rewards\[7\]"):
        learner.tell(learner.ask(), rewards)
    assert learner.n_told == 0 and not learner.memory          # nothing half-done


def test_power_rejects_rewards_of_the_wrong_length():
    learner = make_learner("power", np.zeros(6), STRUCTURE, sigma=0.1)
    with pytest.raises(LearningError, match="30 steps"):
        learner.tell(learner.ask(), np.ones(5))


@pytest.mark.parametrize("kwargs, name", [
    (dict(sigma=-1.0), "sigma"), (dict(sigma=[1.0, 2.0]), "sigma"), (dict(n_best=0), "n_best"),
    (dict(weighting="bad"), "weighting"), (dict(w_form="bad"), "w_form"),
    (dict(exploration="bad"), "exploration"), (dict(variance_clip=(2.0, 3.0)), "variance_clip"),
])
def test_power_bad_hyper_parameters_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_learner("power", np.zeros(6), STRUCTURE, **kwargs)


# ----------------------------------------------------------------------------- all learners
#: Hyper-parameters tuned by hand for the task above (as the papers tuned theirs per method).
TASK_HYPER = {
    "power": dict(sigma=0.3),
    "fdg": dict(perturbation=0.05, step_size=0.5),
    "vpg": dict(sigma=0.3, batch_size=20, step_size=0.02),
    "enac": dict(sigma=0.3, batch_size=20, step_size=0.5),
    "rwr": dict(sigma=0.3),
    "pibb": dict(sigma=0.3, batch_size=10),
    "cmaes": dict(sigma=0.3),
}
BUDGET = 600


def run(learner, n_rollouts: int):
    for _ in range(n_rollouts):
        sample = learner.ask()
        learner.tell(sample, task_rewards(sample))


@pytest.mark.parametrize("name", sorted(LEARNERS))
def test_each_learner_improves_the_quadratic_task(name):
    theta0 = np.zeros(6)
    learner = make_learner(name, theta0, STRUCTURE, seed=1, **TASK_HYPER[name])
    before = mean_return(theta0)
    run(learner, BUDGET)
    after = mean_return(learner.mean)
    # from ≈0.35 to near the optimum 1: the error in θ must shrink a lot
    assert after > before + 0.5 * (1 - before), (before, after)
    assert np.linalg.norm(learner.mean - THETA_STAR) < 0.5 * np.linalg.norm(theta0 - THETA_STAR)


@pytest.mark.parametrize("name", sorted(LEARNERS))
def test_state_dict_round_trip_continues_identically(name):
    a = make_learner(name, np.zeros(6), STRUCTURE, seed=3, **TASK_HYPER[name])
    run(a, 37)                                  # mid-batch for the batch learners
    pending = a.ask()                           # a rollout asked but not yet told
    state = copy.deepcopy(a.state_dict())
    b = make_learner(name, np.ones(6), STRUCTURE, seed=99, **TASK_HYPER[name])
    b.load_state_dict(state)
    np.testing.assert_array_equal(a.mean, b.mean)
    a.tell(pending, task_rewards(pending))
    b.tell(pending, task_rewards(pending))
    for _ in range(25):
        sa, sb = a.ask(), b.ask()
        np.testing.assert_array_equal(sa.params, sb.params)
        a.tell(sa, task_rewards(sa))
        b.tell(sb, task_rewards(sb))
    np.testing.assert_array_equal(a.mean, b.mean)
