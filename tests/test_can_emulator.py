"""The virtual WAM: MuJoCo physics behind the pucks, scenes, the puck side's robustness,
the ``emulate`` command, and the ball's UDP stream."""
from __future__ import annotations

import argparse
import json
import re
import socket
import sys
import threading
import time
import uuid

import can
import mujoco
import numpy as np
import pytest
from can_rig import can_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from wamctl.backend import Status
from wamctl.cli import emulate as emulate_cli
from wamctl.cli import pendant as pendant_cli
from wamctl.cli.emulate import resolve_scene
from wamctl.drivers.can import CanBackend, HeldArm, MujocoArm, VirtualWam, ball_udp
from wamctl.drivers.can import protocol as p
from wamctl.drivers.can.product import idle_brake_joint
from wamctl.drivers.sim import STAND_SCENE, MujocoBackend
from wamctl.drivers.sim.arm import BallAssistant
from wamctl.dynamics import ArmDynamics
from wamctl.errors import ConfigError
from wamctl.robot import HOME, KD_SL, KP_SL, N_JOINTS, START

OPTIONS = dict(zeroing="home", wake_time=0.02, reply_timeout=0.05, query_timeout=0.2,
               probe_timeout=0.1, activate_timeout=2.0)


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def virtual_pair() -> tuple[can.BusABC, can.BusABC]:
    channel = f"emu-test-{uuid.uuid4().hex}"
    return can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)


# -- physics behind the pucks ---------------------------------------------------------------
def test_the_emulated_arm_moves_as_the_sim_does():
    """The same control law through CAN (counts, puck units, transmission) and directly
    on MuJoCo: the trajectories agree to the quantisation of counts and torques."""
    dynamics = ArmDynamics()
    wam_bus, host_bus = virtual_pair()
    physics = MujocoArm(q0=START)
    wam = VirtualWam(wam_bus, physics, zeroed=True, awake=True).start()
    backend = CanBackend(bus=host_bus, **OPTIONS)
    sim = MujocoBackend()
    try:
        backend.open()
        wam.press("activate")
        backend.activate()
        sim.open()
        sim.reset(START)
        sim.activate()
        worst = 0.0
        for k in range(300):
            wave = 0.5 * np.sin(2 * np.pi * 2.0 * k * 0.002)     # something to follow
            for robot in (backend, sim):
                state = robot.read()
                tau = dynamics.gravity(state.q) + KP_SL * (START - state.q) + wave
                assert robot.write(tau) is Status.OK, robot.fault
            worst = max(worst, float(np.abs(backend.read().q - sim.read().q).max()))
        # sim moved (the wave is felt) while both stayed together
        assert np.abs(sim.read().q - START).max() > 5 * 2 * np.pi / 4096 / 42
        assert worst < 5e-3, worst
        assert wam.stats.torque_pairs >= 300 and wam.stats.physics_error is None
    finally:
        backend.close()
        sim.close()
        wam.stop()
        physics.close()
        wam_bus.shutdown()
        host_bus.shutdown()


def test_idle_pucks_brake_the_arm_as_shorted_motors_do():
    """Idle pucks short their motors' windings (WAM manual 7.5: "apply braking"): each joint
    feels the damping diag(J2MP^T (k^2/R) J2MP) (Barrett's motor table), so under its own
    weight the idled arm sinks at its terminal speed tau_g / b, not in free fall."""
    dynamics = ArmDynamics()
    brake = idle_brake_joint()
    np.testing.assert_allclose(brake[:4], [106.08, 95.98, 34.01, 19.48], rtol=1e-3)
    free = MujocoBackend()
    free.open()
    free.reset(START)
    braked = MujocoArm(q0=START)
    for _ in range(250):                        # 0.5 s, many braking time constants
        free.write(np.zeros(N_JOINTS))
        braked.step(np.zeros(N_JOINTS), brake)
    fell = np.abs(free.read().q - START)
    state = braked._sim.read()
    # sinking at the terminal speed of a damped joint: the model's own damping + the brake
    # (J1, J3, J5, J7 carry no gravity torque at the start pose; J2, J4, J6 do)
    damping = braked._damping + brake
    terminal = -dynamics.gravity(state.q) / damping
    for j in (1, 3):
        assert state.dq[j] == pytest.approx(terminal[j], rel=0.15), (j, state.dq, terminal)
    sank = np.abs(braked.joint_positions() - START)
    assert 0 < sank[1] < 0.1 * fell[1], (sank, fell)    # free, the shoulder falls onto its stop
    free.close()
    braked.close()


