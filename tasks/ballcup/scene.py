"""The Ball-in-a-Cup world: the WAM with a cup on its tool plate and a ball on a string.

The scene is built as a :class:`mujoco.MjSpec` from the one arm model
(:data:`wamctl.model.WAM7_XML`, with the WAM's joint friction), so the simulated
arm is the controller's arm. Everything task-specific is added here, in code,
from :class:`BallCupConfig`:

* the floor and the 0.8 m pedestal of the simulator's default scene;
* a **cup** fixed to ``link7`` beside the tool plate, its axis vertical when
  the arm is in the start pose :data:`wamctl.robot.START` (so the string hangs
  straight down through its rest configuration and the ball starts still): a
  wall of 16 boxes, a rounded rim lip of 16 capsules, a base, a mount;
  translucent, so a caught ball can be seen;
* a **string** of ``n_segments`` capsules, 0.40 m long (Kober & Peters 2008,
  §3.4): the first segment ``B0`` is welded under the cup base, each further
  segment hangs from the previous one by a pair of hinges (a universal
  joint) with damping 1e-3 N m s/rad and armature 1e-4 kg m² (see below). It
  collides with the cup, so it can drape over the rim;
* the **ball**, a body named ``ball`` welded to the last segment *beyond* its
  end (centre one ball radius past the string's end, so it never overlaps the
  string), colliding with the cup, the arm, the stand and the floor;
* sites ``cup_rim`` (rim centre: on the cup axis, in the rim plane) and
  ``cup_bottom`` (centre of the inner floor).

Sizes (all SI: m, kg)
---------------------
Kober & Peters do not measure their toy ("a small wooden ball hanging down
from the cup on a 40 cm string"), so cup and ball are those of the public
MuJoCo model of the WAM Ball-in-a-Cup lab setup (the IAS lab's: SimuRLacra's
``wam_7dof_bic.xml`` / ``WAMBallInCupSim``, the same cup meshes as fancy_gym's
``biac_base.xml``):

``cup_inner_radius = 0.0335``, ``cup_wall = 0.0045``, ``cup_base = 0.009``, ``cup_depth = 0.074``
    Inner wall radius 3.3–3.4 cm and outer radius 3.8 cm of the cup meshes
    (SimuRLacra's base cylinder has radius 0.038 and half-height 0.0045);
    the mesh wall is 8.3 cm tall along the axis, of which the 9 mm base, so
    7.4 cm inside. A 4 cm ball passes the opening only within 1.35 cm of the
    axis (:attr:`BallCupConfig.radial_play`).
``ball_radius = 0.02``, ``ball_mass = 0.024``
    SimuRLacra's ball: radius 0.02, nominal mass 24 g.
``cup_mass = 0.132``
    The ``cup`` body (cup and mount) of the same model.
``string_length = 0.40``, string mass 2 g, 15 segments
    Kober & Peters' 40 cm string, from the knot under the cup to the ball's
    surface (the public models use 0.31–0.41 m); a cotton string of that
    length weighs 0.5–2 g, and the heavier end keeps the segments' inertia away
    from MuJoCo's stability margin.

Contacts
--------
The ball's contacts use its own parameters (geom ``priority``): ``solref =
(contact_timeconst, ball_dampratio) = (5 ms, 0.22)``, a soft, under-damped
contact whose restitution in this scene is about 0.5 (``tests`` drop a ball on
the cup floor and measure 0.35–0.65; damping ratio 1 gives none), so a ball
that meets the rim lip bounces off it, inwards or outwards. The string meets
only the cup (default contact parameters): it drapes over the rim and wraps
the base, and never collides with itself, the ball or the arm.

Speed and stability
-------------------
A contact time constant of 5 ms needs a physics step of at most 2.5 ms, and
at 2 ms the bouncing ball gains energy (restitution > 1 measured): the physics
step is **1 ms, two substeps per 2 ms control period**. Measured here
(mujoco 4.0.1, one core shared with other work, 15 segments, the joint 2/4/6
swing below): ~106 µs per 2 ms control tick with string contacts, 90 µs
without (≈19× and 22× real time); a whole rollout (controller, safety,
logging) runs ≈10-14× real time (``wamctl bench ballcup`` prints
``realtime_factor``). Stability was tested with violent swings (libbarrett's
stiff PD tracking ``START + A sin(2π f t)``, torques clipped): the study's
joint 2/4/6 swing at 2× amplitude at 1.2 Hz, and all seven joints at 90 % of
their velocity limits at 1 Hz, with the string draping over the cup:

* string damping 1e-3 + armature 1e-5 (the study's choice): unstable at 2 ms
  for 1.5–2× amplitude (measured before contacts were added);
* damping 1e-2: stable, but it damps the ball's pendulum swing (time constant
  ≈ 0.7 s), which a real string does not;
* **damping 1e-3 + armature 1e-4** (the default): stable at 1 ms with the
  string contacts (at 2 ms the 2× swing went unstable after 0.7 s once the
  string touched the cup). The armature adds 1e-4 kg m² to each hinge: 3 % of
  the ball's inertia about the knot, so the swing is hardly changed.

``tests/test_ballcup_scene.py`` keeps the two violent swings and checks that
the warning counter does fire on a variant without damping and armature at
10 ms; the simulator detects an instability in every rollout
(:mod:`wamctl.drivers.sim.stability`) and the rollout then fails with zero
reward.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import mujoco
import numpy as np

from wamctl import robot
from wamctl.model import WAM7_XML

#: Body names used by the task and its tests.
CUP_BODY = "cup"
#: The camera videos are rendered from.
VIDEO_CAMERA = "side"
BALL_BODY = "ball"
#: Site names: the rim centre and the centre of the cup's inner floor.
RIM_SITE = "cup_rim"
BOTTOM_SITE = "cup_bottom"
#: The arm's link the cup is fixed to, and the tool-plate site on it.
WRIST_BODY = "link7"
TOOL_SITE = "tool"

#: Collision bits (contype, conaffinity). Bit 1: the ball's world (ball, floor,
#: stand; the arm of wam7.xml has conaffinity 1). Bit 2: the string, which
#: touches only the cup (the cup's conaffinity has both bits).
_COLLIDE_CUP = (0, 3)       # hit by the ball and the string
_COLLIDE_ACTIVE = (1, 1)    # the ball, floor and stand
_COLLIDE_STRING = (2, 0)    # the string: the cup only
_NO_COLLISION = (0, 0)      # visual helpers, a string without contacts

#: Number of boxes (wall) and capsules (rim lip) approximating the cup's circle.
CUP_WALL_PIECES = 16
#: The cup's colour; translucent so that a ball inside it can be seen.
CUP_RGBA = (0.85, 0.25, 0.2, 0.45)


@dataclass(frozen=True)
class BallCupConfig:
    """Physical parameters of the Ball-in-a-Cup scene (SI units: m, kg, s).

    Attributes
    ----------
    string_length : float
        From the knot under the cup base to the ball's surface [m].
    n_segments : int
        Capsules in the string, including the welded first segment ``B0``.
    string_mass : float
        Whole string [kg], split equally over the segments.
    string_radius : float
        Capsule radius [m] (the string's contact radius with the cup).
    string_damping : float
        Viscous damping of every string hinge [N m s/rad].
    string_armature : float
        Armature of every string hinge [kg m²]; regularises the tiny segment
        inertia (≈1e-8 kg m²) that otherwise makes the chain diverge.
    string_contacts : bool
        The string collides with the cup (wall, rim, base, mount), so it can
        drape over the rim; it never collides with itself, the ball or the arm.
    ball_radius, ball_mass : float
        [m], [kg].
    cup_inner_radius, cup_depth : float
        Inner radius of the wall and depth from the inner floor to the top of
        the rim [m].
    cup_wall, cup_base : float
        Wall and base thickness [m]; the rim is a rounded lip of the wall's
        thickness.
    cup_mass : float
        Cup plus mount [kg].
    cup_offset : float
        Distance from the tool plate's centre to the cup axis along the tool
        z axis [m] (the cup is held beside the plate by a short mount).
    contact_timeconst : float
        ``solref`` time constant of the ball's contacts [s]: how soft they are.
    ball_dampratio : float
        ``solref`` damping ratio of the ball's contacts with the cup and the
        arm: below 1 the ball bounces (0.22: restitution ≈ 0.5, see the module
        docstring).
    physics_dt : float
        MuJoCo timestep [s] written into the model (``<option timestep>``);
        must divide the control period.
    """

    string_length: float = 0.40
    n_segments: int = 15
    string_mass: float = 2.0e-3
    string_radius: float = 0.0015
    string_damping: float = 1e-3
    string_armature: float = 1e-4
    string_contacts: bool = True
    ball_radius: float = 0.02
    ball_mass: float = 0.024
    cup_inner_radius: float = 0.0335
    cup_depth: float = 0.074
    cup_wall: float = 0.0045
    cup_base: float = 0.009
    cup_mass: float = 0.132
    cup_offset: float = 0.06
    contact_timeconst: float = 0.005
    ball_dampratio: float = 0.22
    physics_dt: float = 0.001

    def __post_init__(self) -> None:
        positive = ("string_length", "string_mass", "string_radius", "ball_radius", "ball_mass",
                    "cup_inner_radius", "cup_depth", "cup_wall", "cup_base", "cup_mass", "cup_offset",
                    "contact_timeconst", "ball_dampratio", "physics_dt")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"BallCupConfig.{name} must be a positive number, got {value!r}")
        if not isinstance(self.n_segments, int) or self.n_segments < 2:
            raise ValueError(f"BallCupConfig.n_segments must be an integer >= 2, got {self.n_segments!r}")
        if self.string_damping < 0 or self.string_armature < 0:
            raise ValueError("BallCupConfig string damping and armature must be >= 0")
        if self.ball_radius >= self.cup_inner_radius:
            raise ValueError(f"the ball (radius {self.ball_radius}) does not fit the cup "
                             f"(inner radius {self.cup_inner_radius})")
        if self.cup_depth <= self.cup_wall:
            raise ValueError(f"BallCupConfig.cup_depth ({self.cup_depth}) must exceed the rim's "
                             f"thickness cup_wall ({self.cup_wall})")

    @property
    def segment_length(self) -> float:
        """Length of one string segment [m]."""
        return self.string_length / self.n_segments

    @property
    def radial_play(self) -> float:
        """How far off the axis the ball's centre can pass through the opening [m]."""
        return self.cup_inner_radius - self.ball_radius

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> BallCupConfig:
        """The inverse of :meth:`to_dict`.

        Raises
        ------
        ValueError
            A field this version does not know (named), or a bad value.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown scene field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**values)

    def with_(self, **changes: Any) -> BallCupConfig:
        """A copy with some fields changed (e.g. a destabilised variant for tests)."""
        return replace(self, **changes)


@dataclass(frozen=True)
class CupFrame:
    """The cup's fixed pose relative to the tool plate (DH frame 7).

    The cup frame has its origin at the centre of the cup's inner floor and
    its z axis along the cup axis, pointing out of the opening. It is the same
    on every backend, so the reward can place the cup from joint angles alone
    (forward kinematics of the tool plate, then this fixed transform).

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        ``R_tc``: cup axes expressed in the tool frame.
    position : ndarray, shape (3,)
        ``p_tc``: cup-frame origin (inner floor centre) in the tool frame [m].
    depth : float
        Inner floor to rim plane along the cup axis [m].
    inner_radius : float
        [m].
    """

    rotation: np.ndarray
    position: np.ndarray
    depth: float
    inner_radius: float

    @property
    def axis(self) -> np.ndarray:
        """Cup axis in the tool frame, shape (3,)."""
        return self.rotation[:, 2]

    @property
    def rim(self) -> np.ndarray:
        """Rim centre in the tool frame [m], shape (3,)."""
        return self.position + self.depth * self.axis

    @property
    def bottom(self) -> np.ndarray:
        """Inner floor centre in the tool frame [m], shape (3,)."""
        return self.position.copy()


def tool_rotation_at_start() -> np.ndarray:
    """World rotation of the tool plate (DH frame 7) at :data:`wamctl.robot.START`, (3, 3)."""
    from wamctl.dynamics import ArmDynamics

    _, rotation = ArmDynamics().tool_pose(robot.START)
    return rotation


def cup_frame(config: BallCupConfig, start_tool_rotation: np.ndarray | None = None) -> CupFrame:
    """Where the cup sits on the tool plate.

    The cup axis is chosen vertical (world +z) at the start pose, with the cup's
    x axis the horizontal direction of the tool's z axis there (away from the
    wrist). Its axis passes ``cup_offset`` from the plate centre along the tool
    z axis, and the plate centre is at half the cup's inner depth.

    Parameters
    ----------
    config : BallCupConfig
    start_tool_rotation : ndarray, shape (3, 3), optional
        World rotation of the tool frame at the start pose (computed with
        Pinocchio when not given).
    """
    r_wt = tool_rotation_at_start() if start_tool_rotation is None else np.asarray(start_tool_rotation)
    up = np.array([0.0, 0.0, 1.0])
    forward = r_wt[:, 2] - up * (r_wt[:, 2] @ up)
    forward /= np.linalg.norm(forward)
    r_wc = np.column_stack([forward, np.cross(up, forward), up])
    r_tc = r_wt.T @ r_wc
    tool_z = np.array([0.0, 0.0, 1.0])
    position = config.cup_offset * tool_z - 0.5 * config.cup_depth * r_tc[:, 2]
    return CupFrame(rotation=r_tc, position=position, depth=config.cup_depth,
                    inner_radius=config.cup_inner_radius)


def _quat(rotation: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation).ravel())
    return quat


def _add_environment(spec: mujoco.MjSpec) -> None:
    """Floor, pedestal and lights, as in the simulator's default scene."""
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 720
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.25, 0.27, 0.30], rgb2=[0.32, 0.34, 0.37], width=512, height=512)
    material = spec.add_material(name="grid", reflectance=0.1)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    material.texrepeat = [8, 8]
    world = spec.worldbody
    world.add_light(name="key", pos=[1.5, -1.5, 3.0], dir=[-0.5, 0.5, -1.0],
                    diffuse=[0.7, 0.7, 0.7])
    world.add_geom(name="stand", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0, 0, -0.4],
                   size=[0.15, 0.15, 0.4], rgba=[0.35, 0.35, 0.38, 1],
                   contype=_COLLIDE_ACTIVE[0], conaffinity=_COLLIDE_ACTIVE[1])
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[0, 0, -0.8],
                   size=[3, 3, 0.05], material="grid",
                   contype=_COLLIDE_ACTIVE[0], conaffinity=_COLLIDE_ACTIVE[1])
    # A side view of the swing plane (x-z), a little from above: the arm, the string, the
    # ball flying over the cup and the (translucent) cup's inside are all in the frame.
    world.add_camera(name=VIDEO_CAMERA, pos=[0.55, -1.75, 1.05], xyaxes=[1, 0, 0, 0, 0.2, 1])
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.55, 0.6, 0.68], rgb2=[0.12, 0.13, 0.16], width=256, height=256)


