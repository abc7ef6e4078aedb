"""The virtual WAM plays a reality behind the bus: the same arm as ``--backend sim --reality``,
and the host never sees the profile."""
from __future__ import annotations

import json
import subprocess
import sys
import uuid

import numpy as np
import pytest
from can_rig import can_rig

from wamctl.backend import Status
from wamctl.drivers.can import MujocoArm
from wamctl.drivers.sim import MujocoBackend
from wamctl.drivers.sim.reality import draw, load_reality
from wamctl.drivers.sim.reality.io import RealityIO
from wamctl.dynamics import ArmDynamics
from wamctl.robot import KP_SL, START

OPTIONS = dict(zeroing="home", wake_time=0.02, reply_timeout=0.05, query_timeout=0.2,
               probe_timeout=0.1, activate_timeout=2.0)
TICKS = 300
#: CAN against in-process, same reality, torque pacing: the counts, the puck units of
#: the torques and the host's own velocity filter (same cut-off, other noise draws)
#: separate them by this much [rad]: mean over ticks and joints (measured 4e-4) and
#: worst tick (measured 5e-3; the delayed PD loop rings up small differences late in
#: the 0.6 s), against 4e-2 between the reality and the nominal arm.
SAME_ARM_MEAN = 1e-3
SAME_ARM_WORST = 1e-2


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _drive(robot, dynamics: ArmDynamics, k: int) -> None:
    state = robot.read()
    wave = 0.5 * np.sin(2 * np.pi * 2.0 * k * 0.002) + 2.0 * np.sin(2 * np.pi * 0.7 * k * 0.002)
    tau = dynamics.gravity(state.q) + KP_SL * (START - state.q) + wave
    assert robot.write(tau) is Status.OK, robot.fault


def _over_can(reality) -> tuple[np.ndarray, dict, list]:
    """The PD law at 500 Hz through CAN against the virtual WAM (torque pacing) playing
    ``reality``: joint trajectory (TICKS, 7), the host's describe(), the pucks' events."""
    dynamics = ArmDynamics()
    q = np.empty((TICKS, 7))
    with can_rig(MujocoArm(q0=START, reality=reality), wam={"pacing": "torque"}, host=OPTIONS) as (wam, backend):
        backend.open()
        wam.press("activate")
        backend.activate()
        for k in range(TICKS):
            _drive(backend, dynamics, k)
            q[k] = backend.read().q
        described = backend.describe()
        assert wam.stats.physics_error is None
    return q, described, wam.events()


def _in_process(reality) -> np.ndarray:
    dynamics = ArmDynamics()
    sim = MujocoBackend(reality=reality)
    sim.open()
    sim.reset(START)
    sim.activate()
    q = np.empty((TICKS, 7))
    for k in range(TICKS):
        _drive(sim, dynamics, k)
        q[k] = sim.read().q
    sim.close()
    return q


def test_the_virtual_wam_plays_the_same_reality_as_the_sim_backend():
    """One drawn reality of ``lab`` (masses, friction with stiction, torque constants, a
    one-tick delay, encoder noise): over CAN (torque pacing: one period per torque pair,
    so the delay is the profile's) and in-process lockstep, the same control law gives
    the same trajectory to SAME_ARM_TOLERANCE, while the nominal arm is far from both
    (the virtual WAM really plays the reality)."""
    reality = draw(load_reality("lab"), 4).to_dict(record=True)
    assert reality["values"]["actuation"]["delay_ticks"] == 1      # this draw has the delay
    can_q, described, _ = _over_can(reality)
    sim_q = _in_process(reality)
    undelayed = dict(reality, values={**reality["values"], "actuation": {"delay_ticks": 0}})
    assert np.abs(can_q - sim_q).mean() < SAME_ARM_MEAN, np.abs(can_q - sim_q).mean()
    assert np.abs(can_q - sim_q).max() < SAME_ARM_WORST, np.abs(can_q - sim_q).max()
    # each part of the reality is felt behind the bus: the delay (measured 2e-3 without it) ...
    assert np.abs(can_q - _in_process(undelayed)).mean() > 3 * np.abs(can_q - sim_q).mean()
    # ... and the physical errors (the nominal arm is 4e-2 rad away)
    assert np.abs(_in_process(None) - sim_q).max() > 3 * SAME_ARM_WORST
    # the host's own account of the run holds no trace of the profile
    text = json.dumps(described, default=str)
    assert "reality" not in text and "wamctl.reality" not in text and "lab" not in text


