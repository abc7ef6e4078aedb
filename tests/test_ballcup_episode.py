"""One Ball-in-a-Cup rollout: determinism, the shipped demo's near miss, faults, the hardware start."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from can_rig import can_rig

from wamctl import robot
from wamctl.backend import Backend, BackendFault, create_backend
from wamctl.dmp import DMP
from wamctl.dynamics import ArmDynamics
from wamctl.episodes import EpisodeManager
from wamctl.errors import BackendError
from wamctl.learners import make_learner
from wamctl.store import Demonstration, RunStore
from wamctl.tasks.ballcup import DEFAULT_DEMO
from wamctl.tasks.ballcup.episode import BallCupEpisode, EpisodeSettings, simulated_episode
from wamctl.tasks.ballcup.scene import BallCupConfig, build_spec


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def episode():
    ep, _ = simulated_episode()
    yield ep
    ep.backend.close()


@pytest.fixture(scope="module")
def imitation(episode):
    return episode.run_episode(episode.dmp.get_params())


def test_imitation_misses_by_a_few_centimetres(imitation):
    """The built-in demonstration: near the cup, not in (as Kober & Peters' robot)."""
    assert not imitation.failed and not imitation.success
    assert 0.02 < imitation.info["miss_m"] < 0.10
    assert 0.3 < imitation.ret < 0.97
    assert np.count_nonzero(imitation.rewards) == 1
    assert imitation.ret == pytest.approx(np.exp(-100 * imitation.info["miss_m"] ** 2), abs=2e-3)


def test_rollouts_are_deterministic_and_independent_of_history(episode, imitation):
    rng = np.random.default_rng(5)
    episode.run_episode(episode.dmp.get_params() + rng.normal(0, 30, imitation.arrays["q"].shape[1] * 31))
    again = episode.run_episode(episode.dmp.get_params())
    np.testing.assert_array_equal(again.rewards, imitation.rewards)
    np.testing.assert_array_equal(again.arrays["ball"], imitation.arrays["ball"])


def test_learner_rewards_fold_the_hold_into_the_last_step(episode, imitation):
    learner = imitation.learner_rewards
    assert learner.shape == (episode.dmp.n_steps,)
    assert learner.sum() == pytest.approx(imitation.ret)
    tick = imitation.info["crossing_tick"]
    expected = tick if tick < episode.dmp.n_steps else episode.dmp.n_steps - 1
    assert learner[expected] == pytest.approx(imitation.ret)


def test_logs_are_aligned_the_ball_starts_under_the_cup(episode, imitation):
    q, ball, rim = imitation.arrays["q"], imitation.arrays["ball"], imitation.arrays["rim"]
    assert q.shape[0] == ball.shape[0] == rim.shape[0] == episode.n_ticks
    np.testing.assert_allclose(q[0], episode.dmp.y0, atol=1e-6)
    config = BallCupConfig()
    drop = rim[0, 2] - ball[0, 2]
    hang = config.cup_depth + config.cup_base + config.string_length + config.ball_radius
    assert drop == pytest.approx(hang, abs=0.01)  # the cup is nearly upright at y0


def test_an_unstable_simulation_fails_every_rollout_and_is_reported(tmp_path):
    """A destabilised string (no damping, no armature): each rollout is detected
    as unstable, gets reward 0 and is stored as failed, never as data."""
    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    unstable = BallCupConfig(string_damping=0.0, string_armature=0.0, string_mass=2e-4)
    with create_backend("sim", scene=build_spec(unstable)) as backend:
        runner = BallCupEpisode(backend, dmp, unstable)
        store = RunStore.create(tmp_path / "run", {})
        learner = make_learner("power", dmp.get_params(), structure=dmp.structure(), seed=0, sigma=10.0)
        summary = EpisodeManager(runner, learner, store).run(3)
    assert summary.failed == [0, 1, 2, 3]        # rollout 0 (the imitation) too
    assert summary.returns == [0.0] * 4 and not any(summary.success)
    for record in store.rollouts():
        assert record.meta["failed"] and record.meta["fault"]["quantity"] == "unstable"
        assert "unstable" in record.meta["fault"]["message"]
        assert not record.rewards.any()
    assert learner.mean == pytest.approx(dmp.get_params())  # nothing was learned from them


class SimAsRobot(Backend):
    """The simulated physics behind the plain Backend interface only (no reset):
    what a real arm offers, so the hardware start path runs."""

    name = "sim-as-robot"

    def __init__(self, inner: Backend) -> None:
        super().__init__(inner.period)
        self.inner = inner
        self.lockstep = inner.lockstep

    def _open(self) -> None:
        self.inner.open()

    def _activate(self) -> None:
        self.inner.activate()

    def _deactivate(self) -> None:
        self.inner.deactivate()

    def _close(self) -> None:
        self.inner.close()

    def read(self):
        state = self.inner.read()
        self.fault = self.inner.fault
        return state

    def write(self, tau):
        status = self.inner.write(tau)
        self.fault = self.inner.fault
        return status

    def ball_position(self):
        return self.inner.ball_position()


def test_hardware_start_moves_to_y0_and_waits_for_a_still_ball():
    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    inner = create_backend("sim", scene=build_spec())
    with SimAsRobot(inner) as robot_like:
        inner.reset(robot.START + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.05]))  # J7 off
        runner = BallCupEpisode(robot_like, dmp)
        info = runner.go_to_start()
        assert info["start"] == "move" and info["settle_s"] >= 0.5
        # the hold's integral took up the cup and ball, which the arm-only
        # feed-forward omits (a plain PD hold sags ~9 mrad on J6)
        np.testing.assert_allclose(robot_like.read().q, dmp.y0, atol=runner.settings.start_tolerance)
        impatient = BallCupEpisode(robot_like, dmp, settings=EpisodeSettings(ball_still_speed=1e-9,
                                                                             settle_timeout=0.6))
        with pytest.raises(BackendError, match="did not settle at the start pose.*the ball moving"):
            impatient.go_to_start()


