r"""CMA-ES (Hansen) through pycma's ask/tell, handed out one rollout at a time.

pycma's :meth:`cma.CMAEvolutionStrategy.ask` proposes a whole generation of λ
candidates (default :math:`\lambda = 4 + \lfloor 3\ln n\rfloor`, μ = λ/2 with weights
:math:`\propto \ln(\mu+\tfrac12) - \ln i`); this learner hands them out with :meth:`ask`,
buffers :meth:`tell` until all λ are back and passes the fitness :math:`-R` (pycma
minimises; the return of Eq. 2 is maximised). Its normal deviates come from this
learner's seeded generator (pycma's ``randn`` option), so runs are reproducible and the
global NumPy RNG is untouched. Returns may have any sign.
"""
from __future__ import annotations

import pickle
from typing import Any

import numpy as np

from ._batch import BatchLearner
from ._common import episode_return, positive
from .base import PolicyStructure, Sample


class _Randn:
    """pycma's ``randn(lam, N)`` drawn from a numpy Generator (picklable, unlike a lambda)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


class CMAES(BatchLearner):
    """CMA-ES (see the module docstring).

    Parameters
    ----------
    sigma : float
        Initial step size σ0 in θ's units.
    batch_size : int, optional
        λ; default pycma's.
    options : dict, optional
        Further pycma options (e.g. ``{"CMA_diagonal": True}``).
    """

    name = "cmaes"

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: float = 1.0,
                 batch_size: int | None = None, options: dict[str, Any] | None = None) -> None:
        from ..extras import require

        cma = require("cma", "cmaes", "the CMA-ES learner")   # only this learner needs pycma

        n = np.size(theta0)
        if n < 2:
            raise ValueError(f"CMA-ES needs at least 2 parameters, got {n}")
        opts: dict[str, Any] = {"verbose": -9, "verb_log": 0, "verb_disp": 0, "randn": None}
        if batch_size is not None:
            opts["popsize"] = positive(batch_size, "batch_size", integer=True)
        opts.update(options or {})
        super().__init__(theta0, structure, seed, 1)        # batch size fixed below
        opts["randn"] = _Randn(self.rng)
        opts.setdefault("seed", int(self.rng.integers(1, 2**31 - 1)))
        self.es = cma.CMAEvolutionStrategy(self.theta.copy(), positive(sigma, "sigma"), opts)
        self.batch_size = int(self.es.popsize)
        self._candidates: list[np.ndarray] = []

    def _draw(self) -> Sample:
        if not self._candidates:
            self._candidates = [np.array(x, dtype=float) for x in self.es.ask()][::-1]
        return Sample(self._candidates.pop())

    def _update(self, samples: list[Sample], rewards: list[np.ndarray]) -> None:
        self.es.tell([s.params for s in samples], [-episode_return(r) for r in rewards])
        self.theta = np.array(self.es.mean, dtype=float)

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["es"] = pickle.dumps(self.es)           # includes its _Randn and generator
        state["candidates"] = [c.copy() for c in self._candidates]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.es = pickle.loads(state["es"])
        self.rng = self.es.opts["randn"].rng
        self._candidates = [np.array(c, dtype=float) for c in state["candidates"]]