def test_behind_the_bus_the_encoder_noise_is_counted_by_the_pucks():
    """Sensing "pucks": the noise is added in joint space so that the pucks' floor to
    counts gives floor(J2MP q CTS / 2 pi + n), as the in-process reading; no quantisation,
    the true velocity kept for the emulator's extrapolation."""
    reality = load_reality("lab").with_values({"encoders.noise_std_counts": 3.0}, None)
    sim = MujocoBackend(reality=reality, reality_sensing="pucks")
    sim.open()
    sim.reset(START)
    io: RealityIO = sim._io
    true_q = np.array(sim.data.qpos[sim._qpos_adr])
    readings = []
    for _ in range(200):
        state = sim.read()
        state.q[:] = true_q
        state.dq[:] = 0.25
        io.measure(state)
        readings.append(io._counts_per_rad @ state.q - io._counts_per_rad @ true_q)
        np.testing.assert_array_equal(state.dq, 0.25)
    noise = np.array(readings)
    assert 2.5 < noise.std() < 3.5                         # motor counts of noise, not quantised
    assert np.abs(noise - np.round(noise)).max() > 0.1
    sim.close()
    with pytest.raises(ValueError, match="sensing"):
        MujocoBackend(reality=reality, reality_sensing="host side")


#: Modules the CAN host runs (the backend, its cycle, its startup, the CLI's learn/play
#: with --backend can): none may import the reality package.
HOST_SIDE = ("wamctl.drivers.can.host", "wamctl.drivers.can", "wamctl.cli.learn", "wamctl.cli.play",
             "wamctl.cli.status", "wamctl.tasks.ballcup.episode", "wamctl.experiment")