def timed_frames(t0: float, ticks: int, seed: int, units: int = 200) -> list[can.Message]:
    """A host's cycle as it is on the bus: GET P, then 0.7 ms later the two packed
    torque frames, every 2 ms from wall time ``t0``, with random torques (up to
    ``units`` puck units: 0.07 N m on J1, 0.04 N m on J7, a new one every tick)."""
    rng = np.random.default_rng(seed)
    get_p = p.encode_get(p.motor_properties(200)["P"])
    t_prop = p.motor_properties(200)["T"]
    frames = []
    for k in range(ticks):
        t = t0 + 0.002 * k
        frames.append(can.Message(arbitration_id=p.encode_id(p.HOST_ID, p.Group.WAM, to_group=True),
                                  data=get_p, is_extended_id=False, timestamp=t))
        values = rng.integers(-units, units, size=8)
        for i, group in enumerate((p.Group.LOWER_TORQUE, p.Group.UPPER_TORQUE)):
            frames.append(can.Message(arbitration_id=p.encode_id(p.HOST_ID, group, to_group=True),
                                      data=p.pack_torques(values[4 * i:4 * i + 4], t_prop),
                                      is_extended_id=False, timestamp=t + 0.0007))
    return frames


def test_clock_pacing_simulates_each_frame_at_its_bus_timestamp():
    """However late the emulator gets to a frame, the arm is simulated to the
    frame's timestamp first: handled promptly or in bursts after stalls, the same
    frames give the same position replies, bit for bit."""
    t0 = time.time() - 0.5
    frames = timed_frames(t0, 60, seed=3)
    replies = []
    for stalls in (False, True):
        got: list[int] = []
        wam_bus, host_bus = virtual_pair()
        wam = VirtualWam(wam_bus, MujocoArm(q0=START), pacing="clock", zeroed=True, awake=True)
        wam._t_sim = t0 - 0.001          # as start() would have set it, without the thread
        wam.press("activate")
        rng = np.random.default_rng(8)
        worst = 0.0
        for msg in frames:
            if stalls and rng.random() < 0.1:
                time.sleep(0.004)         # the emulator is late: a burst of frames follows
            wam.receive(msg)
            if msg.arbitration_id == p.encode_id(p.HOST_ID, p.Group.WAM, to_group=True):
                # answered from the state extrapolated to the request (second order),
                # simulated to it after: within a few counts of the simulated pose
                # (J7, spun at ~5 rad/s by a new random torque every tick, is the worst)
                counts = [p.decode_position(host_bus.recv(timeout=0.05).data) for _ in range(N_JOINTS)]
                theta = np.array(counts) * 2 * np.pi / 4096
                q_reply = p.WAM7_TRANSMISSION.m2jp @ theta
                wam._advance_to(msg.timestamp)    # the exact simulation to the request's instant
                worst = max(worst, float(np.max(np.abs(q_reply - np.array(wam.snapshot()["q"])))))
                got.extend(counts)
        assert worst < 1e-3, worst
        replies.append(got)
        assert wam.stats.late_events == 0 and wam.stats.unstamped == 0
        wam.physics.close()
        wam_bus.shutdown()
        host_bus.shutdown()
    assert len(replies[0]) == 7 * 60
    assert replies[0] == replies[1]
    # and the arm did move under the torques (the replies are not all the same)
    assert len(set(replies[0])) > 7 * 10


