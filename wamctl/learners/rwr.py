r"""Episodic reward-weighted regression (eRWR): Kober & Peters (2008) §2.3, Kober's eRWR sample.

Exploration is Gaussian on the action at every step, σ per dimension (the coupling term
of a DMP, in forcing units), as for the gradient learners. The executed action of
dimension d at step t of rollout j is
:math:`a_{j,t,d} = s_d\phi_t^\top\theta_{j,d} + \epsilon_{j,t,d}` (a DMP's realised forcing
term, which is what Kober's sample recovers from ÿ, ẏ, y). The new weights are the
weighted least-squares fit of those actions on the features, per dimension, over the
``n_best`` best rollouts seen so far (by return):

.. math::
    \theta_d' = \Bigl(\sum_{j,t} q_{j,t}\, s_d^2\phi_t\phi_t^\top + \lambda I\Bigr)^{-1}
                \sum_{j,t} q_{j,t}\, s_d\phi_t\, a_{j,t,d}
    \;=\; (\Phi^\top R\,\Phi)^{-1}\Phi^\top R A,

with :math:`q_{j,t} = R_j` (``weighting="return"``, Kober's sample, default) or the
reward-to-go :math:`Q_j(t)` (``"q"``, the paper's general form); λ = 1e-10 relative to the
diagonal only guards the solve. The update is a fresh regression, not an increment, and
needs rewards >= 0. Non-basis parameters (goals) are not explored and stay fixed.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._batch import ActionNoise
from ._common import check_rewards, choice, episode_return, positive, reward_to_go, to_state
from .base import Learner, PolicyStructure, Sample

RIDGE = 1e-10


class RWR(Learner):
    """Episodic RWR, one rollout per update (see the module docstring).

    Parameters
    ----------
    sigma : float or ndarray, shape (n_dims,)
        Action noise standard deviation per dimension (Kober's demo: 50).
    n_best : int
        Rollouts in the regression (10).
    weighting : {"return", "q"}
    """

    name = "rwr"
    needs_positive_rewards = True

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, *, sigma: ArrayLike = 1.0, n_best: int = 10,
                 weighting: str = "return") -> None:
        super().__init__(theta0, structure, seed)
        self.exploration = ActionNoise(self.structure, sigma)
        self.n_best = positive(n_best, "n_best", integer=True)
        self.weighting = choice(weighting, "weighting", ("return", "q"))
        self.memory: list[dict[str, Any]] = []
        self.n_asked = 0

    def ask(self) -> Sample:
        sample = Sample(self.theta.copy(), noise=self.exploration.draw(self.rng), index=self.n_asked)
        self.n_asked += 1
        return sample

    def tell(self, sample: Sample, rewards: np.ndarray) -> None:
        self._fit(sample, rewards)
        self.n_told += 1

    def observe(self, sample: Sample, rewards: np.ndarray) -> None:
        """Rollout 0 (noise-free) joins the regression's memory like any other."""
        self._fit(sample, rewards)

    def _fit(self, sample: Sample, rewards: np.ndarray) -> None:
        ex = self.exploration
        r = check_rewards(rewards, sample, "RWR", positive=True, n_steps=ex.n_steps)
        if sample.noise is None:
            noise = np.zeros((ex.n_steps, ex.n_dims))
        else:
            noise = np.asarray(sample.noise, dtype=float)
        params = np.asarray(sample.params, dtype=float)
        theta_t = np.broadcast_to(params, (ex.n_steps, params.size)).copy()
        if sample.eps_t is not None:
            theta_t += sample.eps_t
        n_w = ex.n_dims * ex.n_basis
        # realised actions a_{t,d} = s_d φ_tᵀθ_{t,d} + ε_{t,d}, shape (T, D)
        acts = np.einsum("dtb,tdb->td", ex.phi, theta_t[:, :n_w].reshape(ex.n_steps, ex.n_dims, ex.n_basis)) + noise
        R = episode_return(r)
        q = np.full(r.size, R) if self.weighting == "return" else reward_to_go(r)
        self.memory.append({"R": R, "index": sample.index,
                            "lhs": np.einsum("t,dtb,dtc->dbc", q, ex.phi, ex.phi),
                            "rhs": np.einsum("t,dtb,td->db", q, ex.phi, acts)})
        self.memory.sort(key=lambda rec: -rec["R"])
        del self.memory[self.n_best:]
        lhs = sum(rec["lhs"] for rec in self.memory)
        rhs = sum(rec["rhs"] for rec in self.memory)
        if not np.any(lhs):
            return                                               # all returns zero: nothing to fit
        ridge = RIDGE * np.einsum("dbb->db", lhs).max(axis=1)[:, None, None] * np.eye(ex.n_basis) + 1e-300
        theta = self.theta.copy()
        theta[:n_w] = np.linalg.solve(lhs + ridge, rhs[..., None])[..., 0].ravel()
        self.theta = theta

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(memory=to_state(self.memory), n_asked=self.n_asked)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.memory = to_state(list(state["memory"]))
        self.n_asked = int(state["n_asked"])
