"""The ask/tell seam between episodic policy search and whatever runs the rollouts.

A learner proposes a :class:`Sample` (the parameters to execute and, for
per-step exploration, the exploration noise of every step); whoever runs it (a
simulation, a worker process, a cluster, the real arm one trial at a time) hands
back the per-step rewards with :meth:`Learner.tell`. Nothing here knows about
robots, so the same learner drives a 1-D benchmark and the WAM.

Parameter layout
----------------
The flat parameter vector θ is the one of :meth:`wamctl.dmp.DMP.get_params`:
``n_dims`` blocks of ``n_basis`` weights (dimension-major), optionally followed
by ``n_dims`` goals. :class:`PolicyStructure` tells learners that need it (PoWER's
general W form, the gradient estimators, RWR) how θ maps to per-step features.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class PolicyStructure:
    """How θ acts at each time step of a rollout: ā_t = Σ_i φ_i(t) θ_i per dimension.

    Attributes
    ----------
    n_params : int
        Length of θ.
    n_dims : int
        Number of controlled dimensions (joints).
    features : ndarray, shape (T, n_basis) or None
        Basis activations φ(t) of one dimension at each of the T steps (the same
        for all dimensions: one canonical system); ``None`` for black-box use.
    n_extra : int
        Trailing parameters that are not basis weights (e.g. the goals).
    feature_scale : ndarray, shape (n_dims,) or None
        Per-dimension factor on the features (the DMP amplitude scale s_d), so that
        ā_{t,d} = s_d φ(t)ᵀ θ_d; ``None`` means 1.
    """

    n_params: int
    n_dims: int = 1
    features: np.ndarray | None = None
    n_extra: int = 0
    feature_scale: np.ndarray | None = None

    @property
    def n_basis(self) -> int:
        return (self.n_params - self.n_extra) // max(self.n_dims, 1)


@dataclass
class Sample:
    """One rollout to execute.

    Attributes
    ----------
    params : ndarray, shape (n_params,)
        The parameters to run (mean plus parameter-space exploration, if any).
    noise : ndarray, shape (T, n_dims) or None
        Additive exploration on the policy output (the acceleration) at every step,
        for learners that explore in action space; ``None`` otherwise.
    eps_t : ndarray, shape (T, n_params) or None
        Per-step parameter exploration ε_t (PoWER's state-dependent form); then
        the action at step t is (θ + ε_t)ᵀ φ(t). ``None`` when ε is constant.
    index : int
        0-based rollout number within this learner.
    info : dict
        Learner-private bookkeeping (must be JSON-serialisable).
    """

    params: np.ndarray
    noise: np.ndarray | None = None
    eps_t: np.ndarray | None = None
    index: int = 0
    info: dict[str, Any] = field(default_factory=dict)


class Learner(ABC):
    """Episodic policy search with an ask/tell interface.

    Subclasses document their update rule in maths in the class docstring.

    Parameters
    ----------
    theta0 : ndarray, shape (n_params,)
        Initial policy parameters (e.g. from imitation).
    structure : PolicyStructure, optional
        Needed by learners that use per-step features.
    seed : int or numpy.random.Generator, optional
        All randomness comes from here (runs are reproducible).
    """

    name: str = "abstract"
    #: True if :meth:`tell` needs non-negative rewards (PoWER, RWR).
    needs_positive_rewards: bool = False

    def __init__(self, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None) -> None:
        self.theta = np.array(theta0, dtype=float).ravel()
        self.structure = structure or PolicyStructure(n_params=self.theta.size)
        if self.structure.n_params != self.theta.size:
            raise ValueError(f"structure has {self.structure.n_params} parameters, theta0 has {self.theta.size}")
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.n_told = 0

    @property
    def mean(self) -> np.ndarray:
        """The current noise-free policy parameters, shape (n_params,)."""
        return self.theta

    @abstractmethod
    def ask(self) -> Sample:
        """The next rollout to run."""

    @abstractmethod
    def tell(self, sample: Sample, rewards: np.ndarray) -> None:
        """Report the per-step rewards, shape (T,), of ``sample``'s rollout."""

    def initial_sample(self) -> Sample:
        """Kober & Peters' rollout 0: the current mean, without exploration.

        Kober's PoWER samples run the imitated parameters once, noise-free, before
        they explore, and keep that rollout among the ones the update weighs. Run
        it, then hand its rewards to :meth:`observe` (not :meth:`tell`: the learner
        did not ask for it). It uses no randomness.
        """
        return Sample(self.mean.copy(), index=-1, info={"initial": True})

    def observe(self, sample: Sample, rewards: np.ndarray) -> None:
        """Take note of a rollout this learner did not ask for (the noise-free rollout 0).

        Learners that keep a memory of rollouts (PoWER, RWR) add it to the memory
        and update; the default ignores it (a batch estimator or an evolution
        strategy has no place for a sample it did not draw).
        """
        return None

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue later (arrays allowed), for resume."""
        return {"theta": self.theta.copy(), "n_told": self.n_told,
                "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.theta = np.array(state["theta"], dtype=float)
        self.n_told = int(state["n_told"])
        self.rng.bit_generator.state = state["rng"]
