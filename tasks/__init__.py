"""Episodic tasks: what a learner is asked to improve, found by name.

A task owns the policy's parametrisation (a DMP, its start and goal, the initial
parameters), the simulation of one rollout and the reward. Learners
(:mod:`wamctl.learners`) know nothing about tasks; the benchmark
(:mod:`wamctl.bench.learning`) joins the two through the :class:`EpisodicTask`
protocol below, so every method is measured the same way on every task.

Tasks are registered by module name and imported lazily, like python-can's
interfaces, so ``import wamctl.tasks`` is cheap and a task with heavy dependencies
(MuJoCo for ``ballcup``) costs nothing until it is used::

    >>> from wamctl.tasks import load_task
    >>> task = load_task("kober1d")
    >>> theta = task.initial_params()
    >>> round(task.noise_free_return(theta), 3)
    0.765

Each task module exposes ``TASK``, the :class:`EpisodicTask` subclass that
:func:`load_task` instantiates with the caller's keyword options.

Runners
-------
Learning runs (``wamctl learn``, the benchmarks) drive a task through its
:meth:`EpisodicTask.make_runner`, an :class:`~wamctl.episodes.EpisodeRunner`.
:func:`make_runner` builds one from JSON-able data alone, so that another
process (the real-time child of a wall-clock run) can build the same runner
from the run's configuration::

    backend = create_backend(config["backend"]["name"], **options)   # if the task needs one
    runner = make_runner(backend, config)                            # config["task"], config["task_options"]

Reward conventions
------------------
``rollout`` returns the task's *native* per-step rewards r_t, t = 0 … T−1 (the
reward of step t is caused by the action of step t or earlier), the quantity the
gradient methods (FDG, VPG, eNAC) ascend. PoWER and RWR need rewards that act as
an improper probability (r ≥ 0, larger is better); for them the benchmark passes
the rollout's rewards through :meth:`EpisodicTask.positive_rewards`, the task's
stated, monotone transformation. The curves plot
:meth:`EpisodicTask.noise_free_return`, one measure per task for all methods.
"""
from __future__ import annotations

import importlib
import json
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from wamctl.errors import ConfigError
from wamctl.learners.base import PolicyStructure, Sample

if TYPE_CHECKING:  # pragma: no cover
    from collections.abc import Callable, Mapping

    from wamctl.backend import Backend
    from wamctl.episodes import EpisodeResult, EpisodeRunner

#: Task name -> module that defines ``TASK``.
TASKS: dict[str, str] = {
    "reach": "wamctl.tasks.reach",
    "viapoint": "wamctl.tasks.viapoint",
    "swingup": "wamctl.tasks.swingup",
    "kober1d": "wamctl.tasks.kober1d",
    "ballcup": "wamctl.tasks.ballcup",
}

#: The tuned learner hyper-parameters per task and method (written by
#: ``tools/tune_learning.py``; see :meth:`EpisodicTask.default_hyper`).
TUNING_FILE = Path(__file__).with_name("tuning.json")


@dataclass
class RolloutResult:
    """What one rollout produced.

    Attributes
    ----------
    rewards : ndarray, shape (T,)
        Native per-step rewards r_t (the task's units; may be negative).
    info : dict
        Optional task-specific facts about the rollout (JSON-serialisable scalars).
    success : bool or None
        The task's success criterion (None: the task has none).
    """

    rewards: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    success: bool | None = None


