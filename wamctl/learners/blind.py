r"""Blind sampling: σ-perturbations of θ0 and no learning at all, the baseline every method must beat.

Rollout k runs :math:`\theta_k = \theta_0 + \sigma \odot \varepsilon_k`,
:math:`\varepsilon_k \sim \mathcal N(0, I)`, and :meth:`Blind.tell` changes
nothing: the mean stays :math:`\theta_0`. Its first success is when luck alone
finds the task's goal, so a learner's first success says something about
learning only if it comes clearly before blind sampling's. Use it with the
exploration σ of the learner it is compared with (PoWER's, per parameter).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._common import as_sigma, check_rewards
from .base import Learner, PolicyStructure, Sample


class Blind(Learner):
    """Perturb θ0 by σ, never update (see the module docstring).

    Parameters
    ----------
    sigma : float or ndarray, shape (n_params,)
        Standard deviation of the perturbation per parameter, in θ's units.
    """

    name = "blind"

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: ArrayLike = 1.0) -> None:
        super().__init__(theta0, structure, seed)
        self.sigma = as_sigma(sigma, self.theta.size)
        self.n_asked = 0

    def ask(self) -> Sample:
        sample = Sample(self.theta + self.sigma * self.rng.standard_normal(self.sigma.size), index=self.n_asked)
        self.n_asked += 1
        return sample

    def tell(self, sample: Sample, rewards: np.ndarray) -> None:
        check_rewards(rewards, sample, "blind")
        self.n_told += 1

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["n_asked"] = self.n_asked
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.n_asked = int(state["n_asked"])