def test_sim_advance_splits_any_duration_into_stable_steps():
    with MujocoBackend(scene=None) as whole, MujocoBackend(scene=None) as pieces:
        for backend in (whole, pieces):
            backend.reset(START)
            backend.activate()
        tau = np.full(N_JOINTS, 0.5)
        for _ in range(10):
            whole.advance(0.002, tau)            # one physics step each
            pieces.advance(0.0013, tau)          # two steps of another length
            pieces.advance(0.0007, tau)
        assert whole.read().t == pytest.approx(0.02) and pieces.read().t == pytest.approx(0.02)
        # the same motion to the integrator's step-size error (first order: ~1 %)
        moved = np.abs(whole.read().q - START)
        assert moved.max() > 1e-2
        assert np.all(np.abs(pieces.read().q - whole.read().q) <= 0.02 * moved + 1e-6)
        long = whole.advance(0.011, tau)         # 6 steps of 1.83 ms, none above physics_dt
        assert long is Status.OK and whole.read().t == pytest.approx(0.031)


def test_clock_pacing_simulates_the_time_between_frames_and_drops_stale_torques():
    """Frames stamped 2 ms apart for 20 ticks, then none for 200 ms: the arm is simulated
    for exactly the time that passed on the bus, under the torques held until
    HOLD_TIMEOUT after the last torque frame, then under none (as a watchdog would)."""
    from wamctl.drivers.can.emulator.virtual_wam import HOLD_TIMEOUT

    t0 = time.time() - 0.5
    frames = timed_frames(t0, 20, seed=4)
    wam_bus, host_bus = virtual_pair()
    arm = HeldArm()
    wam = VirtualWam(wam_bus, arm, pacing="clock", zeroed=True, awake=True)
    wam._t_sim = t0                        # as start() would have set it, without the thread
    wam.press("activate")
    try:
        for msg in frames:
            wam.receive(msg)
        assert np.any(arm.last_tau != 0.0)
        last = frames[-1].timestamp
        assert arm.simulated == pytest.approx(last - t0, abs=1e-9)
        held = []
        for k in range(1, 101):            # 200 ms without a frame, as the thread advances
            wam._advance_to(last + 0.002 * k)
            held.append(bool(np.any(arm.last_tau != 0.0)))
        assert arm.simulated == pytest.approx(last + 0.2 - t0, abs=1e-9)
        # the torques held until HOLD_TIMEOUT after the last torque frame, then none
        first_zero = held.index(False)
        assert first_zero == pytest.approx(HOLD_TIMEOUT / 0.002, abs=1.5) and not any(held[first_zero:])
        assert wam.stats.dropped_s == 0.0 and wam.stats.late_events == 0
    finally:
        wam_bus.shutdown()
        host_bus.shutdown()


def test_clock_pacing_simulates_before_what_the_arm_feels_not_before_a_plain_read():
    """A GET of MODE (the host's safety poll) is answered where the simulation stands: it
    changes nothing the arm feels and its answer does not depend on the arm. A torque
    frame, a SET and a GET of P are simulated up to first."""
    t0 = time.time() - 0.5
    wam_bus, host_bus = virtual_pair()
    arm = HeldArm()
    wam = VirtualWam(wam_bus, arm, pacing="clock", zeroed=True, awake=True)
    wam._t_sim = t0                        # as start() would have set it, without the thread
    wam.press("activate")
    mode = p.motor_properties(200)["MODE"]
    try:
        def frame(node: int, data: bytes, t: float) -> can.Message:
            return can.Message(arbitration_id=p.encode_id(p.HOST_ID, node), data=data,
                               is_extended_id=False, timestamp=t)

        wam.receive(frame(p.SAFETY_PUCK_ID, p.encode_get(mode), t0 + 0.003))
        wam.receive(frame(3, p.encode_get(mode), t0 + 0.004))
        assert arm.simulated == 0.0                        # two plain reads: nothing simulated
        assert host_bus.recv(timeout=0.05) is not None     # ... and answered
        wam.receive(frame(3, p.encode_get(p.motor_properties(200)["P"]), t0 + 0.005))
        assert arm.simulated == pytest.approx(0.005, abs=1e-6)    # P: the arm at its time
        wam.receive(frame(3, p.encode_set(p.motor_properties(200)["TSTOP"], 0), t0 + 0.007))
        assert arm.simulated == pytest.approx(0.007, abs=1e-6)    # a SET: simulated up to first
        torque = timed_frames(t0 + 0.0083, 1, seed=1)[1]           # a packed-torque frame
        wam.receive(torque)
        assert arm.simulated == pytest.approx(0.009, abs=1e-6)
        assert wam.stats.late_events == 0
    finally:
        wam_bus.shutdown()
        host_bus.shutdown()


