"""``--reality`` on the command line: bad input exits 2 naming file/field/value; runs record the reality."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from wamctl.cli import main
from wamctl.drivers.sim import MujocoBackend
from wamctl.drivers.sim.reality import draw, load_reality
from wamctl.store import RunStore
from wamctl.tasks.ballcup.scene import build_spec

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("profile, words", [
    ({"values": {"tracker": {"latency_ms": 7}}}, ["field 'values.tracker.latency_ms'", "value 7", "wrong unit",
                                                  "tracker.latency_s"]),
    ({"values": {"links": {"mass_rel": [0, 0, 0, 3, 0, 0, 0]}}}, ["field 'values.links.mass_rel[3]'", "value 3.0"]),
    ({"values": {"string": {"knots": 2}}}, ["field 'values.string.knots'", "unknown field"]),
])
def test_a_bad_profile_exits_2_naming_file_field_and_value_and_writes_nothing(tmp_path, capsys, profile, words):
    path = tmp_path / "arm.json"
    path.write_text(json.dumps(profile))
    code = main(["learn", "ballcup", "--reality", str(path), "--rollouts", "1", "--run-dir", "run"])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and all(w in err for w in words), err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("args, words", [
    (["--reality", "nowhere"], ["--reality", "'nowhere'", "lab, nominal"]),
    (["--reality-seed", "4"], ["--reality-seed", "give --reality too"]),
    (["--reality", "lab", "--backend", "can"], ["--reality", "CAN host never reads one"]),
])
def test_bad_reality_options_exit_2(capsys, args, words):
    code = main(["learn", "ballcup", *args, "--rollouts", "1", "--run-dir", "run"])
    err = capsys.readouterr().err
    assert code == 2 and all(w in err for w in words), err


def test_a_run_records_the_drawn_reality_and_resumes_on_the_same_arm(tmp_path, capsys):
    assert main(["learn", "ballcup", "--reality", "lab", "--reality-seed", "3", "--rollouts", "1",
                 "--run-dir", "run", "--hold", "0.2", "--blind", "0"]) == 0
    config = RunStore.open(tmp_path / "run").config
    recorded = config["backend"]["reality"]
    assert recorded == draw(load_reality("lab"), 3).to_dict(record=True)
    assert recorded["name"] == "lab" and recorded["seed"] == 3
    # the record alone rebuilds the same arm (no second draw, no profile file needed)
    a = MujocoBackend(scene=build_spec(), reality=recorded).describe()["reality"]
    assert a == recorded
    assert main(["learn", "ballcup", "--resume", str(tmp_path / "run"), "--rollouts", "2"]) == 0
    assert RunStore.open(tmp_path / "run").config["backend"]["reality"] == recorded
    records = RunStore.open(tmp_path / "run").rollouts()
    assert len(records) == 3 and all(np.isfinite(r.rewards).all() for r in records)   # rollout 0 + 2


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            names.append(("." * node.level) + (node.module or ""))
        elif isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
    return names


def test_nothing_on_the_host_side_imports_the_reality():
    """Only the simulators of the "real" arm may read a reality: not the CAN host, not the core."""
    offenders = []
    for top in ("drivers/can", "wamctl"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if rel.parts[:2] in (("wamctl", "drivers"), ("wamctl", "tasks")):
                continue      # the links to drivers/ and tasks/
            offenders += [f"{rel}: {name}" for name in _imports(path) if "reality" in name.split(".")
                          and not name.endswith("reality_options")]
    assert not offenders, "\n".join(offenders)
