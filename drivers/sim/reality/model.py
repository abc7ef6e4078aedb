"""Applying a reality's physical errors to a scene, before it is compiled.

Everything here is relative to the scene as given (the nominal model, with
whatever masses, friction and string the scene builder chose), so a reality
composes with changes to the nominal model: a mass error of +5 % is 5 % of the
nominal link mass, a Coulomb delta is added to the nominal ``frictionloss``.

What is changed (MJCF names of :data:`wamctl.model.WAM7_XML` and the
Ball-in-a-Cup scene)
--------------------------------------------------------------------------
``links.mass_rel`` (bodies ``link1..link7``)
    ``m' = (1 + e) m`` and the inertia about the COM ``I' = (1 + e) I`` (the
    same shape, a different density). Then every inertial parameter of the link
    about its frame scales: ``pi' = (1 + e) pi`` in Pinocchio's ordering
    (m, m c, I_O), so its gravity and inertia torques scale exactly.
``links.com_offset_m``
    ``c' = c + delta`` in the body frame; the inertia about the COM is kept.
``friction.coulomb_delta_Nm`` (joints ``j1..j7``)
    ``frictionloss' = max(0, frictionloss + delta)``: MuJoCo's dry friction, a
    constraint solved implicitly, so it is stable at any step and holds a
    joint still below the level (static = kinetic friction). The speed-dependent
    breakaway part (``stiction_Nm``) is applied per control period by
    :class:`~wamctl.drivers.sim.reality.io.RealityIO` on top of this level.
``friction.viscous_rel``
    ``damping' = (1 + e) damping`` (MuJoCo's Euler integrator treats joint
    damping implicitly: stable).
``string.length_rel``
    The string is found as the chain of capsule bodies from the body ``ball``
    up to the first body that is not a capsule segment (the cup). Every
    segment's capsule, every segment body's offset from its parent and every
    joint position in the chain scale by ``1 + e``; the ball keeps its offset
    of one radius past the last segment. The segments' masses are unchanged.
``string.ball_mass_rel`` (body ``ball``)
    The ball's mass (explicit inertial, or its geoms' masses) and inertia scale.
    In a scene without a body ``ball`` (the arm alone) both string fields are
    left out, logged and recorded as such; a ball that does not hang from
    capsule segments is an error.

Not modelled: cable-drive compliance. A series-elastic joint (a rotor hinge
carrying the armature, coupled to the link hinge by a fixed tendon with
stiffness) can be built in MjSpec, but no published stiffness of the WAM's
cable transmissions was found to set it, so it is left out rather than made up.
"""
from __future__ import annotations

import importlib
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from wamctl.robot import JOINT_NAMES, N_JOINTS

from ..scene import SCENES, STAND_SCENE, SceneLike
from .profile import Reality

_log = logging.getLogger(__name__)

#: Body names of the arm's links in the MJCF (link i moves with joint j<i>).
LINK_BODIES: tuple[str, ...] = tuple(f"link{i}" for i in range(1, N_JOINTS + 1))
#: The ball: a body of this name in task scenes.
BALL_BODY = "ball"


class RealityModelError(ValueError):
    """A reality's physical error cannot be applied to this scene (named in the message)."""


def scene_spec(scene: SceneLike) -> mujoco.MjSpec:
    """A private, editable :class:`mujoco.MjSpec` of any scene the sim backend takes.

    ``None`` is the default stand scene, a name or ``{"name": ..., **options}``
    a registered scene (:data:`~wamctl.drivers.sim.scene.SCENES`) built by its
    builder, a path an MJCF file, a spec is copied
    (the caller's spec is never changed). A compiled ``MjModel`` cannot be
    edited before compilation.

    Raises
    ------
    RealityModelError
        ``scene`` is a compiled model.
    """
    if scene is None:
        return mujoco.MjSpec.from_file(str(STAND_SCENE))
    if isinstance(scene, Mapping) or (isinstance(scene, str) and scene in SCENES):
        return _named_spec(scene)
    if isinstance(scene, (str, Path)):
        path = Path(scene)
        if not path.is_file():
            raise FileNotFoundError(f"sim scene: no MJCF file {str(path)!r}")
        return mujoco.MjSpec.from_file(str(path))
    if isinstance(scene, mujoco.MjSpec):
        return scene.copy()
    if isinstance(scene, mujoco.MjModel):
        raise RealityModelError("a reality is applied to a scene before it is compiled: pass an MJCF "
                                "path or a mujoco.MjSpec, not a compiled MjModel")
    raise TypeError(f"sim scene must be None, an MJCF path or a mujoco.MjSpec, got {type(scene).__name__}")


