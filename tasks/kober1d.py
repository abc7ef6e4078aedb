"""The 1-D demonstration task that ships with Kober's PoWER samples (matlab_PoWER).

A 1-DoF DMP (:class:`wamctl.dmp.DMP`, ``dcp.m`` version A constants) with 10 basis
functions from y0 = 0 to g = 1 over T = 1 s at dt = 0.005 s, θ0 = 0 (the DMP's own
spring-damper, which is too slow to arrive), and the per-step reward

.. math:: r_k = \\exp(-|1 - y_{k+1}|), \\qquad k = 0 … T-1,

with the return the mean over the steps, so 0 < R ≤ 1 and PoWER needs no
transformation (:meth:`Kober1DTask.positive_rewards` is the identity).

One difference to the Matlab script: it loops over ``rt = 0:dt:T`` and so
integrates 201 Euler steps (1.005 s) and averages 201 rewards; here the episode
has the DMP's T = 200 steps, so the zero-weight return is 0.765 instead of the
script's 0.766. The script runs 1000 rollouts, one per iteration, with exploration
variance 4000 per parameter; PoWER reaches a return of about 0.93 there
(``tests/test_power_kober1d.py`` checks this port against it).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np

from wamctl.dmp import DMP
from wamctl.learners.base import PolicyStructure, Sample

from . import EpisodicTask, RolloutResult
from .reach import AffineDMPRollout, Q

N_BASIS = 10
DURATION = 1.0  # s
DT = 0.005  # s
START = 0.0
GOAL = 1.0


class Kober1DTask(EpisodicTask):
    """Kober's demo task; see the module docstring.

    Parameters
    ----------
    duration, dt : float
        Episode length and step in s.
    n_basis : int
        DMP basis functions (= parameters).
    """

    name: ClassVar[str] = "kober1d"
    is_reaching: ClassVar[bool] = False
    default_rollouts: ClassVar[int] = 1000

    def __init__(self, duration: float = DURATION, dt: float = DT, n_basis: int = N_BASIS) -> None:
        self.dmp = DMP(1, n_basis=n_basis, duration=duration, dt=dt, y0=[START], goal=[GOAL])
        self.affine = AffineDMPRollout(self.dmp)

    def step_rewards(self, y: np.ndarray) -> np.ndarray:
        """exp(−|1 − y_{k+1}|) for k = 0 … T−1 from positions y, shape (T+1,)."""
        return np.exp(-np.abs(GOAL - np.ravel(y)[1:]))

    def initial_params(self) -> np.ndarray:
        return np.zeros(self.dmp.n_params())

    def structure(self) -> PolicyStructure:
        return self.dmp.structure()

    def rollout(self, sample: Sample) -> RolloutResult:
        z = self.affine(sample.params, sample.noise, sample.eps_t)
        return RolloutResult(rewards=self.step_rewards(z[Q]))

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The identity: the rewards are already in (0, 1]."""
        return np.asarray(rewards, dtype=float)

    def score(self, rewards: np.ndarray) -> float:
        """The mean per-step reward, as Kober's "Final Return"."""
        return float(np.mean(rewards))


TASK = Kober1DTask
