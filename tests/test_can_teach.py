"""Teach over CAN: the person of the simulated teach-in, inside the emulated arm.

The scripted hand of ``wamctl teach --backend sim`` (``tasks/ballcup/teach.py``) acts in
the virtual WAM's MuJoCo arm (:class:`wamctl.drivers.sim.arm.Teacher`): it takes hold of
the cup when the arm stands at the start pose, moves it as in simulation, and lets go when
the pucks brake the arm. Recorded over the bus (counts, the velocity filter, puck torques),
the demonstration must imitate as well as the one recorded in simulation.
"""
from __future__ import annotations

import json
import uuid

import can
import numpy as np
import pytest

from wamctl.dmp import DMP
from wamctl.drivers.sim.arm import MujocoArm, TeachingPerson
from wamctl.dynamics import ArmDynamics
from wamctl.robot import KD_SL, KP_SL, START

PERIOD = 0.002


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def sim_demo():
    from wamctl.cli.teach import teach_in_simulation

    return teach_in_simulation()


def _ballcup_arm(**kwargs):
    from wamctl.tasks.ballcup.scene import build_spec
    from wamctl.tasks.ballcup.teach import VirtualHand

    arm = MujocoArm(scene=build_spec(), period=PERIOD, q0=START, **kwargs)
    return arm, arm.add_teacher(VirtualHand)


def imitation_rms(times, q, period=PERIOD):
    """RMS per joint [rad] between a demonstration's movement and its DMP's reproduction
    (the demonstration resampled and cut as :meth:`DMP.imitate` does)."""
    from wamctl.dmp import CUT_SMOOTHING, CUT_VELOCITY_FRACTION

    dmp = DMP.imitate(times, q, dt=period)
    grid = np.arange(times[0], times[-1] + 0.5 * period, period)
    grid = grid[grid <= times[-1] + 1e-12]
    resampled = np.column_stack([np.interp(grid, times, q[:, j]) for j in range(q.shape[1])])
    first, _ = DMP.find_movement(resampled, period, CUT_VELOCITY_FRACTION, CUT_SMOOTHING)
    reproduced = dmp.rollout().q
    demo = resampled[first:first + reproduced.shape[0]]
    return np.sqrt(np.mean((reproduced[: demo.shape[0]] - demo) ** 2, axis=0))


def _imitation_miss(dmp):
    """How far the ball passes the rim [m] when the robot plays the imitation in simulation."""
    from wamctl.tasks.ballcup.task import BallCupTask

    task = BallCupTask(dmp=dmp.to_dict())
    try:
        result = task.episode.run_episode(task.initial_params())
    finally:
        task.close()
    return result.info.get("miss_m")


def test_the_person_grips_at_the_start_pose_teaches_and_lets_go_when_braked(sim_demo):
    """Driven as `wamctl teach` drives the arm (held at the start pose, then gravity
    compensation), the person's demonstration is the simulated teach-in's."""
    arm, teacher = _ballcup_arm()
    dynamics = ArmDynamics()
    person = TeachingPerson()
    hold_ticks = int(round(0.6 / PERIOD))     # the move's settling (0.5 s) and the switch to recording
    q_log, phases = [], []
    try:
        for k in range(int(round(6.0 / PERIOD))):
            state = arm._sim.read()
            q_log.append(state.q.copy())
            tau = dynamics.gravity(state.q)
            if k < hold_ticks:
                tau = tau + KP_SL * (START - state.q) - KD_SL * state.dq
            arm.step(tau, np.zeros(7))
            phases.append(teacher.phase)
        assert teacher.phase == "holding" and teacher.demonstrations == 1
        gripped = phases.index("gripping")
        began = phases.index("teaching")
        # grips once the arm has stood still for `wait`, before the recording starts; moves `grip` later
        assert gripped * PERIOD == pytest.approx(person.wait, abs=0.02) and gripped < hold_ticks
        assert (began - gripped) * PERIOD == pytest.approx(person.grip, abs=2 * PERIOD)
        q = np.array(q_log)
        # the arm did what the simulated person made it do (same hand, same physics; the
        # start differs by the hold's few mrad and by the ball that swung a little meanwhile)
        n = min(sim_demo.q.shape[0], q.shape[0] - began - 1)
        rms = np.sqrt(np.mean((q[began + 1:began + 1 + n] - sim_demo.q[:n]) ** 2, axis=0))
        assert rms.max() < 0.1, rms
        assert np.ptp(q[began:], axis=0).max() > 0.5      # it was a swing, not a hold
        # braked pucks (the program ended): the person lets go at once
        arm.step(dynamics.gravity(arm._sim.read().q), np.full(7, 5.0))
        assert teacher.phase == "waiting" and not np.any(arm._sim.data.xfrc_applied)
    finally:
        arm.close()