def test_between_frames_clock_pacing_follows_the_clock_one_physics_step_at_a_time():
    """The emulator's thread, 30 ms behind the clock (the host paused): every poll simulates
    one piece of MAX_CHUNK and says it is due again at once, so a request arriving in between
    waits for one step of physics, never for the whole catch-up."""
    from wamctl.drivers.can.emulator.virtual_wam import CLOCK_LAG, MAX_CHUNK

    wam_bus, host_bus = virtual_pair()
    arm = HeldArm()
    wam = VirtualWam(wam_bus, arm, pacing="clock", zeroed=True, awake=True)
    try:
        wam._t_sim = time.time() - 0.030
        pieces = []
        while (timeout := wam.poll()) == 0.0:
            pieces.append(arm.simulated)
            assert len(pieces) < 100
        steps = np.diff([0.0, *pieces])
        assert len(steps) >= 20 and np.all(steps <= MAX_CHUNK + 1e-12)
        assert time.time() - CLOCK_LAG - wam._t_sim < MAX_CHUNK + 0.002   # caught up
        assert 0.0 < timeout <= CLOCK_LAG + MAX_CHUNK + 1e-3
    finally:
        wam_bus.shutdown()
        host_bus.shutdown()


# -- scenes ---------------------------------------------------------------------------------
def test_scene_resolution(tmp_path):
    assert resolve_scene(None) is None and resolve_scene("stand") is None
    assert resolve_scene(str(STAND_SCENE)) == str(STAND_SCENE)
    assert isinstance(resolve_scene(f"{__name__}:ball_scene"), mujoco.MjSpec)   # module:callable
    with pytest.raises(ConfigError, match="--scene.*no such MJCF file"):
        resolve_scene(str(tmp_path / "missing.xml"))
    with pytest.raises(ConfigError, match="--scene.*not a scene name"):
        resolve_scene("no-such-scene")
    with pytest.raises(ConfigError, match="cannot load the scene factory"):
        resolve_scene("no_such_module:build")


# -- the puck side --------------------------------------------------------------------------
frames = st.builds(
    lambda can_id, extended, remote, error, data: can.Message(
        arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF), is_extended_id=extended,
        is_remote_frame=remote, is_error_frame=error, data=b"" if remote else data),
    st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(), st.booleans(), st.binary(max_size=8))


class _Sink(can.BusABC):
    """A bus that keeps what is sent (the puck side under fuzzing needs no peer)."""

    def __init__(self) -> None:
        super().__init__(channel="sink")
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None):
        return None, False

    def shutdown(self) -> None:
        super().shutdown()


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.lists(frames, max_size=40), st.booleans())
def test_the_pucks_survive_anything_the_host_sends(messages, awake):
    bus = _Sink()
    wam = VirtualWam(bus, HeldArm(), awake=awake)
    for message in messages:
        wam.handle(message)
    for sent in bus.sent:       # whatever the pucks answered is well-formed and theirs
        source, group, to_group = p.decode_id(sent.arbitration_id)
        assert to_group and group in (p.Group.POSITION_REPLY, p.Group.PROPERTY_REPLY)
        assert source in (*p.WAM_PUCK_IDS, p.SAFETY_PUCK_ID)
    bus.shutdown()


@pytest.mark.parametrize("firmware,hold,en", [(100, 94, 77), (200, 77, 94)])
def test_the_pucks_answer_by_their_firmwares_table(firmware, hold, en):
    bus = _Sink()
    wam = VirtualWam(bus, HeldArm(), awake=True, motor_firmware=firmware)
    wam.pucks[1].extra.update(HOLD=11, EN=22)
    for prop in (hold, en):
        wam.handle(can.Message(arbitration_id=1, data=p.encode_get(prop), is_extended_id=False))
    values = [p.decode_property(m.data) for m in bus.sent]
    assert values == [(hold, 11), (en, 22)]
    bus.shutdown()


