"""``wamctl learn|play|teach`` end to end, including kill -9 and resume."""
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

from wamctl.cli import main
from wamctl.store import Demonstration, RunStore
from wamctl.tasks.ballcup import DEFAULT_DEMO

REPO = Path(__file__).resolve().parents[1]
#: Rollouts of the end-to-end runs (each ~0.2 s).
N = 8


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _wamctl(*args: str, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "wamctl", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> Path:
    """An uninterrupted run of N rollouts, seed 3."""
    root = tmp_path_factory.mktemp("full")
    proc = _wamctl("learn", "ballcup", "--rollouts", str(N), "--seed", "3", "--run-dir", "run", cwd=root)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return root / "run"


def test_learn_writes_the_run_directory(full_run):
    store = RunStore.open(full_run)
    summary = store.read_summary()
    records = store.rollouts()
    assert summary["seed"] == 3 and summary["n_rollouts"] == N and len(records) == N + 1   # and rollout 0
    assert summary["returns"] == [float(np.sum(r.rewards)) for r in records]
    assert summary["success"] == [r.meta["success"] for r in records]
    first = summary["first_success"]
    assert first is None or (summary["success"][first] and not any(summary["success"][:first]))
    for r in records:
        assert {"t", "q", "dq", "tau", "ball", "params", "rewards"} <= set(r.arrays)
        assert r.arrays["q"].shape == (r.arrays["t"].size, 7)
        assert "tick_us" in r.meta["stats"]
    from wamctl.dmp import DMP

    np.testing.assert_array_equal(records[0].params, DMP.from_dict(Demonstration.load(DEFAULT_DEMO).dmp).get_params())
    assert (full_run / "returns.png").read_bytes()[:4] == b"\x89PNG"
    config = json.loads((full_run / "config.json").read_text())
    assert len(config["hyper"]["sigma"]) == 7 * 31 and config["task_options"]["dmp"]["n_basis"] == 31
    assert config["task_options"]["episode"]["hold"] == 1.0 and config["task_options"]["episode"]["attempts"] == 3
    assert config["backend"]["scene"]["name"] == "ballcup"      # a named, JSON-able scene
    assert summary["lost_attempts"] == 0 and summary["failed"] == []
    evaluations = store.read_evaluations()
    assert [e["after"] for e in evaluations] == [0, 5] and summary["evaluations"] == evaluations
    assert {"first_success", "consistent_success", "blind_first_success"} <= set(summary)
    blind = RunStore.open(full_run / "blind")
    assert blind.record_indices() == list(range(1, N + 1)) and len(summary["blind"]["returns"]) == N


def test_kill_9_then_resume_equals_the_uninterrupted_run(tmp_path, full_run):
    proc = _wamctl("learn", "ballcup", "--rollouts", str(N), "--seed", "3", "--run-dir", "run", cwd=tmp_path)
    rollouts = tmp_path / "run" / "rollouts"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if rollouts.is_dir() and len(list(rollouts.glob("0*.npz"))) >= 3:
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    before = {p.name: p.read_bytes() for p in rollouts.glob("0*.npz")}
    assert 3 <= len(before) < N, "the run was not killed mid-way"
    resumed = _wamctl("learn", "ballcup", "--resume", "run", cwd=tmp_path)
    out, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err
    for name, data in before.items():  # earlier records untouched
        assert (rollouts / name).read_bytes() == data
    got = RunStore.open(tmp_path / "run").read_summary()
    want = RunStore.open(full_run).read_summary()
    assert got["returns"] == want["returns"] and got["success"] == want["success"]
    assert got["first_success"] == want["first_success"] and got["evaluations"] == want["evaluations"]
    assert got["blind"] == want["blind"]
    a = np.load(tmp_path / "run" / "learner.npz")["mean"]
    b = np.load(full_run / "learner.npz")["mean"]
    np.testing.assert_array_equal(a, b)


def test_a_damaged_record_stops_resume_with_exit_2(tmp_path, full_run, capsys):
    import shutil

    shutil.copytree(full_run, tmp_path / "run")
    victim = tmp_path / "run" / "rollouts" / "00004.npz"
    victim.write_bytes(victim.read_bytes()[:1000])
    assert main(["learn", "ballcup", "--resume", str(tmp_path / "run"), "--rollouts", str(N + 1)]) == 2
    assert "00004.npz" in capsys.readouterr().err


def test_resume_refuses_new_settings_and_create_refuses_an_old_run(full_run, capsys):
    before = {p: p.read_bytes() for p in full_run.rglob("*") if p.is_file()}
    assert main(["learn", "ballcup", "--resume", str(full_run), "--sigma", "5"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["learn", "ballcup", "--resume", str(full_run), "--seed", "4"]) == 2
    assert "--seed" in capsys.readouterr().err
    assert main(["learn", "ballcup", "--resume", str(full_run), "--rollouts", str(N - 2)]) == 2
    assert f"has {N} learning rollouts already" in capsys.readouterr().err
    assert main(["learn", "reach", "--resume", str(full_run)]) == 2
    assert "learns 'ballcup'" in capsys.readouterr().err
    assert main(["learn", "ballcup", "--run-dir", str(full_run), "--rollouts", "1"]) == 2
    assert {p: p.read_bytes() for p in full_run.rglob("*") if p.is_file()} == before   # nothing changed


def test_play_replays_the_best_rollout_exactly(full_run, capsys):
    summary = RunStore.open(full_run).read_summary()
    assert main(["play", str(full_run)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["return"] == summary["best_return"] and out["bit_exact"] is True
    assert main(["play", str(full_run / "rollouts" / "00002.npz")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["return"] == summary["returns"][2] and out["bit_exact"] is True
    assert main(["play", str(full_run), "--policy", "final"]) == 0
    assert json.loads(capsys.readouterr().out)["policy"].startswith("final mean after 8")


def test_play_refuses_a_replay_that_is_not_the_record(tmp_path, full_run, capsys):
    """A record the simulation does not reproduce (here: its logged ball path edited)
    is not shown as if it were that rollout: exit 1, naming where they part."""
    import shutil

    from wamctl.store import npz_bytes, read_npz

    shutil.copytree(full_run, tmp_path / "run")
    path = tmp_path / "run" / "rollouts" / "00003.npz"
    arrays, meta = read_npz(path)
    arrays["ball"][500:, 0] += 1e-3
    path.write_bytes(npz_bytes(arrays, meta))
    assert main(["play", str(path)]) == 1
    err = capsys.readouterr().err
    assert "does not reproduce the record" in err and "ball differs from tick 500" in err


def test_play_the_demonstration_is_the_imitation(capsys):
    assert main(["play", str(DEFAULT_DEMO)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["policy"].startswith("imitation") and not out["success"] and out["return"] > 0
    assert 0.04 < out["miss_m"] < 0.10      # several centimetres, as Kober & Peters' robot


def _egl_available() -> str | None:
    probe = subprocess.run([sys.executable, "-c", "import os; os.environ['MUJOCO_GL']='egl'; import mujoco;"
                            "m=mujoco.MjModel.from_xml_string('<mujoco/>'); mujoco.Renderer(m, 8, 8)"],
                           capture_output=True, text=True, timeout=60)
    return None if probe.returncode == 0 else (probe.stderr.strip().splitlines() or ["?"])[-1]


def test_play_video_gif(tmp_path):
    reason = _egl_available()
    if reason is not None:
        pytest.skip(f"EGL offscreen rendering unavailable: {reason}")
    proc = _wamctl("play", str(DEFAULT_DEMO), "--video", "out.gif", "--fps", "10", cwd=tmp_path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "out.gif")
    info = json.loads(out)
    assert frames.shape[0] == info["frames"] > 30 and frames.shape[1:3] == (480, 640)
    assert frames.std() > 5  # not a blank picture
    assert "rendering" in err and "encoding" in err     # progress on stderr, not silence
    caption = frames[:, 4:48, :200].astype(float)       # the text box in the top-left corner
    assert (caption.max(axis=(1, 2, 3)) > 200).all() and (caption.min(axis=(1, 2, 3)) < 40).all()


def test_play_video_mp4(tmp_path):
    """The [video] extra (in [test]) writes MP4 through imageio-ffmpeg. (Without it the
    command names the extra: tests/test_extras.py hides the module to check that.)"""
    reason = _egl_available()
    if reason is not None:
        pytest.skip(f"EGL offscreen rendering unavailable: {reason}")
    proc = _wamctl("play", str(DEFAULT_DEMO), "--video", "out.mp4", "--fps", "10", cwd=tmp_path)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "out.mp4", extension=".mp4")
    info = json.loads(out)
    assert frames.shape[0] == info["frames"] > 30 and frames.shape[1:3] == (480, 640)
    assert frames.std() > 5 and (tmp_path / "out.mp4").read_bytes()[4:8] == b"ftyp"


def test_teach_in_simulation_reproduces_the_built_in_demo(tmp_path, capsys):
    """`wamctl teach --backend sim` is the path that made tasks/ballcup/demo.npz."""
    assert main(["teach", "--backend", "sim", "--out", str(tmp_path / "demo.npz")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_params"] == 7 * 31
    fresh, shipped = Demonstration.load(tmp_path / "demo.npz"), Demonstration.load(DEFAULT_DEMO)
    stale = "tasks/ballcup/demo.npz is stale: regenerate it with tools/make_ballcup_demo.py"
    np.testing.assert_array_equal(fresh.q, shipped.q, err_msg=stale)
    # the fit is a least-squares solve: its last bits depend on the BLAS kernel of the CPU
    fresh_dmp, shipped_dmp = dict(fresh.dmp), dict(shipped.dmp)
    np.testing.assert_allclose(fresh_dmp.pop("weights"), shipped_dmp.pop("weights"), rtol=1e-9, atol=1e-9,
                               err_msg=stale)
    assert fresh_dmp == shipped_dmp, stale
    first, last = fresh.meta["cut"]
    assert 0 < first < last < fresh.times.size - 1  # cut at rest on both ends
    # the imitation's error per joint is reported, and it is the DMP's against the recording:
    # small (31 bases fit a smooth swing), not zero (a fit, not a copy)
    rms = np.array(report["imitation_rms_rad"])
    assert rms.shape == (7,) and np.all(rms > 1e-5) and np.all(rms < 0.1), rms


def test_nothing_is_written_when_the_backend_cannot_start(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["learn", "ballcup", "--view", "--rollouts", "1", "--run-dir", str(tmp_path / "run")]) == 1
    assert "display" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_learn_reach_with_enac_writes_a_run_and_resumes_after_kill_9(tmp_path):
    """Every task learns through the same episode stack: a closed-form task with a
    batch learner is stored, killed and resumed like Ball-in-a-Cup."""
    n = 400
    full = _wamctl("learn", "reach", "--method", "enac", "--rollouts", str(n), "--seed", "2", "--run-dir", "full",
                   cwd=tmp_path)
    assert full.wait(timeout=120) == 0, full.stderr.read()
    proc = _wamctl("learn", "reach", "--method", "enac", "--rollouts", str(n), "--seed", "2", "--run-dir", "run",
                   cwd=tmp_path)
    rollouts = tmp_path / "run" / "rollouts"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if rollouts.is_dir() and len(list(rollouts.glob("0*.npz"))) >= 50:
            break
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    killed_at = len(list(rollouts.glob("0*.npz")))
    assert 50 <= killed_at < n + 1, "the run was not killed mid-way"
    resumed = _wamctl("learn", "reach", "--resume", "run", cwd=tmp_path)
    out, err = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, err
    got, want = (RunStore.open(tmp_path / d).read_summary() for d in ("run", "full"))
    assert got["returns"] == want["returns"] and got["evaluations"] == want["evaluations"]
    assert got["first_success"] is None and json.loads(out)["method"] == "enac"
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["task"] == "reach" and config["method"] == "enac" and config["backend"] is None


def test_learn_options_of_another_task_are_refused(capsys):
    assert main(["learn", "reach", "--sigma", "5"]) == 2
    assert "Ball-in-a-Cup option" in capsys.readouterr().err
    assert main(["learn", "swingup", "--backend", "can"]) == 2
    assert "closed form" in capsys.readouterr().err
    assert not Path("runs").exists()


def test_play_view_under_xvfb_replays_the_record_exactly(tmp_path, full_run):
    """The viewer (MuJoCo's passive viewer on a virtual display) shows the stored
    rollout itself: lockstep simulation paced to the wall clock, checked against
    the record. (A simulation paced *by* the wall clock ran other periods and
    showed another rollout: a 20 cm miss instead of the stored catch.)"""
    import shutil

    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("Xvfb is not installed")
    display = f":{90 + os.getpid() % 100}"
    server = subprocess.Popen([xvfb, display, "-screen", "0", "1920x1080x24"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        env = dict(os.environ, PYTHONPATH=str(REPO), DISPLAY=display, MUJOCO_GL="glfw")
        done = subprocess.run([sys.executable, "-m", "wamctl", "play", str(full_run), "--view"], cwd=tmp_path,
                              env=env, capture_output=True, text=True, timeout=180)
    finally:
        server.terminate()
        server.wait(timeout=10)
    if done.returncode != 0 and "could not open the MuJoCo viewer" in done.stderr:
        pytest.skip(f"no GL on the virtual display: {done.stderr.strip()[-200:]}")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["bit_exact"] is True
    assert out["return"] == RunStore.open(full_run).read_summary()["best_return"]


def test_a_benchmark_run_on_seed_k_is_wamctl_learn_seed_k(full_run):
    """`wamctl bench learning --seeds 3-3` runs what `wamctl learn --seed 3` ran, rollout for
    rollout (the benchmark only keeps no records and evaluates at more points)."""
    from wamctl.experiment import make_specs, run_learning
    from wamctl.tasks import load_task

    task = load_task("ballcup")
    spec = make_specs("ballcup", ["power"], {"power": task.default_hyper("power")}, runs=1, rollouts=N, seed=0,
                      n_eval=3, eval_every=5, seeds=[3])[0]
    result = run_learning(spec)
    summary = RunStore.open(full_run).read_summary()
    assert result.summary["returns"] == summary["returns"]
    assert result.summary["first_success"] == summary["first_success"]
    scheduled = [e for e in result.summary["evaluations"] if e["scheduled"]]
    assert [e["value"] for e in scheduled] == [e["value"] for e in summary["evaluations"]]


def test_a_noisy_lab_is_seeded_per_rollout_and_evaluated_from_noisy_starts(tmp_path, capsys):
    args = ["learn", "ballcup", "--world-noise", "lab", "--rollouts", "2", "--blind", "0", "--eval-every", "2",
            "--seed", "5"]
    assert main([*args, "--run-dir", str(tmp_path / "a")]) == 0
    assert main([*args, "--run-dir", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    a, b = RunStore.open(tmp_path / "a"), RunStore.open(tmp_path / "b")
    assert a.read_summary()["returns"] == b.read_summary()["returns"]       # reproducible per seed
    seeds = [r.meta["world_seed"] for r in a.rollouts()]
    assert all(isinstance(s, int) for s in seeds) and len(set(seeds)) == 3
    evaluations = a.read_evaluations()
    assert [e["after"] for e in evaluations] == [0, 2] and all(len(e["noisy"]) == 3 for e in evaluations)
    assert a.config["world_noise"] is True and a.config["task_options"]["world_noise"]["start_jitter"] > 0
    assert main(["learn", "ballcup", "--world-noise", "lab", "--backend", "can", "--rollouts", "1"]) == 2
    assert "world noise is simulated" in capsys.readouterr().err


def test_a_run_stopped_by_a_fault_says_how_to_continue_it(tmp_path, capsys, monkeypatch):
    """Every stop that can be resumed names the command that resumes it."""
    from wamctl import episodes
    from wamctl.errors import BackendError

    def stop(self, total):
        raise BackendError("the rollout was stopped 3 times in a row by faults that are not the motion's")

    monkeypatch.setattr(episodes.EpisodeManager, "run", stop)
    run = tmp_path / "run"
    assert main(["learn", "reach", "--rollouts", "2", "--run-dir", str(run)]) == 1
    err = capsys.readouterr().err
    assert f"continue with --resume {run}" in err and "stopped 3 times in a row" in err
    assert (run / "config.json").is_file()
