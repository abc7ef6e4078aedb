"""The episode manager: a learner improving a policy one stored rollout at a time.

Kober & Peters' loop (NIPS 2008, Algorithm 1, one update per rollout), with
their first trial: rollout 0 runs the initial parameters θ0 (the imitation)
without exploration, and the learner keeps it among the rollouts it weighs
(:meth:`~wamctl.learners.base.Learner.observe`). Then for n = 1, 2, …::

    sample  = learner.ask()                                  # θ_n = θ + ε_n
    episode = runner.run_episode(sample.params, ...)         # robot or simulator
    store.write_rollout(n, ...)                              # atomically, BEFORE the update
    learner.tell(sample, rewards)                            # PoWER: rewards ≥ 0
    if n is an evaluation point: evaluate the mean           # stored, never told
    store.write_summary(...); store.write_learner(...)

so a crash at any moment loses at most the rollout that was running.
Evaluations (:class:`EvaluationPlan`) run the learner's mean without
exploration (and, in a noisy world, from a few seeded noisy starts too); they
are what "consistent success" is judged on (:mod:`wamctl.summary`).

World seeds
-----------
A runner with world noise (a simulated lab, :mod:`wamctl.tasks.ballcup.world`)
draws it from the ``world_seed`` of each call. The manager derives every seed
from the run's seed and the rollout's place (:func:`world_seed`), so a noisy
run is as reproducible as a noise-free one and a resumed run meets the same
world as an uninterrupted one.

Resume by replay
----------------
The records *are* the run's state. :meth:`EpisodeManager.resume` rebuilds the
learner from the configuration (same θ0, structure, seed and hyper-parameters),
observes the stored rollout 0, then for each later record asks the learner for
its next sample, checks that it proposes exactly the stored parameters (else
the directory belongs to other code or another configuration:
:class:`~wamctl.errors.RunDirectoryError`) and tells it the stored rewards;
evaluations missing from the store (a kill between a record and its
evaluation) are run at their place during the replay. Learners are
deterministic given their seed and what they are told, so the rebuilt learner
is bit-identical to the one that wrote the records, and the continued run
equals an uninterrupted one.

Runners
-------
The manager knows nothing about robots: a runner (:class:`EpisodeRunner`)
turns parameters into an :class:`EpisodeResult`. Tasks provide them
(:func:`wamctl.tasks.make_runner`).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .errors import LearningError, RunDirectoryError
from .learners.base import Learner, Sample
from .summary import RECENT_WINDOW, RunSummary

#: File name of the learning plot in the run directory.
PLOT_FILE = "returns.png"
#: Default: evaluate the mean after every this many rollouts.
DEFAULT_EVAL_EVERY = 5
#: Seed streams of :func:`world_seed`.
ROLLOUT_STREAM, EVALUATION_STREAM, BLIND_STREAM = 1, 2, 3


@dataclass
class EpisodeResult:
    """What one rollout produced.

    Attributes
    ----------
    rewards : ndarray, shape (K,)
        Native reward of every control tick of the episode (K ticks).
    learner_rewards : ndarray, shape (T,)
        Native rewards per policy step (T = the policy's steps; the runner says
        how the K ticks map onto them); the manager passes them through the
        runner's :meth:`EpisodeRunner.positive_rewards` for PoWER and RWR.
    success : bool or None
        The task's success criterion (None: the task has none).
    arrays : dict of str to ndarray
        Logged trajectories for the record (e.g. ``t``, ``q``, ``dq``, ``tau``, ``ball``).
    info : dict
        JSON scalars: fault, timing statistics, task facts, the world seed.
    failed : bool
        The rollout did not run to the end (a safety fault, an unstable
        simulation); its rewards are zero and it is reported, never used as data.
    score : float, optional
        The task's curve measure of this rollout if it is not the return (the
        swing-up plots exp(R)).
    """

    rewards: np.ndarray
    learner_rewards: np.ndarray
    success: bool | None = False
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    failed: bool = False
    score: float | None = None

    @property
    def ret(self) -> float:
        """The return: the sum of the native rewards."""
        return float(np.sum(self.rewards))

    @property
    def value(self) -> float:
        """The measure learning curves plot: :attr:`score`, else the return."""
        return self.ret if self.score is None else float(self.score)


class EpisodeRunner(Protocol):
    """Runs one rollout of given policy parameters (a task on a backend)."""

    def run_episode(self, params: np.ndarray, *, noise: np.ndarray | None = None,
                    eps_t: np.ndarray | None = None, world_seed: int | None = None) -> EpisodeResult:
        """Execute θ, shape (n_params,), once (with per-step exploration, in a seeded world) and report."""

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The task's monotone transformation of native per-step rewards into rewards ≥ 0."""