def test_a_puck_in_reset_answers_only_its_monitor():
    bus = _Sink()
    wam = VirtualWam(bus, HeldArm())          # power-up: pucks in RESET
    for prop in (p.COMMON_PROPERTIES["STAT"], p.motor_properties(200)["CTS"], 48):
        wam.handle(can.Message(arbitration_id=2, data=p.encode_get(prop), is_extended_id=False))
    assert [p.decode_property(m.data) for m in bus.sent] == [(5, p.PuckStatus.RESET)]
    bus.shutdown()


def test_software_cannot_promote_the_safety_mode():
    bus = _Sink()
    wam = VirtualWam(bus, HeldArm(), safety_mode=p.SafetyMode.IDLE)
    mode_set = can.Message(arbitration_id=p.SAFETY_PUCK_ID, is_extended_id=False,
                           data=p.encode_set(8, p.SafetyMode.ACTIVE))
    wam.handle(mode_set)
    assert wam.safety.mode is p.SafetyMode.IDLE
    wam.press("activate")
    wam.handle(can.Message(arbitration_id=p.SAFETY_PUCK_ID, is_extended_id=False,
                           data=p.encode_set(8, p.SafetyMode.IDLE)))
    assert wam.safety.mode is p.SafetyMode.IDLE
    bus.shutdown()


# -- the emulate command --------------------------------------------------------------------
def test_parse_fault_specs():
    assert pendant_cli.parse_fault("silent:3@2.5") == pendant_cli.FaultSpec("silent", 3, None, 2.5)
    assert pendant_cli.parse_fault("late:2:4") == pendant_cli.FaultSpec("late", 2, 0.004, 0.0)
    assert pendant_cli.parse_fault("estop").kind == "estop"
    for bad, match in [("late:10:3", "1..7"), ("silent", "takes 1"), ("melt", "unknown kind"),
                       ("garbage:-1", "> 0"), ("idle@soon", "seconds")]:
        with pytest.raises(argparse.ArgumentTypeError, match=match):
            pendant_cli.parse_fault(bad)


def test_emulate_command_serves_a_backend_and_applies_timed_faults():
    channel = f"emulate-cli-{uuid.uuid4().hex}"
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    emulate_cli.register(sub)
    # torque pacing: a clock-paced emulator thread would go on simulating (and holding
    # the GIL) for its 4 s after this test is done, into the next one
    args = parser.parse_args(["emulate", "-i", "virtual", "-c", channel, "--activate",
                              "--seconds", "4", "--fault", "silent:4@1.5", "--pacing", "torque"])
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(args.func(args)), daemon=True)
    thread.start()
    host_bus = can.Bus(interface="virtual", channel=channel)
    backend = CanBackend(bus=host_bus, **OPTIONS)
    try:
        deadline = time.monotonic() + 3.0
        while True:   # the command needs a moment to build its scene
            try:
                backend.open()
                break
            except Exception:
                assert time.monotonic() < deadline
                time.sleep(0.05)
        backend.activate()
        status = Status.OK
        while status is Status.OK and time.monotonic() < deadline + 2.0:
            state = backend.read()
            status = backend.read_status()
            if status is Status.OK:
                status = backend.write(-KD_SL * state.dq)
            time.sleep(0.002)
        assert backend.fault is not None and backend.fault.kind == "puck_silent"
        assert backend.fault.joint == 3
    finally:
        backend.close()
        thread.join(timeout=10)
        host_bus.shutdown()
    assert result == [0]


# -- the ball's UDP stream ------------------------------------------------------------------
positions = st.lists(st.floats(-10, 10), min_size=3, max_size=3)


@given(st.integers(0, 2**32 - 1), st.floats(0, 1e6), positions)
def test_ball_datagram_round_trip(seq, t, position):
    decoded = ball_udp.decode_ball(ball_udp.encode_ball(seq, t, np.array(position)))
    assert decoded is not None
    assert decoded[0] == seq and decoded[1] == t and decoded[2].tolist() == position


def test_invalid_ball_datagrams_are_refused():
    good = ball_udp.encode_ball(1, 0.5, np.zeros(3))
    assert ball_udp.decode_ball(good[:-1]) is None
    assert ball_udp.decode_ball(b"XXXX" + good[4:]) is None
    assert ball_udp.decode_ball(ball_udp.encode_ball(1, 0.5, np.array([0, np.nan, 0]))) is None