def _add_cup(wrist: mujoco.MjsBody, config: BallCupConfig, frame: CupFrame,
             tool_in_wrist: np.ndarray) -> mujoco.MjsBody:
    """The cup body (origin at the inner floor centre, z along the axis).

    Wall: :data:`CUP_WALL_PIECES` boxes from the floor up to the rim lip, their
    inner faces on the inner radius. Rim: a ring of as many capsules of the
    wall's thickness, centred on the wall's mid-radius, their tops at
    ``cup_depth``: a rounded lip the ball rolls or bounces off. Base: a disc
    ``cup_base`` thick under the floor. Mount: a capsule from the tool plate to
    the outer wall.
    """
    cup = wrist.add_body(name=CUP_BODY, pos=tool_in_wrist + frame.position,
                         quat=_quat(frame.rotation))
    r_in, wall, depth = config.cup_inner_radius, config.cup_wall, config.cup_depth
    r_mid = r_in + 0.5 * wall
    lip = 0.5 * wall
    wall_top = depth - lip                       # the walls end at the lip's centre line
    colour = list(CUP_RGBA)
    contact = {"contype": _COLLIDE_CUP[0], "conaffinity": _COLLIDE_CUP[1]}
    pieces = CUP_WALL_PIECES
    half_width = (r_in + wall) * math.tan(math.pi / pieces) + 0.5 * wall
    for k in range(pieces):
        phi = 2.0 * math.pi * k / pieces
        radial = np.array([math.cos(phi), math.sin(phi), 0.0])
        cup.add_geom(name=f"cup_wall{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                     pos=r_mid * radial + [0, 0, 0.5 * wall_top],
                     quat=[math.cos(phi / 2), 0, 0, math.sin(phi / 2)],
                     size=[0.5 * wall, half_width, 0.5 * wall_top],
                     mass=0.5 * config.cup_mass / pieces, rgba=colour, **contact)
        a, b = phi - math.pi / pieces, phi + math.pi / pieces
        ends = [r_mid * math.cos(a), r_mid * math.sin(a), wall_top,
                r_mid * math.cos(b), r_mid * math.sin(b), wall_top]
        cup.add_geom(name=f"cup_rim{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=ends,
                     size=[lip, 0, 0], mass=0.1 * config.cup_mass / pieces, rgba=colour, **contact)
    cup.add_geom(name="cup_base", type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=[0, 0, -0.5 * config.cup_base],
                 size=[r_in + wall, 0.5 * config.cup_base, 0], mass=0.25 * config.cup_mass,
                 rgba=colour, **contact)
    # The mount: from the tool plate's centre to the cup's outer wall.
    plate = frame.rotation.T @ (-frame.position)  # plate centre in cup coordinates
    wall_point = plate.copy()
    wall_point[:2] *= (r_in + wall) / max(float(np.linalg.norm(plate[:2])), 1e-9)
    cup.add_geom(name="cup_mount", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                 fromto=np.concatenate([plate, wall_point]), size=[0.012, 0, 0],
                 mass=0.15 * config.cup_mass, rgba=[0.3, 0.3, 0.32, 1], **contact)
    cup.add_site(name=BOTTOM_SITE, pos=[0, 0, 0], size=[0.005, 0, 0])
    cup.add_site(name=RIM_SITE, pos=[0, 0, depth], size=[0.005, 0, 0], rgba=[0, 1, 0, 0.5])
    return cup