def _named_spec(scene: str | Mapping[str, Any]) -> mujoco.MjSpec:
    """The spec of a registered scene, before it is compiled (as ``load_scene`` builds it)."""
    options = {"name": scene} if isinstance(scene, str) else dict(scene)
    name = options.pop("name", None)
    if not isinstance(name, str) or name not in SCENES:
        raise ValueError(f"sim scene: a scene given as a dict needs a 'name' out of "
                         f"{', '.join(sorted(SCENES))}; got {name!r}")
    target = SCENES[name]
    if isinstance(target, Path):
        if options:
            raise ValueError(f"sim scene {name!r} is an MJCF file and takes no options, got {sorted(options)}")
        return mujoco.MjSpec.from_file(str(target))
    module_name, _, function = target.partition(":")
    spec = getattr(importlib.import_module(module_name), function)(**options)
    if not isinstance(spec, mujoco.MjSpec):
        raise TypeError(f"sim scene {name!r}: its builder returned {type(spec).__name__}, not a mujoco.MjSpec")
    return spec


def apply_to_spec(spec: mujoco.MjSpec, reality: Reality) -> dict[str, Any]:
    """Change ``spec`` in place by the physical errors of ``reality``.

    Fields at their nominal value change nothing (not even by a rounding
    error), so the nominal reality compiles to the same model.

    Returns
    -------
    dict
        The effective values where they differ from the request (the Coulomb
        levels after clipping at zero, the string's segment count and new
        length), for the run's record.

    Raises
    ------
    RealityModelError
        The scene lacks what a non-nominal field needs (a link body, a joint,
        a ball on a string); the message names the field.
    """
    applied: dict[str, Any] = {}
    if not reality.is_nominal("links.mass_rel") or not reality.is_nominal("links.com_offset_m"):
        _apply_links(spec, np.asarray(reality["links.mass_rel"]), np.asarray(reality["links.com_offset_m"]))
    if not reality.is_nominal("friction.coulomb_delta_Nm"):
        applied["friction.coulomb_Nm"] = _apply_coulomb(spec, np.asarray(reality["friction.coulomb_delta_Nm"]))
    if not reality.is_nominal("friction.viscous_rel"):
        rel = np.asarray(reality["friction.viscous_rel"])
        for j, name in enumerate(JOINT_NAMES):
            joint = _joint(spec, name, "friction.viscous_rel")
            joint.damping = np.asarray(joint.damping, dtype=float) * (1.0 + rel[j])
    string_fields = [p for p in ("string.length_rel", "string.ball_mass_rel") if not reality.is_nominal(p)]
    if string_fields and spec.body(BALL_BODY) is None:
        # an arm-only scene (teach-in, moves): the toy's errors have nothing to act on
        _log.info("reality %r: %s not applied: the scene has no ball", reality.name, ", ".join(string_fields))
        applied["string"] = "no ball in the scene"
        return applied
    if not reality.is_nominal("string.length_rel"):
        applied["string"] = _apply_string_length(spec, float(reality["string.length_rel"]))
    if not reality.is_nominal("string.ball_mass_rel"):
        _scale_body_mass(_body(spec, BALL_BODY, "string.ball_mass_rel"), 1.0 + float(reality["string.ball_mass_rel"]))
    return applied


def _body(spec: mujoco.MjSpec, name: str, field: str) -> mujoco.MjsBody:
    body = spec.body(name)
    if body is None:
        raise RealityModelError(f"reality field {field!r}: the scene has no body {name!r}")
    return body


def _joint(spec: mujoco.MjSpec, name: str, field: str) -> mujoco.MjsJoint:
    joint = spec.joint(name)
    if joint is None:
        raise RealityModelError(f"reality field {field!r}: the scene has no joint {name!r}")
    return joint


def _apply_links(spec: mujoco.MjSpec, mass_rel: np.ndarray, com_offset: np.ndarray) -> None:
    for i, name in enumerate(LINK_BODIES):
        body = _body(spec, name, "links.mass_rel")
        if mass_rel[i] != 0.0:
            _scale_body_mass(body, 1.0 + float(mass_rel[i]))
        if np.any(com_offset[i] != 0.0):
            if not body.explicitinertial:
                raise RealityModelError(f"reality field 'links.com_offset_m': body {name!r} has no "
                                        f"explicit <inertial> to move")
            body.ipos = np.asarray(body.ipos, dtype=float) + com_offset[i]