def test_ball_addresses_stay_on_loopback():
    assert ball_udp.parse_address(None) == ("127.0.0.1", 50555)
    assert ball_udp.parse_address("127.0.0.1:6000") == ("127.0.0.1", 6000)
    for bad, match in [("10.0.0.5:6000", "loopback only"), ("127.0.0.1", "HOST:PORT"),
                       ("127.0.0.1:0", "1..65535"), ("127.0.0.1:x", "integer")]:
        with pytest.raises(ConfigError, match=f"--ball-udp.*{match}"):
            ball_udp.parse_address(bad)
    assert ball_udp.parse_address("10.0.0.5:6000", allow_remote=True) == ("10.0.0.5", 6000)


def test_ball_source_keeps_the_newest_and_forgets_stale_positions():
    address = f"127.0.0.1:{free_udp_port()}"
    source = ball_udp.BallPositionSource(address, max_age=0.2)
    sender = ball_udp.BallPositionSender(address)
    try:
        assert source.latest() is None
        for k in range(5):
            sender.send(0.01 * k, np.array([k, 2.0 * k, 3.0]))
        sender._seq += 3                                     # three datagrams lost on the way
        sender.send(1.0, np.array([9.0, 9.0, 9.0]))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(b"garbage", ball_udp.parse_address(address))
        def all_arrived() -> bool:
            latest = source.latest()      # the source reads its socket only when asked
            return latest is not None and source.stats.received == 6 and source.stats.invalid == 1

        assert wait_until(all_arrived)
        np.testing.assert_array_equal(source.latest(), [9.0, 9.0, 9.0])
        assert source.stats.gaps == 1 and source.sender_time == 1.0
        time.sleep(0.25)
        assert source.latest() is None
        with pytest.raises(ConfigError, match="--ball-udp.*cannot listen"):
            ball_udp.BallPositionSource(address)             # the port is taken
    finally:
        sender.close()
        source.close()


def wait_until(condition, timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def ball_scene() -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(STAND_SCENE))
    ball = spec.worldbody.add_body(name="ball", pos=[0.6, 0.0, 0.5])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0], mass=0.01)
    return spec


def test_the_virtual_wam_publishes_the_simulated_ball_to_the_backend():
    address = f"127.0.0.1:{free_udp_port()}"
    physics = MujocoArm(scene=ball_scene(), q0=START)
    with can_rig(physics, wam={"ball_udp": address}, host={"ball_udp": address, **OPTIONS}) as (wam, backend):
        backend.open()
        assert backend.ball_position() is None            # nothing simulated yet
        for _ in range(50):                               # the ball falls for 0.1 s
            backend.read()
            backend.write(np.zeros(N_JOINTS))
        assert wait_until(lambda: wam.stats.steps == 50 and backend.ball_position() is not None)
        time.sleep(0.02)
        received = backend.ball_position()
        np.testing.assert_allclose(received, physics.ball_position(), atol=1e-12)
        assert received[2] < 0.5 - 0.5 * 9.81 * 0.09 ** 2   # it fell


# -- the CLI commands on --backend can ----------------------------------------------------------
#: The README's options for a software bus between processes, with an emulator that simulates
#: a person or a ball beside the arm (its teach block).
SLOW_EMULATOR = ["--reply-timeout", "0.0019", "--max-missed", "7"]


