"""The learners: estimators against hand computations, improvement, errors, resume."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from wamctl.errors import LearningError
from wamctl.learners import LEARNERS, PolicyStructure, Sample, hyper_parameters, make_learner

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
THETA_STAR = 2 * np.array([0.8, -0.5, 0.3, 1.0, 0.6, -0.4])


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
    assert set(LEARNERS) == {"power", "fdg", "vpg", "enac", "rwr", "pibb", "cmaes", "blind"}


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
    "fdg": dict(perturbation=0.05, step_size=0.3),
    "vpg": dict(sigma=0.3, batch_size=20, step_size=1.0),
    "enac": dict(sigma=0.3, batch_size=20, step_size=30.0),
    "rwr": dict(sigma=0.3),
    "pibb": dict(sigma=0.3, batch_size=10),
    "cmaes": dict(sigma=0.3),
    "blind": dict(sigma=0.3),
}
BUDGET = 600


def run(learner, n_rollouts: int):
    for _ in range(n_rollouts):
        sample = learner.ask()
        learner.tell(sample, task_rewards(sample))


@pytest.mark.parametrize("name", sorted(set(LEARNERS) - {"blind"}))
def test_each_learner_improves_the_quadratic_task(name):
    theta0 = np.zeros(6)
    learner = make_learner(name, theta0, STRUCTURE, seed=1, **TASK_HYPER[name])
    before = mean_return(theta0)
    run(learner, BUDGET)
    after = mean_return(learner.mean)
    # from ≈0.51 towards the optimum 1: the error in θ must at least halve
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


# ----------------------------------------------------------------------------- baselines by hand
# Tiny policy: 1 dimension, 2 basis functions, 2 steps, amplitude scale 1.
PHI_2 = np.array([[0.9, 0.1], [0.3, 0.7]])
TINY = PolicyStructure(n_params=2, n_dims=1, features=PHI_2)
TINY_REWARDS = [np.array([0.2, 0.6]), np.array([0.9, 0.1]), np.array([0.4, 0.2])]   # R 0.4, 0.5, 0.3


def run_batch(name, rewards, **hyper):
    learner = make_learner(name, np.zeros(2), TINY, seed=4, step_size=1.0, **hyper)
    samples = [learner.ask() for _ in rewards]
    for s, r in zip(samples, rewards):
        learner.tell(s, r)
    return learner, samples


def scores_by_hand(noise, sigma):
    """ψ_k,i = φ_k,i ε_k / σ² for each step k (T, 2)."""
    return np.array([[PHI_2[k, i] * noise[k, 0] / sigma**2 for i in range(2)] for k in range(2)])


def test_fdg_recovers_a_linear_return_exactly():
    learner = make_learner("fdg", np.array([1.0, -1.0]), seed=0, perturbation=0.1, step_size=0.5)
    assert learner.batch_size == 3                               # n + 1
    samples = [learner.ask() for _ in range(3)]
    for s in samples:
        d = s.params - np.array([1.0, -1.0])
        learner.tell(s, np.array([2.0 * d[0] - 3.0 * d[1] + 0.5]))   # J = gᵀΔθ + J_ref
    np.testing.assert_allclose(learner.last_gradient, [2.0, -3.0], rtol=1e-6)
    np.testing.assert_allclose(learner.mean, [1.0 + 0.5 * 2.0, -1.0 - 0.5 * 3.0], rtol=1e-6)


def quadratic_return(theta: np.ndarray) -> np.ndarray:
    """A smooth return with its optimum at (1, -2, 0.5), as a one-step reward."""
    return np.array([-np.sum((theta - np.array([1.0, -2.0, 0.5])) ** 2)])


def test_fdg_per_parameter_perturbation_is_scalar_fdg_in_scaled_coordinates():
    # θ_B = s ⊙ θ_A with J_B(θ_B) = J_A(θ_B / s): FDG with δ_B = δ s (max s = 1) must walk
    # the same path as scalar-δ FDG on J_A, since its step is preconditioned by (δ/δ_max)².
    scale = np.array([1.0, 1e-3, 0.05])
    a = make_learner("fdg", np.zeros(3), seed=5, perturbation=0.1, step_size=0.2)
    b = make_learner("fdg", np.zeros(3), seed=5, perturbation=0.1 * scale, step_size=0.2)
    np.testing.assert_allclose(b.preconditioner, scale**2)
    for _ in range(5 * a.batch_size):
        sa, sb = a.ask(), b.ask()
        assert np.all(np.abs(sb.params - b.mean) <= 0.1 * scale)
        a.tell(sa, quadratic_return(sa.params))
        b.tell(sb, quadratic_return(sb.params / scale))
    np.testing.assert_allclose(b.mean / scale, a.mean, rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(a.mean - [1.0, -2.0, 0.5]) < np.linalg.norm([1.0, -2.0, 0.5])


def test_fdg_rejects_a_perturbation_of_the_wrong_length():
    with pytest.raises(ValueError, match="perturbation"):
        make_learner("fdg", np.zeros(3), seed=0, perturbation=[0.1, 0.2])


def test_enac_default_batch_is_2n_and_its_regression_is_least_squares():
    sigma = 0.5
    learner = make_learner("enac", np.zeros(2), TINY, seed=4, step_size=1.0, sigma=sigma)
    assert learner.batch_size == 4                               # 2n, Kober's eNAC sample
    rewards = TINY_REWARDS + [np.array([0.3, 0.8])]
    samples = [learner.ask() for _ in rewards]
    for i, (s, r) in enumerate(zip(samples, rewards)):
        learner.tell(s, r)
        if i < 3:                                                # no update before 2n rollouts
            np.testing.assert_array_equal(learner.mean, np.zeros(2))
    design = np.array([[*scores_by_hand(s.noise, sigma).sum(axis=0), 1.0] for s in samples])
    R = np.array([r.mean() for r in rewards])
    solution, residual, *_ = np.linalg.lstsq(design, R, rcond=None)
    assert residual[0] > 1e-6                                    # over-determined: noise is averaged
    np.testing.assert_allclose(learner.mean, solution[:2], rtol=1e-8)


def test_vpg_reinforce_optimal_baseline_by_hand():
    sigma = 0.5
    learner, samples = run_batch("vpg", TINY_REWARDS, sigma=sigma, batch_size=3, estimator="reinforce")
    sums = [scores_by_hand(s.noise, sigma).sum(axis=0) for s in samples]
    returns = [r.mean() for r in TINY_REWARDS]
    g = np.zeros(2)
    for h in range(2):
        b = sum(s[h] ** 2 * R for s, R in zip(sums, returns)) / sum(s[h] ** 2 for s in sums)
        g[h] = sum(s[h] * (R - b) for s, R in zip(sums, returns)) / 3
    np.testing.assert_allclose(learner.mean, g, rtol=1e-10)


def test_vpg_gpomdp_time_variant_baseline_by_hand():
    sigma = 0.5
    learner, samples = run_batch("vpg", TINY_REWARDS, sigma=sigma, batch_size=3, estimator="gpomdp")
    psi = [scores_by_hand(s.noise, sigma) for s in samples]
    g = np.zeros(2)
    for h in range(2):
        for step in range(2):
            cum = [p[: step + 1, h].sum() for p in psi]
            ar = [r[step] / 2 for r in TINY_REWARDS]              # a_l = 1/T
            b = sum(c**2 * x for c, x in zip(cum, ar)) / sum(c**2 for c in cum)
            g[h] += sum(c * (x - b) for c, x in zip(cum, ar)) / 3
    np.testing.assert_allclose(learner.mean, g, rtol=1e-10)


def test_enac_constant_baseline_regression_equals_the_closed_form():
    sigma = 0.5
    learner, samples = run_batch("enac", TINY_REWARDS, sigma=sigma, batch_size=3)
    sums = np.array([scores_by_hand(s.noise, sigma).sum(axis=0) for s in samples])
    R = np.array([r.mean() for r in TINY_REWARDS])
    # Table 5 via the matrix inversion lemma, with sums over the M = 3 rollouts
    F, g, phi, r_sum, M = sums.T @ sums, sums.T @ R, sums.sum(0), R.sum(), 3
    Q = (1 + phi @ np.linalg.solve(M * F - np.outer(phi, phi), phi)) / M
    b = Q * (r_sum - phi @ np.linalg.solve(F, g))
    w = np.linalg.solve(F, g - phi * b)
    np.testing.assert_allclose(learner.mean, w, rtol=1e-8)


def test_enac_time_variant_baseline_by_hand():
    sigma = 0.5
    rewards = TINY_REWARDS + [np.array([0.3, 0.8]), np.array([0.5, 0.05])]
    learner, samples = run_batch("enac", rewards, sigma=sigma, batch_size=5, baseline="time")
    psi = [scores_by_hand(s.noise, sigma) for s in samples]
    F, g = np.zeros((2, 2)), np.zeros(2)
    Phi, r_bar = np.zeros((2, 2)), np.zeros(2)
    for p, r in zip(psi, rewards):
        for k in range(2):
            cum = p[: k + 1].sum(axis=0)
            F += np.outer(cum, p[k])
            g += cum * r[k] / 2
            Phi[:, k] += cum
            r_bar[k] += r[k] / 2
    M = len(rewards)
    Q = (np.eye(2) + Phi.T @ np.linalg.inv(M * F - Phi @ Phi.T) @ Phi) / M
    b = Q @ (r_bar - Phi.T @ np.linalg.inv(F) @ g)
    w = np.linalg.inv(F) @ (g - Phi @ b)
    np.testing.assert_allclose(learner.mean, w, rtol=1e-8)
    # and (w, b) solve the normal equations F w + Φ b = g, Φᵀ w + M b = r̄
    np.testing.assert_allclose(F @ w + Phi @ b, g, atol=1e-10)
    np.testing.assert_allclose(Phi.T @ w + M * b, r_bar, atol=1e-10)


def test_rwr_is_return_weighted_least_squares_of_the_realised_actions():
    learner = make_learner("rwr", np.array([0.5, -0.5]), TINY, seed=2, sigma=0.3, n_best=2)
    samples, rewards = [], TINY_REWARDS
    for r in rewards:
        s = learner.ask()
        samples.append(s)
        learner.tell(s, r)
    # the regression uses the two best by return: rollouts 1 (R 0.5) and 0 (R 0.4)
    returns = [r.mean() for r in rewards]
    best = sorted(range(3), key=lambda j: -returns[j])[:2]
    A, c = np.zeros((2, 2)), np.zeros(2)
    for j in best:
        for t in range(2):
            a = PHI_2[t] @ samples[j].params + samples[j].noise[t, 0]
            A += returns[j] * np.outer(PHI_2[t], PHI_2[t])
            c += returns[j] * PHI_2[t] * a
    np.testing.assert_allclose(learner.mean, np.linalg.solve(A, c), rtol=1e-8)


def test_rwr_rejects_negative_rewards():
    learner = make_learner("rwr", np.zeros(2), TINY, sigma=0.3)
    with pytest.raises(LearningError, match=r"rewards\[1\] = -0.1"):
        learner.tell(learner.ask(), np.array([0.5, -0.1]))


def test_pibb_weights_by_hand():
    learner = make_learner("pibb", np.zeros(2), seed=0, sigma=1.0, batch_size=3)
    samples = [learner.ask() for _ in range(3)]
    returns = [0.2, 0.9, 0.5]
    for s, R in zip(samples, returns):
        learner.tell(s, np.array([R]))
    p = np.exp([10 * (R - 0.9) / (0.9 - 0.2) for R in returns])
    p /= p.sum()
    np.testing.assert_allclose(learner.mean, sum(pk * s.params for pk, s in zip(p, samples)), rtol=1e-12)


def test_cmaes_matches_pycma_driven_directly():
    import cma

    from wamctl.learners.cmaes import _Randn

    x0, seed = np.array([0.5, -0.2, 0.1]), 11
    learner = make_learner("cmaes", x0, seed=seed, sigma=0.3)
    rng = np.random.default_rng(seed)
    es = cma.CMAEvolutionStrategy(x0, 0.3, {"verbose": -9, "verb_log": 0, "verb_disp": 0,
                                            "seed": int(rng.integers(1, 2**31 - 1)), "randn": _Randn(rng)})

    def fitness(x):            # pycma minimises -R
        return -float(np.exp(-np.sum((x - 1.0) ** 2)))

    for _ in range(5):
        xs = es.ask()
        es.tell(xs, [fitness(x) for x in xs])
        for _ in range(learner.batch_size):
            s = learner.ask()
            learner.tell(s, np.array([-fitness(s.params)]))
    np.testing.assert_array_equal(learner.mean, es.mean)


def test_batch_learners_hand_out_one_generation_at_a_time():
    learner = make_learner("pibb", np.zeros(2), seed=0, sigma=1.0, batch_size=2)
    a, b = learner.ask(), learner.ask()
    with pytest.raises(LearningError, match="tell"):
        learner.ask()
    learner.tell(a, np.array([1.0]))
    with pytest.raises(LearningError, match="already told"):
        learner.tell(a, np.array([1.0]))
    learner.tell(b, np.array([0.5]))
    assert learner.generation == 1
    with pytest.raises(LearningError, match="generation"):
        learner.tell(a, np.array([1.0]))


def test_power_goal_parameters_use_the_return_weighted_form():
    # 1 dimension, 2 basis weights + 1 goal (no features): the goal follows ⟨R θ_goal⟩/⟨R⟩
    structure = PolicyStructure(n_params=3, n_dims=1, features=PHI_2, n_extra=1)
    learner = make_learner("power", np.zeros(3), structure, sigma=1.0)
    params = [np.array([1.0, 0.0, 0.3]), np.array([0.0, 2.0, -0.6])]
    for p, r in zip(params, TINY_REWARDS):
        learner.tell(Sample(p), r)
    R = [r.mean() for r in TINY_REWARDS[:2]]
    np.testing.assert_allclose(learner.mean[2], (R[0] * 0.3 - R[1] * 0.6) / (R[0] + R[1]), rtol=1e-9)


def test_blind_sampling_never_learns_and_explores_around_theta0():
    theta0 = np.linspace(-1, 1, 6)
    blind = make_learner("blind", theta0, STRUCTURE, seed=4, sigma=0.3)
    draws = []
    for _ in range(400):
        sample = blind.ask()
        draws.append(sample.params)
        blind.tell(sample, task_rewards(sample))
    np.testing.assert_array_equal(blind.mean, theta0)     # told 400 times, moved not at all
    draws = np.array(draws)
    np.testing.assert_allclose(draws.mean(axis=0), theta0, atol=0.06)
    np.testing.assert_allclose(draws.std(axis=0), 0.3, rtol=0.15)


def test_rollout_0_joins_powers_memory_and_only_there():
    """Kober's first rollout: the mean, noise-free, observed (not told); PoWER keeps it,
    a batch learner ignores it."""
    power = make_learner("power", np.zeros(6), STRUCTURE, seed=2, sigma=0.3)
    initial = power.initial_sample()
    np.testing.assert_array_equal(initial.params, power.mean)
    power.observe(initial, task_rewards(initial))
    assert power.n_told == 0 and len(power.memory) == 1
    np.testing.assert_array_equal(power.mean, np.zeros(6))   # ε = 0: the mean stays
    fresh = make_learner("power", np.zeros(6), STRUCTURE, seed=2, sigma=0.3)
    np.testing.assert_array_equal(power.ask().params, fresh.ask().params)   # no randomness used
    enac = make_learner("enac", np.zeros(6), STRUCTURE, seed=2, **TASK_HYPER["enac"])
    enac.observe(enac.initial_sample(), task_rewards(enac.initial_sample()))
    assert enac.n_told == 0 and enac.ask().info["generation"] == 0
