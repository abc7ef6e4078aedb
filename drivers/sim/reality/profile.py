"""Reality profiles: how a "real" WAM differs from the nominal model, as validated data.

A *reality* is a set of errors relative to whatever the nominal simulation is
(the MJCF arm of :data:`wamctl.model.WAM7_XML` inside a task scene): link masses
and centres of mass, joint friction, motor torque constants, the string and the
ball, and the sensors and actuators between the arm and the host (encoder
noise, the ball tracker, an actuation delay). It is applied by the simulator
that plays the "real" arm (the in-process sim backend, or the virtual WAM
behind a bus); the host side never reads it.

File format (JSON, ``"format": "wamctl.reality/1"``)
----------------------------------------------------
::

    {"format": "wamctl.reality/1", "name": "lab", "description": "...",
     "values": {"friction": {"coulomb_delta_Nm": [0.1, 0.1, ...]}, ...},
     "ranges": {"friction": {"coulomb_delta_Nm": [0.05, 0.15]}, ...},
     "sources": {"friction.coulomb_delta_Nm": "why this number"}}

``values`` holds one concrete reality; every field left out is *nominal* (no
error). ``ranges`` states, per field, the interval ``[low, high]`` from which
:func:`draw` picks a value uniformly (``--reality-seed K``); a pair applies to
every joint of a per-joint field, or a list of 7 pairs gives one per joint.
Fields without a range keep their ``values`` entry in a draw. ``sources``
documents where each number comes from. The unit is part of every field name
(``_m``, ``_s``, ``_Hz``, ``_Nm``, ``_rel`` = a fraction of the nominal value),
so a value in the wrong unit is an unknown name, and the error says which
unit the field takes. A resolved reality (a profile after a draw, as a run
records it) has the same format with ``seed`` set and without ``ranges``.

Fields (sections and names; shapes: 1 = scalar, 7 = one per joint or puck)
--------------------------------------------------------------------------
See :data:`FIELDS` (each entry's ``doc``); ``wamctl.drivers.sim.reality.profiles/lab.json``
is the shipped example with the published source of every magnitude.
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wamctl.errors import ConfigError
from wamctl.robot import N_JOINTS

#: Version tag of reality files.
REALITY_FORMAT = "wamctl.reality/1"
#: Where the shipped profiles live; ``--reality NAME`` looks here first.
PROFILES_DIR = Path(__file__).resolve().parent / "profiles"
#: Top-level keys of a reality file.
TOP_LEVEL_KEYS = ("format", "name", "description", "seed", "values", "ranges", "sources")


@dataclass(frozen=True)
class Field:
    """One entry of the schema.

    Attributes
    ----------
    section, name : str
        ``values[section][name]``; ``path`` is ``"section.name"``.
    unit : str
        Human-readable unit (also encoded in ``name``).
    shape : tuple of int
        ``()`` scalar, ``(7,)`` per joint/puck, ``(7, 3)`` per link and axis.
    kind : {"float", "int", "bool"}
    low, high : float
        Allowed interval (inclusive) of every element; physically sensible
        bounds, not a statement about real arms.
    nominal : float, bool or None
        The value that means "no error" (broadcast over ``shape``).
    optional : bool
        ``null`` is allowed (scalar fields only) and means the nominal behaviour.
    drawable : bool
        Whether a range may be given.
    doc : str
    """

    section: str
    name: str
    unit: str
    shape: tuple[int, ...]
    kind: str
    low: float
    high: float
    nominal: float | bool | None
    doc: str
    optional: bool = False
    drawable: bool = True

    @property
    def path(self) -> str:
        return f"{self.section}.{self.name}"


J = (N_JOINTS,)
#: The schema, in the order a draw consumes random numbers (never reorder: a
#: seed's reality would change; append new fields at the end).
FIELDS: tuple[Field, ...] = (
    Field("links", "mass_rel", "fraction", J, "float", -0.5, 1.0, 0.0,
          "relative error of each link's mass (links 1..7); the inertia about the COM scales "
          "with it (same shape, different density): m' = (1 + e) m, I' = (1 + e) I"),
    Field("links", "com_offset_m", "m", (N_JOINTS, 3), "float", -0.05, 0.05, 0.0,
          "offset of each link's centre of mass in its body frame [m]; the inertia about the "
          "COM is kept"),
    Field("friction", "coulomb_delta_Nm", "N m", J, "float", -5.0, 5.0, 0.0,
          "added to each joint's nominal Coulomb friction (MuJoCo frictionloss) [N m]; the sum "
          "is clipped at 0"),
    Field("friction", "stiction_Nm", "N m", J, "float", 0.0, 5.0, 0.0,
          "breakaway friction above the Coulomb level [N m]: the friction level falls from "
          "Coulomb + stiction at rest to Coulomb with speed (Stribeck curve, see "
          "stribeck_velocity_rad_s)"),
    Field("friction", "stribeck_velocity_rad_s", "rad/s", J, "float", 1e-4, 10.0, 0.05,
          "speed at which the stiction has decayed to 1/e [rad/s]"),
    Field("friction", "viscous_rel", "fraction", J, "float", -1.0, 3.0, 0.0,
          "relative error of each joint's viscous damping: d' = (1 + e) d"),
    Field("motors", "torque_constant_rel", "fraction", J, "float", -0.5, 0.5, 0.0,
          "relative error of each puck's motor torque constant (pucks 1..7, motor side, through "
          "the cable differentials of J2/J3 and J5/J6): tau_m' = (1 + e) tau_m"),
    Field("string", "length_rel", "fraction", (), "float", -0.5, 0.5, 0.0,
          "relative error of the string length (every segment scales)"),
    Field("string", "ball_mass_rel", "fraction", (), "float", -0.8, 2.0, 0.0,
          "relative error of the ball's mass"),
    Field("encoders", "noise_std_counts", "counts", (), "float", 0.0, 100.0, 0.0,
          "standard deviation of white noise on every motor encoder reading [counts], added "
          "before the reading is floored to whole counts"),
    Field("tracker", "noise_std_m", "m", (), "float", 0.0, 0.1, 0.0,
          "standard deviation of white noise on each coordinate of the tracked ball [m]"),
    Field("tracker", "rate_Hz", "Hz", (), "float", 1.0, 10000.0, None,
          "rate of the ball tracker [Hz] (null: a fresh sample every control tick)", optional=True),
    Field("tracker", "latency_s", "s", (), "float", 0.0, 0.5, 0.0,
          "age of a ball sample when the host receives it [s]"),
    Field("actuation", "delay_ticks", "ticks", (), "int", 0, 10, 0,
          "control periods between a torque command and its effect on the arm"),
    Field("encoders", "quantize", "", (), "bool", 0, 1, False,
          "report whole encoder counts (floor of the motor angle), as the pucks do",
          drawable=False),
    Field("encoders", "counts_per_rev", "counts", (), "int", 256, 1 << 22, 4096,
          "encoder counts per motor revolution (CTS); used when quantize or noise is on",
          drawable=False),
)
FIELD_BY_PATH: dict[str, Field] = {f.path: f for f in FIELDS}
SECTIONS: tuple[str, ...] = tuple(dict.fromkeys(f.section for f in FIELDS))

#: Unit suffixes of field names, to tell "wrong unit" from "unknown field".
_UNIT_SUFFIXES = ("_rel", "_m", "_mm", "_cm", "_s", "_ms", "_us", "_Hz", "_kHz", "_Nm", "_Nmm",
                  "_rad_s", "_deg_s", "_counts", "_ticks", "_kg", "_g")


def _stem(name: str) -> str:
    for suffix in sorted(_UNIT_SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


Value = Any  # a float, int, bool, None or ndarray, as the field's kind and shape say


@dataclass(frozen=True, eq=False)
class Reality:
    """A validated reality: one value per schema field, plus where it came from.

    Attributes
    ----------
    name : str
        Profile name (``"lab"``, a file stem, ...).
    values : dict
        ``path -> value`` for every field in :data:`FIELDS` (nominal where the
        source said nothing): floats, ints, bools, ``None`` or read-only arrays.
    ranges : dict
        ``path -> (low, high)`` arrays of the field's shape, for :func:`draw`.
    seed : int or None
        The draw this reality came from (``None``: the profile's own values).
    description : str
    sources : dict
        ``path -> text``: the documentation of the numbers.
    origin : str
        The file (or built-in name) it was read from, for messages.
    """

    name: str
    values: Mapping[str, Value]
    ranges: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    seed: int | None = None
    description: str = ""
    sources: Mapping[str, str] = field(default_factory=dict)
    origin: str = "<memory>"

    def __getitem__(self, path: str) -> Value:
        return self.values[path]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Reality):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def is_nominal(self, path: str) -> bool:
        """True when field ``path`` has its no-error value."""
        spec = FIELD_BY_PATH[path]
        value = self.values[path]
        if spec.optional and value is None:
            return True
        if value is None:
            return False
        return bool(np.all(np.asarray(value) == spec.nominal))

    @property
    def nominal(self) -> bool:
        """True when every field has its no-error value."""
        return all(self.is_nominal(f.path) for f in FIELDS)

    @property
    def noise_seed(self) -> int:
        """Seed of the sensor-noise streams (the draw's seed, or 0)."""
        return 0 if self.seed is None else int(self.seed)

    # -- (de)serialisation -------------------------------------------------------------
    def to_dict(self, *, record: bool = False) -> dict[str, Any]:
        """The JSON form (``from_dict(to_dict())`` gives an equal reality).

        ``record=True`` leaves out the ranges and sources: what a run records
        (name, description, seed and every value) and rebuilds the reality from.
        """
        values: dict[str, dict[str, Any]] = {s: {} for s in SECTIONS}
        for spec in FIELDS:
            values[spec.section][spec.name] = _to_json(self.values[spec.path])
        out: dict[str, Any] = {"format": REALITY_FORMAT, "name": self.name}
        if self.description:
            out["description"] = self.description
        out["seed"] = self.seed
        out["values"] = values
        if not record and self.ranges:
            ranges: dict[str, dict[str, Any]] = {}
            for path, (low, high) in self.ranges.items():
                section, name = path.split(".")
                pairs = np.stack([low, high], axis=-1)
                if pairs.ndim > 1 and np.all(pairs == pairs.reshape(-1, 2)[0]):
                    pairs = pairs.reshape(-1, 2)[0]     # one pair for all joints
                elif pairs.ndim == 3:
                    pairs = pairs[:, 0, :]               # per joint, same for the 3 axes
                ranges.setdefault(section, {})[name] = _to_json(pairs)
            out["ranges"] = ranges
        if not record and self.sources:
            out["sources"] = dict(self.sources)
        return out

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>", *, default_name: str = "reality") -> Reality:
        """Validate ``data`` (the parsed JSON). Raises :class:`ConfigError` naming
        ``source``, the field and the value."""
        return _parse(data, source, default_name)

    def with_values(self, values: Mapping[str, Value], seed: int | None) -> Reality:
        merged = dict(self.values)
        merged.update(values)
        return Reality(self.name, _freeze(merged), self.ranges, seed, self.description, self.sources,
                       self.origin)

    def summary(self) -> dict[str, Any]:
        """Name, seed and the non-nominal values (JSON-ready), for logs and ``describe()``."""
        return {"name": self.name, "seed": self.seed,
                "values": {f.path: _to_json(self.values[f.path]) for f in FIELDS
                           if not self.is_nominal(f.path)}}


# -- loading --------------------------------------------------------------------------------
def builtin_profiles() -> list[str]:
    """Names accepted by ``--reality NAME`` (the files in :data:`PROFILES_DIR`)."""
    return sorted(p.stem for p in PROFILES_DIR.glob("*.json"))


def load_reality(spec: str | Path, option: str = "--reality") -> Reality:
    """A shipped profile by name (``"lab"``, ``"nominal"``) or a JSON file.

    Raises
    ------
    ConfigError
        No such profile or file, invalid JSON, or an invalid field (the message
        names the file, the field and the value).
    """
    text = str(spec)
    path = Path(text)
    if not text.endswith(".json") and (PROFILES_DIR / f"{text}.json").is_file() and not path.exists():
        path = PROFILES_DIR / f"{text}.json"
    elif not path.is_file():
        raise ConfigError(f"not a reality profile name ({', '.join(builtin_profiles())}) or a JSON "
                          f"file", source=option, value=text)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(f"not valid JSON: {err.msg} at line {err.lineno} column {err.colno}",
                          source=str(path)) from None
    except OSError as err:
        raise ConfigError(f"cannot be read: {err.strerror}", source=str(path)) from None
    return _parse(data, str(path), path.stem)


def resolve_reality(spec: str | Path | Mapping[str, Any] | Reality | None,
                    seed: int | None = None, source: str = "reality") -> Reality | None:
    """What a backend's ``reality=`` option may be, as a :class:`Reality` (or None).

    A name or path is loaded (:func:`load_reality`), a mapping is validated (a
    run's ``config.json`` records the resolved reality this way), and with
    ``seed`` a reality is drawn from the profile's ranges (:func:`draw`).
    """
    if spec is None:
        if seed is not None:
            raise ConfigError("a reality seed needs a reality profile", field="--reality-seed", value=seed)
        return None
    if isinstance(spec, Reality):
        reality = spec
    elif isinstance(spec, Mapping):
        reality = _parse(spec, source, "reality")
    else:
        reality = load_reality(spec, option=source if source.startswith("--") else "--reality")
    return draw(reality, seed) if seed is not None else reality


# -- drawing --------------------------------------------------------------------------------
def draw(profile: Reality, seed: int) -> Reality:
    """A random reality: every field with a range drawn uniformly from it.

    Deterministic for a given profile and seed (numpy's PCG64 from
    ``seed``, fields consumed in :data:`FIELDS` order, one number per element
    even for fields without a range, so adding a range to one field does not
    change what the others draw). Integer fields are drawn uniformly among the
    integers of the range.

    Raises
    ------
    ConfigError
        A negative seed or a profile without ranges.
    """
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        raise ConfigError("must be an integer >= 0", field="--reality-seed", value=seed)
    if not profile.ranges:
        raise ConfigError(f"profile {profile.name!r} states no ranges to draw from; give its values "
                          f"without --reality-seed", source=profile.origin, field="ranges")
    rng = np.random.default_rng(int(seed))
    drawn: dict[str, Value] = {}
    for spec in FIELDS:
        if not spec.drawable:
            continue
        u = rng.random(spec.shape or None)
        if spec.path not in profile.ranges:
            continue
        low, high = profile.ranges[spec.path]
        if spec.kind == "int":
            value = np.floor(low + u * (high - low + 1)).astype(int)
            value = np.minimum(value, high.astype(int))
        else:
            value = low + u * (high - low)
        drawn[spec.path] = value
    return profile.with_values(drawn, int(seed))


# -- validation -----------------------------------------------------------------------------
def _parse(data: Any, source: str, default_name: str) -> Reality:
    if not isinstance(data, Mapping):
        raise ConfigError(f"a reality must be a JSON object, got {type(data).__name__}", source=source)
    for key in data:
        if key not in TOP_LEVEL_KEYS:
            raise ConfigError(f"unknown field; known: {', '.join(TOP_LEVEL_KEYS)}", source=source,
                              field=str(key))
    if data.get("format", REALITY_FORMAT) != REALITY_FORMAT:
        raise ConfigError(f"unsupported format (expected {REALITY_FORMAT!r})", source=source,
                          field="format", value=data.get("format"))
    name = data.get("name", default_name)
    if not (isinstance(name, str) and name):
        raise ConfigError("must be a non-empty string", source=source, field="name", value=name)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError("must be a string", source=source, field="description", value=description)
    seed = data.get("seed")
    if seed is not None and not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise ConfigError("must be null or an integer >= 0", source=source, field="seed", value=seed)
    values = {f.path: _nominal_value(f) for f in FIELDS}
    for spec, raw in _leaves(data.get("values", {}), "values", source):
        values[spec.path] = _check_value(spec, raw, source, f"values.{spec.path}")
    ranges: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for spec, raw in _leaves(data.get("ranges", {}), "ranges", source):
        ranges[spec.path] = _check_range(spec, raw, source, f"ranges.{spec.path}")
    sources = data.get("sources", {})
    if not isinstance(sources, Mapping):
        raise ConfigError("must be an object of field path -> text", source=source, field="sources")
    for path, text in sources.items():
        if path not in FIELD_BY_PATH:
            raise ConfigError(_unknown_message(path), source=source, field=f"sources.{path}")
        if not isinstance(text, str):
            raise ConfigError("must be a string", source=source, field=f"sources.{path}", value=text)
    return Reality(name, _freeze(values), ranges, seed, description, dict(sources), source)


def _leaves(block: Any, where: str, source: str) -> Iterable[tuple[Field, Any]]:
    if not isinstance(block, Mapping):
        raise ConfigError(f"must be an object with sections {', '.join(SECTIONS)}", source=source,
                          field=where, value=block)
    for section, entries in block.items():
        if section not in SECTIONS:
            raise ConfigError(f"unknown section; known: {', '.join(SECTIONS)}", source=source,
                              field=f"{where}.{section}")
        if not isinstance(entries, Mapping):
            raise ConfigError("must be an object of field -> value", source=source,
                              field=f"{where}.{section}", value=entries)
        for name, raw in entries.items():
            path = f"{section}.{name}"
            if path not in FIELD_BY_PATH:
                raise ConfigError(_unknown_message(path), source=source, field=f"{where}.{path}",
                                  value=raw)
            yield FIELD_BY_PATH[path], raw


def _unknown_message(path: str) -> str:
    section, _, name = path.partition(".")
    known = [f for f in FIELDS if f.section == section]
    same_stem = [f for f in known if _stem(f.name) == _stem(name)]
    if same_stem:
        f = same_stem[0]
        return (f"wrong unit: this quantity is given in {f.unit or 'no unit'} as "
                f"{f.path!r}")
    names = ", ".join(f.name for f in known) if known else ", ".join(SECTIONS)
    return f"unknown field; known here: {names}"


def _describe_bounds(spec: Field) -> str:
    unit = f" {spec.unit}" if spec.unit and spec.unit != "fraction" else ""
    return f"[{spec.low:g}, {spec.high:g}]{unit}"


def _as_array(spec: Field, raw: Any, source: str, where: str) -> np.ndarray:
    try:
        array = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"must be a number or a list of numbers (shape {spec.shape or 'scalar'})",
                          source=source, field=where, value=raw) from None
    if array.dtype == object or _has_bool(raw):
        raise ConfigError("must be numbers, not true/false", source=source, field=where, value=raw)
    if spec.shape and array.shape == ():
        array = np.full(spec.shape, float(array))      # one value for every joint
    if array.shape != spec.shape:
        raise ConfigError(f"must have shape {list(spec.shape) or 'scalar'} (one value, or one per "
                          f"joint), got {list(array.shape)}", source=source, field=where, value=raw)
    return array


def _has_bool(raw: Any) -> bool:
    if isinstance(raw, bool):
        return True
    if isinstance(raw, (list, tuple)):
        return any(_has_bool(r) for r in raw)
    return False


def _check_value(spec: Field, raw: Any, source: str, where: str) -> Value:
    if raw is None:
        if spec.optional:
            return None
        raise ConfigError(f"must not be null (nominal: {spec.nominal!r})", source=source, field=where)
    if spec.kind == "bool":
        if not isinstance(raw, bool):
            raise ConfigError("must be true or false", source=source, field=where, value=raw)
        return raw
    array = _as_array(spec, raw, source, where)
    bad = ~np.isfinite(array) | (array < spec.low) | (array > spec.high)
    if spec.kind == "int":
        bad |= array != np.round(array)
    if bad.any():
        index = np.unravel_index(int(np.flatnonzero(bad)[0]), array.shape) if array.shape else ()
        at = "".join(f"[{i}]" for i in index)
        what = "an integer" if spec.kind == "int" else "a number"
        raise ConfigError(f"must be {what} in {_describe_bounds(spec)}", source=source,
                          field=where + at, value=float(array[index]) if array.shape else raw)
    if spec.kind == "int":
        return int(array) if not spec.shape else array.astype(int)
    return float(array) if not spec.shape else array


def _check_range(spec: Field, raw: Any, source: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    if not spec.drawable:
        raise ConfigError("this field is a property of the hardware and is not drawn; give it under "
                          "'values'", source=source, field=where, value=raw)
    try:
        pairs = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        pairs = np.asarray([])
    per_joint = spec.shape[:1]
    if pairs.shape == (2,):
        pairs = np.broadcast_to(pairs, (*spec.shape, 2))
    elif spec.shape and pairs.shape == (*per_joint, 2):
        pairs = np.broadcast_to(pairs.reshape(*per_joint, *([1] * (len(spec.shape) - 1)), 2),
                                (*spec.shape, 2))
    else:
        shape = "[low, high]" + (f" or {spec.shape[0]} such pairs" if spec.shape else "")
        raise ConfigError(f"must be {shape}", source=source, field=where, value=raw)
    low, high = np.array(pairs[..., 0]), np.array(pairs[..., 1])
    for bound, label in ((low, "low"), (high, "high")):
        bad = ~np.isfinite(bound) | (bound < spec.low) | (bound > spec.high)
        if spec.kind == "int":
            bad |= bound != np.round(bound)
        if bad.any():
            raise ConfigError(f"{label} end must be in {_describe_bounds(spec)}", source=source,
                              field=where, value=raw)
    if np.any(low > high):
        raise ConfigError("low end above high end", source=source, field=where, value=raw)
    low.setflags(write=False)
    high.setflags(write=False)
    return low, high


def _nominal_value(spec: Field) -> Value:
    if spec.optional and spec.nominal is None:
        return None
    if spec.kind == "bool":
        return bool(spec.nominal)
    if not spec.shape:
        return int(spec.nominal) if spec.kind == "int" else float(spec.nominal)  # type: ignore[arg-type]
    dtype = int if spec.kind == "int" else float
    return np.full(spec.shape, spec.nominal, dtype=dtype)


def _freeze(values: Mapping[str, Value]) -> dict[str, Value]:
    out: dict[str, Value] = {}
    for path, value in values.items():
        spec = FIELD_BY_PATH[path]
        if isinstance(value, (np.ndarray, np.generic)):
            if not spec.shape:   # a drawn scalar
                value = int(value) if spec.kind == "int" else float(value)
            else:
                value = np.array(value, dtype=int if spec.kind == "int" else float)
                value.setflags(write=False)
        out[path] = value
    return out


def _to_json(value: Value) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and not math.isfinite(value):  # pragma: no cover - validated away
        raise ValueError(value)
    return value


__all__ = ["FIELDS", "FIELD_BY_PATH", "PROFILES_DIR", "REALITY_FORMAT", "SECTIONS", "Field", "Reality",
           "builtin_profiles", "draw", "load_reality", "resolve_reality"]
