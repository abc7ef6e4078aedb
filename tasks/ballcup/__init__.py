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
are of order 10–1000). σ is given per joint (``--sigma`` takes one value or
seven), and the default :data:`EXPLORATION_SIGMA` is the same for all joints:
σ = 10. With it, measured with ``wamctl bench learning --task ballcup
--methods power --runs 20`` (20 seeds × 100 rollouts): the ball went into the
cup within 100 rollouts in 20 of 20 runs, first success after 2–65 rollouts
(median 19.5), the noise-free return of the mean rose from 0.70 (the
imitation) to 0.98 ± 0.02, and 90 % (median) of the last 10 rollouts of a run
were successes. What else was tried is in :data:`TUNING_RECORD`.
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
#: What was tried for σ (uniform over joints; rollouts to the first success).
#: "seeds" = independent PoWER runs of 100 rollouts from the built-in demo.
TUNING_RECORD: tuple[dict[str, Any], ...] = (
    {"sigma": 10.0, "seeds": 20, "success_within_100": 20, "first_success_median": 19.5,
     "first_success_range": (2, 65), "final_return_mean": 0.982, "last10_success_median": 0.9,
     "note": "chosen: fast enough, and the learned mean is consistently good"},
    {"sigma": 20.0, "seeds": 20, "success_within_100": 20, "first_success_median": 9.0,
     "first_success_range": (1, 43), "last10_return_mean": 0.76,
     "note": "first success sooner, but the late rollouts scatter more (mean return of the "
             "last 10: 0.76); seeds 0-19 of numpy.random.default_rng"},
    {"sigma": 40.0, "seeds": 3, "first_success": (2, 6, 7), "last10_return_mean": (0.45, 0.65, 0.24),
     "note": "exploration too wide: most late rollouts miss"},
    {"sigma": 10.0, "seeds": 3, "first_success": (5, 42, 8), "last10_return_mean": (0.77, 0.93, 0.78),
     "note": "first screening at sigma 10 (seeds 0-2, learnrun script)"},
)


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
