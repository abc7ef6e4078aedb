"""Kober & Peters' Ball-in-a-Cup reward, as pure functions of logged paths.

The reward (Kober & Peters 2008, §3.4) is zero at every step but one::

    r(t_c) = exp(−α (x_c − x_b)² − α (y_c − y_b)²),   α = 100 m⁻²,
    r(t)   = 0                                        for t ≠ t_c,

where t_c is the moment the ball passes the rim of the cup moving downward,
(x_c, y_c) is the rim centre and (x_b, y_b) the ball centre in the horizontal
plane, all in metres in the world frame. A ball passing 5 cm from the rim
centre earns exp(−0.25) ≈ 0.78; one that clears the rim by 2.2 cm (the radial
play of a 4 cm ball in the 8.4 cm cup) earns ≈ 0.95.

The crossing rule, precisely
----------------------------
The rim plane is the **horizontal** plane through the rim centre (site
``cup_rim``): the paper measures the miss in world x and y and calls the pass
"downward", both of which refer to the world's vertical. With the ball's height
above that plane ``h_k = z_b,k − z_c,k`` at tick k, the crossing is the **first**
tick k ≥ 1 with ``h_{k−1} > 0`` and ``h_k ≤ 0`` (the ball moves down relative to
the rim; an upward pass, ``h`` rising through 0, never counts). Between the two
ticks the paths are interpolated linearly: with ``s = h_{k−1} / (h_{k−1} − h_k)``
∈ (0, 1], the ball and the rim centre at the crossing are
``p_{k−1} + s (p_k − p_{k−1})``, and the reward is booked at tick k. Ticks with a
non-finite ball position (a lost ball on a tracker) are never part of a
crossing. Only the first crossing counts: later passes earn nothing.

Success is separate from the reward: the ball is inside the cup at the end of
the episode (:func:`ball_in_cup`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Kober & Peters' scaling parameter α [1/m²].
ALPHA = 100.0


@dataclass(frozen=True)
class RimCrossing:
    """The ball's first downward pass through the rim plane.

    Attributes
    ----------
    tick : int
        The first tick at or below the plane (the reward is booked here).
    fraction : float
        ``s`` in (0, 1]: where between ticks ``tick − 1`` and ``tick`` the
        plane was crossed.
    ball_xy, rim_xy : ndarray, shape (2,)
        Interpolated horizontal positions at the crossing [m].
    """

    tick: int
    fraction: float
    ball_xy: np.ndarray
    rim_xy: np.ndarray

    @property
    def miss_distance(self) -> float:
        """Horizontal distance between ball and rim centre at the crossing [m]."""
        return float(np.hypot(*(self.ball_xy - self.rim_xy)))


def _as_path(name: str, path: np.ndarray) -> np.ndarray:
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"{name} must have shape (T, 3), got {path.shape}")
    return path


def rim_crossing(ball: np.ndarray, rim: np.ndarray) -> RimCrossing | None:
    """Find the first downward crossing of the horizontal rim plane.

    Parameters
    ----------
    ball : ndarray, shape (T, 3)
        Ball centre per tick, world frame [m].
    rim : ndarray, shape (T, 3)
        Rim centre per tick, world frame [m].

    Returns
    -------
    RimCrossing or None
        ``None`` if the ball never passes the plane downward.
    """
    ball, rim = _as_path("ball", ball), _as_path("rim", rim)
    if ball.shape != rim.shape:
        raise ValueError(f"ball {ball.shape} and rim {rim.shape} paths differ in length")
    height = ball[:, 2] - rim[:, 2]
    finite = np.isfinite(height) & np.all(np.isfinite(ball), axis=1) & np.all(np.isfinite(rim), axis=1)
    before, after = height[:-1], height[1:]
    with np.errstate(invalid="ignore"):
        down = (before > 0.0) & (after <= 0.0) & finite[:-1] & finite[1:]
    hits = np.flatnonzero(down)
    if hits.size == 0:
        return None
    k = int(hits[0]) + 1
    s = float(height[k - 1] / (height[k - 1] - height[k]))
    ball_xy = ball[k - 1, :2] + s * (ball[k, :2] - ball[k - 1, :2])
    rim_xy = rim[k - 1, :2] + s * (rim[k, :2] - rim[k - 1, :2])
    return RimCrossing(tick=k, fraction=s, ball_xy=ball_xy, rim_xy=rim_xy)


def crossing_reward(crossing: RimCrossing | None, alpha: float = ALPHA) -> float:
    """exp(−α ‖(x_c, y_c) − (x_b, y_b)‖²) at a crossing, 0 without one."""
    if crossing is None:
        return 0.0
    d = crossing.ball_xy - crossing.rim_xy
    return float(np.exp(-alpha * float(d @ d)))


def rewards(ball: np.ndarray, rim: np.ndarray, alpha: float = ALPHA) -> np.ndarray:
    """Per-tick rewards of one rollout, shape (T,): zero except at the crossing tick.

    Parameters
    ----------
    ball, rim : ndarray, shape (T, 3)
        Ball centre and rim centre per tick [m].
    alpha : float
        Scaling parameter [1/m²] (Kober & Peters: 100).
    """
    ball = _as_path("ball", ball)
    out = np.zeros(ball.shape[0])
    crossing = rim_crossing(ball, rim)
    if crossing is not None:
        out[crossing.tick] = crossing_reward(crossing, alpha)
    return out


def ball_in_cup(ball: np.ndarray, bottom: np.ndarray, axis: np.ndarray,
                depth: float, inner_radius: float) -> bool:
    """Is the ball's centre inside the cup's inner cylinder?

    With ``b`` the inner floor centre, ``a`` the unit cup axis and ``c`` the
    ball centre, the height along the axis is ``h = (c − b)·a`` and the radial
    distance ``ρ = ‖c − b − h a‖``; inside means ``0 ≤ h ≤ depth`` and
    ``ρ ≤ inner_radius``. A ball resting on the floor has ``h`` = its radius.

    Parameters
    ----------
    ball, bottom, axis : ndarray, shape (3,)
        World positions [m] and the cup axis (normalised here).
    depth, inner_radius : float
        [m].
    """
    ball, bottom, axis = (np.asarray(v, dtype=float) for v in (ball, bottom, axis))
    if not np.all(np.isfinite(ball)):
        return False
    axis = axis / np.linalg.norm(axis)
    rel = ball - bottom
    h = float(rel @ axis)
    rho = float(np.linalg.norm(rel - h * axis))
    return 0.0 <= h <= depth and rho <= inner_radius


__all__ = ["ALPHA", "RimCrossing", "ball_in_cup", "crossing_reward", "rewards", "rim_crossing"]
