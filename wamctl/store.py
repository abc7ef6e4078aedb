"""Run directories (every rollout on disk before the learner sees it) and demonstration files.

A learning run is a directory::

    RUN/
      config.json          what was run (task, learner, seed, hyper-parameters, policy)
      rollouts/00000.npz   rollout 0: the noise-free initial policy (the imitation)
      rollouts/00001.npz   one record per rollout, written once, never changed
      ...
      evaluations.json     the learner's mean evaluated every k rollouts (rewritten each time)
      summary.json         returns, successes, first and consistent success (rewritten each rollout)
      learner.npz          the learner's mean after the last update (for replay/inspection)
      blind/               the blind baseline: a run directory of σ-perturbations of θ0
      returns.png          the learning plot, written at the end

Every file is written atomically (:func:`atomic_write_bytes`: a temporary file
in the same directory, flushed and ``fsync``-ed, then ``os.replace``-d over the
target and the directory ``fsync``-ed), so after a crash or ``kill -9`` each
file is either its previous version or the new one, never a torn mix. A record
is complete the moment its name appears.

Records are ``.npz`` archives of plain arrays (no pickles) plus one entry
``meta``: a JSON document (a 0-d unicode array) with the scalar facts. They
are the run's ground truth: a resumed run rebuilds its learner by replaying
them (see :mod:`wamctl.episodes`), so nothing else needs to survive a crash.
"""
from __future__ import annotations

import io
import json
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import RunDirectoryError

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
EVALUATIONS_FILE = "evaluations.json"
LEARNER_FILE = "learner.npz"
ROLLOUT_DIR = "rollouts"
#: Record file names: five digits, from 0 (``00000.npz``: rollout 0).
RECORD_DIGITS = 5
_RECORD_RE = re.compile(rf"^(\d{{{RECORD_DIGITS}}})\.npz$")
_META_KEY = "meta"
#: Prefix of temporary files; leftovers of a crash are removed on open.
_TMP_PREFIX = ".tmp-"


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _file_mode()


# -- atomic files ---------------------------------------------------------------------
def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old or the new file, never half.

    Temp file in the same directory → write → flush → ``fsync`` → ``os.replace``
    → ``fsync`` of the directory (so the rename itself survives a power cut).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX, suffix=path.suffix, dir=path.parent)
    try:
        os.fchmod(fd, _FILE_MODE)  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(err, OSError) and err.filename is None:   # e.g. ENOSPC from fsync
            raise OSError(err.errno, err.strerror, str(path)) from err   # say which file
        raise
    _fsync_dir(path.parent)
    return path


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays as Python numbers/lists and every
    non-finite float as ``None`` (JSON has no NaN or infinity; a fault's
    "value" of an instability is NaN)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def atomic_write_json(path: str | os.PathLike[str], document: Any) -> Path:
    """:func:`atomic_write_bytes` of ``document`` as indented, strict JSON (see :func:`jsonable`)."""
    text = json.dumps(jsonable(document), indent=2, sort_keys=False, allow_nan=False, default=_json_default)
    return atomic_write_bytes(path, (text + "\n").encode())


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def npz_bytes(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None) -> bytes:
    """An uncompressed ``.npz`` archive of ``arrays`` (+ JSON ``meta``) as bytes."""
    if _META_KEY in arrays:
        raise ValueError(f"array name {_META_KEY!r} is reserved for the metadata")
    buffer = io.BytesIO()
    payload = {name: np.asarray(value) for name, value in arrays.items()}
    for name, value in payload.items():
        if value.dtype == object:
            raise ValueError(f"array {name!r} has dtype object; records hold plain arrays only")
    payload[_META_KEY] = np.array(json.dumps(jsonable(dict(meta or {})), allow_nan=False,
                                             default=_json_default))
    np.savez(buffer, **payload)  # type: ignore[arg-type]  # numpy's stub mistakes the names for flags
    return buffer.getvalue()