def test_a_still_ball_is_told_from_a_swinging_one_through_a_noisy_tracker():
    """The hardware start's still-ball test: 1 mm of tracker noise on a hanging ball passes
    (differentiated per tick it read as ~0.7 m/s and never passed); a 40 cm pendulum swinging
    at 0.05 m/s peak does not; one at 0.01 m/s does."""
    from wamctl.tasks.ballcup.episode import ball_is_still

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 0.5, 0.002)
    hanging = np.array([0.6, 0.0, 0.4]) + rng.normal(0.0, 1e-3, (t.size, 3))
    assert ball_is_still(hanging, 0.02, 0.5)
    omega = np.sqrt(9.81 / 0.4)
    for peak, still in ((0.05, False), (0.01, True)):
        swing = np.zeros((t.size, 3))
        swing[:, 0] = peak / omega * np.sin(omega * t)
        assert ball_is_still(swing, 0.02, 0.5) is still, peak
    assert not ball_is_still(hanging[:1], 0.02, 0.5)
    assert not ball_is_still(np.full((10, 3), np.nan), 0.02, 0.5)


def test_the_hardware_start_begins_with_a_noisy_ball_tracker():
    """With the lab tracker's 1 mm noise on every reading the start still finds the ball
    still and begins (the per-tick speed test waited until its timeout)."""
    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    inner = create_backend("sim", scene=build_spec())
    rng = np.random.default_rng(0)
    with SimAsRobot(inner) as robot_like:
        exact = robot_like.ball_position
        robot_like.ball_position = lambda: exact() + rng.normal(0.0, 1e-3, 3)
        inner.reset(robot.START)
        info = BallCupEpisode(robot_like, dmp, settings=EpisodeSettings(settle_timeout=5.0)).go_to_start()
        assert info["start"] == "move" and info["settle_s"] < 5.0


def glitch(backend: Backend, when, kind: str = "late_reply") -> list[int]:
    """Make ``backend.read`` report a ``kind`` fault on the reads ``when(n)`` picks
    (n counts reads from 1); returns the reads that faulted."""
    original, count, hits = backend.read, [0], []

    def read():
        count[0] += 1
        state = original()
        if when(count[0]):
            hits.append(count[0])
            backend.fault = BackendFault(kind, f"injected {kind}")
        return state

    backend.read = read
    return hits


def test_a_transient_fault_repeats_the_rollout_with_the_same_parameters(imitation):
    """A late reply says nothing about θ: the rollout runs again, and (a simulator
    being deterministic) scores exactly what it scores undisturbed."""
    ep, _ = simulated_episode()
    said = []
    ep.notify = said.append
    try:
        hits = glitch(ep.backend, lambda n: n == 400)
        result = ep.run_episode(ep.dmp.get_params())
    finally:
        ep.backend.close()
    assert hits == [400] and not result.failed
    (lost,) = result.info["lost_attempts"]
    assert lost["attempt"] == 1 and lost["phase"] == "movement" and lost["quantity"] == "late_reply"
    assert len(said) == 1 and "same parameters again" in said[0]
    np.testing.assert_array_equal(result.rewards, imitation.rewards)


def test_a_lost_attempt_is_a_warning_of_the_episode_logger_by_default(caplog):
    """Without a ``notify``, the operator's sentence goes through logging (stderr under
    the command line, an application's own handlers otherwise), never a bare print."""
    ep, _ = simulated_episode()
    try:
        glitch(ep.backend, lambda n: n == 400)
        with caplog.at_level(logging.WARNING, logger="wamctl"):
            result = ep.run_episode(ep.dmp.get_params())
    finally:
        ep.backend.close()
    assert not result.failed and len(result.info["lost_attempts"]) == 1
    (record,) = [r for r in caplog.records if r.name == "wamctl.tasks.ballcup.episode"]
    assert record.levelno == logging.WARNING and "same parameters again" in record.getMessage()


