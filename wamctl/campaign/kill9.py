"""kill -9 during ``wamctl learn ballcup``, then ``--resume``: nothing completed is lost.

Written against the run store and the ``learn`` command; until they exist
here, :func:`run` reports the section as skipped.
"""
from __future__ import annotations

import importlib.util
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class Kill9Report:
    trials: int = 0
    rollouts_lost: int | None = None
    ok: bool = False
    skipped: str | None = None
    details: list[dict[str, Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def run(trials: int = 10, seed: int = 0) -> Kill9Report:
    if importlib.util.find_spec("wamctl.cli.learn") is None:
        return Kill9Report(skipped="`wamctl learn` is not installed here (wamctl.cli.learn)")
    raise NotImplementedError
