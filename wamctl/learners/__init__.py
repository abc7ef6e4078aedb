"""Episodic policy search behind one ask/tell interface (:mod:`wamctl.learners.base`).

=========  ===========================================================  ==========================
name       method                                                       follows
=========  ===========================================================  ==========================
power      PoWER, Algorithm 1 / Eq. 8 of Kober & Peters (NIPS 2008)     Kober's samples 1 and 2
fdg        finite-difference gradient, regression with offset          Peters & Schaal 2008 Tab. 2
vpg        episodic REINFORCE / G(PO)MDP with optimal baselines         Peters & Schaal 2008 Tab. 3, 4
enac       episodic natural actor-critic                                Peters & Schaal 2008 Tab. 5, 6
rwr        episodic reward-weighted regression                          Kober's eRWR sample
pibb       PI^BB, probability-weighted averaging                        Stulp & Sigaud 2012
cmaes      CMA-ES through pycma's ask/tell                              Hansen
blind      σ-perturbations of θ0, no updates (the do-nothing baseline)  —
=========  ===========================================================  ==========================

Use :func:`make_learner` to build one by name.
"""
from __future__ import annotations

import inspect
from typing import Any

import numpy as np

from .base import Learner, PolicyStructure, Sample
from .blind import Blind
from .cmaes import CMAES
from .enac import ENAC
from .fdg import FDG
from .pibb import PIBB
from .power import PoWER
from .rwr import RWR
from .vpg import VPG

#: Learners by the name ``make_learner`` and the CLI use.
LEARNERS: dict[str, type[Learner]] = {"power": PoWER, "fdg": FDG, "vpg": VPG, "enac": ENAC,
                                      "rwr": RWR, "pibb": PIBB, "cmaes": CMAES, "blind": Blind}


def hyper_parameters(name: str) -> dict[str, Any]:
    """The hyper-parameters of learner ``name`` and their defaults."""
    cls = _lookup(name)
    return {p.name: p.default for p in inspect.signature(cls.__init__).parameters.values()
            if p.kind is inspect.Parameter.KEYWORD_ONLY}


def _lookup(name: str) -> type[Learner]:
    try:
        return LEARNERS[name]
    except KeyError:
        raise ValueError(f"unknown learner {name!r}; valid names: {', '.join(sorted(LEARNERS))}") from None


def make_learner(name: str, theta0: np.ndarray, structure: PolicyStructure | None = None,
                 seed: int | np.random.Generator | None = None, **hyper: Any) -> Learner:
    """Build the learner ``name`` (a key of :data:`LEARNERS`).

    Raises
    ------
    ValueError
        For an unknown name (the message lists the valid ones) or a bad value.
    TypeError
        For a hyper-parameter the learner does not have (named in the message).
    """
    cls = _lookup(name)
    known = hyper_parameters(name)
    for key in hyper:
        if key not in known:
            raise TypeError(f"learner {name!r} has no hyper-parameter {key!r}; "
                            f"it takes: {', '.join(sorted(known))}")
    return cls(theta0, structure, seed, **hyper)


__all__ = ["LEARNERS", "Learner", "PolicyStructure", "Sample", "make_learner", "hyper_parameters",
           "PoWER", "FDG", "VPG", "ENAC", "RWR", "PIBB", "CMAES", "Blind"]
