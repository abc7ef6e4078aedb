"""``wamctl learn ballcup --init RUN_DIR`` and ``--randomize NAME|FILE``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from wamctl.cli import main
from wamctl.drivers.sim import MujocoBackend
from wamctl.drivers.sim.reality import load_reality
from wamctl.drivers.sim.reality.randomize import RealityDraws, draw_seed
from wamctl.store import RunStore
from wamctl.transfer import stored_policy


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _learn(*args: str) -> dict:
    return main(["learn", "ballcup", "--blind", "0", *args])


@pytest.fixture(scope="module")
def source_run(tmp_path_factory):
    """A short CMA-ES run (its step size adapts, so its exploration is not its initial one)."""
    path = tmp_path_factory.mktemp("runs") / "source"
    assert main(["learn", "ballcup", "--method", "cmaes", "--rollouts", "22", "--blind", "0",
                 "--eval-every", "22", "--run-dir", str(path)]) == 0
    return path


def test_the_stored_policy_is_the_replayed_learner_and_learner_npz_agrees(source_run):
    policy = stored_policy(source_run)
    arrays, meta = RunStore.open(source_run).read_learner()
    np.testing.assert_allclose(policy.mean, arrays["mean"], atol=1e-9)
    assert policy.rollouts == 22 and policy.method == "cmaes"
    initial = RunStore.open(source_run).config["hyper"]["sigma"]
    assert policy.exploration["sigma"] != pytest.approx(initial)   # adapted after the first generation (20 rollouts)
    from wamctl.dmp import DMP
    from wamctl.store import Demonstration
    from wamctl.tasks.ballcup import DEFAULT_DEMO
    assert np.abs(policy.mean - DMP.from_dict(Demonstration.load(DEFAULT_DEMO).dmp).get_params()).max() > 1.0


def test_init_starts_from_the_learned_mean_and_its_exploration(source_run, capsys):
    assert _learn("--method", "cmaes", "--rollouts", "2", "--init", str(source_run), "--run-dir", "b") == 0
    policy = stored_policy(source_run)
    new = RunStore.open("b")
    np.testing.assert_allclose(new.read_rollout(0).params, policy.mean, atol=1e-12)   # rollout 0: that policy
    assert new.config["hyper"]["sigma"] == pytest.approx(policy.exploration["sigma"])
    assert new.config["init"] == {"run_dir": str(source_run), "method": "cmaes", "rollouts": 22,
                                  "exploration": ["sigma"]}
    # resumable as any run: nothing more on the command line
    assert main(["learn", "ballcup", "--resume", "b", "--rollouts", "3"]) == 0
    assert RunStore.open("b").record_indices() == [0, 1, 2, 3]


def test_init_with_another_learner_or_sigma_keeps_its_own_exploration(source_run):
    assert _learn("--rollouts", "1", "--init", str(source_run), "--run-dir", "p") == 0
    config = RunStore.open("p").config
    assert config["method"] == "power" and config["init"]["exploration"] == []
    assert len(config["hyper"]["sigma"]) == stored_policy(source_run).mean.size
    np.testing.assert_allclose(RunStore.open("p").read_rollout(0).params, stored_policy(source_run).mean)


@pytest.mark.parametrize(("args", "needle"), [
    (["--init", "nowhere"], "--init"),
    (["--init", "SRC", "--demo", "demo.npz"], "--demo"),
    (["--randomize", "nominal"], "ranges"),
    (["--randomize", "lab", "--reality", "lab"], "--randomize"),
    (["--randomize", "lab", "--backend", "can", "-i", "virtual", "-c", "x"], "--randomize"),
    (["--randomize", "nosuch"], "--randomize, value 'nosuch'"),
])
def test_bad_transfer_options_exit_2_naming_them(source_run, capsys, args, needle):
    from wamctl.tasks.ballcup import DEFAULT_DEMO

    (source_run.parent / "demo.npz").write_bytes(DEFAULT_DEMO.read_bytes())
    args = [str(source_run.parent / "demo.npz") if a == "demo.npz" else a for a in args]
    args = [str(source_run) if a == "SRC" else a for a in args]
    assert _learn("--rollouts", "1", *args) == 2
    assert needle in capsys.readouterr().err
    assert not list(RunStore.open(source_run).path.parent.glob("runs"))


def test_init_and_randomize_are_run_options_resume_refuses(source_run, capsys):
    assert main(["learn", "ballcup", "--resume", str(source_run), "--init", str(source_run)]) == 2
    assert "--init" in capsys.readouterr().err


def test_randomised_backend_draws_a_new_arm_at_every_reset_reproducibly():
    lab = load_reality("lab")
    draws = RealityDraws(lab, 3)
    a, b = MujocoBackend(reality=draws.to_dict()), MujocoBackend(reality=draws.to_dict())
    a.open()
    b.open()
    seen = []
    for k in range(1, 4):
        a.reset()
        b.reset()
        ra, rb = a.describe()["reality"], b.describe()["reality"]
        assert ra == rb == draws.reality(k).to_dict(record=True)
        assert a.describe()["randomize"] == {"profile": "lab", "seed": 3, "draw": k}
        seen.append(json.dumps(ra["values"]))
        masses = a.model.body_mass[1:9].copy()
        assert not np.array_equal(masses, MujocoBackend().model.body_mass[1:9])
    assert len(set(seen)) == 3                                           # every reset another arm
    assert draws.reality(2).seed == draw_seed(3, 2) != draw_seed(4, 2)   # the run's seed matters
    a.close()
    b.close()


def test_a_randomised_run_records_its_draws_and_learns(capsys):
    assert _learn("--rollouts", "2", "--randomize", "lab", "--seed", "5", "--run-dir", "r") == 0
    backend = RunStore.open("r").config["backend"]
    assert backend["reality"]["format"] == "wamctl.reality-draws/1" and backend["reality"]["seed"] == 5
    assert backend["reality"]["profile"]["ranges"]
