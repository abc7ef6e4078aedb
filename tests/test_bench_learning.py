"""``wamctl bench learning`` and the run-one-learning-run machinery behind it (tiny budgets)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from wamctl.cli import main
from wamctl.experiment import (
    RunSpec,
    eval_points,
    make_specs,
    rollouts_to_fraction,
    run_learning,
    run_many,
    summarize_method,
)

METHOD_KEYS = {"mean", "std", "median", "final_mean", "final_std", "rollouts_to_95pct", "rollouts_to_target",
               "runs_below_start", "hyper", "cpu_s"}


def _bench(capsys, tmp_path, *extra: str) -> dict:
    code = main(["bench", "learning", "--out", str(tmp_path), *extra])
    out = capsys.readouterr().out
    assert code == 0
    return json.loads(out)


@given(st.integers(1, 5000), st.integers(2, 40))
def test_eval_points_are_log_spaced_from_zero_to_the_budget(n, k):
    points = eval_points(n, k)
    assert points[0] == 0 and points[-1] == n
    assert all(a < b for a, b in zip(points, points[1:]))
    assert len(points) <= k + 2
    if n >= 1000 and k >= 20:  # log spacing: a dense start, a sparse end
        assert points[5] <= 10 and points[-2] >= n / 2


def test_rollouts_to_fraction_by_hand():
    x = [0, 10, 20, 40]
    assert rollouts_to_fraction(x, [0.0, 0.5, 0.96, 1.0]) == 20
    assert rollouts_to_fraction(x, [-100.0, -10.0, -5.0, -4.0]) == 20  # 95 % of 96 is 91.2
    assert rollouts_to_fraction(x, [1.0, 0.5, 0.2, 0.1]) is None


def test_a_run_is_a_pure_function_of_its_spec():
    specs = make_specs("kober1d", ["power"], {"power": {"sigma": 63.2}}, runs=3, rollouts=40, seed=7)
    first = [run_learning(s) for s in specs]
    again = run_many(list(reversed(specs)))[::-1]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.curve, b.curve)
    # independent seeds per run: the runs differ, and they start at θ0's return
    assert not np.array_equal(first[0].curve, first[1].curve)
    assert {r.curve[0] for r in first} == {first[0].curve[0]}
    assert first[0].curve.shape == (len(specs[0].eval_points),)
    assert first[0].rollout_returns.shape == (41,)      # Kober's rollout 0, then 40


def test_power_learns_kober1d():
    spec = make_specs("kober1d", ["power"], {"power": {"sigma": 4000 ** 0.5}}, runs=1, rollouts=300, seed=1)[0]
    curve = run_learning(spec).curve
    assert curve[0] == pytest.approx(0.765, abs=1e-3) and curve[-1] > 0.85


def test_success_is_aggregated_over_runs_from_each_runs_one_summary():
    from wamctl.summary import RunSummary

    specs = make_specs("swingup", ["power"], {"power": {"sigma": [40.0] * 9 + [0.1]}}, runs=3, rollouts=30,
                       seed=0, eval_every=5)
    results = run_many(specs)
    summary = summarize_method(results, success_at=(10, 30))
    firsts = [RunSummary.from_dict(r.summary).first_success for r in results]
    assert summary["success"]["first_success"]["per_run"] == firsts
    assert summary["success"]["first_success"]["reached"] == sum(f is not None for f in firsts)
    assert set(summary["success"]["mean_success_at"]) == {"10", "30"}
    for r in results:   # the mean was evaluated at the curve's points and every 5 rollouts
        assert {e["after"] for e in r.summary["evaluations"]} >= set(range(0, 31, 5)) | set(r.spec.eval_points)
    reach = summarize_method(run_many(make_specs("reach", ["power"], {"power": {"sigma": 100.0}}, runs=1,
                                                 rollouts=10, seed=0)))
    assert "success" not in reach                 # no success criterion: no success table


def test_bench_end_to_end(capsys, tmp_path):
    # PoWER and RWR get the positive transform, eNAC the native (negative) rewards
    report = _bench(capsys, tmp_path, "--task", "reach", "--methods", "power,enac,rwr", "--runs", "2",
                    "--rollouts", "30", "--workers", "1")
    assert list(report["methods"]) == ["power", "enac", "rwr"]
    assert {"task", "rollouts", "methods", "seed", "runs", "wall_s", "budget", "png",
            "reference_returns", "is_reaching"} <= set(report)
    assert report["task"] == "reach" and report["runs"] == 2 and report["rollouts"][-1] == 30
    power = report["methods"]["power"]
    assert METHOD_KEYS <= set(power)
    assert len(power["mean"]) == len(power["std"]) == len(report["rollouts"])
    assert report["reference_returns"]["optimum (any acceleration)"] < 0
    png = tmp_path / "learning-reach.png"
    assert report["png"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_workers_do_not_change_the_numbers(capsys, tmp_path):
    args = ["--task", "kober1d", "--methods", "power", "--runs", "3", "--rollouts", "30", "--no-plot", "--seed", "4"]
    one = _bench(capsys, tmp_path, *args, "--workers", "1")
    two = _bench(capsys, tmp_path, *args, "--workers", "2")
    assert one["methods"]["power"]["mean"] == two["methods"]["power"]["mean"]
    assert one["methods"]["power"]["std"] == two["methods"]["power"]["std"]


def test_dask_cluster_gives_the_same_numbers(capsys, tmp_path):
    distributed = pytest.importorskip("distributed")
    args = ["--task", "kober1d", "--methods", "power", "--runs", "2", "--rollouts", "30", "--no-plot"]
    local = _bench(capsys, tmp_path, *args, "--workers", "1")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        remote = _bench(capsys, tmp_path, *args, "--scheduler", cluster.scheduler_address)
    assert remote["scheduler"] == cluster.scheduler_address
    assert remote["methods"]["power"]["mean"] == local["methods"]["power"]["mean"]


@pytest.mark.parametrize(("argv", "option", "value"), [
    (["--task", "nosuch"], "--task", "nosuch"),
    (["--task", "reach", "--methods", "power,nosuch"], "--methods", "nosuch"),
    (["--task", "reach", "--runs", "0"], "--runs", "0"),
    (["--task", "reach", "--rollouts", "-3"], "--rollouts", "-3"),
    (["--task", "reach", "--workers", "zero"], "--workers", "zero"),
])
def test_bad_values_exit_2_naming_option_and_value(capsys, argv, option, value):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "learning", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert option in err and value in err


def test_specs_share_seeds_across_methods_not_runs():
    specs = make_specs("reach", ["power", "rwr"], {}, runs=2, rollouts=5, seed=0)
    assert [s.method for s in specs] == ["power", "power", "rwr", "rwr"]
    seeds = [tuple(s.seed.generate_state(2)) for s in specs]
    assert seeds[0] == seeds[2] and seeds[1] == seeds[3] and seeds[0] != seeds[1]
    assert isinstance(specs[0], RunSpec) and specs[0].eval_points[-1] == 5


@pytest.mark.parametrize("task", ["reach", "swingup"])
def test_every_tuning_grid_point_builds_its_learner(task):
    import importlib.util
    from pathlib import Path

    from wamctl.learners import make_learner
    from wamctl.tasks import load_task

    path = Path(__file__).resolve().parents[1] / "tools" / "tune_learning.py"
    spec = importlib.util.spec_from_file_location("tune_learning", path)
    tune = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tune)
    t = load_task(task)
    unit = tune.EXPLORATION_UNIT[task](t.initial_params().size)
    for method in tune.METHODS:
        grid = tune.grid_for(method, unit)
        assert len(grid) >= 4
        for hyper in grid + tune.refine(grid[0]):
            make_learner(method, t.initial_params(), structure=t.structure(), seed=0, **hyper)
