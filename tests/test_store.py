"""Run store: atomic files, records written once, damage named, demonstrations."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from wamctl.errors import ConfigError, RunDirectoryError
from wamctl.store import Demonstration, RunStore, atomic_write_bytes, atomic_write_json, npz_bytes, read_npz

REPO = Path(__file__).resolve().parents[1]


def _record(rng: np.random.Generator, n: int = 50) -> dict[str, np.ndarray]:
    return {"params": rng.normal(size=217), "rewards": rng.random(n), "q": rng.normal(size=(n, 7))}


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "x.json"
    atomic_write_json(target, {"a": 1})
    atomic_write_json(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]
    assert (target.stat().st_mode & 0o777) == 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_json_is_strict_non_finite_becomes_null_and_failures_keep_the_old_file(tmp_path):
    target = tmp_path / "s.json"
    atomic_write_json(target, {"value": float("nan"), "v": np.array([1.0, np.inf]), "n": np.int64(3)})
    assert json.loads(target.read_text()) == {"value": None, "v": [1.0, None], "n": 3}
    with pytest.raises(TypeError):
        atomic_write_json(target, {"bad": object()})
    assert json.loads(target.read_text())["n"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(0, 20), st.integers(1, 7)),
              elements=st.floats(allow_nan=False, width=64)),
       st.dictionaries(st.text(min_size=1, max_size=8).filter(lambda k: k != "meta"),
                       st.one_of(st.integers(-10**6, 10**6), st.booleans(), st.none(),
                                 st.text(max_size=10)), max_size=5))
def test_npz_round_trip_keeps_arrays_and_meta(tmp_path_factory, array, meta):
    path = tmp_path_factory.mktemp("npz") / "r.npz"
    atomic_write_bytes(path, npz_bytes({"a": array}, meta))
    got, got_meta = read_npz(path)
    np.testing.assert_array_equal(got["a"], array)
    assert got_meta == meta


def test_records_round_trip_in_order_and_are_written_once(tmp_path):
    rng = np.random.default_rng(0)
    store = RunStore.create(tmp_path / "run", {"seed": 1})
    written = [_record(rng) for _ in range(3)]
    for i, rec in enumerate(written, start=1):
        store.write_rollout(i, rec, {"return": float(rec["rewards"].sum())})
    again = RunStore.open(tmp_path / "run")
    assert again.config == {"seed": 1}
    assert again.record_indices() == [1, 2, 3]
    for rec, stored in zip(written, again.rollouts()):
        np.testing.assert_array_equal(stored.params, rec["params"])
        np.testing.assert_array_equal(stored.arrays["q"], rec["q"])
        assert stored.meta["return"] == pytest.approx(rec["rewards"].sum())
    with pytest.raises(RunDirectoryError, match="never overwritten"):
        store.write_rollout(2, written[0], {})
    with pytest.raises(RunDirectoryError, match="not stored yet"):
        store.write_rollout(5, written[0], {})


def test_create_refuses_an_existing_run(tmp_path):
    RunStore.create(tmp_path / "run", {})
    with pytest.raises(RunDirectoryError, match="--resume"):
        RunStore.create(tmp_path / "run", {})


@pytest.mark.parametrize("damage", ["truncate", "garbage", "no_params"])
def test_a_damaged_record_is_named(tmp_path, damage):
    rng = np.random.default_rng(1)
    store = RunStore.create(tmp_path / "run", {})
    for i in (1, 2):
        store.write_rollout(i, _record(rng), {})
    path = store.record_path(2)
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    else:
        path.write_bytes(npz_bytes({"rewards": np.zeros(3)}, {}))
    with pytest.raises(RunDirectoryError, match="00002.npz"):
        RunStore.open(tmp_path / "run").rollouts()


def test_gaps_and_stray_files_are_reported(tmp_path):
    rng = np.random.default_rng(2)
    store = RunStore.create(tmp_path / "run", {})
    for i in (1, 2):
        store.write_rollout(i, _record(rng), {})
    (tmp_path / "run" / "rollouts" / "00004.npz").write_bytes(store.record_path(2).read_bytes())
    with pytest.raises(RunDirectoryError, match="00003.npz: missing"):
        store.record_indices()
    (tmp_path / "run" / "rollouts" / "00004.npz").unlink()
    (tmp_path / "run" / "rollouts" / "notes.txt").write_text("hi")
    with pytest.raises(RunDirectoryError, match="notes.txt"):
        store.record_indices()


def test_open_removes_crash_leftovers(tmp_path):
    RunStore.create(tmp_path / "run", {})
    leftover = tmp_path / "run" / "rollouts" / ".tmp-abc.npz"
    leftover.write_bytes(b"half a record")
    assert RunStore.open(tmp_path / "run").record_indices() == []
    assert not leftover.exists()


def test_missing_or_damaged_config_is_a_run_directory_error(tmp_path):
    with pytest.raises(RunDirectoryError, match="does not exist"):
        RunStore.open(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDirectoryError, match="config.json: missing"):
        RunStore.open(tmp_path / "empty")
    (tmp_path / "empty" / "config.json").write_text("{not json")
    with pytest.raises(RunDirectoryError, match="damaged"):
        RunStore.open(tmp_path / "empty")


_WRITER = """
import sys, numpy as np
from wamctl.store import RunStore
store = RunStore.create(sys.argv[1], {})
rng = np.random.default_rng(0)
i = 1
while True:
    store.write_rollout(i, {"params": rng.normal(size=217), "rewards": rng.random(2000),
                            "q": rng.normal(size=(2000, 7))}, {"i": i})
    i += 1
"""


def test_records_survive_sigkill_at_any_moment(tmp_path):
    """Kill a writer mid-stream: every record that exists is complete."""
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(run)], env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120  # generous: the machine may be busy
        while time.monotonic() < deadline and proc.poll() is None:
            if (run / "rollouts").is_dir() and len(list((run / "rollouts").glob("0*.npz"))) >= 3:
                break
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    store = RunStore.open(run)
    records = store.rollouts()  # raises if any record is torn
    assert len(records) >= 3
    assert [r.meta["i"] for r in records] == list(range(1, len(records) + 1))


def test_demonstration_round_trip_and_bad_files(tmp_path):
    rng = np.random.default_rng(3)
    demo = Demonstration(np.arange(10) * 0.002, rng.normal(size=(10, 7)), rng.normal(size=(10, 7)),
                         np.full((10, 3), np.nan), {"format": "wamctl.dmp/1", "n_dims": 7}, {"source": "test"})
    path = demo.save(tmp_path / "d.npz")
    back = Demonstration.load(path)
    np.testing.assert_array_equal(back.q, demo.q)
    assert back.dmp == demo.dmp and back.meta == {"source": "test"}
    atomic_write_bytes(tmp_path / "other.npz", npz_bytes({"q": demo.q}, {"format": "something/1"}))
    with pytest.raises(ConfigError, match="format"):
        Demonstration.load(tmp_path / "other.npz")
    with pytest.raises(ConfigError, match="missing.npz"):
        Demonstration.load(tmp_path / "missing.npz")