def _add_string_and_ball(cup: mujoco.MjsBody, config: BallCupConfig) -> None:
    """B0 welded under the base, B1..B(N-1) on hinge pairs, the ball past the end."""
    seg = config.segment_length
    seg_mass = config.string_mass / config.n_segments
    contype, conaffinity = _COLLIDE_STRING if config.string_contacts else _NO_COLLISION
    parent = cup
    pos = [0.0, 0.0, -config.cup_base]  # the knot: under the cup base, on the axis
    for i in range(config.n_segments):
        body = parent.add_body(name=f"B{i}", pos=pos)
        if i > 0:  # B0 is the knot, welded to the cup
            for axis_name, axis in (("x", [1, 0, 0]), ("y", [0, 1, 0])):
                body.add_joint(name=f"string{i}_{axis_name}", type=mujoco.mjtJoint.mjJNT_HINGE,
                               axis=axis, damping=config.string_damping,
                               armature=config.string_armature, limited=mujoco.mjtLimited.mjLIMITED_FALSE)
        body.add_geom(name=f"G{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[0, 0, 0, 0, 0, -seg], size=[config.string_radius, 0, 0],
                      mass=seg_mass, rgba=[0.9, 0.85, 0.7, 1], contype=contype, conaffinity=conaffinity)
        parent, pos = body, [0.0, 0.0, -seg]
    ball = parent.add_body(name=BALL_BODY, pos=[0.0, 0.0, -seg - config.ball_radius])
    # priority 1: the ball's soft, bouncy contact parameters apply to all its contacts
    ball.add_geom(name="ball_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                  size=[config.ball_radius, 0, 0], mass=config.ball_mass,
                  rgba=[0.75, 0.55, 0.3, 1], condim=3, priority=1,
                  solref=[config.contact_timeconst, config.ball_dampratio],
                  contype=_COLLIDE_ACTIVE[0], conaffinity=_COLLIDE_ACTIVE[1])


