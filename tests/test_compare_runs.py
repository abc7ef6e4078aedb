"""tools/compare_runs.py: the sim-vs-CAN comparison table and figure from run directories."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "compare_runs.py"


@pytest.fixture(scope="module")
def compare():
    spec = importlib.util.spec_from_file_location("compare_runs", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_run(path: Path, backend: dict, returns: list[float], success: list[bool], **extra) -> Path:
    """A run directory's two files; index 0 of the lists is rollout 0 (the imitation)."""
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"seed": 3, "task": "ballcup", "method": "power",
                                                  "backend": backend}))
    (path / "summary.json").write_text(json.dumps(
        {"returns": returns, "success": success, "first_success": 1, **extra}))   # a wrong one: recomputed
    return path


def test_table_and_plot(compare, tmp_path, capsys):
    sim = make_run(tmp_path / "sim", {"name": "sim", "period": 0.002}, [0.5] * 13 + [0.99] * 3,
                   [False] * 13 + [True] * 3,
                   evaluations=[{"after": k, "value": 0.5, "success": k >= 5} for k in range(0, 16)])
    can = make_run(tmp_path / "can", {"name": "can", "max_missed": 5}, [0.5, 0.4, 0.0, 0.97],
                   [False, False, False, True], failed=[2], lost_attempts=4)
    assert compare.main([str(sim), str(can), "--plot", str(tmp_path / "cmp.png")]) == 0
    out = json.loads(capsys.readouterr().out)
    a, b = out["runs"]
    assert a["backend"] == "sim" and a["rollouts"] == 15 and a["first_success"] == 13
    assert a["consistent_success"] == 4 and b["consistent_success"] is None and a["task"] == "ballcup"
    assert a["successes"] == 3 and a["success_rate_last_10"] == 0.3 and a["success_rate_first_10"] == 0.0
    assert a["mean_return_last_10"] == pytest.approx((7 * 0.5 + 3 * 0.99) / 10)
    assert b["backend_options"] == {"max_missed": 5} and b["failed"] == 1 and b["lost_attempts"] == 4
    assert (tmp_path / "cmp.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_directory_that_is_not_a_run_is_named(compare, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert compare.main([str(tmp_path / "empty")]) == 2
    assert "empty/config.json: missing" in capsys.readouterr().err
