"""Batch learners handed out one rollout at a time, and per-step action exploration.

A batch learner (FDG, VPG, eNAC, PI^BB, CMA-ES) updates after a *generation* of
``batch_size`` rollouts drawn around one fixed mean. :meth:`BatchLearner.ask` hands the
generation's samples out one by one; :meth:`BatchLearner.tell` buffers their rewards and
updates once all of them are back, so a caller drives it exactly like PoWER, one rollout
at a time, or runs a whole generation in parallel.
"""
from __future__ import annotations

from abc import abstractmethod
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import LearningError
from ._common import as_sigma, block_features, check_rewards, positive, to_state
from .base import Learner, PolicyStructure, Sample


def sample_to_state(sample: Sample) -> dict[str, Any]:
    return {"params": np.array(sample.params), "noise": None if sample.noise is None else np.array(sample.noise),
            "eps_t": None if sample.eps_t is None else np.array(sample.eps_t),
            "index": sample.index, "info": to_state(sample.info)}


def sample_from_state(state: dict[str, Any]) -> Sample:
    return Sample(np.array(state["params"]), None if state["noise"] is None else np.array(state["noise"]),
                  None if state["eps_t"] is None else np.array(state["eps_t"]), int(state["index"]),
                  to_state(dict(state["info"])))


class BatchLearner(Learner):
    """Base of the learners that update after ``batch_size`` rollouts.

    Subclasses implement :meth:`_draw` (one sample around :attr:`theta`) and
    :meth:`_update` (the estimator, given the generation's samples and rewards).
    """

    #: Whether every rollout must report one reward per feature step.
    needs_features_length = False

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None,
                 seed: int | np.random.Generator | None, batch_size: int) -> None:
        super().__init__(theta0, structure, seed)
        self.batch_size = positive(batch_size, "batch_size", integer=True)
        self.generation = 0
        self.n_asked = 0
        self._handed_out = 0
        self._buffer: dict[int, tuple[Sample, np.ndarray]] = {}

    @abstractmethod
    def _draw(self) -> Sample:
        """One exploratory sample around the current mean (params/noise set)."""

    @abstractmethod
    def _update(self, samples: list[Sample], rewards: list[np.ndarray]) -> None:
        """Move :attr:`theta` from a complete generation."""

    def ask(self) -> Sample:
        if self._handed_out >= self.batch_size:
            raise LearningError(
                f"{self.name}: all {self.batch_size} rollouts of generation {self.generation} are out; "
                f"tell() their rewards before asking for more")
        sample = self._draw()
        sample.index = self.n_asked
        sample.info["generation"] = self.generation
        self.n_asked += 1
        self._handed_out += 1
        return sample

    def tell(self, sample: Sample, rewards: np.ndarray) -> None:
        gen = sample.info.get("generation")
        if gen != self.generation:
            raise LearningError(f"{self.name}: rollout {sample.index} belongs to generation {gen}, "
                                f"the current one is {self.generation}")
        if sample.index in self._buffer:
            raise LearningError(f"{self.name}: rollout {sample.index} was already told")
        n_steps = None
        if self.needs_features_length and self.structure.features is not None:
            n_steps = self.structure.features.shape[0]
        r = check_rewards(rewards, sample, self.name, positive=self.needs_positive_rewards, n_steps=n_steps)
        self._buffer[sample.index] = (sample, r)
        self.n_told += 1
        if len(self._buffer) == self.batch_size:
            ordered = [self._buffer[k] for k in sorted(self._buffer)]
            self._update([s for s, _ in ordered], [r for _, r in ordered])
            self._buffer.clear()
            self._handed_out = 0
            self.generation += 1

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(generation=self.generation, n_asked=self.n_asked, handed_out=self._handed_out,
                     buffer=[(sample_to_state(s), r.copy()) for s, r in self._buffer.values()])
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.generation = int(state["generation"])
        self.n_asked = int(state["n_asked"])
        self._handed_out = int(state["handed_out"])
        self._buffer = {}
        for s_state, r in state["buffer"]:
            sample = sample_from_state(s_state)
            self._buffer[sample.index] = (sample, np.array(r, dtype=float))


def noise_of(sample: Sample) -> np.ndarray:
    """The per-step action noise of a sample that must have it (the gradient learners' own)."""
    if sample.noise is None:
        raise ValueError(f"rollout {sample.index} carries no action noise; it was not asked from this learner")
    return sample.noise


class ActionNoise:
    r"""Gaussian exploration on the policy output at every step, and its score function.

    The action of dimension d at step t is :math:`a_{t,d} = s_d\phi_t^\top\theta_d + \epsilon_{t,d}`,
    :math:`\epsilon_{t,d} \sim \mathcal N(0, \sigma_d^2)` (for a DMP: the coupling term
    ``noise``, in forcing units). Then
    :math:`\psi_t = \nabla_\theta \log\pi(a_t) = s_d\phi_t\epsilon_{t,d}/\sigma_d^2` for the
    weights of dimension d; the trailing non-basis parameters (goals) are not explored
    and get no gradient.
    """

    def __init__(self, structure: PolicyStructure, sigma: ArrayLike) -> None:
        self.phi, self.scale = block_features(structure)      # (D, T, B)
        self.n_dims, self.n_steps, self.n_basis = self.phi.shape
        self.n_params = structure.n_params
        self.sigma = as_sigma(sigma, self.n_dims, "sigma (one per dimension)")

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """ε, shape (T, n_dims)."""
        return self.sigma * rng.standard_normal((self.n_steps, self.n_dims))

    def scores(self, noise: np.ndarray) -> np.ndarray:
        """ψ_t for every step, shape (T, n_params) (zeros for the non-basis parameters)."""
        psi = np.zeros((self.n_steps, self.n_params))
        per_dim = np.einsum("dtb,td->tdb", self.phi, noise / self.sigma ** 2)
        psi[:, : self.n_dims * self.n_basis] = per_dim.reshape(self.n_steps, -1)
        return psi
