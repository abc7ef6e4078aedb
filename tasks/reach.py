"""Peters & Schaal's minimum-motor-command reaching task (Neural Networks 2008, eq. 51).

One joint starts at rest at q = 0 and must be at the goal g = 1, at rest, from
the half horizon H/2 on, while the squared accelerations before are minimised:

.. math::

    r = -\\sum_{i=0}^{H/2} c_1\\,\\ddot q_i^2
        - \\sum_{i=H/2+1}^{H} c_2\\,[(q_i - g)^2 + \\dot q_i^2],
    \\qquad c_1 = 1/100,\\; c_2 = 1000.

Choices the paper leaves open (it gives neither dt nor H), stated here:
T = 1 s, dt = 0.005 s, so H = 200 steps (the horizon of Kober's code); the
policy is a 1-DoF DMP (:class:`wamctl.dmp.DMP`) with 10 basis
functions from 0 to the fixed goal 1, θ0 = 0 (the DMP's own spring-damper
reach); θ is the 10 weights. The policy *is* the DMP: the acceleration it
outputs plus the exploration drives the joint directly (q̈ = DMP output + ε),
so the reward is computed on the DMP rollout's own q, q̇, q̈.

Per-step rewards (what :meth:`ReachTask.rollout` returns) split the sum so that
every term is charged to the step whose action caused it: the acceleration
term of index i to step i, the state terms of index i to step i − 1 (the
action that led to state i). The T = H step rewards sum exactly to eq. 51.

Positive rewards for PoWER/RWR: the complete return is transformed,
``r'_{T-1} = exp((R − R0) / C*)`` with R = −cost the native return, R0 the
return of θ0 and C* the analytic minimum cost (below), and r'_t = 0 before, so
every reward-to-go Q(t) = Σ_{t'≥t} r'_{t'} equals the transformed return. This
is the paper's stated transformation for the swing-up ("the complete return …
transformed by an exp(·)"), in the cost's natural unit C* so that its
temperature does not depend on the arbitrary c's, and shifted by the constant
R0 so that θ0 gets 1: without the shift θ0 would get e^(−85) on the reach task,
below the 1e-10 that PoWER's and RWR's denominators add, and nothing would
move. Being exp of an affine function of R with positive slope it is > 0 and
strictly increasing; a constant shift only rescales all weights alike.

Optimum: the cost is quadratic in the accelerations and the DMP's integrator is
linear, so the minimum over *all* acceleration sequences is a linear
least-squares problem, solved exactly (:meth:`ReachTask.optimal_trajectory`):
this is the discrete counterpart of the paper's analytic solution (a cubic
reaching g with zero velocity at H/2, then holding). The best any 10-weight DMP
can do is a second, smaller least-squares problem over θ.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from wamctl.dmp import DMP
from wamctl.learners.base import PolicyStructure, Sample

from . import EpisodicTask, RolloutResult

#: Paper constants of task 1 (Peters & Schaal 2008, eq. 51).
C1 = 1.0 / 100.0
C2 = 1000.0
START = 0.0
GOAL = 1.0
#: The project's choices for what the paper leaves open.
DURATION = 1.0  # s
DT = 0.005  # s
N_BASIS = 10

#: Trajectory channels in :class:`AffineDMPRollout`'s stacked layout.
Q, DQ, DDQ = 0, 1, 2


class AffineDMPRollout:
    """A 1-DoF DMP rollout as the exact affine map it is.

    With start and goal fixed, Euler integration of the DMP is linear in the
    weights θ, in the additive acceleration noise ε and in per-step parameter
    exploration ε_t, so

    .. math::

        z = z_0 + P\\,θ + G\\,(ε + k), \\qquad k_t = \\sum_i K_{ti}\\,[ε_t]_{ti},

    with z = [q; q̇; q̈] stacked, shape (3, T+1). z0, P (3, T+1, n) and G
    (3, T+1, T) are read off the DMP itself (one rollout per unit input), and
    K (T, n) maps per-step weights onto the acceleration channel, recovered from
    P = G K on the acceleration rows. The construction checks that P = G K holds
    on all rows (i.e. weights and noise enter the same acceleration channel);
    if not, per-step exploration falls back to the DMP's own rollout.

    Parameters
    ----------
    dmp : DMP
        A 1-DoF DMP; its start, goal and duration are frozen into the map.
    """

    def __init__(self, dmp: DMP) -> None:
        if dmp.n_dims != 1:
            raise ValueError("AffineDMPRollout needs a 1-DoF DMP")
        self.dmp = dmp
        n, steps = dmp.n_params(), dmp.n_steps
        self.n_params, self.n_steps = n, steps
        self.z0 = _stack(dmp.rollout(params=np.zeros(n)))
        eye_n = np.eye(n)
        self.P = np.stack([_stack(dmp.rollout(params=eye_n[i])) - self.z0 for i in range(n)], axis=-1)
        impulse = np.zeros((steps, 1))
        columns = []
        for t in range(steps):
            impulse[t, 0] = 1.0
            columns.append(_stack(dmp.rollout(params=np.zeros(n), noise=impulse)) - self.z0)
            impulse[t, 0] = 0.0
        self.G = np.stack(columns, axis=-1)
        # Acceleration at step t depends on inputs 0..t: G[DDQ, :T] is lower triangular.
        self.K = np.linalg.solve(self.G[DDQ, :steps], self.P[DDQ, :steps])
        # Check on every row except the last acceleration, which the DMP computes from
        # the noise-free forcing at x_T (no exploration acts on row T).
        mismatch = np.einsum("ckt,tn->ckn", self.G, self.K) - self.P
        mismatch[DDQ, steps] = 0.0
        scale = max(float(np.abs(self.P).max()), 1.0)
        self.per_step_exact = bool(np.abs(mismatch).max() <= 1e-8 * scale)

    def __call__(self, params: np.ndarray, noise: np.ndarray | None = None,
                 eps_t: np.ndarray | None = None) -> np.ndarray:
        """The stacked trajectory z = [q; q̇; q̈], shape (3, T+1).

        Parameters
        ----------
        params : ndarray, shape (n,)
        noise : ndarray, shape (T,) or (T, 1), optional
            Additive acceleration exploration.
        eps_t : ndarray, shape (T, n), optional
            Per-step parameter exploration.
        """
        z = self.z0 + self.P @ np.asarray(params, dtype=float)
        drive = np.zeros(self.n_steps)
        if noise is not None:
            drive += np.asarray(noise, dtype=float).reshape(self.n_steps)
        if eps_t is not None:
            if not self.per_step_exact:
                traj = self.dmp.rollout(params=np.asarray(params, dtype=float),
                                        noise=None if noise is None else drive[:, None], eps_t=eps_t)
                return _stack(traj)
            drive += np.einsum("tn,tn->t", self.K, eps_t)
        if noise is not None or eps_t is not None:
            z = z + self.G @ drive
        return z


@dataclass(frozen=True)
class CostTerm:
    """One quadratic cost term: Σ_i weight · (channel[i] − target)² over ``indices``."""

    channel: int
    indices: np.ndarray
    weight: float
    target: float


class QuadraticDMPTask(EpisodicTask):
    """A 1-DoF DMP task whose cost is a sum of :class:`CostTerm` on its own rollout.

    Subclasses define :meth:`cost_terms`; everything else (per-step rewards,
    the exact optimum, the positive transformation) follows from them.

    Parameters
    ----------
    duration : float
        Movement and episode duration T in s.
    dt : float
        Time step in s; the horizon is H = round(duration / dt).
    n_basis : int
        DMP basis functions (= number of learned parameters).
    """

    is_reaching: ClassVar[bool] = True
    default_rollouts: ClassVar[int] = 2000

    def __init__(self, duration: float = DURATION, dt: float = DT, n_basis: int = N_BASIS) -> None:
        self.dmp = DMP(1, n_basis=n_basis, duration=duration, dt=dt, y0=[START], goal=[GOAL])
        self.horizon = self.dmp.n_steps
        self.affine = AffineDMPRollout(self.dmp)
        self.terms = self.cost_terms(self.horizon)
        # Stacked-row bookkeeping for the vectorised cost: channel, index, weight, target, step.
        channel = np.concatenate([np.full(t.indices.size, t.channel) for t in self.terms])
        index = np.concatenate([t.indices for t in self.terms])
        self._rows = (channel, index)
        self._weight = np.concatenate([np.full(t.indices.size, t.weight) for t in self.terms])
        self._target = np.concatenate([np.full(t.indices.size, t.target) for t in self.terms])
        # Accelerations are charged to their own step, states to the step that reached them.
        self._step = np.where(channel == DDQ, index, index - 1)
        if self._step.min() < 0 or self._step.max() >= self.horizon:
            raise ValueError("a cost term falls outside the steps 0..H-1")
        self._best_any, self._best_traj = self._solve_any_acceleration()
        self._best_dmp, self._best_theta = self._solve_dmp()
        self._initial_return = self.noise_free_return(self.initial_params())

    # -- the task definition -------------------------------------------------
    def cost_terms(self, horizon: int) -> list[CostTerm]:
        """Eq. 51: c1 q̈² for i ≤ H/2, c2[(q−g)² + q̇²] for H/2 < i ≤ H."""
        half = horizon // 2
        first, second = np.arange(0, half + 1), np.arange(half + 1, horizon + 1)
        return [CostTerm(DDQ, first, C1, 0.0), CostTerm(Q, second, C2, GOAL), CostTerm(DQ, second, C2, 0.0)]

    # -- rewards on any trajectory -------------------------------------------
    def step_rewards(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """Per-step native rewards of a trajectory, shape (T,); they sum to −cost.

        Parameters
        ----------
        q, dq, ddq : ndarray, shape (T+1,)
            Position (rad), velocity (rad/s), acceleration (rad/s²) at the T+1 time points.
        """
        z = np.vstack([np.ravel(q), np.ravel(dq), np.ravel(ddq)])
        return self._rewards_of(z)

    def cost(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> float:
        """The cost (−return) of a trajectory, as printed in the paper's equation."""
        return -float(self.step_rewards(q, dq, ddq).sum())

    def _rewards_of(self, z: np.ndarray) -> np.ndarray:
        values = z[self._rows]
        penalty = self._weight * (values - self._target) ** 2
        return -np.bincount(self._step, weights=penalty, minlength=self.horizon)

    # -- EpisodicTask ----------------------------------------------------------
    def initial_params(self) -> np.ndarray:
        return np.zeros(self.dmp.n_params())

    def structure(self) -> PolicyStructure:
        return self.dmp.structure()

    def rollout(self, sample: Sample) -> RolloutResult:
        z = self.affine(sample.params, sample.noise, sample.eps_t)
        return RolloutResult(rewards=self._rewards_of(z))

    def noise_free_return(self, theta: np.ndarray) -> float:
        return float(self._rewards_of(self.affine(theta)).sum())

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """exp((R − R0) / C*) at the last step, 0 before (see the module docstring)."""
        out = np.zeros_like(np.asarray(rewards, dtype=float))
        out[-1] = np.exp((float(np.sum(rewards)) - self._initial_return) / abs(self._best_any))
        return out

    def optimum(self) -> float:
        """The highest return of any acceleration sequence (the "analytic" optimum)."""
        return self._best_any

    def reference_returns(self) -> dict[str, float]:
        return {"optimum (any acceleration)": self._best_any,
                f"best {self.dmp.n_params()}-weight DMP": self._best_dmp}

    def best_dmp_params(self) -> np.ndarray:
        """θ of the best DMP (exact least squares), shape (n_params,)."""
        return self._best_theta.copy()

    def optimal_trajectory(self) -> np.ndarray:
        """The optimal [q; q̇; q̈] over all acceleration sequences, shape (3, T+1)."""
        return self._best_traj.copy()

    # -- exact optima ----------------------------------------------------------
    def _least_squares(self, offset: np.ndarray, jacobian: np.ndarray) -> tuple[float, np.ndarray]:
        """min_x Σ w (S(offset + J x) − target)²; returns (−cost, x)."""
        root = np.sqrt(self._weight)
        A = root[:, None] * jacobian[self._rows]
        b = root * (self._target - offset[self._rows])
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
        z = offset + jacobian @ x
        return float(self._rewards_of(z).sum()), x

    def _solve_any_acceleration(self) -> tuple[float, np.ndarray]:
        # Any acceleration sequence is the DMP's own output plus a suitable noise
        # sequence (G's acceleration rows are triangular and invertible), so the
        # optimum over noise with θ = 0 is the optimum over all accelerations.
        best, eps = self._least_squares(self.affine.z0, self.affine.G)
        return best, self.affine(np.zeros(self.affine.n_params), eps)

    def _solve_dmp(self) -> tuple[float, np.ndarray]:
        return self._least_squares(self.affine.z0, self.affine.P)


class ReachTask(QuadraticDMPTask):
    """Task 1 of Peters & Schaal 2008 (eq. 51); see the module docstring."""

    name: ClassVar[str] = "reach"


def _stack(traj: Any) -> np.ndarray:
    return np.vstack([np.ravel(traj.q), np.ravel(traj.dq), np.ravel(traj.ddq)])


TASK = ReachTask
