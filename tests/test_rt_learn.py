"""Learning, playing and teaching through the real-time session.

Lockstep learning stays in this process and bit for bit what it was; on the wall clock the
loop runs in the real-time child and every episode comes back with the host probe's figures
and a cause for each of its faults, in the run's records. Tests that run the wall clock assert
what happened, never how fast: a stall of this host may cost an attempt (said, with its cause).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from wamctl.cli import main
from wamctl.store import RunStore


def _learn(argv, capsys):
    code = main(["learn", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# -- lockstep: in this process, the same run as before ------------------------------------------
def _old_in_process_run(run_dir, seed, rollouts):
    """The run as `wamctl learn` made it before the session existed: backend, runner, learner
    and manager built here, by hand, from the CLI's own config.json."""
    from wamctl.backend import create_backend
    from wamctl.episodes import EpisodeManager, EvaluationPlan
    from wamctl.learners import make_learner
    from wamctl.tasks import load_task, make_runner

    config = RunStore.open(run_dir).config
    task = load_task(config["task"], **config["task_options"])
    learner = make_learner(config["method"], task.initial_params(), structure=task.structure(),
                           seed=config["seed"], **config["hyper"])
    options = dict(config["backend"])
    with create_backend(options.pop("name"), **options) as backend:
        store = RunStore.create(run_dir.parent / "by-hand", config)
        manager = EpisodeManager(make_runner(backend, config), learner, store, seed=seed,
                                 plan=EvaluationPlan.from_dict(config["evaluation"]))
        return manager.run(rollouts), store


def test_lockstep_learning_runs_in_process_and_is_the_run_it_was(tmp_path, capsys, monkeypatch):
    from wamctl import rtsession

    def no_child(*args, **kwargs):
        raise AssertionError("a lockstep run started a real-time child")

    monkeypatch.setattr(rtsession.RealtimeRunner, "start", no_child)
    run_dir = tmp_path / "cli"
    code, out, err = _learn(["ballcup", "--rollouts", "2", "--blind", "0", "--seed", "3",
                             "--run-dir", str(run_dir)], capsys)
    assert code == 0, err
    cli = RunStore.open(run_dir)
    summary, by_hand = _old_in_process_run(run_dir, 3, 2)
    assert json.loads(out)["rollouts"] == 2
    assert cli.read_summary()["returns"] == summary.to_dict()["returns"]    # exactly
    for index in cli.record_indices():
        mine, theirs = cli.read_rollout(index), by_hand.read_rollout(index)
        np.testing.assert_array_equal(mine.params, theirs.params)
        np.testing.assert_array_equal(mine.arrays["q"], theirs.arrays["q"])
        assert "host_probe" not in mine.meta and mine.meta["stats"]["clock"] == "lockstep"


# -- the wall clock: the loop in the real-time child ------------------------------------------------
def _run_until_not_the_hosts(argv, capsys, tries=3):
    """Run the command; a failure is retried only when it says the host caused it."""
    for _ in range(tries):
        code, out, err = _learn(argv, capsys)
        if code == 0 or "cause: host" not in err:
            return code, out, err
    return code, out, err


@pytest.mark.wallclock
def test_learning_on_the_wall_clock_runs_each_rollout_in_the_real_time_child(tmp_path, capsys):
    run_dir = tmp_path / "rt"
    argv = ["ballcup", "--realtime", "--rollouts", "1", "--eval-every", "1", "--blind", "0", "--hold", "0.2",
            "--run-dir", str(run_dir)]
    code, out, err = _run_until_not_the_hosts(argv, capsys)
    if code != 0 and "cause: host" in err:
        pytest.skip(f"this host stalled every try (said so): {err[-300:]}")
    assert code == 0, err
    store = RunStore.open(run_dir)
    assert store.record_indices() == [0, 1]
    for index in store.record_indices():
        meta = store.read_rollout(index).meta
        # the child's loop (wall clock, SCHED_FIFO asked for) and the probe's figures for its window
        assert meta["stats"]["clock"] == "wall" and "sched_fifo" in meta["stats"]
        assert set(meta["host_probe"]) >= {"late_events", "p99_us", "max_us"}
        for lost in meta.get("lost_attempts", []):      # a host stall cost an attempt: whose, said
            assert lost["cause"] in ("host", "ours", "unknown")
    assert json.loads(out)["rollouts"] == 1


