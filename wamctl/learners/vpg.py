r"""'Vanilla' policy gradients with optimal baselines (Peters & Schaal 2008, Tables 3 and 4).

Exploration is Gaussian on the action at every step (:class:`~._batch.ActionNoise`),
:math:`\psi_k = \nabla_\theta\log\pi(a_k|s_k) = \phi_k\epsilon_k/\sigma^2`, and the
rewards are weighted :math:`a_l = 1/T` so that :math:`R = \sum_l a_l r_l` is the return of
Kober & Peters' Eq. 2. With ⟨·⟩ the average over the M rollouts of a batch and h a
gradient element:

``estimator="reinforce"`` — episodic REINFORCE, one optimal baseline per element (Table 3):

.. math::
    b_h = \frac{\langle(\sum_k\psi_{k,h})^2 R\rangle}{\langle(\sum_k\psi_{k,h})^2\rangle},\qquad
    g_h = \Bigl\langle\bigl(\textstyle\sum_k\psi_{k,h}\bigr)(R - b_h)\Bigr\rangle

``estimator="gpomdp"`` — G(PO)MDP / policy gradient theorem with the time-variant optimal
baseline (Table 4), :math:`\Psi_{l,h} = \sum_{k\le l}\psi_{k,h}`:

.. math::
    b_{l,h} = \frac{\langle\Psi_{l,h}^2\,a_l r_l\rangle}{\langle\Psi_{l,h}^2\rangle},\qquad
    g_h = \Bigl\langle\sum_l \Psi_{l,h}\,(a_l r_l - b_{l,h})\Bigr\rangle

Update :math:`\theta \leftarrow \theta + \alpha g` (ascent: the return is maximised).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ._batch import ActionNoise, BatchLearner, noise_of
from ._common import choice, episode_return, positive
from .base import PolicyStructure, Sample


def reinforce_gradient(score_sums: np.ndarray, returns: np.ndarray) -> np.ndarray:
    """Table 3 from Σ_k ψ_k per rollout (M, n) and the returns (M,)."""
    sq = score_sums ** 2
    den = sq.mean(axis=0)
    baseline = np.divide((sq * returns[:, None]).mean(axis=0), den, out=np.zeros_like(den), where=den > 0)
    return (score_sums * (returns[:, None] - baseline)).mean(axis=0)


def gpomdp_gradient(scores: list[np.ndarray], weighted_rewards: list[np.ndarray]) -> np.ndarray:
    """Table 4 from per-step ψ (T, n) and a_l r_l (T,) of each rollout."""
    cum = [np.cumsum(psi, axis=0) for psi in scores]                  # Ψ_l, (T, n)
    sq_mean = sum(c ** 2 for c in cum) / len(cum)
    num = sum(c ** 2 * ar[:, None] for c, ar in zip(cum, weighted_rewards)) / len(cum)
    baseline = np.divide(num, sq_mean, out=np.zeros_like(num), where=sq_mean > 0)   # (T, n)
    return sum((c * (ar[:, None] - baseline)).sum(axis=0) for c, ar in zip(cum, weighted_rewards)) / len(cum)


class VPG(BatchLearner):
    """Vanilla policy gradient (see the module docstring).

    Parameters
    ----------
    sigma : float or ndarray, shape (n_dims,)
        Action noise standard deviation per dimension (forcing units for a DMP).
    batch_size : int
        Rollouts per gradient.
    step_size : float
        α.
    estimator : {"gpomdp", "reinforce"}
    """

    name = "vpg"
    needs_features_length = True

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: ArrayLike = 1.0, batch_size: int = 20,
                 step_size: float = 0.01, estimator: str = "gpomdp") -> None:
        super().__init__(theta0, structure, seed, batch_size)
        self.exploration = ActionNoise(self.structure, sigma)
        self.step_size = positive(step_size, "step_size")
        self.estimator = choice(estimator, "estimator", ("gpomdp", "reinforce"))
        self.last_gradient: np.ndarray | None = None

    def _draw(self) -> Sample:
        return Sample(self.theta.copy(), noise=self.exploration.draw(self.rng))

    def gradient(self, samples: list[Sample], rewards: list[np.ndarray]) -> np.ndarray:
        scores = [self.exploration.scores(noise_of(s)) for s in samples]
        if self.estimator == "reinforce":
            returns = np.array([episode_return(r) for r in rewards])
            return reinforce_gradient(np.array([psi.sum(axis=0) for psi in scores]), returns)
        return gpomdp_gradient(scores, [r / r.size for r in rewards])

    def _update(self, samples: list[Sample], rewards: list[np.ndarray]) -> None:
        self.last_gradient = self.gradient(samples, rewards)
        self.theta = self.theta + self.step_size * self.last_gradient