def test_the_can_host_side_never_imports_the_reality_package():
    """In a fresh interpreter, everything the host side imports, and a CAN backend
    constructed, leave wamctl.drivers.sim.reality unloaded: the host process has no
    code that could read a profile (the virtual WAM, in its own process, does)."""
    code = "\n".join([
        "import importlib, sys",
        *(f"importlib.import_module({m!r})" for m in HOST_SIDE),
        "from wamctl.backend import create_backend",
        "backend = create_backend('can', interface='virtual', channel='isolation-check')",
        "backend.describe()",
        "print(sorted(m for m in sys.modules if m.startswith('wamctl.drivers.sim.reality')))",
    ])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_the_isolation_check_sees_an_import_of_the_reality_package():
    """The check above can fail: the in-process sim backend with a reality loads it."""
    code = ("import sys\nfrom wamctl.drivers.sim import MujocoBackend\nMujocoBackend(reality='lab')\n"
            "print(sorted(m for m in sys.modules if 'reality' in m))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert "wamctl.drivers.sim.reality" in out.stdout


def test_emulate_refuses_a_bad_profile_before_it_opens_a_bus(tmp_path, capsys):
    from wamctl.cli import main

    bad = tmp_path / "arm.json"
    bad.write_text(json.dumps({"format": "wamctl.reality/1", "values": {"string": {"length_cm": 3}}}))
    assert main(["emulate", "-i", "virtual", "-c", "x", "--reality", str(bad), "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "length_cm" in err
    assert main(["emulate", "-i", "virtual", "-c", "x", "--reality-seed", "3", "--seconds", "0.1"]) == 2
    assert "--reality" in capsys.readouterr().err


def test_emulate_runs_a_drawn_reality_and_says_so(capsys):
    from wamctl.cli import main

    assert main(["emulate", "-i", "virtual", "-c", f"e-{uuid.uuid4().hex}", "--reality", "lab",
                 "--reality-seed", "7", "--seconds", "0.2"]) == 0
    assert "reality lab (seed 7)" in capsys.readouterr().err


#: Wall clock against lockstep, one Ball-in-a-Cup episode at 100 Hz: the CAN start is a
#: move and a wait for a still ball (the lockstep one a reset), the frames act at their bus
#: times, so the arm's path differs by this much at most [rad], mean over ticks and joints
#: (measured 0.8-2.7e-3 in three runs on a loaded 2-core host, worst tick 1-2e-2; the
#: reality's own effect, this reality against the nominal arm: 6.2e-3). The ball's flight
#: after the rim is chaotic: its outcome is not compared.
WALL_CLOCK_MEAN = 4e-3


@pytest.mark.slow
@pytest.mark.wallclock
def test_one_reality_gives_the_same_episode_over_can_on_the_wall_clock_and_in_lockstep():
    """The emulator in clock pacing (the arm on the wall clock, every frame at its bus time)
    against the in-process lockstep sim, the same reality (lab without its one-tick delay:
    on the wall clock the delay is the bus's own): the joint path agrees to WALL_CLOCK_MEAN
    and is further from the nominal arm's. At 100 Hz and with a light string, as the
    emulator thread shares this process. A rollout the host's stalls stopped (a loop
    overrun in an attempt, after which the idled arm sinks and later attempts start from
    anywhere: the episode says so) cannot be compared: skipped, naming it."""
    import socket

    from wamctl import robot
    from wamctl.backend import create_backend
    from wamctl.dmp import DMP
    from wamctl.errors import WamError
    from wamctl.store import Demonstration
    from wamctl.tasks.ballcup import DEFAULT_DEMO
    from wamctl.tasks.ballcup.episode import BallCupEpisode, EpisodeSettings
    from wamctl.tasks.ballcup.scene import BallCupConfig, build_spec, scene_options

    period = 0.01
    reality = load_reality("lab").with_values({"actuation.delay_ticks": 0}, None).to_dict(record=True)
    light = BallCupConfig(n_segments=5, string_contacts=False)
    dmp = DMP.from_dict({**Demonstration.load(DEFAULT_DEMO).dmp, "dt": period})
    # the tracker's 1 mm noise differentiated at 100 Hz is ~0.3 m/s of "speed": the still-ball
    # test of the hardware start needs a threshold above it; the wrist's stiction (0.3 N m on
    # J6) held PoseHold's integral up to 16 mrad off y0 in one run: the start is not what is
    # compared here, the movement from it is
    settings = EpisodeSettings(attempts=8, start_tolerance=2e-2, ball_still_speed=5.0)

    def lockstep(real):
        sim = create_backend("sim", period=period, scene=scene_options(light), reality=real)
        sim.open()
        try:
            return BallCupEpisode(sim, dmp, light, settings, notify=lambda _: None).run_episode(dmp.get_params())
        finally:
            sim.close()

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    physics = MujocoArm(scene=build_spec(light), q0=robot.START, period=period, reality=reality)
    lost: list[str] = []
    with can_rig(physics, wam={"pacing": "clock", "ball_udp": address, "auto_activate": 0.2},
                 host={"ball_udp": address, "period": period, **OPTIONS}) as (wam, backend):
        backend.open()
        wam.press("activate")
        try:
            over_can = BallCupEpisode(backend, dmp, light, settings, notify=lost.append).run_episode(dmp.get_params())
        except WamError as err:
            # an attempt lost to a stall idles the pucks, and the arm sinks until the operator
            # re-activates it: a later start may then find it anywhere
            if "overrun" in str(err) or any("overrun" in m for m in lost):
                pytest.skip(f"the host's stalls stopped the rollout ({len(lost)} attempts lost: "
                            f"{lost[:1]}): {err}")
            raise
        described = backend.describe()
    if over_can.failed and "overrun" in over_can.info["fault"]["message"]:
        pytest.skip(f"the host stalled in the movement: {over_can.info['fault']['message']}")
    assert not over_can.failed, over_can.info["fault"]
    same, nominal = lockstep(reality), lockstep(None)
    q_can, q_sim, q_nom = over_can.arrays["q"], same.arrays["q"], nominal.arrays["q"]
    n = min(len(q_can), len(q_sim))
    apart = float(np.abs(q_can[:n] - q_sim[:n]).mean())
    assert apart < WALL_CLOCK_MEAN, apart
    assert float(np.abs(q_nom[:n] - q_sim[:n]).mean()) > 1.5 * apart
    assert "reality" not in json.dumps(described, default=str) + json.dumps(over_can.info, default=str)
