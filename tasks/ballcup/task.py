"""``ballcup`` as a task: the DMP, the scene and the episode settings, and its runner on any backend."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from wamctl.learners.base import PolicyStructure, Sample
from wamctl.tasks import EpisodicTask, RolloutResult

from . import DEFAULT_DEMO, DEFAULT_ROLLOUTS, EVAL_EVERY, power_hyper

if TYPE_CHECKING:  # pragma: no cover
    from wamctl.backend import Backend

    from .episode import BallCupEpisode


class BallCupTask(EpisodicTask):
    """Ball-in-a-Cup on the WAM: any backend for ``wamctl learn``, a simulator for the benchmark.

    Every option is JSON-able (it is what a run's ``config.json`` stores as
    ``task_options``), so the same task can be rebuilt in another process.

    Parameters
    ----------
    demo : path, optional
        Demonstration file (default :data:`DEFAULT_DEMO`); its DMP and scene are
        used unless ``dmp`` / ``scene`` are given.
    dmp : dict, optional
        A fitted :class:`~wamctl.dmp.DMP` (``DMP.to_dict``): the policy and θ0.
    scene : dict, optional
        :class:`~wamctl.tasks.ballcup.scene.BallCupConfig` fields (the simulated
        world, and the cup's geometry for the reward on every backend).
    episode : dict, optional
        :class:`~wamctl.tasks.ballcup.episode.EpisodeSettings` fields (hold, attempts, ...).
    world_noise : dict, optional
        :class:`~wamctl.tasks.ballcup.world.WorldNoise` fields: simulate a noisy lab
        (rollouts with a world seed). None: an exact world.
    hold, physics_dt : float, optional
        Shorthands for ``episode["hold"]`` and ``scene["physics_dt"]``.
    """

    name: ClassVar[str] = "ballcup"
    is_reaching: ClassVar[bool] = False
    default_rollouts: ClassVar[int] = DEFAULT_ROLLOUTS
    needs_backend: ClassVar[bool] = True
    eval_every: ClassVar[int] = EVAL_EVERY

    def __init__(self, demo: str | Path | None = None, dmp: dict[str, Any] | None = None,
                 scene: dict[str, Any] | None = None, episode: dict[str, Any] | None = None,
                 world_noise: dict[str, Any] | None = None, hold: float | None = None,
                 physics_dt: float | None = None) -> None:
        from wamctl.dmp import DMP
        from wamctl.store import Demonstration

        from .episode import EpisodeSettings
        from .scene import BallCupConfig
        from .world import WorldNoise

        self.demo_path = Path(demo) if demo is not None else DEFAULT_DEMO
        if dmp is None or scene is None:
            demonstration = Demonstration.load(self.demo_path)
            dmp = demonstration.dmp if dmp is None else dmp
            scene = dict(demonstration.meta.get("scene") or {}) if scene is None else scene
        scene = dict(scene)
        if physics_dt is not None:
            scene["physics_dt"] = physics_dt
        episode = dict(episode or {})
        if hold is not None:
            episode["hold"] = hold
        self.dmp_dict = dict(dmp)
        self.dmp = DMP.from_dict(self.dmp_dict)
        self.config = BallCupConfig.from_dict(scene) if scene else BallCupConfig()
        self.settings = EpisodeSettings(**episode)
        self.world_noise = None if world_noise is None else WorldNoise.from_dict(dict(world_noise))
        self._episode: BallCupEpisode | None = None

    # -- a runner on a backend -------------------------------------------------------------
    def options(self) -> dict[str, Any]:
        return {"dmp": self.dmp_dict, "scene": self.config.to_dict(), "episode": self.settings.to_dict(),
                "world_noise": None if self.world_noise is None else self.world_noise.to_dict()}

    def backend_options(self) -> dict[str, Any]:
        from .scene import scene_options

        return {"period": self.dmp.dt, "realtime": False, "scene": scene_options(self.config)}

    def make_runner(self, backend: Backend | None = None,
                    notify: Callable[[str], None] | None = None) -> BallCupEpisode:
        """The :class:`~wamctl.tasks.ballcup.episode.BallCupEpisode` on ``backend`` (opened here)."""
        from .episode import BallCupEpisode

        if backend is None:
            raise ValueError("Ball-in-a-Cup runs on a backend (sim or can)")
        backend.open()
        return BallCupEpisode(backend, self.dmp, self.config, self.settings, notify=notify,
                              world_noise=self.world_noise)

    # -- the simulator of this process, built on first use --------------------------------------
    @property
    def episode(self) -> BallCupEpisode:
        """A runner on this process's own lockstep simulator (for :meth:`rollout`)."""
        if self._episode is None:
            from wamctl.backend import create_backend

            self._episode = self.make_runner(create_backend("sim", **self.backend_options()))
        return self._episode

    def close(self) -> None:
        if self._episode is not None:
            self._episode.backend.close()
            self._episode = None

    # -- EpisodicTask ---------------------------------------------------------------------
    def initial_params(self) -> np.ndarray:
        return self.dmp.get_params()

    def structure(self) -> PolicyStructure:
        return self.dmp.structure()

    def rollout(self, sample: Sample) -> RolloutResult:
        result = self.episode.run_episode(sample.params, noise=sample.noise, eps_t=sample.eps_t)
        info = {"failed": result.failed, "return": result.ret, "miss_m": result.info.get("miss_m")}
        return RolloutResult(rewards=result.learner_rewards, info=info, success=result.success)

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The identity: Kober's reward is already in [0, 1]."""
        return np.asarray(rewards, dtype=float).copy()

    def optimum(self) -> float | None:
        return 1.0

    def default_hyper(self, method: str) -> dict[str, Any]:
        tuned = super().default_hyper(method)
        if tuned or method != "power":
            return tuned
        return power_hyper(self.dmp.n_basis)


__all__ = ["BallCupTask"]
