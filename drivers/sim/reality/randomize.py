"""Domain randomisation: a new reality drawn from a profile's ranges for every rollout.

Learning in simulation under randomised dynamics (Peng, Andrychowicz, Zaremba &
Abbeel, ICRA 2018, "Sim-to-real transfer of robotic control with dynamics
randomization"; for Ball-in-a-Cup on a WAM the randomiser of BayRn, Muratore
et al., RA-L 2021) trains a policy that works across the arms the ranges
describe, so that the one real arm is, with luck, among them. The ranges are a
reality profile's (``ranges`` of :mod:`.profile`, e.g. ``lab``'s, each with
its published source).

:class:`RealityDraws` is the seeded sequence: draw ``k`` is
``draw(profile, s_k)`` with ``s_k`` from ``numpy.random.SeedSequence([seed,
k])``, so draws of different ``k`` are independent and the sequence is the
same on every machine. The sim backend takes it as its ``reality`` option (the
JSON form of :meth:`RealityDraws.to_dict`, which a run's ``config.json``
records) and switches to the next draw at every ``reset()``, i.e. at every
rollout's start; the model is compiled anew (~20 ms for the Ball-in-a-Cup
scene against ~0.4 s for a rollout). Evaluations of the mean reset too, so they
judge the policy across draws; a rollout attempt repeated after a transient
fault starts on the next draw.

Known limit: the backend counts its own resets, so a run continued with
``--resume`` draws from the start of the sequence again; its stored rollouts
are unchanged, but it does not meet the same arms an uninterrupted run would.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from wamctl.errors import ConfigError

from .profile import Reality, draw, resolve_reality

#: Format tag of a draw sequence.
DRAWS_FORMAT = "wamctl.reality-draws/1"


def draw_seed(seed: int, k: int) -> int:
    """The reality seed of draw ``k`` of sequence ``seed`` (a 32-bit integer)."""
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1, np.uint32)[0])


@dataclass(frozen=True)
class RealityDraws:
    """A seeded sequence of realities drawn from ``profile``'s ranges.

    Attributes
    ----------
    profile : Reality
        Must state ranges (checked).
    seed : int
        >= 0; the sequence's seed (a run's seed).
    """

    profile: Reality
    seed: int

    def __post_init__(self) -> None:
        if not (isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool) and self.seed >= 0):
            raise ConfigError("the randomisation seed must be an integer >= 0", field="--seed", value=self.seed)
        if not self.profile.ranges:
            raise ConfigError(f"profile {self.profile.name!r} states no ranges to randomise over",
                              source=self.profile.origin, field="ranges")

    def reality(self, k: int) -> Reality:
        """Draw ``k`` (k >= 0)."""
        return draw(self.profile, draw_seed(self.seed, k))

    def to_dict(self) -> dict[str, Any]:
        return {"format": DRAWS_FORMAT, "seed": int(self.seed), "profile": self.profile.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "--randomize") -> RealityDraws:
        if data.get("format") != DRAWS_FORMAT:
            raise ConfigError(f"expected format {DRAWS_FORMAT!r}", source=source, field="format",
                              value=data.get("format"))
        profile = resolve_reality(data.get("profile"), source=source)
        if profile is None:
            raise ConfigError("needs a profile", source=source, field="profile", value=None)
        return cls(profile, data.get("seed"))  # type: ignore[arg-type]


def is_draws(value: Any) -> bool:
    """True for the JSON form (or an instance) of :class:`RealityDraws`."""
    return isinstance(value, RealityDraws) or (isinstance(value, Mapping) and value.get("format") == DRAWS_FORMAT)


def resolve_draws(profile: Any, seed: int) -> dict[str, Any]:
    """``--randomize NAME|FILE`` with the run's seed -> the JSON form the backend takes."""
    reality = resolve_reality(profile, source="--randomize")
    if reality is None:
        raise ConfigError("needs a profile", field="--randomize", value=profile)
    return RealityDraws(reality, seed).to_dict()


__all__ = ["DRAWS_FORMAT", "RealityDraws", "draw_seed", "is_draws", "resolve_draws"]
