"""The CLI spine: `wamctl move`, `wamctl status`, `wamctl bench loop`, in-process and via -m."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wamctl import robot
from wamctl.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo may write MUJOCO_LOG.TXT into the cwd


def test_python_m_wamctl_help_lists_the_commands():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-m", "wamctl", "--help"], capture_output=True,
                         text=True, env=env, timeout=120, check=True).stdout
    for command in ("move", "status", "bench"):
        assert command in out


@pytest.mark.parametrize("argv", [["move", "--help"], ["status", "--help"],
                                  ["bench", "loop", "--help"]])
def test_help_explains(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "--backend" in out and "--period" in out


def test_move_start_plans_moves_and_reports_the_final_error(capsys):
    assert main(["move", "start"]) == 0
    out = capsys.readouterr().out
    assert "move plan" in out and "final error" in out
    assert out.count("J7") == 2  # one row in the plan, one in the result


def test_move_to_explicit_joint_angles(capsys):
    goal = robot.START + 0.1
    assert main(["move", "--to", *map(str, goal), "--speed", "0.5", "--settle", "0.2"]) == 0
    assert "max |error|" in capsys.readouterr().out


def test_the_wall_clock_move_on_injected_time(capsys, monkeypatch):
    """What the real-time child of `wamctl move --realtime` runs (the move runner on the
    real-time sim backend, wall clock, stall policy, the hold between calls) on injected
    time: one FakeTime drives the loop's clock and the simulation's, so the host's timing
    cannot decide the outcome."""
    import argparse
    import types

    from rich.console import Console

    import wamctl.clock
    from wamctl.cli import move as move_cli
    from wamctl.clock import FakeTime
    from wamctl.drivers.sim import MujocoBackend
    from wamctl.drivers.sim import backend as sim_backend
    from wamctl.movesession import MoveRunner

    fake = FakeTime(start_ns=10**12, read_cost_ns=200)
    monkeypatch.setattr(wamctl.clock, "time", types.SimpleNamespace(
        monotonic_ns=fake.now_ns, sleep=fake.sleep, perf_counter_ns=fake.now_ns))
    monkeypatch.setattr(sim_backend, "time", types.SimpleNamespace(monotonic=fake.monotonic))
    args = argparse.Namespace(backend="sim", yes=True)
    with MujocoBackend(realtime=True) as backend:
        runner = MoveRunner(backend, {"speed": 1.0, "settle": 0.1})
        from wamctl.moves import named_pose

        assert move_cli._move(runner, named_pose("home").tolist(), args, Console(), Console(stderr=True),
                              session=False) == 0
        assert backend.is_active and backend.held_command is not None   # held, not let go
    out = capsys.readouterr().out
    assert "wall clock" in out and "final error" in out
    assert fake.sleeps and fake.t_ns > 10**12 + 10**9   # it ran on the fake wall clock (> 1 s)
    assert "overruns 0" in out and "late events 0" in out


@pytest.mark.wallclock
def test_move_on_the_wall_clock_runs_in_the_real_time_child(capsys):
    """`wamctl move home --realtime`: the loop in its real-time child, the host probe beside
    it. Functional, on the host's own wall clock: the move completes, or a stall the arm
    does not survive stops it and the command says whose it was; only a stall the probe
    saw as the host's is run again."""
    for _ in range(3):
        code = main(["move", "home", "--realtime", "--settle", "0.1"])
        captured = capsys.readouterr()
        if code == 0 or "cause: host" not in captured.err:
            break
    assert code == 0, captured.err
    assert "wall clock" in captured.out and "final error" in captured.out
    assert "host probe: late events" in captured.out


@pytest.mark.parametrize("argv, needle", [
    (["move", "--to", "0", "0", "0", "3.2", "0", "0", "0"], "J4"),
    (["move"], "exactly one"),
    (["move", "home", "--to", "0", "0", "0", "1", "0", "0", "0"], "exactly one"),
])
def test_move_rejects_bad_targets_before_moving(argv, needle, capsys):
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_status_json_reports_backend_state_and_limits(capsys):
    assert main(["status", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["backend"]["backend"] == "sim" and report["status"] == "OK"
    joints = report["joints"]
    assert [j["joint"] for j in joints] == [f"J{i}" for i in range(1, 8)]
    np.testing.assert_allclose([j["torque_limit_nm"] for j in joints], robot.TORQUE_LIMIT)
    np.testing.assert_allclose([j["soft_upper_rad"] for j in joints],
                               robot.JOINT_UPPER - robot.POSITION_MARGIN)


def test_status_table(capsys):
    assert main(["status"]) == 0
    out = capsys.readouterr().out
    assert "joint state" in out and "J7" in out


def _check_bench(report, clock):
    assert report["clock"] == clock
    for key in ("ticks", "overruns", "skipped_periods", "sched_fifo", "mlockall", "gc_frozen",
                "late_events", "stalls", "longest_hold_us"):
        assert key in report
    assert set(report["lateness_us"]) >= {"p50", "p99", "max"}
    assert set(report["compute_us"]) >= {"p50", "p99"}
    if clock == "lockstep" or report["fault"] is None:
        assert report["fault"] is None and report["tracking_error_rad"] < 0.05
    else:   # on the wall clock the host may stall the loop beyond the envelope: then it says so
        assert report["fault"]["quantity"] == "overrun" and report["fault"]["cause"] in ("host", "ours")


def test_bench_loop_wall_clock_prints_one_json_object_with_the_host_probe(capsys):
    code = main(["bench", "loop", "--seconds", "0.6"])
    captured = capsys.readouterr()
    report = json.loads(captured.out)  # stdout is exactly one JSON object
    _check_bench(report, "wall")
    assert code == (0 if report["fault"] is None else 1)
    assert report["lockstep"]["ticks"] == 300
    assert report["ticks"] == 300 or report["fault"] is not None
    probe = report["host_probe"]
    assert set(probe) == {"late_events", "p99_us", "max_us"} and probe["late_events"] >= 0
    if report["probe"]["tool"] == "none":   # no SCHED_FIFO here: the report says why
        assert report["probe"]["errors"]
    else:
        assert report["probe"]["tool"] in ("cyclictest", "python") and report["probe"]["samples"] > 0
    assert "late_events_le_probe_plus_1" in report["targets"]
    assert "bench loop" in captured.err  # the table goes to stderr


def test_bench_loop_lockstep(capsys):
    assert main(["bench", "loop", "--seconds", "0.6", "--lockstep", "--period", "0.001"]) == 0
    report = json.loads(capsys.readouterr().out)
    _check_bench(report, "lockstep")
    assert report["ticks"] == 600 and report["period_s"] == 0.001
