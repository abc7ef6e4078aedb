"""The transfer protocol's counting, the identify-then-replan pieces, and ``wamctl bench transfer``."""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from wamctl.bench.transfer import quartiles
from wamctl.drivers.sim.reality import load_reality
from wamctl.drivers.sim.reality.adapt import World, power_protocol, string_length_error, within_ranges
from wamctl.tasks import load_task


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def task():
    return load_task("ballcup")


@dataclass
class _Result:
    success: bool
    learner_rewards: np.ndarray


class ScriptedWorld:
    """A world whose k-th rollout (1-based) succeeds iff k is in ``wins``; records what ran."""

    def __init__(self, task, wins: set[int]) -> None:
        self.task, self.wins, self.rollouts, self.cpu_s = task, wins, 0, 0.0
        self.params: list[np.ndarray] = []

    def run(self, params, noise=None, eps_t=None):
        self.rollouts += 1
        self.params.append(np.array(params))
        return _Result(self.rollouts in self.wins, np.zeros(self.task.dmp.n_steps))


HYPER = {"sigma": 10.0, "n_best": 3}


def test_every_execution_counts_and_nine_of_ten_of_the_mean_is_consistent(task):
    # rollout 1: the mean; 2-6: PoWER; 7: the mean after 5 -> wins, confirmed by 8-16 (one miss allowed)
    world = ScriptedWorld(task, {7, 8, 9, 10, 11, 12, 13, 14, 16, 17})
    result = power_protocol(world, task.initial_params(), HYPER, 0, cap=50)
    assert (result.first, result.consistent, result.rollouts) == (7, 16, 16)
    # the confirmations execute the mean: the same parameters as rollout 7
    assert all(np.array_equal(p, world.params[6]) for p in world.params[7:16])


def test_two_misses_end_a_confirmation_and_learning_goes_on_until_the_cap(task):
    world = ScriptedWorld(task, {3, 7, 8})          # 7 wins, 9 and 10 miss: not consistent
    result = power_protocol(world, task.initial_params(), HYPER, 0, cap=20)
    assert result.first == 3 and result.consistent is None and result.rollouts == 20
    assert not np.array_equal(world.params[10], world.params[6])   # back to exploring after the misses


def test_a_successful_start_is_confirmed_at_once_and_the_cap_bounds_a_confirmation(task):
    world = ScriptedWorld(task, set(range(1, 11)))
    assert power_protocol(world, task.initial_params(), HYPER, 0, cap=30).consistent == 10
    world = ScriptedWorld(task, set(range(1, 11)))
    result = power_protocol(world, task.initial_params(), HYPER, 0, cap=6)
    assert result.consistent is None and result.rollouts == 6 and result.first == 1


def test_quartiles_count_a_miss_as_the_cap():
    q = quartiles([4, None, 10, 6], cap=30)
    assert q["reached"] == 3 and q["median"] == 8.0 and q["q3"] == pytest.approx(15.0)
    assert q["per_reality"] == [4, None, 10, 6]


def test_within_ranges_clips_to_the_profile_support():
    lab = load_reality("lab")
    out = within_ranges(lab, {"links.mass_rel": np.full(7, 0.3), "string.length_rel": -0.2,
                              "actuation.delay_ticks": 1})
    np.testing.assert_allclose(out["links.mass_rel"], 0.1)
    assert out["string.length_rel"] == pytest.approx(-0.075) and out["actuation.delay_ticks"] == 1


def test_the_hanging_ball_gives_the_string_length_error(task):
    """A real string 5 % short: the first tick's ball-to-rim distance against the nominal
    simulation's gives -0.05 to a millimetre of the 40 cm string, through the tracker's noise."""
    lab = load_reality("lab")
    short = lab.with_values({"string.length_rel": -0.05}, 3).to_dict(record=True)
    real, nominal = World(task, short), World(task, None)
    try:
        theta = task.initial_params()
        e = string_length_error(real.run(theta), nominal.run(theta), task.config.string_length)
    finally:
        real.close()
        nominal.close()
    assert e == pytest.approx(-0.05, abs=0.0025)


@pytest.mark.slow
def test_bench_transfer_prints_one_json_object_and_a_figure(capsys, tmp_path):
    from wamctl.cli import main

    out = tmp_path / "t.png"
    assert main(["bench", "transfer", "--realities", "1", "--cap", "3", "--sim-budget", "2",
                 "--replan-budget", "2", "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["conditions"]) == {"imitation", "nominal_sim", "randomized_sim", "identify_replan"}
    for condition in report["conditions"].values():
        assert condition["first"]["median"] <= 3 and len(condition["consistent"]["per_reality"]) == 1
    assert report["conditions"]["identify_replan"]["sim_rollouts_per_reality"][0] >= 2 + 1
    assert report["identification_abs_error_median"]["string.length_rel"] < 0.005
    assert out.is_file() and report["figure"] == str(out)


@pytest.mark.slow
def test_bench_transfer_does_not_depend_on_the_number_of_workers(capsys, tmp_path):
    from wamctl.cli import main

    reports = []
    for workers in ("1", "2"):
        assert main(["bench", "transfer", "--realities", "2", "--cap", "3", "--sim-budget", "2",
                     "--replan-budget", "2", "--workers", workers, "--out", str(tmp_path / "t.png")]) == 0
        reports.append(json.loads(capsys.readouterr().out))
    serial, pooled = ({name: (c["first"]["per_reality"], c["consistent"]["per_reality"],
                              c["sim_rollouts_per_reality"]) for name, c in r["conditions"].items()}
                      for r in reports)
    assert serial == pooled
    assert reports[0]["identification_abs_error_median"] == reports[1]["identification_abs_error_median"]
    assert reports[0]["policies"] == {k: {**v, "cpu_s": reports[0]["policies"][k]["cpu_s"]}
                                      for k, v in reports[1]["policies"].items()}


def test_the_posterior_profile_narrows_what_was_identified_and_keeps_the_rest():
    from wamctl.drivers.sim.reality.adapt import posterior_profile
    from wamctl.drivers.sim.reality.randomize import RealityDraws

    lab = load_reality("lab")
    values = {"links.mass_rel": np.full(7, 0.02), "string.length_rel": -0.03}
    std = {"links.mass_rel": np.full(7, 0.01)}
    post = posterior_profile(lab, values, std)
    low, high = post.ranges["links.mass_rel"]
    np.testing.assert_allclose(low, 0.0, atol=1e-12)
    np.testing.assert_allclose(high, 0.04)
    assert post.ranges["string.length_rel"][0] == pytest.approx(-0.04)
    assert post.ranges["string.ball_mass_rel"] == lab.ranges["string.ball_mass_rel"]
    drawn = RealityDraws.from_dict(RealityDraws(post, 1).to_dict()).reality(4)
    assert np.all((drawn["links.mass_rel"] >= 0.0) & (drawn["links.mass_rel"] <= 0.04))
    assert -0.04 <= drawn["string.length_rel"] <= -0.02
