r"""A simulated person teaching Ball-in-a-Cup: a virtual hand on the cup.

On the real arm (``wamctl teach --backend can``) a person grips the cup and
moves the gravity-compensated WAM; the recorded joint angles are the
demonstration. In simulation the person is a **virtual hand**: a
spring-damper wrench on the cup that pulls it towards a scripted, human-like
cup motion, while the arm itself only runs gravity compensation through the
control loop, exactly as on the real arm. The arm is compliant, so it lags
the hand and its redundant elbow does what the dynamics make it do; what is
recorded is the arm's response, not the script.

The hand (world frame, at the rim centre ``cup_rim``)::

    F = K_p (p_h(t) − p_rim) + D_p (ṗ_h(t) − v_rim)            [N]
    τ = K_r log(R_h R_cupᵀ)  − D_r ω_cup                        [N m]

with the hand's orientation R_h the cup's start orientation (the cup is held
upright) and p_h(t) = p_rim(0) + Σ_i d_i m((t − t_i)/T_i): a sum of
minimum-jerk strokes ``m(s) = 10 s³ − 15 s⁴ + 6 s⁵`` (s clipped to [0, 1]),
each a displacement d_i [m] over T_i [s] starting when the previous one ends
(Flash & Hogan's model of a human point-to-point hand movement).

:data:`BALLCUP_SCRIPT` is the demonstration shipped in ``demo.npz``
(``tools/make_ballcup_demo.py``): a swing back and forth to start the ball
swinging, then a pull up and back that throws the ball over the cup, and a
drop of the cup under the falling ball, while the person watches the ball and
reaches for it with the cup (:class:`VirtualHand`). It is written in round
numbers as a person would describe the motion, with a 2 cm lateral drift that
makes it non-planar, and it is the first script so written: it was not searched,
fitted or picked for its outcome. Like a person's one-off demonstration it is
not perfect: the teach-in itself does not catch the ball (the pull is a little
short). Imitated by the robot, which replays the recorded joint path open loop
through its own tracking, it misses the cup by several centimetres, as Kober &
Peters report for their robot.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from wamctl.backend import JointState

from .scene import BALL_BODY, CUP_BODY, RIM_SITE

if TYPE_CHECKING:
    from wamctl.drivers.sim.backend import MujocoBackend


def minimum_jerk(s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """m(s), m'(s), m''(s) of the minimum-jerk profile for s clipped to [0, 1]."""
    x = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    m = x**3 * (10.0 - 15.0 * x + 6.0 * x**2)
    dm = 30.0 * x**2 * (1.0 - x) ** 2
    ddm = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
    return np.asarray(m), np.asarray(dm), np.asarray(ddm)


@dataclass(frozen=True)
class Stroke:
    """One minimum-jerk hand movement.

    Attributes
    ----------
    duration : float
        [s], > 0.
    displacement : tuple of 3 floats
        World-frame displacement of the hand (x forward, y left, z up) [m].
    """

    duration: float
    displacement: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"stroke duration must be > 0 s, got {self.duration!r}")
        if len(self.displacement) != 3 or not all(math.isfinite(v) for v in self.displacement):
            raise ValueError(f"stroke displacement must be 3 finite numbers [m], got {self.displacement!r}")


def _vector3(values: Iterable[float]) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in values)
    return x, y, z


