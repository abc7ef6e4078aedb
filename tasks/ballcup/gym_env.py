"""Ball-in-a-Cup as an episodic black-box Gymnasium environment (like fancy_gym's MP envs).

One step is one whole rollout::

    import gymnasium as gym
    import wamctl.tasks.ballcup.gym_env  # registers the id
    env = gym.make("wamctl/BallInCupDMP-v0")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0.1)
    # terminated is always True; reward is Kober & Peters' return in [0, 1]

* **action**: the 7 × 31 DMP weights as an offset from the imitated θ0,
  normalised: ``Box(-1, 1, (217,))`` and θ = θ0 + ``ACTION_SCALE`` · action,
  ``ACTION_SCALE`` = 100 weight units (PoWER explores with σ of the order of
  10 per weight, see :mod:`wamctl.tasks.ballcup`).
* **observation**: the context of the episode, the same at every reset (the
  start joint angles [rad] and the ball's start position [m], shape (10,)); after
  the step, the final joint angles and ball position (clipped into the box:
  joint stops, ±3 m).
* **reward**: the return of the rollout, r(t_c) of the ball's downward rim
  crossing (0 if none, or if the rollout failed).
* **info**: ``success`` (ball in the cup at the end), ``failed`` (a safety fault
  or an unstable simulation), ``miss_m`` (horizontal miss at the crossing,
  if any), ``ball_above_rim_max_m`` and ``ball_final`` (a summary of the ball path).

The simulation is deterministic: the same action gives the same reward.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as err:   # one message naming the extra, not a traceback
    from wamctl.errors import MissingExtraError

    if not (err.name or "gymnasium").startswith("gymnasium"):
        raise
    raise MissingExtraError("the Gymnasium environment", "gymnasium", "gym") from err

#: Registered environment id.
ENV_ID = "wamctl/BallInCupDMP-v0"
#: DMP weight units per unit of action (about 10 × PoWER's σ).
ACTION_SCALE = 100.0
#: Half-width of the observed ball workspace [m].
BALL_BOX = 3.0


class BallInCupDMPEnv(gym.Env):
    """One-step episodic Ball-in-a-Cup over DMP weights (see the module docstring).

    Parameters
    ----------
    demo : path, optional
        Demonstration file (default: the built-in one).
    hold : float
        Time the final pose is held after the movement [s].
    action_scale : float
        Weight units per unit of action.
    """

    metadata = {"render_modes": []}

    def __init__(self, demo: str | Path | None = None, hold: float = 1.0,
                 action_scale: float = ACTION_SCALE) -> None:
        super().__init__()
        from .episode import simulated_episode

        self._episode, _ = simulated_episode(demo, hold)
        self.theta0 = self._episode.dmp.get_params()
        from wamctl import robot

        n = self.theta0.size
        self.action_scale = float(action_scale)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float64)
        low = np.concatenate([robot.JOINT_LOWER, np.full(3, -BALL_BOX)])
        high = np.concatenate([robot.JOINT_UPPER, np.full(3, BALL_BOX)])
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self._low, self._high = low, high
        self._start_obs: np.ndarray | None = None

    def _context(self) -> np.ndarray:
        if self._start_obs is None:
            episode = self._episode
            episode.go_to_start()
            ball = episode.backend.ball_position()
            if ball is None:   # pragma: no cover - the sim scene always has one
                raise RuntimeError("the Ball-in-a-Cup scene reports no ball")
            self._start_obs = self._observe(episode.dmp.y0, ball)
        return self._start_obs.copy()

    def _observe(self, q: np.ndarray, ball: np.ndarray) -> np.ndarray:
        obs = np.concatenate([q, np.nan_to_num(np.asarray(ball, dtype=np.float64))])
        return np.clip(obs, self._low, self._high)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return self._context(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64).reshape(self.action_space.shape)
        if not np.all(np.isfinite(action)):
            raise ValueError("action must be finite")
        result = self._episode.run_episode(self.theta0 + self.action_scale * action)
        q_final = result.arrays["q"][-1].astype(np.float64)
        ball_final = result.arrays["ball"][-1].astype(np.float64)
        obs = self._observe(q_final, ball_final)
        info = {"success": result.success, "failed": result.failed, "miss_m": result.info.get("miss_m"),
                "ball_above_rim_max_m": result.info.get("ball_above_rim_max_m"),
                "ball_final": ball_final.tolist()}
        if result.failed:
            info["fault"] = result.info.get("fault", {}).get("message")
        return obs, float(result.ret), True, False, info

    def close(self) -> None:
        self._episode.backend.close()
        super().close()


def register() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        # no TimeLimit: every episode terminates by itself after its one step
        gym.register(id=ENV_ID, entry_point=f"{__name__}:BallInCupDMPEnv")


register()

__all__ = ["ACTION_SCALE", "BALL_BOX", "ENV_ID", "BallInCupDMPEnv", "register"]