def test_the_view_is_refused_on_the_wall_clock(capsys):
    code, _, err = _learn(["ballcup", "--realtime", "--view", "--rollouts", "1"], capsys)
    assert code == 2 and "--view" in err and "--realtime" in err


def test_faults_of_the_child_are_told_with_their_cause_and_kept_in_the_records(tmp_path):
    """The attempt the child lost comes back attributed (host/ours/unknown), is stored in the
    rollout's record, and the operator is told its cause."""
    from wamctl.episodes import EpisodeManager
    from wamctl.learners import make_learner
    from wamctl.rtsession import RealtimeRunner, episode_runner
    from wamctl.tasks import load_task

    task = load_task("reach")
    learner = make_learner("power", task.initial_params(), structure=task.structure(), seed=0,
                           **task.default_hyper("power"))
    config = {"task": "reach", "backend": {"name": "loop_fakes:FailsafeArm", "marker": str(tmp_path / "m"),
                                           "period": 0.002, "lockstep": False}}
    told = []
    store = RunStore.create(tmp_path / "run", {"task": "reach"})
    with episode_runner(config, told.append, factory="loop_fakes:make_lossy_episodes", priority=20) as runner:
        assert isinstance(runner, RealtimeRunner)
        summary = EpisodeManager(runner, learner, store, seed=0).run(2)
    assert summary.n_learning == 2
    for index in store.record_indices():
        meta = store.read_rollout(index).meta
        (lost,) = meta["lost_attempts"]
        assert lost["quantity"] == "puck_silent" and lost["wall_ns"] > 0
        assert lost["cause"] in ("host", "ours", "unknown") and "probe_late_us" in lost
        assert "host_probe" in meta
    causes = [line for line in told if "cause: " in line]
    assert len(causes) == 3 and all(line.startswith("attempt 1 in the movement stopped:") for line in causes)
    assert sum("running the same parameters again" in line for line in told) == 3   # the child's own words


# -- play on the wall clock ----------------------------------------------------------------------
@pytest.mark.wallclock
def test_play_on_the_wall_clock_runs_the_policy_in_the_real_time_child(capsys):
    from wamctl.tasks.ballcup import DEFAULT_DEMO

    for _ in range(3):
        code = main(["play", str(DEFAULT_DEMO), "--realtime", "--hold", "0.2"])
        captured = capsys.readouterr()
        if code == 0 or "cause: host" not in captured.err:
            break
    assert code == 0, captured.err
    out = json.loads(captured.out)
    assert out["clock"] == "wall" and set(out["host_probe"]) >= {"late_events", "p99_us", "max_us"}
    assert out["policy"] == "imitation (demonstration)" and "bit_exact" not in out   # nothing to replay
    if not out["failed"]:
        assert out["miss_m"] is None or 0 <= out["miss_m"] < 0.5


def test_play_shows_only_the_lockstep_simulation(capsys):
    from wamctl.tasks.ballcup import DEFAULT_DEMO

    assert main(["play", str(DEFAULT_DEMO), "--realtime", "--video", "x.gif"]) == 2
    assert "--video" in capsys.readouterr().err


def test_a_stop_the_child_raises_is_told_with_its_cause(tmp_path):
    """A call that raises (e.g. a rollout whose start failed in every attempt) returns no
    result to annotate: the stop itself is attributed, told and noted on the error."""
    from wamctl.errors import SafetyFault
    from wamctl.rtsession import RealtimeRunner, SessionSpec

    spec = SessionSpec("loop_fakes:FailsafeArm", {"marker": str(tmp_path / "m"), "period": 0.002, "lockstep": False},
                       "loop_fakes:make_probe_runner", priority=20)
    told = []
    with RealtimeRunner(spec, notify=told.append, explain=True) as runner:
        with pytest.raises(SafetyFault) as info:
            runner.call("stop_in_a_loop")
    fault = info.value.attribution
    assert fault["quantity"] == "puck_silent" and fault["cause"] in ("host", "ours", "unknown")
    assert any(note.startswith("cause: ") for note in info.value.__notes__)
    assert len(told) == 1 and told[0].startswith("stopped: ") and f"cause: {fault['cause']}" in told[0]
