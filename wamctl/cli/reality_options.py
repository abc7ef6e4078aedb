"""``--reality NAME|FILE [--reality-seed K]``: simulate a "real" arm that differs from the model.

A command that creates a sim backend adds the options with
:func:`add_reality_arguments` and merges :func:`reality_options` into the
backend's constructor options. The result is the *resolved* reality (profile
name, seed and every drawn value) as a JSON object, so a run that stores its
backend options in ``config.json`` records exactly which reality it ran on,
and ``--resume`` rebuilds the same one without drawing again.

The profile is read here, in the process that simulates the arm; on the CAN
backend it is refused: the host never sees a reality (the virtual WAM applies
it behind the bus).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..backend import backend_class
from ..errors import ConfigError
from .common import number_in


def add_reality_arguments(parser: argparse.ArgumentParser, title: str = "reality (--backend sim)") -> None:
    """Add ``--reality`` and ``--reality-seed`` to ``parser`` (in a group called ``title``)."""
    group = parser.add_argument_group(title)
    group.add_argument("--reality", default=None, metavar="NAME|FILE",
                       help="simulate an arm that differs from the model: a shipped profile (lab, "
                            "nominal) or a JSON profile (see wamctl.drivers.sim.reality.profile)")
    group.add_argument("--reality-seed", type=number_in(int, 0), default=None, metavar="K",
                       help="draw a random reality from the profile's stated ranges (seeded, "
                            "reproducible); without it the profile's own values are used")


def reality_options(args: argparse.Namespace) -> dict[str, Any]:
    """``{"reality": <resolved reality as JSON>}`` for the sim backend, or ``{}``.

    Raises
    ------
    ConfigError
        A bad profile (the message names the file, field and value), a seed
        without a profile, or a reality with a backend other than ``sim``.
    """
    name = getattr(args, "reality", None)
    seed = getattr(args, "reality_seed", None)
    if name is None:
        if seed is not None:
            raise ConfigError("--reality-seed draws from a profile: give --reality too",
                              field="--reality-seed", value=seed)
        return {}
    backend = getattr(args, "backend", "sim")
    resolve = getattr(backend_class(backend), "resolve_reality", None)
    if resolve is None:
        raise ConfigError(f"the {backend} backend does not simulate a reality (the sim backend does, "
                          f"and `wamctl emulate` behind the bus); the CAN host never reads one",
                          field="--reality", value=name)
    return {"reality": resolve(name, seed)}


def add_transfer_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--init RUN_DIR`` and ``--randomize NAME|FILE`` (``wamctl learn``)."""
    group = parser.add_argument_group("transfer")
    group.add_argument("--init", type=Path, default=None, metavar="RUN_DIR",
                       help="start from the policy a stored run learned: its mean, and its exploration "
                            "when the learner is the same and --sigma is not given (e.g. a sim run, "
                            "continued on --backend can)")
    group.add_argument("--randomize", default=None, metavar="NAME|FILE",
                       help="sim only: domain randomisation, every rollout on a new arm drawn from the "
                            "ranges of a reality profile (lab, or a JSON profile), seeded by --seed")


def transfer_config(args: argparse.Namespace, config: dict[str, Any]) -> dict[str, Any]:
    """``config`` of a new run with ``--init`` and ``--randomize`` applied (a changed copy).

    Raises
    ------
    ConfigError
        A run that cannot be started from, randomisation off the sim backend or
        together with ``--reality``, a bad profile.
    """
    init = getattr(args, "init", None)
    randomize = getattr(args, "randomize", None)
    if init is not None:
        if getattr(args, "demo", None) is not None:
            raise ConfigError("--init takes the policy (and its DMP) from the run; do not give --demo too",
                              field="--demo", value=str(args.demo))
        from ..transfer import init_config

        config = init_config(config, init, keep_hyper=getattr(args, "sigma", None) is not None)
    if randomize is not None:
        backend = config.get("backend")
        if backend is None or backend.get("name") != "sim":
            raise ConfigError("domain randomisation draws simulated arms: use --backend sim",
                              field="--randomize", value=randomize)
        if getattr(args, "reality", None) is not None:
            raise ConfigError("--randomize draws a new reality for every rollout; do not give --reality too",
                              field="--randomize", value=randomize)
        resolve = backend_class("sim").resolve_randomization  # type: ignore[attr-defined]
        config = dict(config, backend={**backend, "reality": resolve(randomize, int(config.get("seed") or 0))})
    return config


__all__ = ["add_reality_arguments", "add_transfer_arguments", "reality_options", "transfer_config"]