def test_any_fault_in_the_start_phase_is_retried():
    """The move to y0 and the hold run no parameters: even a fault that would fail a
    movement (here a backend fault of kind 'unstable') only repeats the start."""
    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    inner = create_backend("sim", scene=build_spec())
    with SimAsRobot(inner) as robot_like:
        inner.reset(robot.START)
        hits = glitch(robot_like, lambda n: n == 200, kind="unstable")
        runner = BallCupEpisode(robot_like, dmp, notify=lambda _: None)
        result = runner.run_episode(dmp.get_params())
    assert hits == [200] and not result.failed
    (lost,) = result.info["lost_attempts"]
    assert lost["phase"] == "start" and lost["quantity"] == "unstable"


def test_a_fault_of_the_motion_is_a_failed_rollout_not_a_retry():
    ep, _ = simulated_episode()
    try:
        glitch(ep.backend, lambda n: n == 400, kind="unstable")
        result = ep.run_episode(ep.dmp.get_params())
    finally:
        ep.backend.close()
    assert result.failed and result.ret == 0.0 and "lost_attempts" not in result.info
    assert result.info["fault"]["quantity"] == "unstable"


def test_a_rollout_lost_in_every_attempt_stops_the_run():
    ep, _ = simulated_episode()
    ep.notify = lambda _: None
    try:
        hits = glitch(ep.backend, lambda n: n % 1000 == 0, kind="puck_silent")
        with pytest.raises(BackendError, match="3 times in a row"):
            ep.run_episode(ep.dmp.get_params())
    finally:
        ep.backend.close()
    assert len(hits) == EpisodeSettings().attempts


def test_the_hold_integral_is_what_brings_the_arm_to_y0():
    """Cross-check of the hardware start: a plain PD hold of y0 sags by several
    mrad under the cup and ball; the integral hold (with its friction compensation:
    the joints' dry friction makes the loop creep slowly) is within the start
    tolerance after 5 s."""
    from wamctl.controllers import JointTracking, PoseHold, TrajectoryReference
    from wamctl.loop import ControlLoop

    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    with create_backend("sim", scene=build_spec()) as sim:
        errors = {}
        for name in ("pd", "pi"):
            sim.deactivate()
            sim.reset(dmp.y0)
            loop = ControlLoop(sim, ArmDynamics())
            hold = (JointTracking(loop.dynamics, TrajectoryReference(dmp.y0[None, :])) if name == "pd"
                    else PoseHold(loop.dynamics, dmp.y0))
            loop.run(hold, 2500).raise_for_fault()       # 5 s
            errors[name] = float(np.max(np.abs(sim.read().q - dmp.y0)))
    assert errors["pd"] > 3e-3 and errors["pi"] < EpisodeSettings().start_tolerance, errors


def test_the_hardware_start_waits_for_the_ball_to_hang_below_the_cup():
    """A caught ball must be taken out before the next rollout (it would score 0 and
    count as a success): the start says so, and gives up naming it."""
    import mujoco

    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    inner = create_backend("sim", scene=build_spec())
    with SimAsRobot(inner) as robot_like:
        inner.reset(dmp.y0)
        model, data = inner.model, inner.data
        string = [j for j in range(model.njnt) if not model.joint(j).name.startswith("j")]
        data.qpos[model.jnt_qposadr[string[0]]] = np.pi          # the ball up in the cup
        mujoco.mj_forward(model, data)
        said = []
        runner = BallCupEpisode(robot_like, dmp, settings=EpisodeSettings(settle_timeout=1.0),
                                notify=said.append)
        with pytest.raises(BackendError, match="take the ball out of the cup"):
            runner.go_to_start()
        assert len(said) == 1 and "not hanging below the cup" in said[0]


def test_a_backend_without_a_ball_is_refused():
    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    with create_backend("sim") as plain:  # the stand scene: no ball
        with pytest.raises(BackendError, match="ball"):
            BallCupEpisode(plain, dmp).run_episode(dmp.get_params())


def test_dmp_period_must_match_the_backend():
    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    with create_backend("sim", period=0.001, scene=build_spec()) as backend:
        with pytest.raises(ValueError, match="period"):
            BallCupEpisode(backend, dmp)


def test_the_outcome_does_not_hinge_on_the_physics_step(imitation):
    """At half the scene's 1 ms MuJoCo step the imitation misses by the same few
    centimetres (the study's advice: check the result against a finer step)."""
    fine, _ = simulated_episode(physics_dt=0.0005)
    try:
        result = fine.run_episode(fine.dmp.get_params())
    finally:
        fine.backend.close()
    assert fine.backend.describe()["physics_dt_s"] == 0.0005
    assert not result.failed and not result.success
    assert result.info["miss_m"] == pytest.approx(imitation.info["miss_m"], abs=0.015)


