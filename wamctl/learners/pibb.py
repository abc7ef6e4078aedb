r"""PI^BB: black-box path-integral policy improvement (Stulp & Sigaud 2012).

Each generation draws K parameter vectors :math:`\theta_k \sim \mathcal N(\mu, \Sigma)`
(no per-step noise, no time averaging), runs them and turns the returns into weights
with eliteness h (10, as dmpbbo's "PI-BB"):

.. math::
    P_k = \frac{\exp\bigl(h\,(R_k - R_\max)/(R_\max - R_\min)\bigr)}
               {\sum_l \exp\bigl(h\,(R_l - R_\max)/(R_\max - R_\min)\bigr)},
    \qquad \mu' = \sum_k P_k\theta_k

(the cost :math:`J = -R` of the paper, so the best rollout gets the largest weight; equal
returns give equal weights). With ``adapt_covariance`` the covariance follows
:math:`\Sigma' = (1-\lambda)\Sigma + \lambda\sum_k P_k(\theta_k-\mu)(\theta_k-\mu)^\top`,
its diagonal kept ≥ ``min_sigma``² — the low-pass filtered, bounded update of dmpbbo.
Returns may have any sign. Sources: F. Stulp and O. Sigaud, "Path integral policy
improvement with covariance matrix adaptation", ICML 2012 (arXiv:1206.4621), and dmpbbo's
implementation (github.com/stulp/dmpbbo, ``dmpbbo/bbo/updaters.py``: weighting "PI-BB",
eliteness 10; ``UpdaterCovarAdaptation``).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._batch import BatchLearner
from ._common import as_sigma, episode_return, positive
from .base import PolicyStructure, Sample


def pibb_weights(returns: np.ndarray, eliteness: float) -> np.ndarray:
    """P_k from the returns (K,)."""
    spread = returns.max() - returns.min()
    if spread <= 0:
        return np.full(returns.size, 1.0 / returns.size)
    p = np.exp(eliteness * (returns - returns.max()) / spread)
    return p / p.sum()


class PIBB(BatchLearner):
    """PI^BB (see the module docstring).

    Parameters
    ----------
    sigma : float or ndarray, shape (n_params,)
        Initial exploration standard deviation per parameter.
    batch_size : int
        K, rollouts per update (10).
    eliteness : float
        h (10).
    adapt_covariance : bool
    covariance_rate : float
        λ in (0, 1].
    min_sigma : float, optional
        Floor of the standard deviations (default 1 % of the initial ones).
    """

    name = "pibb"

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: ArrayLike = 1.0, batch_size: int = 10,
                 eliteness: float = 10.0, adapt_covariance: bool = False, covariance_rate: float = 0.5,
                 min_sigma: ArrayLike | None = None) -> None:
        super().__init__(theta0, structure, seed, batch_size)
        sig = as_sigma(sigma, self.theta.size)
        self.covariance = np.diag(sig ** 2)
        self.eliteness = positive(eliteness, "eliteness")
        self.adapt_covariance = bool(adapt_covariance)
        self.covariance_rate = positive(covariance_rate, "covariance_rate")
        if self.covariance_rate > 1:
            raise ValueError(f"covariance_rate must be in (0, 1], got {covariance_rate!r}")
        self.min_sigma = 0.01 * sig if min_sigma is None else as_sigma(min_sigma, self.theta.size, "min_sigma")

    def _draw(self) -> Sample:
        return Sample(self.rng.multivariate_normal(self.theta, self.covariance, method="cholesky"))

    def _update(self, samples: list[Sample], rewards: list[np.ndarray]) -> None:
        thetas = np.array([s.params for s in samples])
        p = pibb_weights(np.array([episode_return(r) for r in rewards]), self.eliteness)
        if self.adapt_covariance:
            dev = thetas - self.theta
            cov = (1 - self.covariance_rate) * self.covariance + self.covariance_rate * (dev.T * p) @ dev
            floor = self.min_sigma ** 2
            diag = np.diag(cov)
            cov[np.diag_indices_from(cov)] = np.maximum(diag, floor)
            self.covariance = cov
        self.theta = p @ thetas

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["covariance"] = self.covariance.copy()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.covariance = np.array(state["covariance"], dtype=float)
