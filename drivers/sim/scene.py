"""Loading a simulation scene and choosing the physics step.

A *scene* is an MJCF world that contains the WAM (joints ``j1..j7``, motors
``j1_motor..j7_motor``, from ``wamctl/model/wam7.xml``) plus whatever a task
needs: a floor, a stand, a cup on ``link7``, a ball on a string.

Scenes can be named, so a backend can be described by JSON-able data alone
(another process builds the same world from it): ``scene="stand"``, or a dict
``{"name": "ballcup", <field>: <value>, ...}`` whose other entries are the
scene builder's options. Names map to builders imported on first use
(:data:`SCENES`), as backends are found by name.
"""
from __future__ import annotations

import copy
import importlib
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Union

import mujoco

#: The default scene: the arm on a pedestal above a floor.
STAND_SCENE: Path = Path(__file__).resolve().parent / "scenes" / "stand.xml"

#: Largest physics step chosen automatically [s]; the arm with its armature is
#: stable at 2 ms, a string of light segments needs 1 ms: at 2 ms MuJoCo flagged
#: the chain unstable (``mjWARN_BADQACC``) in swing tests of the kind
#: ``tests/test_ballcup_scene.py`` runs (tiny-inertia chains are touchy: the rope
#: models of MuJoCo issues #263 and #1212 put damping and armature on every joint).
MAX_AUTO_PHYSICS_DT = 1e-3

#: Relative tolerance for "the physics step divides the control period".
_DIVIDES_RTOL = 1e-9

#: Named scenes: name -> an MJCF file, or ``"module:function"`` returning a
#: :class:`mujoco.MjSpec` from keyword options (imported on first use).
SCENES: dict[str, Path | str] = {
    "stand": STAND_SCENE,
    "ballcup": "wamctl.tasks.ballcup.scene:build_named",
}

SceneLike = Union[None, str, Path, Mapping[str, Any], "mujoco.MjSpec", "mujoco.MjModel"]


def load_scene(scene: SceneLike) -> tuple[mujoco.MjModel, str]:
    """Compile a scene into a private :class:`mujoco.MjModel`.

    Parameters
    ----------
    scene : None, str, Path, dict, mujoco.MjSpec or mujoco.MjModel
        ``None`` is the default stand scene; a name in :data:`SCENES` or a dict
        ``{"name": ..., **options}`` is built by its registered builder; another
        string or a path names an MJCF file; a spec is compiled; a compiled
        model is copied (the backend changes its ``opt.timestep``, which must
        not leak into the caller's model).

    Returns
    -------
    model : mujoco.MjModel
    name : str
        A short name for ``describe()`` (the file stem or the model's name).
    """
    if scene is None:
        return mujoco.MjModel.from_xml_path(str(STAND_SCENE)), STAND_SCENE.stem
    if isinstance(scene, Mapping):
        options = dict(scene)
        name = options.pop("name", None)
        if not isinstance(name, str) or name not in SCENES:
            raise ValueError(f"sim scene: a scene given as a dict needs a 'name' out of "
                             f"{', '.join(sorted(SCENES))}; got {name!r}")
        return _named(name, options)
    if isinstance(scene, str) and scene in SCENES:
        return _named(scene, {})
    if isinstance(scene, (str, Path)):
        path = Path(scene)
        if not path.is_file():
            raise FileNotFoundError(f"sim scene: no MJCF file {str(path)!r}")
        return mujoco.MjModel.from_xml_path(str(path)), path.stem
    if isinstance(scene, mujoco.MjSpec):
        return scene.compile(), scene.modelname or "spec"
    if isinstance(scene, mujoco.MjModel):
        model = copy.deepcopy(scene)
        return model, _model_name(model)
    raise TypeError(f"sim scene must be None, an MJCF path, a mujoco.MjSpec or a mujoco.MjModel, "
                    f"got {type(scene).__name__}")


def _named(name: str, options: dict[str, Any]) -> tuple[mujoco.MjModel, str]:
    """Build the registered scene ``name`` with keyword ``options``."""
    target = SCENES[name]
    if isinstance(target, Path):
        if options:
            raise ValueError(f"sim scene {name!r} is an MJCF file and takes no options, got {sorted(options)}")
        return mujoco.MjModel.from_xml_path(str(target)), name
    module_name, _, function = target.partition(":")
    builder = getattr(importlib.import_module(module_name), function)
    spec = builder(**options)
    return spec.compile(), name


def _model_name(model: mujoco.MjModel) -> str:
    # the names buffer starts with the model's name, NUL-terminated
    return bytes(model.names).split(b"\0", 1)[0].decode() or "model"


def substeps(period: float, physics_dt: float) -> int | None:
    """``n`` with ``n * physics_dt == period`` (to 1e-9 relative), else ``None``."""
    if physics_dt <= 0.0:
        return None
    n = round(period / physics_dt)
    if n < 1 or abs(n * physics_dt - period) > _DIVIDES_RTOL * period:
        return None
    return n


def choose_physics_dt(period: float, scene_timestep: float,
                      physics_dt: float | None = None) -> tuple[float, int]:
    """Physics step [s] and number of substeps per control period.

    Rules: an explicit ``physics_dt`` must divide ``period``; without one, the
    scene's ``<option timestep>`` is used if it divides ``period``, else the
    largest ``period / n`` that is at most :data:`MAX_AUTO_PHYSICS_DT`.

    Raises
    ------
    ValueError
        ``physics_dt`` is not positive, exceeds ``period`` or does not divide it
        (the message names both values).
    """
    if physics_dt is not None:
        if not (physics_dt > 0.0 and math.isfinite(physics_dt)):
            raise ValueError(f"sim: physics_dt must be a positive number of seconds, got {physics_dt!r}")
        if physics_dt > period * (1.0 + _DIVIDES_RTOL):
            raise ValueError(f"sim: physics_dt={physics_dt!r} s is longer than the control "
                             f"period={period!r} s; it must divide the period")
        n = substeps(period, physics_dt)
        if n is None:
            raise ValueError(f"sim: physics_dt={physics_dt!r} s does not divide the control "
                             f"period={period!r} s (period/physics_dt = {period / physics_dt:.6g}, "
                             f"not an integer)")
        return period / n, n
    n = substeps(period, scene_timestep)
    if n is not None:
        return period / n, n
    n = math.ceil(period / MAX_AUTO_PHYSICS_DT * (1.0 - _DIVIDES_RTOL))
    return period / n, n