def test_world_noise_is_seeded_per_rollout_and_repeated_with_its_attempt():
    """A noisy lab: the same θ and world seed give the same rollout; another seed
    another one; no seed the exact world. A repeated attempt meets the same world."""
    from wamctl.tasks.ballcup.world import WorldNoise

    ep, _ = simulated_episode(world_noise=WorldNoise())
    ep.notify = lambda _: None
    theta = ep.dmp.get_params()
    try:
        exact = ep.run_episode(theta)
        a = ep.run_episode(theta, world_seed=5)
        b = ep.run_episode(theta, world_seed=5)
        c = ep.run_episode(theta, world_seed=6)
        glitch(ep.backend, lambda n: n == 300)
        retried = ep.run_episode(theta, world_seed=5)
    finally:
        ep.backend.close()
    np.testing.assert_array_equal(a.arrays["ball"], b.arrays["ball"])
    assert a.info["world_seed"] == 5 and exact.info["world_seed"] is None
    assert not np.array_equal(a.arrays["q"], c.arrays["q"]) and not np.array_equal(a.arrays["q"], exact.arrays["q"])
    jitter = np.abs(a.arrays["q"][0] - exact.arrays["q"][0])
    assert 0 < jitter.max() < 6 * WorldNoise().start_jitter           # the start is jittered, a little
    assert retried.info["lost_attempts"] and np.array_equal(retried.arrays["ball"], a.arrays["ball"])


def test_world_noise_needs_a_simulator():
    from wamctl.tasks.ballcup.world import WorldNoise

    demo = Demonstration.load(DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    inner = create_backend("sim", scene=build_spec())
    with SimAsRobot(inner) as robot_like, pytest.raises(ValueError, match="world noise is simulated"):
        BallCupEpisode(robot_like, dmp, world_noise=WorldNoise())


@pytest.mark.wallclock
def test_an_episode_over_can_takes_the_ball_from_udp_only():
    """The same episode code on the CAN backend against the virtual WAM (MuJoCo
    behind the pucks, ball-in-a-cup scene, ball positions over loopback UDP): the
    start is a Ruckig move plus a wait for a still ball, and the ball path comes
    from the UDP stream. The loop runs on the wall clock here, so on a busy machine
    the rollout may trip a limit; then it must be reported as failed with zero reward."""
    import socket

    from wamctl.drivers.can import MujocoArm
    from wamctl.drivers.sim.arm import BallAssistant

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    # 100 Hz, not 500: with the pucks, the string and the ball simulated by a Python
    # thread of this process a tick takes a few ms, and a loop whose ticks overrun
    # its period is stopped (wamctl.stall). The DMP is integrated at
    # the same step.
    period = 0.01
    # a light string (5 segments, no string contacts): the emulator thread shares this
    # process and a shared host; what is tested is where the episode's ball comes from
    light = BallCupConfig(n_segments=5, string_contacts=False)
    # the lab assistant steadies the ball once the arm is still at the start (the faithful,
    # lightly damped string would swing for ~13 s, all of it exposed to this host's stalls)
    physics = MujocoArm(scene=build_spec(light), q0=robot.START, period=period, assistant=BallAssistant())
    # the emulated operator presses Shift+Activate after a fault (a stall of this busy host
    # in the start phase is retried, and the retry waits for the pendant)
    host = {"ball_udp": address, "zeroing": "home", "wake_time": 0.02, "reply_timeout": 0.05,
            "query_timeout": 0.2, "probe_timeout": 0.1, "activate_timeout": 2.0, "period": period}
    dmp = DMP.from_dict({**Demonstration.load(DEFAULT_DEMO).dmp, "dt": period})
    with can_rig(physics, wam={"ball_udp": address, "auto_activate": 0.2}, host=host) as (wam, backend):
        backend.open()
        wam.press("activate")
        result = BallCupEpisode(backend, dmp, light, EpisodeSettings(attempts=6),
                                notify=lambda _: None).run_episode(dmp.get_params())
    assert result.info["start"] == "move" and result.info["settle_s"] >= 0.5
    ball = result.arrays["ball"]
    assert np.isfinite(ball).all(axis=1).mean() > 0.95   # a position (almost) every tick
    assert ball[0, 2] < result.arrays["rim"][0, 2] - 0.4  # hanging under the cup at the start
    if result.failed:
        assert result.info["fault"]["message"] and not result.rewards.any()
    else:
        assert result.info["ticks"] == dmp.n_steps + int(round(1.0 / backend.period))
        assert 0.0 <= result.ret <= 1.0