@pytest.mark.slow
@pytest.mark.wallclock
def test_status_and_move_drive_the_emulator_in_its_own_process_with_backend_can(capsys):
    """``wamctl status`` and ``wamctl move`` with ``--backend can`` against the virtual WAM
    in a real-time process of its own (:class:`EmulatorProcess`) over a bus that crosses
    processes (vcan0, else the bus the emulator serves): the move's loop runs in its own real-time
    child, as the commands build it from their options. Functional, at 500 Hz on the
    host's wall clock: an attempt is run again only when the command says the host
    probe saw the stall that stopped it (``cause: host``), never blindly."""
    from wamctl.cli import main
    from wamctl.drivers.can.emulator.process import emulator_on_a_shared_bus

    # torque pacing: the emulator simulates when a cycle's torques arrive, after it has
    # answered; with clock pacing it simulates at every frame and, across the Python hub on a
    # 2-core VM, answered past a 1.4 ms deadline (the README's measured limit of this host)
    with emulator_on_a_shared_bus(pose="home", activate=True, auto_activate=0.3, pacing="torque") as (bus, wam):
        can_args = ["--backend", "can", "-i", bus["interface"], "-c", bus["channel"], *SLOW_EMULATOR]
        assert main(["status", *can_args, "--json"]) == 0
        capsys.readouterr()
        for _ in range(3):
            code = main(["move", "start", *can_args, "--yes"])
            captured = capsys.readouterr()
            if code == 0 or "cause: host" not in captured.err:
                break
        assert code == 0, captured
        assert "wall clock" in captured.out and "host probe: late events" in captured.out
        assert main(["status", *can_args, "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        idled = wam.events("pucks_idle")
    # the move reached the start pose; then the command closed the backend, which idled
    # the pucks (torque pacing: the emulated arm stands still once no torques come)
    error = float(re.search(r"max \|error\| ([0-9.e+-]+) rad", captured.out).group(1))
    # SL's PD gains against the joints' dry friction leave up to f / Kp (0.04 rad at J7)
    from wamctl.robot import FRICTION, KP_SL
    assert error < 5e-3 + float(np.max(FRICTION / KP_SL)), captured.out
    q = np.array([row["q_rad"] for row in report["joints"]])
    np.testing.assert_allclose(q, START, atol=0.2)
    assert report["backend"]["backend"] == "can" and report["backend"]["safety_mode"] == "ACTIVE"
    assert idled, "the move's end idles the pucks (the backend is closed)"


# -- the lab assistant who steadies the ball --------------------------------------------------
def _hold_or_swing(arm: MujocoArm, dynamics: ArmDynamics, seconds: float, amplitude: float = 0.0,
                   t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Track START + amplitude sin(2 pi t) on J2, J4, J6 with SL's PD gains for ``seconds``;
    returns (ball positions (n, 3) [m], assisting flags (n,))."""
    n = int(round(seconds / arm.period))
    balls, assisting = np.empty((n, 3)), np.empty(n, dtype=bool)
    wave = np.array([0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0])
    for k in range(n):
        t = t0 + k * arm.period
        reference = START + amplitude * np.sin(2 * np.pi * t) * wave
        velocity = amplitude * 2 * np.pi * np.cos(2 * np.pi * t) * wave
        state = arm._sim.read()
        tau = dynamics.gravity(state.q) + KP_SL * (reference - state.q) + KD_SL * (velocity - state.dq)
        arm.step(tau, np.zeros(N_JOINTS))
        balls[k], assisting[k] = arm.ball_position(), arm.assisting
    return balls, assisting


def _kicked_ballcup_arm(assistant: BallAssistant | None) -> tuple[MujocoArm, np.ndarray]:
    arm = MujocoArm(scene=resolve_scene("ballcup"), q0=START, assistant=assistant)
    hanging = arm.ball_position().copy()          # the scene starts with the string hanging still
    arm._sim.data.qvel[arm._other_dof[:2]] = [3.0, 2.0]     # a swing of ~1.4 m/s
    return arm, hanging


def _ball_in_the_cup(arm: MujocoArm) -> None:
    """Fold the string up over its anchor: the ball lies in (or over) the cup, at rest."""
    import mujoco

    data = arm._sim.data
    data.qpos[arm._string_qpos[0]] = np.pi      # first hinge: the string points up
    data.qvel[arm._other_dof] = 0.0
    mujoco.mj_forward(arm._sim.model, data)


@pytest.mark.parametrize("helper", [None, BallAssistant()], ids=["nobody", "assistant"])
def test_the_assistant_takes_a_caught_ball_out_of_the_cup(helper):
    arm = MujocoArm(scene=resolve_scene("ballcup"), q0=START, assistant=helper)
    hanging = arm.ball_position().copy()
    assert arm.ball_hangs()
    _ball_in_the_cup(arm)
    assert not arm.ball_hangs() and arm.ball_position()[2] > hanging[2] + 0.3
    balls, _ = _hold_or_swing(arm, ArmDynamics(), 1.2)
    assert not arm.ball_hangs() and arm.balls_taken_out == 0   # never within a rollout's hold
    balls, _ = _hold_or_swing(arm, ArmDynamics(), 1.3, t0=1.2)
    if helper is None:        # nobody empties the cup: the next rollout would start with it caught
        assert not arm.ball_hangs() and arm.balls_taken_out == 0
    else:                     # once the arm has been still 1.5 s, out and hanging still again
        assert arm.balls_taken_out == 1 and arm.ball_hangs()
        # (the PD hold sags ~8 mm under the 132 g cup, which the arm-only gravity model omits)
        np.testing.assert_allclose(balls[-1], hanging, atol=0.01)
    arm.close()


def test_the_assistant_stops_the_swinging_ball_below_the_cup_once_the_arm_is_still():
    dynamics = ArmDynamics()
    period = 0.002
    speeds = {}
    for helper in (None, BallAssistant()):
        arm, hanging = _kicked_ballcup_arm(helper)
        balls, assisting = _hold_or_swing(arm, dynamics, 3.5)
        speeds[helper is not None] = np.linalg.norm(np.diff(balls, axis=0), axis=1) / period
        if helper is not None:
            wait = helper.arm_still_time
            # hands off for the first 1.5 s (a rollout's final hold), holding a few ticks
            # later, the ball at rest 1.5 s after that, where it hangs
            assert not assisting[: int((wait - 0.05) / period)].any()
            assert assisting[int((wait + 0.15) / period)]
            assert np.all(speeds[True][int((wait + 1.5) / period):] < 0.02), speeds[True].max()
            np.testing.assert_allclose(balls[-1], hanging, atol=0.01)   # the PD hold's sag under the cup
            # the arm starts to move: the assistant lets go at once, the brake is off
            _, assisting = _hold_or_swing(arm, dynamics, 0.1, amplitude=0.3)
            assert not assisting[int(0.02 / period):].any()
            assert not np.any(arm._sim.data.xfrc_applied)
        arm.close()
    assert speeds[False][int(3.0 / period):].max() > 0.1    # nobody steadies it: it swings on


def test_the_assistant_never_touches_the_ball_while_the_arm_moves():
    dynamics = ArmDynamics()
    paths = []
    for helper in (None, BallAssistant()):
        arm, _ = _kicked_ballcup_arm(helper)
        balls, assisting = _hold_or_swing(arm, dynamics, 2.0, amplitude=0.2)
        assert not assisting.any()
        paths.append(balls)
        arm.close()
    np.testing.assert_array_equal(paths[0], paths[1])    # pure physics: bit for bit


def test_emulate_brings_the_assistant_for_ball_scenes_only(monkeypatch):
    parser = argparse.ArgumentParser()
    emulate_cli.register(parser.add_subparsers())
    made = []
    real = emulate_cli.importlib.import_module("wamctl.drivers.sim.arm").MujocoArm

    def recording(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr("wamctl.drivers.sim.arm.MujocoArm", recording)
    for flags, expected in (([], False), (["--scene", "ballcup"], True),
                            (["--scene", "ballcup", "--no-assistant"], False)):
        args = parser.parse_args(["emulate", "-i", "virtual", "-c", f"a-{uuid.uuid4().hex}",
                                  "--seconds", "0.05", *flags])
        monkeypatch.setattr(sys, "stdin", None)
        assert args.func(args) == 0
        assert (made[-1].assistant is not None) is expected, flags


def test_the_hanging_test_does_not_depend_on_the_pose_at_power_up():
    """Powered up at home (folded, the cup on its side) the emulator still knows how far
    below the cup a hanging ball is: from the string's length, not from that pose."""
    arm = MujocoArm(scene=resolve_scene("ballcup"), q0=HOME, assistant=BallAssistant())
    arm._sim.reset(START)                 # the arm at the start pose, the string straight down
    assert arm.ball_hangs()
    _ball_in_the_cup(arm)
    assert not arm.ball_hangs()
    arm.close()