class EpisodicTask(ABC):
    """The contract between a task and the learning benchmark.

    A concrete task sets the class attributes, implements the abstract methods
    and may override :meth:`optimum` and :meth:`summarize`. It must be cheap to
    construct a second time in a worker process (the benchmark builds one per
    process) and deterministic: the same :class:`~wamctl.learners.base.Sample`
    gives the same rewards.

    Attributes
    ----------
    name : str
        The registry name (``TASKS`` key).
    is_reaching : bool
        True for cost-minimisation tasks whose curves are drawn as cost = −return
        on log-log axes (Kober & Peters 2008, Fig. 1).
    default_rollouts : int
        Rollout budget of one learning run when the user gives none.
    needs_backend : bool
        The task runs on a robot (a :class:`~wamctl.backend.Backend`), not in closed form.
    default_method : str
        The learner of ``wamctl learn TASK`` when none is given.
    eval_every : int
        How often ``wamctl learn`` evaluates the learner's mean (rollouts).
    """

    name: ClassVar[str] = "abstract"
    is_reaching: ClassVar[bool] = False
    default_rollouts: ClassVar[int] = 1000
    needs_backend: ClassVar[bool] = False
    default_method: ClassVar[str] = "power"
    eval_every: ClassVar[int] = 10

    @abstractmethod
    def initial_params(self) -> np.ndarray:
        """θ0, shape (n_params,): where every learning run starts (e.g. from imitation)."""

    @abstractmethod
    def structure(self) -> PolicyStructure:
        """How θ maps to the per-step features (for PoWER's W, the gradients, RWR)."""

    @abstractmethod
    def rollout(self, sample: Sample) -> RolloutResult:
        """Execute ``sample`` (parameters plus any per-step exploration) once.

        Returns
        -------
        RolloutResult
            ``rewards`` has shape (T,), the task's native per-step rewards.
        """

    @abstractmethod
    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The stated transformation of native rewards into rewards ≥ 0 for PoWER/RWR.

        Must be strictly increasing in the native return (a better rollout never
        gets less weight) and return an array of the same shape (T,).
        """

    def score(self, rewards: np.ndarray) -> float:
        """The measure the learning curves plot, of one rollout's native rewards (default: the return).

        In the task's native units (for ``is_reaching`` tasks the negative cost).
        """
        return float(np.sum(rewards))

    def noise_free_return(self, theta: np.ndarray) -> float:
        """:meth:`score` of θ without exploration."""
        return self.score(self.rollout(Sample(np.asarray(theta, dtype=float))).rewards)

    def options(self) -> dict[str, Any]:
        """JSON-able keyword options that rebuild this task (``load_task(name, **options)``)."""
        return {}

    def backend_options(self) -> dict[str, Any]:
        """``create_backend("sim", **options)`` for a task that needs a backend (JSON-able)."""
        return {}

    def make_runner(self, backend: Backend | None = None,
                    notify: Callable[[str], None] | None = None) -> EpisodeRunner:
        """The :class:`~wamctl.episodes.EpisodeRunner` of this task (default: :class:`TaskRunner`)."""
        if self.needs_backend:
            raise NotImplementedError(f"task {self.name!r} needs a backend and must implement make_runner")
        return TaskRunner(self)

    def optimum(self) -> float | None:
        """The best achievable :meth:`noise_free_return`, if known (a reference line)."""
        return None

    def reference_returns(self) -> dict[str, float]:
        """Named reference levels of :meth:`noise_free_return` drawn as lines on the plot.

        The default is ``{"optimum": self.optimum()}`` when the optimum is known.
        """
        best = self.optimum()
        return {} if best is None else {"optimum": float(best)}

    def default_hyper(self, method: str) -> dict[str, Any]:
        """The tuned hyper-parameters of ``method`` on this task (``tasks/tuning.json``).

        Returns an empty dict (the learner's own defaults) when the file or the
        entry does not exist. ``blind`` perturbs θ0 with PoWER's σ.
        """
        if method == "blind":   # the do-nothing baseline explores as the learner it is compared with
            power = self.default_hyper("power")
            return {"sigma": power["sigma"]} if "sigma" in power else {}
        entry = _tuning().get(self.name, {}).get(method, {})
        return dict(entry.get("chosen", {}))


@cache
def _tuning() -> dict[str, Any]:
    if not TUNING_FILE.exists():
        return {}
    try:
        return json.loads(TUNING_FILE.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(f"not valid JSON ({err})", source=str(TUNING_FILE)) from None


class TaskRunner:
    """An :class:`EpisodicTask` as an :class:`~wamctl.episodes.EpisodeRunner` (closed-form tasks).

    The task is deterministic: ``world_seed`` has nothing to act on.
    """

    def __init__(self, task: EpisodicTask) -> None:
        self.task = task

    def run_episode(self, params: np.ndarray, *, noise: np.ndarray | None = None,
                    eps_t: np.ndarray | None = None, world_seed: int | None = None) -> EpisodeResult:
        from wamctl.episodes import EpisodeResult

        result = self.task.rollout(Sample(np.asarray(params, dtype=float), noise, eps_t))
        rewards = np.asarray(result.rewards, dtype=float)
        return EpisodeResult(rewards=rewards, learner_rewards=rewards, success=result.success,
                             info=dict(result.info), score=self.task.score(rewards))

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        return self.task.positive_rewards(rewards)


def make_runner(backend: Backend | None, config: Mapping[str, Any],
                notify: Callable[[str], None] | None = None) -> EpisodeRunner:
    """The runner of a run's task from its JSON-able configuration.

    Parameters
    ----------
    backend : Backend or None
        Opened, created from ``config["backend"]`` by the caller
        (:func:`wamctl.backend.create_backend`); None for closed-form tasks.
    config : mapping
        A run's ``config.json``: ``task`` (a :data:`TASKS` name) and
        ``task_options`` (the task's :meth:`EpisodicTask.options`).
    notify : callable, optional
        Receives sentences for the operator (lost attempts, the ball not hanging).

    Raises
    ------
    ConfigError
        An unknown task, or a task that needs a backend without one.
    """
    task = load_task(str(config["task"]), **dict(config.get("task_options") or {}))
    if task.needs_backend and backend is None:
        raise ConfigError("the task runs on a robot: give it a backend", field="task", value=task.name)
    return task.make_runner(backend, notify)


def load_task(name: str, **options: Any) -> EpisodicTask:
    """Instantiate the task registered as ``name`` with keyword ``options``.

    Raises
    ------
    ConfigError
        If ``name`` is not registered, or its module cannot be imported for a
        reason other than its own missing dependency (which is re-raised).
    """
    try:
        module_name = TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown task; known: {', '.join(sorted(TASKS))}",
                          field="task", value=name) from None
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name == module_name:
            raise ConfigError("task is registered but not installed", field="task", value=name) from None
        raise
    task = module.TASK(**options)
    if not isinstance(task, EpisodicTask):  # pragma: no cover - a registry error, not user input
        raise TypeError(f"{module_name}.TASK is not an EpisodicTask")
    return task


__all__ = ["TASKS", "TUNING_FILE", "EpisodicTask", "RolloutResult", "TaskRunner", "load_task", "make_runner"]
