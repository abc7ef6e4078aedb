r"""Episodic natural actor-critic (Peters & Schaal 2008, Tables 5 and 6).

Exploration and :math:`\psi_k = \phi_k\epsilon_k/\sigma^2` as in :mod:`.vpg`, reward
weights :math:`a_l = 1/T`; M rollouts per batch.

``baseline="constant"`` (Table 5; the critic's only basis function is a constant), in the
regression form

.. math::
    \begin{bmatrix} w \\ J_0 \end{bmatrix} = (\Psi^\top\Psi)^{-1}\Psi^\top R,\qquad
    \Psi_j = \Bigl[\textstyle\sum_t\psi_{j,t}^\top,\ 1\Bigr],

needing M ≥ n + 1 rollouts (else the pseudo-inverse gives the minimum-norm solution).
The default is M = 2n, as Kober's eNAC sample: with M = n + 1 the regression is exactly
determined, so nothing averages the noise out and an occasional near-singular batch
throws θ far off whatever the step size (1 of 20 reach runs diverged at every α).

``baseline="time"`` (Table 6), with :math:`\Psi_{j,k} = \sum_{l\le k}\psi_{j,l}` and
:math:`\Sigma_j` the sum over the M rollouts (sums, not means, are what make the M in Q
consistent: then (w, b) solves :math:`F w + \Phi b = g`, :math:`\Phi^\top w + M b = \bar r`):

.. math::
    F = \Sigma_j\sum_k \Psi_{j,k}\psi_{j,k}^\top,\quad
    g = \Sigma_j\sum_k \Psi_{j,k} a_k r_{j,k},\quad
    \Phi = [\Sigma_j\Psi_{j,1} \dots \Sigma_j\Psi_{j,K}],\quad \bar r_k = \Sigma_j a_k r_{j,k},

.. math::
    Q = M^{-1}\bigl(I + \Phi^\top(M F - \Phi\Phi^\top)^{-1}\Phi\bigr),\quad
    b = Q(\bar r - \Phi^\top F^{-1} g),\quad w = F^{-1}(g - \Phi b).

Inverses fall back to the pseudo-inverse when a matrix is singular or badly conditioned.
Update :math:`\theta \leftarrow \theta + \alpha w` (ascent).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ._batch import ActionNoise, BatchLearner, noise_of
from ._common import choice, episode_return, positive
from .base import PolicyStructure, Sample

#: Default rollouts per update, × n_params (Kober's eNAC sample: 2·n_rfs).
DEFAULT_BATCH_FACTOR = 2
#: Above this condition number a solve uses the pseudo-inverse.
MAX_CONDITION = 1e12


def solve_or_pinv(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹b, or pinv(a) b if a is singular / ill-conditioned."""
    if np.linalg.cond(a) < MAX_CONDITION:
        try:
            return np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            pass
    return np.linalg.pinv(a) @ b


def enac_constant_baseline(score_sums: np.ndarray, returns: np.ndarray) -> tuple[np.ndarray, float]:
    """Table 5: (w, J0) from Σ_t ψ_t per rollout (M, n) and the returns (M,)."""
    design = np.hstack([score_sums, np.ones((score_sums.shape[0], 1))])
    solution = solve_or_pinv(design.T @ design, design.T @ returns)
    return solution[:-1], float(solution[-1])


def enac_time_baseline(scores: list[np.ndarray], weighted_rewards: list[np.ndarray]) -> np.ndarray:
    """Table 6: the natural gradient w from per-step ψ (T, n) and a_k r_k (T,) per rollout."""
    # Sums over the rollouts (not means): with them the M in Q makes (w, b) the solution
    # of F w + Φ b = g, Φᵀ w + M b = r̄, i.e. b_k = ⟨a_k r_k⟩ - ⟨Ψ_k⟩ᵀ w.
    m = len(scores)
    cum = [np.cumsum(psi, axis=0) for psi in scores]
    fisher = np.sum([c.T @ psi for c, psi in zip(cum, scores)], axis=0)
    g = np.sum([c.T @ ar for c, ar in zip(cum, weighted_rewards)], axis=0)
    elig = np.sum(cum, axis=0).T                                         # Φ, (n, K)
    r_bar = np.sum(weighted_rewards, axis=0)                             # (K,)
    inner = solve_or_pinv(m * fisher - elig @ elig.T, elig)             # (MF - ΦΦᵀ)⁻¹Φ, (n, K)
    q = (np.eye(elig.shape[1]) + elig.T @ inner) / m
    b = q @ (r_bar - elig.T @ solve_or_pinv(fisher, g))
    return solve_or_pinv(fisher, g - elig @ b)


class ENAC(BatchLearner):
    """Episodic natural actor-critic (see the module docstring).

    Parameters
    ----------
    sigma : float or ndarray, shape (n_dims,)
        Action noise standard deviation per dimension.
    batch_size : int, optional
        Rollouts per update M; default 2 n_params (:data:`DEFAULT_BATCH_FACTOR`; the
        constant baseline needs at least n + 1).
    step_size : float
        α.
    baseline : {"constant", "time"}
    """

    name = "enac"
    needs_features_length = True

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: ArrayLike = 1.0,
                 batch_size: int | None = None, step_size: float = 0.1, baseline: str = "constant") -> None:
        n = np.size(theta0)
        super().__init__(theta0, structure, seed, DEFAULT_BATCH_FACTOR * n if batch_size is None else batch_size)
        self.exploration = ActionNoise(self.structure, sigma)
        self.step_size = positive(step_size, "step_size")
        self.baseline = choice(baseline, "baseline", ("constant", "time"))
        self.last_gradient: np.ndarray | None = None

    def _draw(self) -> Sample:
        return Sample(self.theta.copy(), noise=self.exploration.draw(self.rng))

    def natural_gradient(self, samples: list[Sample], rewards: list[np.ndarray]) -> np.ndarray:
        scores = [self.exploration.scores(noise_of(s)) for s in samples]
        n_w = self.exploration.n_dims * self.exploration.n_basis
        w = np.zeros(self.theta.size)
        # only the explored (basis) parameters enter the Fisher matrix
        scores = [psi[:, :n_w] for psi in scores]
        if self.baseline == "constant":
            returns = np.array([episode_return(r) for r in rewards])
            w[:n_w], _ = enac_constant_baseline(np.array([psi.sum(axis=0) for psi in scores]), returns)
        else:
            w[:n_w] = enac_time_baseline(scores, [r / r.size for r in rewards])
        return w

    def _update(self, samples: list[Sample], rewards: list[np.ndarray]) -> None:
        self.last_gradient = self.natural_gradient(samples, rewards)
        self.theta = self.theta + self.step_size * self.last_gradient