def test_the_person_does_not_touch_an_arm_that_is_not_at_the_start_pose():
    arm, teacher = _ballcup_arm()
    dynamics = ArmDynamics()
    goal = START + np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
    try:
        for _ in range(int(round(1.0 / PERIOD))):
            state = arm._sim.read()
            arm.step(dynamics.gravity(state.q) + KP_SL * (goal - state.q) - KD_SL * state.dq, np.zeros(7))
        assert teacher.phase == "waiting"
    finally:
        arm.close()


@pytest.mark.wallclock
def test_a_demonstration_recorded_over_the_bus_imitates_as_well_as_the_simulated_one(sim_demo):
    """The teach-in through CAN frames (python-can's virtual bus; counts, puck torques, the
    transmission): the virtual WAM in torque pacing (one period simulated per torque pair)
    and the loop on the lockstep clock, so the emulated arm's time is the tick count. The
    backend measures velocity on the wall clock, which here is not the arm's: the velocity
    limit is left to the functional test over the hub (`wamctl teach` in its real-time
    process), and the recording's times are the ticks'. That velocity enters the PD law,
    so the host's timing does reach the recording, and where the imitated ball passes the
    rim is chaotic in it (a CI run measured 23.8 cm against the 20 cm bound): marked
    ``wallclock``."""
    from dataclasses import replace

    from wamctl.cli.teach import record_run
    from wamctl.clock import LockstepClock
    from wamctl.drivers.can import CanBackend, VirtualWam
    from wamctl.loop import ControlLoop
    from wamctl.moves import move_to
    from wamctl.safety import SafetyLimits

    channel = f"teach-{uuid.uuid4().hex}"
    wam_bus, host_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    arm, teacher = _ballcup_arm()
    wam = VirtualWam(wam_bus, arm, pacing="torque", zeroed=True, awake=True).start()
    backend = CanBackend(bus=host_bus, zeroing="home", wake_time=0.02, reply_timeout=0.2, query_timeout=0.5,
                         probe_timeout=0.2, activate_timeout=2.0)
    try:
        backend.open()
        wam.press("activate")
        limits = SafetyLimits()
        limits = replace(limits, velocity=1e3 * limits.velocity)
        loop = ControlLoop(backend, limits=limits, clock=LockstepClock(PERIOD), stall=None)
        moved = move_to(backend, START, loop=loop)
        assert moved.loop.fault is None, moved.loop.fault
        result, recording = record_run(backend, 5.0, loop=loop)
        assert result.fault is None, result.fault
        assert teacher.demonstrations == 1
    finally:
        backend.close()
        wam.stop()
        arm.close()
        wam_bus.shutdown()
        host_bus.shutdown()
    times = np.arange(recording["q"].shape[0]) * PERIOD      # the emulated arm's time: the ticks'
    over_can = imitation_rms(times, recording["q"])
    in_sim = imitation_rms(sim_demo.times, sim_demo.q)
    dmp_can = DMP.imitate(times, recording["q"], dt=PERIOD)
    missed = {name: _imitation_miss(dmp) for name, dmp in (("can", dmp_can), ("sim", DMP.from_dict(sim_demo.dmp)))}
    print(json.dumps({"imitation_rms_rad": {"can": over_can.round(5).tolist(), "sim": in_sim.round(5).tolist()},
                      "imitation_miss_m": missed}))
    # as well as the simulated one: the DMP reproduces the movement as closely (over all joints
    # within 25 %, each joint within twice the simulated one's error or 2 mrad) ...
    assert np.sqrt(np.mean(over_can ** 2)) <= 1.25 * np.sqrt(np.mean(in_sim ** 2)), (over_can, in_sim)
    assert np.all(over_can <= 2 * in_sim + 2e-3), (over_can, in_sim)
    # ... and played by the robot in simulation the ball passes the rim near the cup, as the
    # simulated teach-in's does (a near miss, as in the paper; how near is chaotic: ~1 mrad
    # at the start moves it by centimetres)
    assert missed["can"] is not None and missed["can"] < 0.2, missed
    dmp_sim = DMP.from_dict(sim_demo.dmp)
    # the movement is cut where the speed falls below 2 % of its peak: with the ball still
    # rocking in the cup at the end, that moment varies by a few tenths of a second
    assert dmp_can.duration == pytest.approx(dmp_sim.duration, abs=0.3)
    # the same movement: the two reproductions agree to a few centiradians
    n = min(dmp_can.n_steps, dmp_sim.n_steps) + 1
    apart = np.sqrt(np.mean((dmp_can.rollout().q[:n] - dmp_sim.rollout().q[:n]) ** 2, axis=0))
    assert apart.max() < 0.1, apart


