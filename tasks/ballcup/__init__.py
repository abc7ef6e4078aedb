"""Ball-in-a-Cup on the WAM (Kober & Peters 2008, §3.4): scene, teach-in, episode, reward.

Modules
-------
:mod:`~wamctl.tasks.ballcup.scene`
    The MuJoCo world (cup on ``link7``, 40 cm string, ball) as an ``MjSpec``.
:mod:`~wamctl.tasks.ballcup.reward`
    Kober's rim-crossing reward and the ball-in-cup test, pure functions.
:mod:`~wamctl.tasks.ballcup.kinematics`
    Cup rim/bottom from joint angles (any backend).
:mod:`~wamctl.tasks.ballcup.teach`
    The simulated person: a virtual hand that moves the compliant arm.
:mod:`~wamctl.tasks.ballcup.episode`
    One rollout on any backend (start pose, DMP through the control loop, reward).
:mod:`~wamctl.tasks.ballcup.gym_env`
    ``wamctl/BallInCupDMP-v0``: one step = one rollout, for black-box RL code.

This module is also the ``ballcup`` entry of the learning benchmark
(:class:`~wamctl.tasks.ballcup.task.BallCupTask`, ``wamctl bench learning --task ballcup``).

Defaults and the exploration knob
---------------------------------
PoWER explores every DMP weight with a standard deviation σ_j per joint j,
in weight units (the forcing units of :mod:`wamctl.dmp`; the imitated weights
are of order 10–1000). Its defaults (σ, the importance sampler's size, the
variance adaptation) are the ones ``tools/tune_learning.py --tasks ballcup``
chose in ``tasks/tuning.json`` (by the share of successful evaluations of the
learner's mean over 200 rollouts, on tuning seeds only, the same criterion for
every method); :data:`EXPLORATION_SIGMA` and :data:`POWER_HYPER` are what
applies without that file. ``--sigma`` sets σ per joint (one value or seven).
The trade-off the tuning meets, measured with ``wamctl bench ballcup``: a σ
small enough that blind sampling almost never succeeds (~1 % at σ = 4-5) leaves
PoWER stuck where the ball just grazes the outside of the rim (a miss of
~5.8 cm, return 0.71: throws that come closer hit the rim and bounce off,
scoring less), and a σ that gets over the rim lets blind sampling succeed too.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: The built-in demonstration (``tools/make_ballcup_demo.py`` regenerates it).
DEFAULT_DEMO: Path = Path(__file__).resolve().parent / "demo.npz"
#: Rollouts of a default learning run (Kober & Peters: success after ~75).
DEFAULT_ROLLOUTS = 100
#: ``wamctl learn ballcup`` evaluates the learner's mean after every this many rollouts.
EVAL_EVERY = 5
#: The learner of ``wamctl learn ballcup``.
DEFAULT_LEARNER = "power"
#: PoWER's exploration σ per joint [weight units], J1..J7 (see the module docstring).
EXPLORATION_SIGMA: tuple[float, ...] = (10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0)
#: The other PoWER hyper-parameters (Kober's: 10 best rollouts, constant σ).
POWER_HYPER: dict[str, Any] = {"n_best": 10, "weighting": "q", "w_form": "diagonal",
                               "exploration": "episode"}


def power_hyper(n_basis: int, sigma: tuple[float, ...] = EXPLORATION_SIGMA) -> dict[str, Any]:
    """PoWER's keyword arguments for a 7-joint DMP with ``n_basis`` weights per joint."""
    per_param = np.repeat(np.asarray(sigma, dtype=float), n_basis)
    return {"sigma": per_param.tolist(), **POWER_HYPER}


def __getattr__(name: str) -> Any:
    # The benchmark's task class is imported on first use, so ``wamctl.tasks.ballcup.scene``
    # and friends stay importable without the benchmark machinery.
    if name in ("TASK", "BallCupTask"):
        from .task import BallCupTask

        return BallCupTask
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["DEFAULT_DEMO", "DEFAULT_LEARNER", "DEFAULT_ROLLOUTS", "EVAL_EVERY", "EXPLORATION_SIGMA", "POWER_HYPER",
           "TASK", "BallCupTask", "power_hyper"]
