"""``wamctl bench ballcup``: the difficulty figure of the shipped scene and demonstration."""
from __future__ import annotations

import json

import numpy as np
import pytest

from wamctl.cli import main


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _bench(capsys, *args: str) -> dict:
    assert main(["bench", "ballcup", *args]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1          # one JSON object, progress on stderr
    return json.loads(out)


def test_one_json_object_with_the_imitation_and_the_draws(capsys):
    report = _bench(capsys, "--perturbations", "3", "--sigma", "5", "--workers", "1", "--seed", "2")
    assert {"imitation_miss_cm", "imitation_return", "perturbation_success_fraction",
            "perturbation_return_median", "realtime_factor"} <= set(report)
    assert 4 < report["imitation_miss_cm"] < 10 and not report["imitation_success"]
    assert report["imitation_return"] == pytest.approx(np.exp(-100 * (report["imitation_miss_cm"] / 100) ** 2),
                                                       abs=2e-3)
    assert report["perturbations"] == 3 and report["sigma"] == [5.0] * 7
    assert report["perturbation_success_fraction"] == report["successes"] / 3
    assert report["scene"]["string_contacts"] and report["realtime_factor"] > 0


def test_the_draws_do_not_depend_on_the_workers(capsys):
    one = _bench(capsys, "--perturbations", "4", "--workers", "1", "--seed", "9", "--sigma", "20")
    two = _bench(capsys, "--perturbations", "4", "--workers", "2", "--seed", "9", "--sigma", "20")
    for key in ("perturbation_success_fraction", "perturbation_return_median", "imitation_return"):
        assert one[key] == two[key]


def test_the_default_sigma_is_the_one_learning_uses(capsys):
    from wamctl.tasks import load_task

    report = _bench(capsys, "--perturbations", "1", "--workers", "1")
    sigma = load_task("ballcup").default_hyper("power")["sigma"]
    assert report["sigma"] == [sigma[31 * j] for j in range(7)]


def test_bad_sigma_is_refused(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "ballcup", "--sigma", "1,2"])
    assert exit_info.value.code == 2 and "give one value or 7" in capsys.readouterr().err