@pytest.mark.slow
@pytest.mark.wallclock
def test_wamctl_teach_over_the_bus_against_the_emulator_then_learn_from_it(tmp_path, capsys, sim_demo):
    """`wamctl teach --backend can` (its loop in a real-time child) against the virtual WAM in
    its own real-time process over a bus between processes (vcan0, else `wamctl hub`), the
    person's hand inside the emulated arm; then `wamctl learn ballcup --demo` takes the file.

    The emulator runs in torque pacing (one period simulated per torque pair) and the host
    with the noisy-host options: on this 2-core VM the emulated arm's physics and the hand
    cost the emulator's thread 0.4 ms a period, and clock pacing, which simulates at every
    frame, made the replies late. Run again only when the command says the host probe saw
    the stall that stopped it (`cause: host`)."""
    from wamctl.cli import main
    from wamctl.drivers.can.emulator.process import emulator_on_a_shared_bus
    from wamctl.store import Demonstration

    out = tmp_path / "can-demo.npz"
    with emulator_on_a_shared_bus(pacing="torque", pose="start", activate_when_asked=True, auto_activate=0.3,
                                  scene="wamctl.tasks.ballcup.scene:build_spec",
                                  hand="wamctl.tasks.ballcup.teach:VirtualHand") as (bus, _):
        for _ in range(3):
            code = main(["teach", "--backend", "can", "-i", bus["interface"], "-c", bus["channel"],
                         "--reply-timeout", "0.0019", "--max-missed", "7", "--seconds", "6", "--out", str(out)])
            captured = capsys.readouterr()
            if code == 0 or "cause: host" not in captured.err:
                break
    assert code == 0, captured.err
    demo = Demonstration.load(out)
    assert demo.meta["backend"] == "can" and demo.meta["source"] == "kinesthetic"
    assert set(demo.meta["host_probe"]) >= {"late_events", "p99_us", "max_us"}
    over_can, in_sim = imitation_rms(demo.times, demo.q), imitation_rms(sim_demo.times, sim_demo.q)
    assert np.sqrt(np.mean(over_can ** 2)) <= 1.25 * np.sqrt(np.mean(in_sim ** 2)), (over_can, in_sim)
    assert np.all(over_can <= 2 * in_sim + 2e-3), (over_can, in_sim)
    assert DMP.from_dict(demo.dmp).duration == pytest.approx(DMP.from_dict(sim_demo.dmp).duration, abs=0.3)
    assert _imitation_miss(DMP.from_dict(demo.dmp)) < 0.2
    run_dir = tmp_path / "run"
    assert main(["learn", "ballcup", "--demo", str(out), "--rollouts", "1", "--blind", "0",
                 "--run-dir", str(run_dir)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["rollouts"] == 1 and result["failed"] == 0


@pytest.mark.parametrize("asked", [True, False])
def test_the_emulated_operator_activates_when_a_host_waits_for_it(asked):
    from wamctl.drivers.can import CanBackend, HeldArm, VirtualWam
    from wamctl.drivers.can import protocol as p
    from wamctl.errors import BackendError

    channel = f"asked-{uuid.uuid4().hex}"
    wam_bus, host_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    wam = VirtualWam(wam_bus, HeldArm(START), zeroed=True, awake=True, activate_when_asked=asked).start()
    backend = CanBackend(bus=host_bus, zeroing="home", wake_time=0.02, reply_timeout=0.05, query_timeout=0.2,
                         probe_timeout=0.1, activate_timeout=1.0)
    try:
        assert wam.safety.mode is p.SafetyMode.IDLE          # nobody pressed it at power-up
        backend.open()
        if asked:
            backend.activate()
            assert wam.safety.mode is p.SafetyMode.ACTIVE
            assert any("the host asks" in e["text"] for e in wam.events("activated"))
        else:
            with pytest.raises(BackendError, match="not activated"):
                backend.activate()
    finally:
        backend.close()
        wam.stop()
        wam_bus.shutdown()
        host_bus.shutdown()


def test_the_person_looks_once_per_period_whatever_durations_the_clock_pacing_simulates():
    arm, teacher = _ballcup_arm()
    looks = []
    teacher.beat = lambda q, braked: looks.append((arm.sim_time(), braked))
    rng = np.random.default_rng(0)
    try:
        tau = ArmDynamics().gravity(START)
        for seconds in rng.uniform(0.0001, 0.0045, size=400):   # frames at irregular bus times
            arm.advance(tau, np.zeros(7), float(seconds))
        times = np.array([t for t, _ in looks])
        assert len(looks) == int(arm.sim_time() / PERIOD + 1e-9)        # one look per period simulated
        assert np.all(np.diff(times) >= 0) and np.all(times >= np.arange(1, len(looks) + 1) * PERIOD - 1e-9)
        assert not any(braked for _, braked in looks)
        arm.advance(tau, np.full(7, 3.0), 0.003)
        assert looks[-1][1]                                             # braked pucks are felt
    finally:
        arm.close()
