"""Pieces shared by the learners: reward checks, returns, exploration widths, memories."""
from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import LearningError
from .base import PolicyStructure, Sample


def check_rewards(rewards: Any, sample: Sample, learner: str, *, positive: bool = False,
                  n_steps: int | None = None) -> np.ndarray:
    """Per-step rewards as a float array of shape (T,), or a clear :class:`LearningError`.

    Parameters
    ----------
    rewards : array_like, shape (T,)
    sample : Sample
        The rollout the rewards belong to (named in the messages).
    learner : str
        Learner name for the messages.
    positive : bool
        Require r_t >= 0 (PoWER, RWR: the reward must be an improper probability).
    n_steps : int, optional
        Required length (the features' T), if the learner uses per-step features.
    """
    r = np.asarray(rewards, dtype=float)
    if r.ndim == 0:
        r = r.reshape(1)
    if r.ndim != 1 or r.size == 0:
        raise LearningError(f"{learner}: rewards of rollout {sample.index} must be a non-empty 1-D array "
                            f"(one per step), got shape {np.shape(rewards)}")
    if n_steps is not None and r.size != n_steps:
        raise LearningError(f"{learner}: rollout {sample.index} has {r.size} rewards but the policy "
                            f"features have {n_steps} steps")
    bad = np.flatnonzero(~np.isfinite(r))
    if bad.size:
        raise LearningError(f"{learner}: rewards[{bad[0]}] = {float(r[bad[0]])} of rollout {sample.index} "
                            f"is not finite")
    if positive:
        neg = np.flatnonzero(r < 0)
        if neg.size:
            k = int(neg[0])
            raise LearningError(
                f"{learner} needs rewards >= 0 (the return-weighted path distribution must be an "
                f"improper probability): rewards[{k}] = {float(r[k])!r} at step {k} of rollout {sample.index}; "
                f"transform the reward, e.g. r = exp(-cost)")
    return r


def episode_return(rewards: np.ndarray) -> float:
    r"""The return of Kober & Peters (2008) Eq. 2, :math:`R = T^{-1}\sum_t r_t`."""
    return float(np.mean(rewards))


def reward_to_go(rewards: np.ndarray) -> np.ndarray:
    r""":math:`Q(t) = T^{-1}\sum_{\tilde t \ge t} r_{\tilde t}`, shape (T,) (normalised like R)."""
    return np.cumsum(rewards[::-1])[::-1] / rewards.size


def as_sigma(sigma: ArrayLike, n: int, name: str = "sigma") -> np.ndarray:
    """Exploration standard deviations, scalar or one per parameter, as shape (n,)."""
    s = np.array(sigma, dtype=float).reshape(-1)
    if s.size == 1:
        s = np.full(n, float(s[0]))
    if s.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have {n} entries (one per parameter), got {s.size}")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"{name} must be finite and > 0, got {s}")
    return s


def positive(value: Any, name: str, *, integer: bool = False, minimum: float = 0.0) -> Any:
    """Validate a hyper-parameter: finite and > minimum (an int if ``integer``)."""
    if integer:
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= minimum:
            raise ValueError(f"{name} must be an integer > {minimum:g}, got {value!r}")
        return int(value)
    v = float(value)
    if not (np.isfinite(v) and v > minimum):
        raise ValueError(f"{name} must be a number > {minimum:g}, got {value!r}")
    return v


def choice(value: str, name: str, options: tuple[str, ...]) -> str:
    if value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")
    return value


def block_features(structure: PolicyStructure) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension features s_d φ(t): shape (n_dims, T, n_basis), and the scale (n_dims,)."""
    if structure.features is None:
        raise ValueError("this learner needs the policy's per-step features: pass structure=dmp.structure()")
    phi = np.asarray(structure.features, dtype=float)
    scale = (np.ones(structure.n_dims) if structure.feature_scale is None
             else np.asarray(structure.feature_scale, dtype=float))
    if phi.ndim != 2 or phi.shape[1] != structure.n_basis:
        raise ValueError(f"structure.features must have shape (T, {structure.n_basis}), got {phi.shape}")
    return scale[:, None, None] * phi[None], scale


def to_state(value: Any) -> Any:
    """Deep-copy arrays so a state dict does not alias the learner."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, dict):
        return {k: to_state(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_state(v) for v in value]
    return value