def _scale_body_mass(body: mujoco.MjsBody, factor: float) -> None:
    """Mass and inertia times ``factor``: the explicit inertial, else every geom's."""
    if body.explicitinertial:
        body.mass = body.mass * factor
        full = np.asarray(body.fullinertia, dtype=float)
        if np.all(np.isfinite(full)) and np.any(full != 0.0):
            body.fullinertia = full * factor
        else:
            body.inertia = np.asarray(body.inertia, dtype=float) * factor
        return
    if not body.geoms:
        raise RealityModelError(f"body {body.name!r} has neither an inertial nor geoms to scale")
    for geom in body.geoms:
        if np.isfinite(geom.mass) and geom.mass > 0.0:
            geom.mass = geom.mass * factor
        else:
            geom.density = geom.density * factor


def _apply_coulomb(spec: mujoco.MjSpec, delta: np.ndarray) -> list[float]:
    levels = []
    for j, name in enumerate(JOINT_NAMES):
        joint = _joint(spec, name, "friction.coulomb_delta_Nm")
        joint.frictionloss = max(0.0, float(joint.frictionloss) + float(delta[j]))
        levels.append(float(joint.frictionloss))
    return levels


def _segment_length(body: mujoco.MjsBody) -> float | None:
    """Length of the body's capsule if it is a string segment (one capsule geom), else None."""
    capsules = [g for g in body.geoms if g.type == mujoco.mjtGeom.mjGEOM_CAPSULE]
    if len(capsules) != 1 or len(body.geoms) != 1:
        return None
    geom = capsules[0]
    fromto = np.asarray(geom.fromto, dtype=float)
    if np.all(np.isfinite(fromto)) and np.any(fromto != 0.0):
        return float(np.linalg.norm(fromto[3:] - fromto[:3]))
    return 2.0 * float(geom.size[1])


def string_segments(spec: mujoco.MjSpec) -> list[mujoco.MjsBody]:
    """The string's segment bodies, from the one at the cup to the one holding the ball.

    Raises
    ------
    RealityModelError
        No body ``ball``, or the ball does not hang from capsule segments.
    """
    ball = _body(spec, BALL_BODY, "string.length_rel")
    chain = []
    parent = ball.parent
    while parent is not None and parent.name != "world" and _segment_length(parent) is not None:
        chain.append(parent)
        parent = parent.parent
    if not chain:
        raise RealityModelError("reality field 'string.length_rel': the ball does not hang from a "
                                "chain of capsule segments in this scene")
    return chain[::-1]


def _apply_string_length(spec: mujoco.MjSpec, rel: float) -> dict[str, Any]:
    scale = 1.0 + rel
    chain = string_segments(spec)
    lengths = [_segment_length(b) or 0.0 for b in chain]
    for k, body in enumerate(chain):
        if k > 0:   # the first segment's knot stays where it is tied
            body.pos = np.asarray(body.pos, dtype=float) * scale
        for joint in body.joints:
            joint.pos = np.asarray(joint.pos, dtype=float) * scale
        geom = body.geoms[0]
        fromto = np.asarray(geom.fromto, dtype=float)
        if np.all(np.isfinite(fromto)) and np.any(fromto != 0.0):
            geom.fromto = fromto * scale
        else:
            geom.pos = np.asarray(geom.pos, dtype=float) * scale
            size = np.asarray(geom.size, dtype=float).copy()
            size[1] *= scale
            geom.size = size
    ball = _body(spec, BALL_BODY, "string.length_rel")
    offset = np.asarray(ball.pos, dtype=float)
    norm = float(np.linalg.norm(offset))
    if norm > 0.0:   # ball centre: the last segment's end (scaled) plus one ball radius
        ball.pos = offset + (scale - 1.0) * lengths[-1] * offset / norm
    return {"segments": len(chain), "length_m": scale * float(sum(lengths)),
            "nominal_length_m": float(sum(lengths))}


__all__ = ["BALL_BODY", "LINK_BODIES", "RealityModelError", "apply_to_spec", "scene_spec", "string_segments"]
