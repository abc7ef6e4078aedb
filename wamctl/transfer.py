"""Starting a run from another run's policy: ``wamctl learn TASK --init RUN_DIR``.

A policy learned in simulation is carried to another world (the real arm,
``--backend can``; a reality, ``--reality``; randomised simulation,
``--randomize``) as its *learned mean* and, where the learner has one, its
*exploration*: PoWER's per-parameter σ after its last adaptation (Kober &
Peters, NIPS 2008, adapt the exploration with the same reward weighting as
the mean), PI^BB's or CMA-ES's σ. Continuing with the exploration the source
run ended with is what "fine-tuning" means for these learners; the original σ
would throw away what the run learned about where to look.

How the policy is read
----------------------
The run's learner is rebuilt from its ``config.json`` and its stored rollouts
exactly as ``--resume`` does (every rollout's parameters are regenerated from
the seed and checked against the record, the rewards told again), so the
mean and the exploration are those after the last stored rollout, whatever
the learner, with no state file to trust; ``learner.npz`` is checked against
the replay.

How the new run starts from it
------------------------------
The new run's DMP is the source run's with the weights set to the learned
mean, so rollout 0 executes that policy without exploration, the learner
starts from it, ``--resume`` and the blind baseline need nothing new, and the
new ``config.json`` names the source (``"init"``). Exploration is carried over
when both runs use the same learner and ``--sigma`` is not given.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError, RunDirectoryError


@dataclass(frozen=True)
class StoredPolicy:
    """What a run learned, after its last stored rollout.

    Attributes
    ----------
    run_dir : Path
    task, method : str
    rollouts : int
        Learning rollouts replayed (rollout 0, the initial policy, not counted).
    mean : ndarray, shape (n_params,)
        The learner's mean.
    exploration : dict
        The learner's exploration state that a new run of the same learner
        takes as hyper-parameters (``{"sigma": [...]}``), empty if it has none.
    task_options : dict
        The source run's task options (its DMP, scene, episode settings).
    """

    run_dir: Path
    task: str
    method: str
    rollouts: int
    mean: np.ndarray
    exploration: dict[str, Any]
    task_options: dict[str, Any]


def stored_policy(run_dir: str | Path) -> StoredPolicy:
    """Rebuild the learner of the run in ``run_dir`` from its records.

    Raises
    ------
    RunDirectoryError
        Not a run, a damaged record, or records the learner does not reproduce.
    """
    from .learners import make_learner
    from .store import RunStore
    from .tasks import load_task

    store = RunStore.open(Path(run_dir))
    config = store.config
    where = str(store.path / "config.json")
    try:
        task = load_task(config["task"], **dict(config["task_options"]))
        learner = make_learner(config["method"], task.initial_params(), structure=task.structure(),
                               seed=config["seed"], **dict(config["hyper"]))
    except (KeyError, TypeError, ValueError) as err:
        raise RunDirectoryError(f"{where}: cannot rebuild the learner ({type(err).__name__}: {err})") from None
    indices = store.record_indices()
    if not indices:
        raise RunDirectoryError(f"{store.path}: the run has no rollouts yet; nothing was learned")
    if indices[0] != 0:
        raise RunDirectoryError(f"{store.path}: the run's records must start at rollout 0")
    for index in indices:
        record = store.read_rollout(index)
        sample = learner.initial_sample() if index == 0 else learner.ask()
        if sample.params.shape != record.params.shape or not np.allclose(sample.params, record.params,
                                                                          rtol=0, atol=1e-9):
            raise RunDirectoryError(f"{store.record_path(index)}: the learner rebuilt from {where} proposes "
                                    f"other parameters; the run was made with another configuration or code")
        rewards = np.asarray(record.arrays.get("learner_rewards", record.rewards), dtype=float)
        if learner.needs_positive_rewards:
            rewards = np.asarray(task.positive_rewards(rewards), dtype=float)
        if index == 0:
            learner.observe(sample, rewards)
        else:
            learner.tell(sample, rewards)
    saved = store.read_learner()
    if saved is not None and int(saved[1].get("n_told", -1)) == learner.n_told and "mean" in saved[0]:
        if not np.allclose(saved[0]["mean"], learner.mean, rtol=0, atol=1e-9):
            raise RunDirectoryError(f"{store.file('learner.npz')}: differs from the policy rebuilt from the records")
    exploration = _exploration(learner, dict(config["hyper"]))
    return StoredPolicy(store.path, str(config["task"]), str(config["method"]), len(indices) - 1,
                        np.array(learner.mean, dtype=float), exploration, dict(config["task_options"]))


def _exploration(learner: Any, hyper: dict[str, Any]) -> dict[str, Any]:
    """The learner's exploration now, as the hyper-parameter a new run of it starts from.

    PoWER: its per-parameter σ (adapted if ``adapt_variance``); CMA-ES: its
    step size σ (the covariance's shape is not a hyper-parameter and is not
    carried); PI^BB: the square root of its covariance's diagonal. Others: none.
    """
    if "sigma" not in hyper:
        return {}
    es = getattr(learner, "es", None)
    if es is not None:
        return {"sigma": float(es.sigma)}
    state = learner.state_dict()
    if "sigma" in state:
        return {"sigma": np.asarray(state["sigma"], dtype=float).tolist()}
    covariance = state.get("covariance")
    if covariance is not None:
        return {"sigma": np.sqrt(np.diag(np.asarray(covariance, dtype=float))).tolist()}
    return {}


def init_config(config: dict[str, Any], run_dir: str | Path, *, keep_hyper: bool = False) -> dict[str, Any]:
    """A new run's ``config.json`` started from the policy of the run in ``run_dir``.

    Parameters
    ----------
    config : dict
        The new run's configuration (not changed; a changed copy is returned).
    keep_hyper : bool
        The user set the exploration (``--sigma``): do not carry it over.

    Raises
    ------
    ConfigError
        The source run learns another task, its policy is not a DMP the new run
        can execute (other structure or step), or it cannot be read.
    """
    from .dmp import DMP

    try:
        policy = stored_policy(run_dir)
    except RunDirectoryError as err:
        raise ConfigError(str(err), field="--init", value=str(run_dir)) from None
    if policy.task != config["task"]:
        raise ConfigError(f"the run learned {policy.task!r}, not {config['task']!r}", field="--init",
                          value=str(run_dir))
    new = copy.deepcopy(config)
    source_dmp = policy.task_options.get("dmp")
    own_dmp = new["task_options"].get("dmp")
    if source_dmp is None or own_dmp is None:
        raise ConfigError(f"task {policy.task!r} has no stored policy to start from (its parameters are "
                          f"the task's own)", field="--init", value=str(run_dir))
    dmp = DMP.from_dict(source_dmp)
    mine = DMP.from_dict(own_dmp)
    if (dmp.n_dims, dmp.n_basis) != (mine.n_dims, mine.n_basis) or abs(dmp.dt - mine.dt) > 1e-12:
        raise ConfigError(f"the run's DMP ({dmp.n_dims} x {dmp.n_basis} weights, step {dmp.dt} s) does not fit "
                          f"this run ({mine.n_dims} x {mine.n_basis}, step {mine.dt} s)", field="--init",
                          value=str(run_dir))
    if policy.mean.shape != dmp.get_params().shape:
        raise ConfigError(f"the run's mean has {policy.mean.size} parameters, its DMP {dmp.get_params().size}",
                          field="--init", value=str(run_dir))
    dmp.set_params(policy.mean)
    new["task_options"]["dmp"] = dmp.to_dict()
    carried = bool(policy.exploration) and not keep_hyper and policy.method == new["method"]
    if carried:
        new["hyper"] = {**new["hyper"], **policy.exploration}
    new["init"] = {"run_dir": str(policy.run_dir), "method": policy.method, "rollouts": policy.rollouts,
                   "exploration": sorted(policy.exploration) if carried else []}
    return new


__all__ = ["StoredPolicy", "init_config", "stored_policy"]
