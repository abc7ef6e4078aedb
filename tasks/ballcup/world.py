"""Seeded world noise for the simulated lab: what makes two runs of the same θ differ.

A real Ball-in-a-Cup lab never starts two rollouts alike: the arm settles a
little off its start pose, the ball still sways on its string when the motion
starts, and the arm tracks its reference through friction, cogging and
amplifier noise. The simulator is exact unless told otherwise; a
:class:`WorldNoise` tells it, from one seed per rollout, so a noisy run is
still reproducible rollout for rollout:

* **start jitter**: the arm starts at ``y0 + δq``, ``δq ~ N(0, start_jitter²)``
  per joint [rad] (the hardware start settles to 1 mrad, ``EpisodeSettings``);
* **ball swing**: the first free string hinge pair (the knot's segment, so the
  whole string below it) starts deflected by ``N(0, swing_angle²)`` [rad] and
  turning at ``N(0, swing_rate²)`` [rad/s] about both axes: the ball sways a few
  millimetres, as after the assistant lets go of it;
* **tracking noise**: white joint torque noise ``N(0, torque²)`` [N m] per joint,
  redrawn every control tick, added to the controller's command.

Draws come from ``numpy.random.default_rng(world_seed)`` in a fixed order (start
jitter, ball swing, then one torque draw per tick), so a rollout is a pure
function of θ, its exploration and its world seed. On the real arm (``--backend
can``) the world is real and none of this applies.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any, Protocol, TypeGuard

import mujoco
import numpy as np

from wamctl import robot
from wamctl.backend import Backend, JointState
from wamctl.controllers import Controller

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


#: Named profiles for ``--world-noise``.
PROFILES: tuple[str, ...] = ("off", "lab")


@dataclass(frozen=True)
class WorldNoise:
    """Standard deviations of the simulated lab's noise (see the module docstring).

    Attributes
    ----------
    start_jitter : float
        Of each joint's start angle [rad].
    swing_angle : float
        Of the string's initial deflection about each hinge axis [rad].
    swing_rate : float
        Of its initial angular velocity about each axis [rad/s].
    torque : tuple of 7 floats
        Of the per-tick joint torque noise [N m], J1..J7.
    """

    start_jitter: float = 1e-3
    swing_angle: float = 0.02
    swing_rate: float = 0.1
    #: 0.5 % of each joint's torque limit (wamctl.robot.TORQUE_LIMIT)
    torque: tuple[float, ...] = tuple(float(v) for v in 0.005 * robot.TORQUE_LIMIT)

    def __post_init__(self) -> None:
        for name in ("start_jitter", "swing_angle", "swing_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"WorldNoise.{name} must be a number >= 0, got {value!r}")
        torque = tuple(float(v) for v in self.torque)
        if len(torque) != robot.N_JOINTS or not all(math.isfinite(v) and v >= 0 for v in torque):
            raise ValueError(f"WorldNoise.torque must be {robot.N_JOINTS} numbers >= 0 [N m], got {self.torque!r}")
        object.__setattr__(self, "torque", torque)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["torque"] = list(self.torque)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> WorldNoise:
        """The inverse of :meth:`to_dict`; unknown fields are named in the ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown world-noise field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**values)

    @classmethod
    def profile(cls, name: str) -> WorldNoise | None:
        """``"off"``: None (an exact world); ``"lab"``: the defaults above."""
        if name == "off":
            return None
        if name == "lab":
            return cls()
        raise ValueError(f"unknown world-noise profile {name!r}; known: {', '.join(PROFILES)}")


class Simulator(Protocol):
    """What :func:`perturb_start` needs of a backend: a resettable MuJoCo world."""

    model: mujoco.MjModel
    data: mujoco.MjData

    def reset(self, q: np.ndarray | None = None, dq: np.ndarray | None = None) -> JointState: ...


def is_simulator(backend: Backend) -> TypeGuard[Simulator]:
    """Whether ``backend`` is a simulation that :func:`perturb_start` can reset."""
    return callable(getattr(backend, "reset", None)) and hasattr(backend, "model") and hasattr(backend, "data")


def perturb_start(backend: Backend, q0: np.ndarray, noise: WorldNoise, rng: np.random.Generator) -> None:
    """Reset the simulation to a jittered start with the ball swaying (sim only).

    Draws the start jitter (7 values) and the swing (2 angles, 2 rates), in
    that order, from ``rng``.
    """
    if not is_simulator(backend):
        raise TypeError(f"world noise is simulated; backend {backend.name!r} has no MuJoCo world to reset")
    jitter = noise.start_jitter * rng.standard_normal(robot.N_JOINTS)
    angle = noise.swing_angle * rng.standard_normal(2)
    rate = noise.swing_rate * rng.standard_normal(2)
    backend.reset(np.asarray(q0, dtype=float) + jitter)
    model, data = backend.model, backend.data
    for k, axis in enumerate(("x", "y")):
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"string1_{axis}")
        if joint < 0:
            raise ValueError("the scene has no string hinge 'string1_x'/'string1_y' to swing the ball on")
        data.qpos[model.jnt_qposadr[joint]] = angle[k]
        data.qvel[model.jnt_dofadr[joint]] = rate[k]
    mujoco.mj_forward(model, data)


class TorqueNoise:
    """A controller plus white joint torque noise (the lab's tracking noise).

    Parameters
    ----------
    controller : wamctl.controllers.Controller
    sigma : array_like, shape (7,)
        Standard deviation per joint [N m].
    rng : numpy.random.Generator
        One draw of 7 values per tick.
    """

    def __init__(self, controller: Controller, sigma: ArrayLike, rng: np.random.Generator) -> None:
        self.controller = controller
        self.sigma = np.asarray(sigma, dtype=float).reshape(robot.N_JOINTS)
        self.rng = rng
        self._draw = np.zeros(robot.N_JOINTS)

    def reset(self, state: JointState) -> None:
        self.controller.reset(state)

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        self.controller.update(tick, state, tau_out)
        self.rng.standard_normal(out=self._draw)
        self._draw *= self.sigma
        tau_out += self._draw


__all__ = ["PROFILES", "TorqueNoise", "WorldNoise", "perturb_start"]
