"""Kober's 1-D demo task (the one shipped with matlab_PoWER), with our DMP and PoWER.

Task (as Kober's matlab_PoWER sample scripts set it up, ``matlab_PoWER.zip`` from
jenskober.de/code.php, with Schaal's ``dcp.m``): a 1-D DMP with 10 basis functions, never
fitted (s = 1), y0 = 0, g = 1, T = 1 s, dt = 0.005, θ0 = 0; dcp.m's ``run`` is called
201 times and the reward after each call is r = exp(-|1 - y|); the return is their mean.
Our rollout has rows 0..200; y after dcp.m's 201st call is one more Euler step from row
200, y_201 = y_200 + dt·ẏ_200, which depends only on row 200. The features seen by
those 201 steps are the basis at rows 0..200.
"""
from __future__ import annotations

import numpy as np
import pytest

from wamctl.dmp import DMP
from wamctl.learners import PolicyStructure, Sample, make_learner

DMP_1D = DMP(1, 10, duration=1.0, dt=0.005)
STRUCTURE = PolicyStructure(n_params=10, features=DMP_1D.basis(DMP_1D.phase))
VARIANCE = 4000.0           # Kober's exploration variance per parameter
N_ROLLOUTS = 1000


def kober_rewards(params, eps_t=None) -> np.ndarray:
    eps = None if eps_t is None else eps_t[: DMP_1D.n_steps]   # the 201st ε acts after the last reward
    traj = DMP_1D.rollout(params=params, eps_t=eps)
    y = np.append(traj.q[1:, 0], traj.q[-1, 0] + DMP_1D.dt * traj.dq[-1, 0])
    return np.exp(-np.abs(1.0 - y))


def learn(seed: int, **hyper) -> tuple[float, float]:
    """Kober's loop: one noise-free rollout of θ0, then one explored rollout per update."""
    learner = make_learner("power", np.zeros(10), STRUCTURE, seed=seed, sigma=np.sqrt(VARIANCE), **hyper)
    first = Sample(learner.mean.copy())
    learner.tell(first, kober_rewards(first.params))
    at_100 = None
    for i in range(1, N_ROLLOUTS):
        sample = learner.ask()
        learner.tell(sample, kober_rewards(sample.params, sample.eps_t))
        if i == 100:
            at_100 = kober_rewards(learner.mean).mean()
    return at_100, kober_rewards(learner.mean).mean()


def test_zero_weight_return_is_dcp_m_version_a():
    # 0.766 with dcp.m version A (tau = 0.5/T); version B would give 0.884
    assert round(kober_rewards(np.zeros(10)).mean(), 3) == 0.766


@pytest.mark.parametrize("hyper", [
    dict(weighting="return", w_form="simple"),          # sample 2 with constant variance
    dict(weighting="q", w_form="diagonal"),             # sample 1 (the default)
])
def test_power_learns_kober_demo_like_the_matlab_samples(hyper):
    results = [learn(seed, **hyper) for seed in (0, 1, 2)]
    finals = np.array([final for _, final in results])
    early = np.array([r100 for r100, _ in results])
    # transcription of Kober's code: ≈0.929 after 1000 rollouts, 0.84-0.89 at 100
    assert np.all((finals > 0.91) & (finals < 0.95)), finals
    assert abs(finals.mean() - 0.93) < 0.015, finals
    assert np.all(early > 0.80) and np.all(early < finals), early


@pytest.mark.parametrize("hyper", [
    dict(w_form="general"), dict(exploration="step"),
    dict(weighting="return", w_form="simple", adapt_variance=True),
])
def test_power_variants_learn_kober_demo(hyper):
    finals = np.array([learn(seed, **hyper)[1] for seed in (0, 1)])
    assert np.all(finals > 0.9), finals


def explored_rewards(sample) -> np.ndarray:
    """As :func:`kober_rewards`, for samples that explore on the acceleration (``noise``)."""
    noise = None if sample.noise is None else sample.noise[: DMP_1D.n_steps]
    traj = DMP_1D.rollout(params=sample.params, noise=noise, eps_t=sample.eps_t)
    y = np.append(traj.q[1:, 0], traj.q[-1, 0] + DMP_1D.dt * traj.dq[-1, 0])
    return np.exp(-np.abs(1.0 - y))


@pytest.mark.parametrize("name, hyper, budget, band", [
    # Kober's FD sample: δ = 0.005, α = 1e5, 11 rollouts per gradient, 5000 rollouts → 0.933-0.937
    ("fdg", dict(perturbation=0.005, step_size=1e5), 5000, (0.92, 0.95)),
    # Kober's eRWR sample: σ = 50 on the acceleration, 10 best, 1000 rollouts → ≈0.872 (best 0.883);
    # the global weighted least squares here (not per-basis LWR) lands a little higher
    ("rwr", dict(sigma=50.0), 1000, (0.85, 0.93)),
])
def test_baselines_on_kober_demo(name, hyper, budget, band):
    learner = make_learner(name, np.zeros(10), STRUCTURE, seed=0, **hyper)
    for _ in range(budget):
        sample = learner.ask()
        learner.tell(sample, explored_rewards(sample))
    final = kober_rewards(learner.mean).mean()
    assert band[0] < final < band[1], final