@dataclass(frozen=True)
class HandScript:
    """A scripted cup motion: rest, strokes one after another, rest.

    Attributes
    ----------
    strokes : tuple of Stroke
    lead_in : float
        Rest before the first stroke [s] (the recording starts at rest, so the
        imitation can cut the movement at zero velocity).
    hold : float
        Rest after the last stroke [s].
    catch_reaction : float or None
        The person watches the ball and, once it falls towards the cup, moves the
        cup under it (:class:`VirtualHand`), seeing it this late [s]; ``None``:
        the strokes only, blind.
    """

    strokes: tuple[Stroke, ...]
    lead_in: float = 0.3
    hold: float = 1.0
    catch_reaction: float | None = None

    def __post_init__(self) -> None:
        if self.catch_reaction is not None and not (math.isfinite(self.catch_reaction)
                                                    and 0.0 <= self.catch_reaction <= 1.0):
            raise ValueError(f"catch_reaction must be in [0, 1] s or None, got {self.catch_reaction!r}")

    @property
    def duration(self) -> float:
        """Total length [s]."""
        return self.lead_in + sum(s.duration for s in self.strokes) + self.hold

    def offset(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Hand displacement from the start [m] and velocity [m/s] at time ``t`` [s]."""
        p, v = np.zeros(3), np.zeros(3)
        start = self.lead_in
        for stroke in self.strokes:
            s = (t - start) / stroke.duration
            m, dm, _ = minimum_jerk(s)
            d = np.asarray(stroke.displacement)
            p += float(m) * d
            v += float(dm) / stroke.duration * d
            start += stroke.duration
        return p, v

    def to_dict(self) -> dict[str, Any]:
        return {"lead_in": self.lead_in, "hold": self.hold, "catch_reaction": self.catch_reaction,
                "strokes": [{"duration": s.duration, "displacement": list(s.displacement)}
                            for s in self.strokes]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HandScript:
        strokes = tuple(Stroke(float(s["duration"]), _vector3(s["displacement"])) for s in d["strokes"])
        reaction = d.get("catch_reaction")
        return cls(strokes, lead_in=float(d.get("lead_in", 0.3)), hold=float(d.get("hold", 1.0)),
                   catch_reaction=None if reaction is None else float(reaction))

    @classmethod
    def from_vector(cls, x: np.ndarray, lead_in: float = 0.3, hold: float = 1.0) -> HandScript:
        """Strokes from a flat vector (duration, dx, dz) per stroke (planar, y = 0)."""
        x = np.asarray(x, dtype=float).reshape(-1, 3)
        return cls(tuple(Stroke(float(d), (float(dx), 0.0, float(dz))) for d, dx, dz in x),
                   lead_in=lead_in, hold=hold)


#: The built-in demonstration (``demo.npz``, ``tools/make_ballcup_demo.py``): a
#: person's swing-up and catch, written down as they would describe it, in round
#: numbers, not fitted to anything: swing the cup back (35 cm, drifting 2 cm to
#: the left, 5 cm down) and forward (25 cm) to start the ball swinging, pull it
#: up and back (35 cm up, 25 cm back, 2 cm left) to throw the ball over the
#: cup, then drop it 20 cm under the falling ball; from the moment the ball
#: comes down the person watches it, 0.15 s late (a human visuomotor delay),
#: and reaches for it with the cup. The lateral drift makes the motion
#: non-planar, as a person's is.
BALLCUP_SCRIPT = HandScript((
    Stroke(0.60, (-0.35, 0.02, -0.05)),     # swing back (the ball lags, starts swinging)
    Stroke(0.40, (0.25, -0.02, -0.05)),     # and forward
    Stroke(0.60, (-0.25, 0.02, 0.35)),      # pull up and back: the ball flies over the cup
    Stroke(0.45, (0.05, -0.02, -0.20)),     # drop the cup under the falling ball
), catch_reaction=0.15)


#: Time over which the catching hand turns from the script to the ball [s].
CATCH_BLEND = 0.1
#: How far from the scripted path the catching hand reaches for the ball [m].
CATCH_REACH = 0.10


@dataclass
class HandGains:
    """Stiffness and damping of the virtual hand (a firm human grip).

    Attributes
    ----------
    position : float
        K_p [N/m]. A person's arm holding a tool: ~300–2000 N/m.
    position_damping : float
        D_p [N s/m].
    rotation : float
        K_r [N m/rad].
    rotation_damping : float
        D_r [N m s/rad].
    """

    position: float = 1500.0
    position_damping: float = 60.0
    rotation: float = 20.0
    rotation_damping: float = 0.3


class VirtualHand:
    """Applies the hand wrench on the simulated cup once per control tick.

    Use as the control loop's ``on_tick`` callback while the arm runs gravity
    compensation. Needs the sim backend (``model``, ``data``, ``apply_wrench``):
    this is the simulated person, not part of the robot.

    Catching (``script.catch_reaction`` not None): a person does not throw the
    ball blind, they watch it and bring the cup under it. From the moment the
    ball, seen ``τ = catch_reaction`` late, is above the rim and falling, the
    hand's horizontal target moves (over :data:`CATCH_BLEND` s) from the script
    to where the ball is now by the person's linear extrapolation of what they
    saw, ``p_b(t − τ) + τ v_b(t − τ)``, at most :data:`CATCH_REACH` off the
    script; the vertical motion stays scripted. Once the ball has come down
    past the rim, the hand stays where it reached. The
    cup, pulled by the compliant hand through the arm, lags that target, so the
    person catches only if the throw was good.

    Parameters
    ----------
    backend : wamctl.drivers.sim.MujocoBackend
        Opened, with the Ball-in-a-Cup scene.
    script : HandScript
    gains : HandGains, optional
    """

    def __init__(self, backend: MujocoBackend, script: HandScript = BALLCUP_SCRIPT,
                 gains: HandGains | None = None) -> None:
        for needed in ("model", "data", "apply_wrench", "clear_wrenches"):
            if not hasattr(backend, needed):
                raise TypeError(f"the virtual hand needs the sim backend (no {needed!r} on "
                                f"{type(backend).__name__}); on the real arm, a person teaches")
        self.backend = backend
        self.script = script
        self.gains = gains or HandGains()
        model = backend.model
        self._cup = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, CUP_BODY)
        self._rim = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, RIM_SITE)
        self._ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BALL_BODY)
        if self._cup < 0 or self._rim < 0:
            raise ValueError(f"the scene has no body {CUP_BODY!r} or site {RIM_SITE!r}")
        if script.catch_reaction is not None and self._ball < 0:
            raise ValueError(f"a catching hand needs a body {BALL_BODY!r} to watch")
        self._velocity = np.zeros(6)
        self._quat = np.zeros(4)
        self._quat_err = np.zeros(4)
        self._rotvec = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        """Take the hand's reference from the cup as it is now (call after the backend's reset)."""
        data = self.backend.data
        self.start = data.site_xpos[self._rim].copy()
        self._hand_quat = np.zeros(4)
        mujoco.mju_mat2Quat(self._hand_quat, data.xmat[self._cup])
        self._seen: list[tuple[np.ndarray, np.ndarray]] = []   # ball (position, velocity) per call
        self.catch_weight = 0.0
        self.catch_started: float | None = None
        self._catch_xy: np.ndarray | None = None
        self._catch_v = np.zeros(2)
        self.backend.clear_wrenches()

    def _watch(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Record the ball now; return what the person sees of it (``catch_reaction`` ago)."""
        reaction = self.script.catch_reaction
        if reaction is None:
            return None
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(self.backend.model, self.backend.data, mujoco.mjtObj.mjOBJ_BODY,
                                 self._ball, velocity, 0)
        self._seen.append((self.backend.data.xpos[self._ball].copy(), velocity[3:].copy()))
        lag = int(round(reaction / self.backend.period))
        return self._seen[max(0, len(self._seen) - 1 - lag)]

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The hand's position [m] and velocity [m/s] at time ``t`` (script, then catching)."""
        offset, velocity = self.script.offset(t)
        position = self.start + offset
        seen = self._watch(t)
        if seen is None:
            return position, velocity
        ball, ball_velocity = seen
        rim = self.backend.data.site_xpos[self._rim]
        if self.catch_started is None and ball[2] > rim[2] and ball_velocity[2] < 0.0 \
                and t > self.script.lead_in:
            self.catch_started = t
        if self.catch_started is not None:
            if self._catch_xy is None or ball[2] > rim[2]:
                # follow while the ball is still above the rim; once it has come down
                # (in the cup or past it) the hand stays where it went
                reaction = float(self.script.catch_reaction or 0.0)
                self._catch_xy = ball[:2] + reaction * ball_velocity[:2]
                self._catch_v = ball_velocity[:2].copy()
            else:
                self._catch_v = np.zeros(2)
            self.catch_weight = min(1.0, (t - self.catch_started) / CATCH_BLEND)
            w = self.catch_weight
            reach = self._catch_xy - position[:2]
            distance = float(np.hypot(*reach))
            if distance > CATCH_REACH:     # a person reaches this far for the ball, no further
                reach *= CATCH_REACH / distance
            position[:2] = position[:2] + w * reach
            velocity[:2] = (1.0 - w) * velocity[:2] + w * self._catch_v
        return position, velocity

    def wrench(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Force [N], torque [N m] and the application point (the rim) [m] at time ``t``."""
        data, g = self.backend.data, self.gains
        target, velocity = self.target(t)
        rim = data.site_xpos[self._rim].copy()
        mujoco.mj_objectVelocity(self.backend.model, data, mujoco.mjtObj.mjOBJ_SITE, self._rim,
                                 self._velocity, 0)
        omega, v_rim = self._velocity[:3], self._velocity[3:]
        force = g.position * (target - rim) + g.position_damping * (velocity - v_rim)
        # orientation error as a rotation vector: log(R_h R_cupᵀ)
        mujoco.mju_mat2Quat(self._quat, data.xmat[self._cup])
        mujoco.mju_negQuat(self._quat, self._quat)
        mujoco.mju_mulQuat(self._quat_err, self._hand_quat, self._quat)
        mujoco.mju_quat2Vel(self._rotvec, self._quat_err, 1.0)
        torque = g.rotation * self._rotvec - g.rotation_damping * omega
        return force, torque, rim

    def __call__(self, tick: int, state: JointState) -> None:
        """``on_tick``: set the wrench for the period that starts now."""
        force, torque, point = self.wrench((tick + 1) * self.backend.period)
        self.backend.apply_wrench(CUP_BODY, force, torque, point=point)


__all__ = ["BALLCUP_SCRIPT", "CATCH_BLEND", "CATCH_REACH", "HandGains", "HandScript", "Stroke", "VirtualHand",
           "minimum_jerk"]
