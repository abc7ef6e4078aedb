"""``ballcup`` as a task: its JSON-able options, its runner on a backend, the benchmark protocol."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from wamctl import tasks
from wamctl.backend import create_backend


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def task():
    task = tasks.load_task("ballcup")
    yield task
    task.close()


def test_protocol_shapes_and_the_imitation_return(task):
    from wamctl.learners.base import Sample

    theta = task.initial_params()
    structure = task.structure()
    assert theta.shape == (7 * 31,) and structure.n_params == theta.size and structure.n_dims == 7
    result = task.rollout(Sample(theta))
    assert result.rewards.shape == (structure.features.shape[0],)
    assert result.rewards.sum() == pytest.approx(task.noise_free_return(theta))
    assert 0 < result.rewards.sum() < 1 and result.success is False
    np.testing.assert_array_equal(task.positive_rewards(result.rewards), result.rewards)


def test_the_runner_is_built_from_json_in_another_process(task):
    """What the real-time child of a wall-clock run needs: the backend and the runner
    from JSON-able data alone (no MjSpec crossing the process boundary)."""
    config = json.loads(json.dumps({"task": "ballcup", "task_options": task.options(),
                                    "backend": {"name": "sim", **task.backend_options()}}))
    code = (
        "import json, sys\n"
        "from wamctl.backend import create_backend\n"
        "from wamctl.tasks import load_task, make_runner\n"
        "config = json.loads(sys.stdin.read())\n"
        "spec = dict(config['backend'])\n"
        "backend = create_backend(spec.pop('name'), **spec)\n"
        "runner = make_runner(backend, config, notify=print)\n"
        "theta0 = load_task('ballcup', **config['task_options']).initial_params()\n"
        "r = runner.run_episode(theta0)\n"
        "print(json.dumps({'return': r.ret, 'ticks': r.info['ticks']}))\n")
    done = subprocess.run([sys.executable, "-c", code], input=json.dumps(config), capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    child = json.loads(done.stdout.strip().splitlines()[-1])
    with create_backend("sim", **task.backend_options()) as backend:
        here = tasks.make_runner(backend, config).run_episode(task.initial_params())
    assert child == {"return": here.ret, "ticks": here.info["ticks"]}     # the same rollout, bit for bit


def test_options_rebuild_the_same_task(task):
    again = tasks.load_task("ballcup", **json.loads(json.dumps(task.options())))
    np.testing.assert_array_equal(again.initial_params(), task.initial_params())
    assert again.config == task.config and again.settings == task.settings
    with pytest.raises(ValueError, match="unknown scene field"):
        tasks.load_task("ballcup", scene={"cup_radius": 0.1})


def test_power_defaults_are_the_tuned_ones_and_blind_shares_their_sigma(task):
    from wamctl.tasks import _tuning

    hyper = task.default_hyper("power")
    assert len(hyper["sigma"]) == 7 * 31
    tuned = _tuning()["ballcup"]["power"]["chosen"]       # shipped in tasks/tuning.json
    assert tuned and hyper == tuned
    assert task.default_hyper("blind") == {"sigma": hyper["sigma"]}


def test_without_a_tuning_entry_power_falls_back_to_the_paper_s_exploration(monkeypatch):
    """A task file without a ``ballcup``/``power`` entry (a new demonstration being tuned)
    gets PoWER with the paper's per-joint exploration for its own basis count."""
    import wamctl.tasks as tasks_module
    from wamctl.tasks.ballcup import power_hyper

    monkeypatch.setattr(tasks_module, "_tuning", lambda: {})
    fresh = tasks.load_task("ballcup")
    try:
        assert fresh.default_hyper("power") == power_hyper(31)
        assert fresh.default_hyper("blind") == {"sigma": power_hyper(31)["sigma"]}
    finally:
        fresh.close()