class Store(Protocol):
    """Where a manager keeps the run: a :class:`~wamctl.store.RunStore` or :class:`NullStore`."""

    def record_indices(self) -> list[int]: ...

    def read_rollout(self, index: int) -> Any: ...

    def write_rollout(self, index: int, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Any: ...

    def write_summary(self, summary: dict[str, Any]) -> Any: ...

    def write_learner(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Any: ...

    def read_learner(self) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None: ...

    def read_evaluations(self) -> list[dict[str, Any]]: ...

    def write_evaluations(self, evaluations: list[dict[str, Any]]) -> Any: ...


class NullStore:
    """A store that keeps nothing: benchmarks run thousands of rollouts whose records nobody reads."""

    def record_indices(self) -> list[int]:
        return []

    def read_rollout(self, index: int) -> Any:  # pragma: no cover - nothing is ever stored
        raise RunDirectoryError(f"rollout {index}: a NullStore keeps no records")

    def write_rollout(self, index: int, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        pass

    def write_summary(self, summary: dict[str, Any]) -> None:
        pass

    def write_learner(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        pass

    def read_learner(self) -> None:
        return None

    def read_evaluations(self) -> list[dict[str, Any]]:
        return []

    def write_evaluations(self, evaluations: list[dict[str, Any]]) -> None:
        pass


def world_seed(seed: int | None, stream: int, *index: int) -> int:
    """The world seed of one call: a 32-bit integer from ``SeedSequence([seed, stream, *index])``.

    ``stream`` is :data:`ROLLOUT_STREAM` (index: the rollout), :data:`EVALUATION_STREAM`
    (the evaluation point and the start) or :data:`BLIND_STREAM` (the blind draw).
    """
    entropy = [0 if seed is None else int(seed) & 0xFFFFFFFF, stream, *(int(i) for i in index)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


@dataclass(frozen=True)
class EvaluationPlan:
    """When the learner's mean is evaluated, and how.

    Attributes
    ----------
    every : int
        After every ``every``-th rollout (0: only at ``at``). After rollout 0 too.
    at : tuple of int
        Further rollout counts (the benchmarks' log-spaced curve points).
    noisy : int
        Seeded noisy starts per evaluation besides the noise-free one (only with
        world noise; their outcomes are stored as the mean's robustness).
    """

    every: int = DEFAULT_EVAL_EVERY
    at: tuple[int, ...] = ()
    noisy: int = 0

    def __post_init__(self) -> None:
        if self.every < 0 or self.noisy < 0 or any(a < 0 for a in self.at):
            raise ValueError(f"an evaluation plan takes counts >= 0, got {self}")

    def due(self, n: int) -> bool:
        """Is the mean evaluated after ``n`` rollouts?"""
        return n in self.at or self.scheduled(n)

    def scheduled(self, n: int) -> bool:
        """Is ``n`` on the every-``every`` schedule (what consistent success is judged on)?"""
        return self.every > 0 and n % self.every == 0

    def to_dict(self) -> dict[str, Any]:
        return {"every": self.every, "at": list(self.at), "noisy": self.noisy}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvaluationPlan:
        return cls(every=int(d.get("every", DEFAULT_EVAL_EVERY)), at=tuple(int(a) for a in d.get("at", ())),
                   noisy=int(d.get("noisy", 0)))


class EpisodeManager:
    """Runs a learner against a runner, persisting every rollout in a store.

    Parameters
    ----------
    runner : EpisodeRunner
    learner : Learner
        Fresh (nothing told yet); :meth:`resume` replays the store into it.
    store : Store
        A :class:`~wamctl.store.RunStore` (a run directory) or :class:`NullStore`.
    seed : int, optional
        The run's seed: recorded in the summary and the root of the world seeds.
    plan : EvaluationPlan, optional
    world_noise : bool
        Give every rollout a world seed (the runner then simulates a noisy lab).
    initial_rollout : bool
        Run Kober's noise-free rollout 0 first (False: start at rollout 1, as the
        blind baseline does, whose rollout 0 would repeat the learning run's).
    store_logs : bool
        Keep the runner's trajectories in the records (False: parameters,
        rewards and facts only).
    stream : int
        Seed stream of the rollouts (:data:`ROLLOUT_STREAM`; the blind baseline
        uses :data:`BLIND_STREAM`).
    on_rollout : callable (index, EpisodeResult, RunSummary) -> None, optional
        Called after each rollout is stored and told (progress displays).
    on_evaluation : callable (dict, RunSummary) -> None, optional
        Called after each evaluation of the mean.
    """

    def __init__(self, runner: EpisodeRunner, learner: Learner, store: Store, seed: int | None = None, *,
                 plan: EvaluationPlan | None = None, world_noise: bool = False, initial_rollout: bool = True,
                 store_logs: bool = True, stream: int = ROLLOUT_STREAM,
                 on_rollout: Callable[[int, EpisodeResult, RunSummary], None] | None = None,
                 on_evaluation: Callable[[dict[str, Any], RunSummary], None] | None = None) -> None:
        self.runner = runner
        self.learner = learner
        self.store = store
        self.seed = seed
        self.plan = plan or EvaluationPlan()
        self.world_noise = bool(world_noise)
        self.initial_rollout = bool(initial_rollout)
        self.store_logs = bool(store_logs)
        self.stream = int(stream)
        self.summary = RunSummary(seed)
        self.on_rollout = on_rollout
        self.on_evaluation = on_evaluation
        if not self.initial_rollout:
            self.summary.returns.append(math.nan)   # a placeholder for the rollout 0 this run skips
            self.summary.success.append(None)
        self._last_result: EpisodeResult | None = None

    @property
    def n_done(self) -> int:
        """Learning rollouts done (rollout 0 not counted)."""
        return self.summary.n_learning

    @property
    def started(self) -> bool:
        """Has any rollout (rollout 0 included) been stored?"""
        return self.summary.n > (0 if self.initial_rollout else 1)

    # -- seeds -------------------------------------------------------------------------
    def rollout_seed(self, index: int) -> int | None:
        return world_seed(self.seed, self.stream, index) if self.world_noise else None

    # -- resume ------------------------------------------------------------------------
    def resume(self) -> int:
        """Replay the stored records into the learner; returns how many learning rollouts there were.

        Raises
        ------
        RunDirectoryError
            A record is damaged (named), missing, or the learner proposes other
            parameters than a record holds (the run cannot be continued
            faithfully with this configuration or code).
        """
        if self.learner.n_told or self.started:
            raise LearningError("resume() needs a fresh learner and manager")
        indices = self.store.record_indices()
        first = 0 if self.initial_rollout else 1
        if indices and indices[0] != first:
            raise RunDirectoryError(f"{self._where(indices[0])}: the run's records must start at rollout {first}")
        stored = {e["after"]: e for e in self.store.read_evaluations()}
        for index in indices:
            record = self.store.read_rollout(index)
            sample = self.learner.initial_sample() if index == 0 else self.learner.ask()
            self._check_replay(index, sample, record.params)
            meta = record.meta
            told = record.arrays.get("learner_rewards", record.rewards)
            self._tell(index, sample, told)
            self.summary.add(float(np.sum(record.rewards)), meta.get("success"),
                             bool(meta.get("failed", False)), len(meta.get("lost_attempts") or ()))
            self._last_result = None
            if self.plan.due(index):
                if index in stored:
                    self.summary.add_evaluation(stored[index])
                else:   # killed between the record and its evaluation: run it now, at its place
                    self._evaluate(index)
        self._check_saved_learner()
        if indices:
            self.store.write_summary(self.summary.to_dict())
            self.store.write_evaluations(self.summary.evaluations)
        return self.n_done

    def _where(self, index: int) -> str:
        path = getattr(self.store, "record_path", None)
        return str(path(index)) if callable(path) else f"rollout {index}"

    def _check_replay(self, index: int, sample: Sample, stored: np.ndarray) -> None:
        if sample.params.shape == stored.shape and np.array_equal(sample.params, stored):
            return
        diff = (float(np.max(np.abs(sample.params - stored))) if sample.params.shape == stored.shape
                else math.inf)
        raise RunDirectoryError(
            f"{self._where(index)}: the learner rebuilt from config.json proposes other parameters "
            f"for rollout {index} (max difference {diff:.3g}); the run was made with another "
            f"configuration or code version and cannot be resumed")

    def _check_saved_learner(self) -> None:
        """The saved mean must equal the replayed one if both cover the same rollouts."""
        saved = self.store.read_learner()
        if saved is None:
            return
        arrays, meta = saved
        if int(meta.get("n_told", -1)) == self.learner.n_told and "mean" in arrays:
            if not np.array_equal(arrays["mean"], self.learner.mean):
                where = getattr(self.store, "file", None)
                name = str(where("learner.npz")) if callable(where) else "learner.npz"
                raise RunDirectoryError(f"{name}: the saved policy differs from the one rebuilt from the "
                                        f"records; the run directory is inconsistent")

    # -- running -----------------------------------------------------------------------
    def _tell(self, index: int, sample: Sample, native: np.ndarray) -> np.ndarray:
        rewards = np.asarray(native, dtype=float)
        if self.learner.needs_positive_rewards:
            rewards = np.asarray(self.runner.positive_rewards(rewards), dtype=float)
        if index == 0:
            self.learner.observe(sample, rewards)
        else:
            self.learner.tell(sample, rewards)
        return rewards

    def step(self) -> tuple[int, EpisodeResult]:
        """One rollout (rollout 0 first): ask, run, store, tell, maybe evaluate.

        Returns its number and result.
        """
        index = self.summary.n
        sample = self.learner.initial_sample() if index == 0 else self.learner.ask()
        started = time.perf_counter()
        episode = self.runner.run_episode(sample.params, noise=sample.noise, eps_t=sample.eps_t,
                                          world_seed=self.rollout_seed(index))
        wall = time.perf_counter() - started
        if episode.failed and np.any(episode.rewards):
            raise LearningError(f"rollout {index} failed but has nonzero rewards: a runner must "
                                f"zero the rewards of a failed rollout")
        learner_rewards = np.asarray(episode.learner_rewards, dtype=float)
        arrays = dict(episode.arrays) if self.store_logs else {}
        arrays.update(params=np.asarray(sample.params, dtype=float),
                      rewards=np.asarray(episode.rewards, dtype=float), learner_rewards=learner_rewards)
        for name in ("noise", "eps_t"):   # per-step exploration: what a replay needs besides θ
            value = getattr(sample, name)
            if value is not None:
                arrays[name] = np.asarray(value, dtype=float)
        meta = {"return": episode.ret, "value": episode.value, "success": episode.success,
                "failed": bool(episode.failed), "wall_time_s": round(wall, 4), "sample_info": sample.info,
                **episode.info}
        self.store.write_rollout(index, arrays, meta)
        self._tell(index, sample, learner_rewards)
        self.summary.add(episode.ret, episode.success, episode.failed,
                         len(episode.info.get("lost_attempts") or ()))
        self._last_result = None
        if index == 0:
            self._last_result = EpisodeResult(episode.rewards, episode.learner_rewards, episode.success,
                                              {"params": arrays["params"]}, episode.info, episode.failed,
                                              episode.score)
        if self.plan.due(index):
            self._evaluate(index)
        self.store.write_summary(self.summary.to_dict())
        self.store.write_learner({"mean": np.asarray(self.learner.mean, dtype=float)},
                                 {"n_told": self.learner.n_told, "learner": self.learner.name})
        if self.on_rollout is not None:
            self.on_rollout(index, episode, self.summary)
        return index, episode

    def _evaluate(self, after: int) -> dict[str, Any]:
        """Run the mean noise-free (and from noisy starts); store and return the evaluation."""
        mean = np.asarray(self.learner.mean, dtype=float)
        reuse = self._last_result
        if (after == 0 and reuse is not None and not self.world_noise
                and np.array_equal(reuse.arrays.get("params", np.empty(0)), mean)):
            result = reuse   # rollout 0 ran exactly this mean, noise-free, in an exact world
        else:
            result = self.runner.run_episode(mean)
        evaluation: dict[str, Any] = {"after": after, "value": result.value, "return": result.ret,
                                      "success": result.success, "failed": bool(result.failed),
                                      "scheduled": self.plan.scheduled(after)}
        for key in ("miss_m",):
            if key in result.info:
                evaluation[key] = result.info[key]
        if self.world_noise and self.plan.noisy:
            noisy = []
            for j in range(self.plan.noisy):
                seeded = self.runner.run_episode(mean, world_seed=world_seed(self.seed, EVALUATION_STREAM, after, j))
                noisy.append({"value": seeded.value, "success": seeded.success})
            evaluation["noisy"] = noisy
        self.summary.add_evaluation(evaluation)
        self.store.write_evaluations(self.summary.evaluations)
        if self.on_evaluation is not None:
            self.on_evaluation(evaluation, self.summary)
        return evaluation

    def run(self, n_rollouts: int) -> RunSummary:
        """Run until learning rollouts 1 … ``n_rollouts`` (and rollout 0) are stored."""
        while self.summary.n_learning < n_rollouts or not self.started:
            self.step()
        return self.summary


def run_blind(runner: EpisodeRunner, learner: Learner, store: Store, summary: RunSummary, n_draws: int,
              seed: int | None, *, world_noise: bool = False,
              on_draw: Callable[[int, EpisodeResult], None] | None = None) -> RunSummary:
    """The blind baseline of a run: draws 1 … ``n_draws`` of a :class:`~wamctl.learners.blind.Blind`
    learner, stored in ``store`` (parameters and rewards only), added to ``summary``.

    Draws already in ``store`` are replayed (checked against the learner, as on
    resume) and not run again. Returns ``summary``.
    """
    manager = EpisodeManager(runner, learner, store, seed, plan=EvaluationPlan(every=0),
                             world_noise=world_noise, initial_rollout=False, store_logs=False,
                             stream=BLIND_STREAM)
    manager.resume()
    summary.blind_returns = [r for r in manager.summary.returns[1:]]
    summary.blind_success = list(manager.summary.success[1:])

    def record(index: int, episode: EpisodeResult, _: RunSummary) -> None:
        summary.add_blind(episode.ret, episode.success)
        if on_draw is not None:
            on_draw(index, episode)

    manager.on_rollout = record
    manager.run(n_draws)
    return summary


def evaluation_points(values: Iterable[dict[str, Any]], points: Iterable[int]) -> list[float]:
    """The evaluated ``value`` after each of ``points`` rollouts (the benchmark curves)."""
    by_point = {e["after"]: float(e["value"]) for e in values}
    missing = [p for p in points if p not in by_point]
    if missing:
        raise LearningError(f"no evaluation after {missing[0]} rollouts")
    return [by_point[p] for p in points]


__all__ = ["BLIND_STREAM", "DEFAULT_EVAL_EVERY", "EVALUATION_STREAM", "PLOT_FILE", "RECENT_WINDOW",
           "ROLLOUT_STREAM", "EpisodeManager", "EpisodeResult", "EpisodeRunner", "EvaluationPlan",
           "NullStore", "RunSummary", "Store", "evaluation_points", "run_blind", "world_seed"]