def read_npz(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Arrays and metadata of an archive written by :func:`npz_bytes`.

    Raises
    ------
    RunDirectoryError
        The file is missing, truncated or not such an archive (the message names it).
    """
    path = Path(path)
    if path.is_file() and not zipfile.is_zipfile(path):
        raise RunDirectoryError(f"{path}: not a NumPy .npz archive (wrong file?)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files if name != _META_KEY}
            meta = json.loads(str(archive[_META_KEY])) if _META_KEY in archive.files else {}
    except FileNotFoundError:
        raise RunDirectoryError(f"{path}: no such file") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        raise RunDirectoryError(f"{path}: damaged record ({type(err).__name__}: {err})") from None
    return arrays, meta


# -- records ----------------------------------------------------------------------------
@dataclass
class RolloutRecord:
    """One rollout as stored.

    Attributes
    ----------
    index : int
        1-based rollout number.
    arrays : dict of str to ndarray
        ``params`` (n_params,), ``rewards`` (T,) and whatever the task logged
        (``t``, ``q``, ``dq``, ``tau``, ``ball``, ...).
    meta : dict
        JSON facts: ``return``, ``success``, ``fault``, timing statistics, ...
    """

    index: int
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def params(self) -> np.ndarray:
        return self.arrays["params"]

    @property
    def rewards(self) -> np.ndarray:
        return self.arrays["rewards"]


class RunStore:
    """A run directory (see the module docstring). Use :meth:`create` or :meth:`open`.

    Parameters
    ----------
    path : path-like
        The run directory.
    config : dict
        The run's configuration (``config.json``).
    """

    def __init__(self, path: str | os.PathLike[str], config: dict[str, Any]) -> None:
        self.path = Path(path)
        self.config = config

    # -- opening ------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | os.PathLike[str], config: Mapping[str, Any]) -> RunStore:
        """Start a new run directory and write ``config.json``.

        Raises
        ------
        RunDirectoryError
            ``path`` exists and is not an empty directory (a finished or
            interrupted run is continued with :meth:`open`, never overwritten).
        """
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise RunDirectoryError(f"{path}: already exists and is not empty; pass it to --resume "
                                    f"to continue that run, or choose another --run-dir")
        document = json.loads(json.dumps(jsonable(dict(config)), allow_nan=False, default=_json_default))
        # Built next to its final place and renamed into it: a crash leaves either
        # no run directory or one with its config.json, never a skeleton that can
        # neither be resumed nor created again.
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{path.name}-", dir=path.parent))
        try:
            (staging / ROLLOUT_DIR).mkdir()
            atomic_write_json(staging / CONFIG_FILE, document)
            os.replace(staging, path)   # also over an empty directory
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        _fsync_dir(path.parent)
        return cls(path, document)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> RunStore:
        """Open an existing run directory (for resume or replay).

        Leftover temporary files of an interrupted write are removed.

        Raises
        ------
        RunDirectoryError
            No directory, no or damaged ``config.json``.
        """
        path = Path(path)
        if not path.is_dir():
            raise RunDirectoryError(f"{path}: not a run directory (does not exist)")
        config_path = path / CONFIG_FILE
        try:
            config = json.loads(config_path.read_text())
        except FileNotFoundError:
            raise RunDirectoryError(f"{config_path}: missing; {path} is not a run directory") from None
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
            raise RunDirectoryError(f"{config_path}: damaged ({err})") from None
        if not isinstance(config, dict):
            raise RunDirectoryError(f"{config_path}: expected a JSON object, got {type(config).__name__}")
        (path / ROLLOUT_DIR).mkdir(exist_ok=True)
        for leftover in list(path.glob(_TMP_PREFIX + "*")) + list((path / ROLLOUT_DIR).glob(_TMP_PREFIX + "*")):
            leftover.unlink(missing_ok=True)
        return cls(path, config)

    # -- rollouts -------------------------------------------------------------------------
    def record_path(self, index: int) -> Path:
        """``rollouts/NNNNN.npz`` of rollout ``index`` (0: the noise-free rollout 0)."""
        if index < 0:
            raise ValueError(f"rollout numbers start at 0, got {index}")
        return self.path / ROLLOUT_DIR / f"{index:0{RECORD_DIGITS}d}.npz"

    def record_indices(self) -> list[int]:
        """The stored rollout numbers, checked to be consecutive (from 0, or from 1 in a
        run without rollout 0 such as a blind baseline).

        Raises
        ------
        RunDirectoryError
            A gap (e.g. 00003 missing while 00004 exists) or a stray file name.
        """
        directory = self.path / ROLLOUT_DIR
        indices = []
        for entry in directory.iterdir() if directory.is_dir() else ():
            match = _RECORD_RE.match(entry.name)
            if match is None:
                raise RunDirectoryError(f"{entry}: unexpected file in {directory} (records are "
                                        f"named like 00001.npz)")
            indices.append(int(match.group(1)))
        indices.sort()
        for expected, found in enumerate(indices, start=indices[0] if indices and indices[0] <= 1 else 0):
            if found != expected:
                raise RunDirectoryError(f"{self.record_path(expected)}: missing, but later records "
                                        f"exist (first later one: {self.record_path(found).name})")
        return indices

    def __len__(self) -> int:
        return len(self.record_indices())

    def write_rollout(self, index: int, arrays: Mapping[str, np.ndarray],
                      meta: Mapping[str, Any]) -> Path:
        """Store rollout ``index`` atomically. Records are written once.

        ``arrays`` must contain ``params`` and ``rewards``.

        Raises
        ------
        RunDirectoryError
            The record exists already, or ``index`` is not the next number.
        """
        missing = {"params", "rewards"} - set(arrays)
        if missing:
            raise ValueError(f"a rollout record needs arrays {sorted(missing)}")
        path = self.record_path(index)
        if path.exists():
            raise RunDirectoryError(f"{path}: exists; records are never overwritten")
        if index > 1 and not self.record_path(index - 1).exists():
            raise RunDirectoryError(f"{path}: rollout {index - 1} is not stored yet")
        return atomic_write_bytes(path, npz_bytes(arrays, {"index": index, **dict(meta)}))

    def read_rollout(self, index: int) -> RolloutRecord:
        """Load rollout ``index``; a damaged file raises :class:`RunDirectoryError` naming it."""
        path = self.record_path(index)
        arrays, meta = read_npz(path)
        missing = {"params", "rewards"} - set(arrays)
        if missing:
            raise RunDirectoryError(f"{path}: damaged record (no {', '.join(sorted(missing))})")
        return RolloutRecord(index, arrays, meta)

    def rollouts(self) -> list[RolloutRecord]:
        """All records, in order (each fully read and checked)."""
        return [self.read_rollout(i) for i in self.record_indices()]

    # -- derived files --------------------------------------------------------------------
    def write_summary(self, summary: Mapping[str, Any]) -> Path:
        return atomic_write_json(self.path / SUMMARY_FILE, dict(summary))

    def read_summary(self) -> dict[str, Any]:
        path = self.path / SUMMARY_FILE
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, json.JSONDecodeError) as err:
            raise RunDirectoryError(f"{path}: damaged ({err})") from None

    def write_evaluations(self, evaluations: list[dict[str, Any]]) -> Path:
        """The evaluations of the learner's mean so far (``evaluations.json``)."""
        return atomic_write_json(self.path / EVALUATIONS_FILE, {"evaluations": list(evaluations)})

    def read_evaluations(self) -> list[dict[str, Any]]:
        """What :meth:`write_evaluations` wrote ([] if nothing yet)."""
        path = self.path / EVALUATIONS_FILE
        try:
            document = json.loads(path.read_text())
        except FileNotFoundError:
            return []
        except (OSError, json.JSONDecodeError) as err:
            raise RunDirectoryError(f"{path}: damaged ({err})") from None
        evaluations = document.get("evaluations") if isinstance(document, dict) else None
        if not isinstance(evaluations, list) or not all(isinstance(e, dict) and "after" in e for e in evaluations):
            raise RunDirectoryError(f"{path}: damaged (expected {{'evaluations': [{{'after': ...}}, ...]}})")
        return evaluations

    def sub(self, name: str, config: Mapping[str, Any]) -> RunStore:
        """A run directory inside this one (the blind baseline), created on first use."""
        path = self.path / name
        if (path / CONFIG_FILE).is_file():
            store = RunStore.open(path)
            if store.config != json.loads(json.dumps(jsonable(dict(config)), default=_json_default)):
                raise RunDirectoryError(f"{path / CONFIG_FILE}: was made for another configuration")
            return store
        return RunStore.create(path, config)

    def write_learner(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
        """The learner's state after the last update (``learner.npz``)."""
        return atomic_write_bytes(self.path / LEARNER_FILE, npz_bytes(arrays, meta))

    def read_learner(self) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        path = self.path / LEARNER_FILE
        if not path.exists():
            return None
        return read_npz(path)

    def file(self, name: str) -> Path:
        """Path of a file in the run directory (e.g. the plot)."""
        return self.path / name


# -- demonstrations ---------------------------------------------------------------------
#: Format tag of a demonstration file.
DEMONSTRATION_FORMAT = "wamctl.demonstration/1"


@dataclass
class Demonstration:
    """A recorded teach-in and the primitive fitted to it (one ``.npz`` file).

    File format (``numpy.savez``, no pickles)::

        times   float64 (N,)     sample times [s], from 0, at the control rate
        q       float64 (N, 7)   joint positions [rad]
        dq      float64 (N, 7)   joint velocities [rad/s]
        ball    float64 (N, 3)   ball position [m] (NaN where none was measured)
        meta    JSON string:     {"format": "wamctl.demonstration/1",
                                  "dmp": <wamctl.dmp.DMP.to_dict()>,  # the fitted primitive
                                  "cut": [first, last],  # sample indices of the movement
                                  "backend": ..., "period_s": ..., "source": ..., ...}

    Attributes
    ----------
    times, q, dq, ball : ndarray
        As above.
    dmp : dict
        The fitted DMP's description (``DMP.from_dict`` restores it).
    meta : dict
        Everything else (provenance).
    """

    times: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ball: np.ndarray
    dmp: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the file atomically."""
        meta = {"format": DEMONSTRATION_FORMAT, **self.meta, "dmp": self.dmp}
        arrays = {"times": self.times, "q": self.q, "dq": self.dq, "ball": self.ball}
        return atomic_write_bytes(path, npz_bytes(arrays, meta))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Demonstration:
        """Read a demonstration file.

        Raises
        ------
        ConfigError
            The file is missing, damaged, of another format or lacks a field
            (the message names the file and the field).
        """
        from .errors import ConfigError

        try:
            arrays, meta = read_npz(path)
        except RunDirectoryError as err:
            raise ConfigError(f"cannot read the demonstration ({err})", source=str(path)) from None
        if meta.get("format") != DEMONSTRATION_FORMAT:
            raise ConfigError(f"not a demonstration file (expected format {DEMONSTRATION_FORMAT!r})",
                              source=str(path), field="format", value=meta.get("format"))
        for name in ("times", "q", "dq", "ball"):
            if name not in arrays:
                raise ConfigError("missing array", source=str(path), field=name)
        if not isinstance(meta.get("dmp"), dict):
            raise ConfigError("missing the fitted DMP", source=str(path), field="dmp")
        _check_demonstration(str(path), arrays, meta["dmp"])
        dmp = meta.pop("dmp")
        meta.pop("format")
        return cls(arrays["times"], arrays["q"], arrays["dq"], arrays["ball"], dmp, meta)


def _check_demonstration(source: str, arrays: Mapping[str, np.ndarray], dmp: Mapping[str, Any]) -> None:
    """Shapes and finiteness of a demonstration's arrays and fitted DMP.

    ``times`` (N,), ``q`` and ``dq`` (N, 7) finite, ``ball`` (N, 3) (NaN where
    no ball was seen); the DMP has 7 dimensions and finite ``y0``, ``goal``,
    ``weights`` and ``amplitude``. Raises ConfigError naming file, field, value.
    """
    from . import robot
    from .errors import ConfigError

    n = np.shape(arrays["times"])[0] if np.ndim(arrays["times"]) == 1 else None
    if n is None or n < 2:
        raise ConfigError("must have shape (N >= 2,)", source=source, field="times",
                          value=str(np.shape(arrays["times"])))
    for name, width in (("q", robot.N_JOINTS), ("dq", robot.N_JOINTS), ("ball", 3)):
        if np.shape(arrays[name]) != (n, width):
            raise ConfigError(f"must have shape ({n}, {width}) like times", source=source,
                              field=name, value=str(np.shape(arrays[name])))
    for name in ("times", "q", "dq"):
        values = np.asarray(arrays[name], dtype=float)
        bad = np.argwhere(~np.isfinite(values))
        if bad.size:
            where = ", ".join(str(int(i)) for i in bad[0])
            raise ConfigError(f"not finite at [{where}]", source=source, field=name,
                              value=float(values[tuple(bad[0])]))
    if dmp.get("n_dims") != robot.N_JOINTS:
        raise ConfigError(f"the fitted DMP must have {robot.N_JOINTS} dimensions (J1..J7)",
                          source=source, field="dmp.n_dims", value=dmp.get("n_dims"))
    for key in ("y0", "goal", "weights", "amplitude"):
        if key not in dmp:
            continue
        try:
            values = np.asarray(dmp[key], dtype=float)
        except (TypeError, ValueError):
            raise ConfigError("not an array of numbers", source=source, field=f"dmp.{key}") from None
        if values.ndim == 0 or values.shape[0] != robot.N_JOINTS:
            raise ConfigError(f"must have {robot.N_JOINTS} rows (J1..J7)", source=source,
                              field=f"dmp.{key}", value=str(values.shape))
        bad = np.argwhere(~np.isfinite(values))
        if bad.size:
            where = ", ".join(str(int(i)) for i in bad[0])
            raise ConfigError(f"not finite at [{where}]", source=source, field=f"dmp.{key}",
                              value=float(values[tuple(bad[0])]))


__all__ = ["CONFIG_FILE", "DEMONSTRATION_FORMAT", "EVALUATIONS_FILE", "Demonstration", "jsonable", "LEARNER_FILE",
           "ROLLOUT_DIR", "SUMMARY_FILE", "RolloutRecord", "RunStore",
           "atomic_write_bytes", "atomic_write_json", "npz_bytes", "read_npz"]