def build_spec(config: BallCupConfig | None = None) -> mujoco.MjSpec:
    """The Ball-in-a-Cup scene as an (uncompiled) :class:`mujoco.MjSpec`.

    Parameters
    ----------
    config : BallCupConfig, optional
        Physical parameters (defaults: :class:`BallCupConfig`).

    Returns
    -------
    mujoco.MjSpec
        Pass it to the sim backend (``scene=``) or call ``.compile()``. The arm
        part is :data:`wamctl.model.WAM7_XML` unchanged; the string's rest
        configuration (all hinges at zero) hangs straight down at the start pose.
    """
    config = config or BallCupConfig()
    spec = mujoco.MjSpec.from_file(str(WAM7_XML))
    spec.modelname = "wam7_ballcup"
    spec.option.timestep = config.physics_dt
    _add_environment(spec)
    wrist = spec.body(WRIST_BODY)
    tool = spec.site(TOOL_SITE)
    if wrist is None or tool is None:  # pragma: no cover - guards a regenerated wam7.xml
        raise RuntimeError(f"{WAM7_XML}: no body {WRIST_BODY!r} or site {TOOL_SITE!r}")
    if not np.allclose(tool.quat, [1, 0, 0, 0]):  # pragma: no cover
        raise RuntimeError("the tool site must be aligned with link7")
    frame = cup_frame(config)
    cup = _add_cup(wrist, config, frame, np.array(tool.pos, dtype=float))
    _add_string_and_ball(cup, config)
    return spec


def build_model(config: BallCupConfig | None = None) -> mujoco.MjModel:
    """:func:`build_spec` compiled."""
    return build_spec(config).compile()


def build_named(**fields: Any) -> mujoco.MjSpec:
    """The scene of ``create_backend("sim", scene={"name": "ballcup", **fields})``.

    ``fields`` are :class:`BallCupConfig` fields (JSON-able: what a run's
    ``config.json`` stores), so a backend in another process builds the same
    world from data alone.
    """
    return build_spec(BallCupConfig.from_dict(fields))


def scene_options(config: BallCupConfig | None = None) -> dict[str, Any]:
    """The JSON-able ``scene`` option of the sim backend for ``config``."""
    return {"name": "ballcup", **(config or BallCupConfig()).to_dict()}


__all__ = ["BALL_BODY", "BOTTOM_SITE", "CUP_BODY", "RIM_SITE", "BallCupConfig", "CupFrame", "build_named",
           "scene_options",
           "build_model", "build_spec", "cup_frame", "tool_rotation_at_start"]
