"""CanBackend against the virtual WAM on python-can's in-process ``virtual`` bus (threads)."""
from __future__ import annotations

import time
import uuid
from dataclasses import dataclass

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wamctl.backend import Status, create_backend
from wamctl.drivers.can import CanBackend, HeldArm, VirtualWam
from wamctl.drivers.can import protocol as p
from wamctl.drivers.can.emulator.pucks import JOINT_ENCODER_COUNTS
from wamctl.drivers.can.host import CanStatistics
from wamctl.drivers.can.protocol import CAN_ERR_ACK
from wamctl.errors import BackendError, CommunicationError
from wamctl.robot import HOME, JOINT_LOWER, JOINT_UPPER, N_JOINTS

#: Generous deadlines: the machine is shared and the emulator is a Python thread;
#: fault latencies are counted in ticks, so they do not depend on these.
TEST_OPTIONS = dict(zeroing="home", wake_time=0.02, reply_timeout=0.05, safety_poll_ticks=1,
                    query_timeout=0.2, probe_timeout=0.1, activate_timeout=2.0)
RECEIVE_CATEGORIES = ("position_replies", "late_replies", "duplicate_replies", "implausible_replies",
                      "property_replies", "unexpected", "malformed", "error_frames")


@dataclass
class Rig:
    arm: HeldArm
    wam: VirtualWam
    backend: CanBackend
    buses: tuple[can.BusABC, can.BusABC]


@pytest.fixture
def rig():
    made: list[Rig] = []

    def make(arm: HeldArm | None = None, wam_options: dict | None = None, **backend_options) -> Rig:
        channel = f"wam-test-{uuid.uuid4().hex}"
        wam_bus = can.Bus(interface="virtual", channel=channel)
        host_bus = can.Bus(interface="virtual", channel=channel)
        arm = arm or HeldArm()
        wam = VirtualWam(wam_bus, arm, **(wam_options or {})).start()
        backend = CanBackend(bus=host_bus, **{**TEST_OPTIONS, **backend_options})
        made.append(Rig(arm, wam, backend, (wam_bus, host_bus)))
        return made[-1]

    yield make
    for r in made:
        r.backend.close()
        r.wam.stop()
        for bus in r.buses:
            bus.shutdown()
        assert r.wam.error is None, f"the emulator thread died: {r.wam.error!r}"


def random_pose(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(JOINT_LOWER + 0.1, JOINT_UPPER - 0.1)


def motor_counts(q: np.ndarray, cts: np.ndarray) -> np.ndarray:
    return p.WAM7_TRANSMISSION.joint_to_motor_position(q) * cts / (2 * np.pi)


def assert_within_one_count(q_read: np.ndarray, q_true: np.ndarray, cts: np.ndarray) -> None:
    error = np.abs(motor_counts(q_read, cts) - motor_counts(q_true, cts))
    assert np.all(error <= 1.0 + 1e-6), f"motor count errors {error}"


def activate(r: Rig) -> None:
    r.wam.press("activate")
    r.backend.activate()


def tick(backend: CanBackend, tau: np.ndarray | None = None) -> Status:
    backend.read()
    status = backend.read_status()
    write_status = backend.write(np.zeros(N_JOINTS) if tau is None else tau)
    return Status.ERROR if Status.ERROR in (status, write_status) else Status.OK


def ticks_to_fault(backend: CanBackend, limit: int = 10, pace: float = 0.0) -> int:
    """Run ticks until one reports ERROR; return how many it took (1 = the first)."""
    for n in range(1, limit + 1):
        start = time.monotonic()
        if tick(backend) is Status.ERROR:
            return n
        time.sleep(max(0.0, pace - (time.monotonic() - start)))
    pytest.fail(f"no fault within {limit} ticks; statistics {backend.stats}")


def wait_for(condition, timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.002)
    return condition()


def torques_stopped(wam: VirtualWam) -> bool:
    snap = wam.snapshot()
    return all(puck["torque"] == 0 and puck["mode"] == "IDLE" for puck in snap["pucks"].values())


# -- start-up ---------------------------------------------------------------------------------
def test_start_up_wakes_reset_pucks_reads_them_and_defines_home(rig):
    rng = np.random.default_rng(1)
    cts = tuple(int(c) for c in rng.choice([4096, 40960], N_JOINTS))
    ipnm = tuple(int(i) for i in rng.integers(1500, 6000, N_JOINTS))
    # torque limits these IPNM can deliver (start-up refuses the default ones for some)
    r = rig(HeldArm(random_pose(rng)), dict(cts=cts, ipnm=ipnm), torque_limit=(20, 20, 10, 10, 5, 5, 2))
    assert all(puck.status is p.PuckStatus.RESET for puck in r.wam.pucks.values())
    r.backend.open()
    assert sorted(r.backend.pucks) == [*p.WAM_PUCK_IDS, p.SAFETY_PUCK_ID]
    assert all(puck.status is p.PuckStatus.READY for puck in r.wam.pucks.values())
    described = r.backend.describe()["pucks"]
    assert [described[n]["cts"] for n in p.WAM_PUCK_IDS] == list(cts)
    assert [described[n]["ipnm"] for n in p.WAM_PUCK_IDS] == list(ipnm)
    assert [described[n]["pidx"] for n in p.WAM_PUCK_IDS] == [1, 2, 3, 4, 1, 2, 3]
    # not zeroed at power-up: the position was defined at home, the flag set
    assert r.backend.zeroed_at_start is False and r.wam.safety.props["ZERO"] == 1
    assert_within_one_count(r.backend.read().q, HOME, np.array(cts))
    # the safety limits arrived in the units libbarrett uses
    assert r.wam.safety.props["VL2"] == int(1.5 * 4096) and r.wam.safety.props["TL2"] == 8100


def test_a_zeroed_arm_keeps_its_counts(rig):
    q = random_pose(np.random.default_rng(2))
    r = rig(HeldArm(q), dict(zeroed=True, awake=True))
    r.backend.open()
    assert r.backend.zeroed_at_start is True
    assert_within_one_count(r.backend.read().q, q, np.full(N_JOINTS, 4096))


@pytest.mark.parametrize("zeroing,answer", [("refuse", None), ("prompt", False)])
def test_an_unzeroed_arm_is_refused_with_instructions(rig, zeroing, answer):
    r = rig(zeroing=zeroing, confirm=lambda question: answer)
    with pytest.raises(CommunicationError, match="not zeroed.*home pose"):
        r.backend.open()
    assert r.wam.safety.props["ZERO"] == 0, "nothing may be defined without the operator"


def test_the_operator_confirms_zeroing(rig):
    asked = []
    r = rig(zeroing="prompt", confirm=lambda question: asked.append(question) or True)
    r.backend.open()
    assert len(asked) == 1 and "home" in asked[0]
    assert r.wam.safety.props["ZERO"] == 1


def test_a_missing_puck_is_named(rig):
    r = rig()
    r.wam.silence(5)
    with pytest.raises(CommunicationError, match=r"no answer from puck\(s\) 5 .*found: 1, 2, 3, 4, 6, 7, 10"):
        r.backend.open()


@pytest.mark.parametrize("options,match", [
    (dict(motor_firmware=60), "puck 1: motor puck firmware version 60 is not supported"),
    (dict(safety_firmware=42), "puck 10: safety puck firmware version 42 is not supported"),
])
def test_unsupported_firmware_is_named(rig, options, match):
    r = rig(wam_options=options)
    with pytest.raises(p.UnsupportedFirmwareError, match=match):
        r.backend.open()


def test_created_through_the_registry_with_the_cli_options():
    backend = create_backend("can", interface="virtual", channel=f"reg-{uuid.uuid4().hex}",
                             bitrate=None, ball_udp="127.0.0.1:50999", period=0.002)
    assert isinstance(backend, CanBackend) and backend.lockstep is False
    assert backend.reply_timeout == pytest.approx(0.001)


# -- the cycle --------------------------------------------------------------------------------
@pytest.mark.parametrize("joint_encoders", [False, True])
def test_positions_round_trip_through_counts(rig, joint_encoders):
    rng = np.random.default_rng(3)
    r = rig(wam_options=dict(joint_encoders=joint_encoders))
    r.backend.open()
    cts = np.array([r.backend.pucks[n].cts for n in p.WAM_PUCK_IDS])
    for _ in range(20):
        q = random_pose(rng)
        r.arm.place(q)
        # the held arm jumps between poses, which no motor can (the backend would call
        # the replies implausible): forget the last counts, as after zeroing
        r.backend._cycle.tracker.forget_counts()
        state = r.backend.read()
        assert r.backend.read_status() is Status.OK
        assert_within_one_count(state.q, q, cts)
        if joint_encoders:   # pucks 1-4 also report their joint encoders
            expected = np.floor(q[:4] * np.array(JOINT_ENCODER_COUNTS[:4]) / (2 * np.pi))
            assert r.backend.joint_encoder_counts[:4].tolist() == expected.tolist()
    assert r.backend.stats.position_replies == N_JOINTS * r.backend.stats.cycles


def test_torques_arrive_in_each_pucks_slot(rig):
    rng = np.random.default_rng(5)
    r = rig()
    r.backend.open()
    activate(r)
    limit = np.array([25.0, 20.0, 15.0, 15.0, 5.0, 5.0, 2.0])   # libbarrett's PID output limits
    ipnm = np.array([r.backend.pucks[n].ipnm for n in p.WAM_PUCK_IDS], dtype=float)
    for _ in range(20):
        tau = rng.uniform(-limit, limit)
        assert tick(r.backend, tau) is Status.OK
        expected = p.motor_torque_to_puck(p.WAM7_TRANSMISSION.j2mt @ tau, ipnm)
        assert wait_for(lambda expected=expected: [pk.torque for pk in r.wam.pucks.values()]
                        == expected.tolist())
        # what the physics receives: within the quantisation of one puck unit per motor
        bound = np.abs(p.WAM7_TRANSMISSION.j2mp).T @ (1.0 / ipnm)
        assert wait_for(lambda tau=tau, bound=bound: np.all(np.abs(r.arm.last_tau - tau) <= bound + 1e-9))


def test_no_torque_before_activation(rig):
    r = rig()
    r.backend.open()
    assert tick(r.backend, np.full(N_JOINTS, 3.0)) is Status.OK
    assert wait_for(lambda: r.arm.steps >= 1)
    assert np.all(r.arm.last_tau == 0.0) and np.all(r.arm.last_braked)


def test_a_bad_command_stops_torques(rig):
    r = rig()
    r.backend.open()
    activate(r)
    tick(r.backend, np.ones(N_JOINTS))
    r.backend.read()
    assert r.backend.write(np.array([0, 0, np.nan, 0, 0, 0, 0])) is Status.ERROR
    assert r.backend.fault.kind == "bad_command" and r.backend.fault.joint == 2
    assert wait_for(lambda: torques_stopped(r.wam))


# -- faults -----------------------------------------------------------------------------------
def fault_rig(rig, **options) -> Rig:
    r = rig(**options)
    r.backend.open()
    activate(r)
    for _ in range(5):
        assert tick(r.backend, np.full(N_JOINTS, 0.5)) is Status.OK
    return r


FAULTS = {
    "puck_silent": lambda r: r.wam.silence(3),
    "estop": lambda r: r.wam.press("estop"),
    "idle": lambda r: r.wam.press("idle"),
    "bus_off": lambda r: r.wam.bus_off(),
    "error_frame": lambda r: r.wam.send_error_frame(CAN_ERR_ACK),
}


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_each_fault_is_detected_within_two_ticks_and_stops_torques(rig, kind):
    r = fault_rig(rig)
    pairs_before = r.wam.stats.torque_pairs
    FAULTS[kind](r)
    time.sleep(0.005)             # let the emulator act, as between two real ticks
    assert ticks_to_fault(r.backend) <= 2
    assert r.backend.fault.kind == kind
    if kind == "puck_silent":
        assert r.backend.fault.joint == 2 and "J3" in r.backend.fault.message
    assert wait_for(lambda: torques_stopped(r.wam)), r.wam.snapshot()["pucks"]
    # after the fault nothing more is sent as torque, and nothing raises
    time.sleep(0.02)
    pairs = r.wam.stats.torque_pairs
    for _ in range(3):
        assert tick(r.backend, np.ones(N_JOINTS)) is Status.ERROR
    time.sleep(0.02)
    assert r.wam.stats.torque_pairs == pairs and pairs >= pairs_before


def test_late_replies_are_told_from_silence(rig):
    # a paced loop, as the real one: replies 40 ms late arrive after the 20 ms
    # deadline but before the next request 80 ms later
    r = fault_rig(rig, reply_timeout=0.02)
    r.wam.delay_replies(6, 0.04)
    assert ticks_to_fault(r.backend, pace=0.08) <= 2
    assert r.backend.fault.kind == "late_reply" and r.backend.fault.joint == 5
    assert r.backend.stats.late_replies >= 1
    assert wait_for(lambda: torques_stopped(r.wam))


def test_idle_with_a_sparser_poll_is_detected_within_k_plus_one_ticks(rig):
    r = fault_rig(rig, safety_poll_ticks=5)
    r.wam.press("idle")
    assert ticks_to_fault(r.backend) <= 6
    assert r.backend.fault.kind == "idle"


def test_reactivation_after_shift_idle(rig):
    r = fault_rig(rig)
    r.wam.press("idle")
    ticks_to_fault(r.backend)
    r.backend.idle()
    r.wam.auto_activate = 0.01       # the operator presses Shift+Activate again
    r.backend.activate()
    assert r.backend.fault is None and r.wam.stats.auto_activations >= 1
    assert tick(r.backend, np.ones(N_JOINTS)) is Status.OK


@pytest.mark.parametrize("how", ["backend_fault", "loop_idle"])
def test_after_a_fault_only_the_operator_can_reactivate(rig, how):
    """A fault demotes the safety puck to Shift-idle: no program can drive the arm
    again (the firmware ignores promotions) until Shift+Activate is pressed."""
    r = fault_rig(rig, activate_timeout=0.3)
    if how == "backend_fault":
        r.wam.silence(4)
        ticks_to_fault(r.backend)
        r.wam.silence(4, False)
    else:                              # what the loop calls on a limit violation
        tick(r.backend)
    r.backend.idle()
    assert wait_for(lambda: r.wam.safety.mode is p.SafetyMode.IDLE), r.wam.safety.mode
    with pytest.raises(BackendError, match="not activated"):
        r.backend.activate()
    assert r.wam.safety.mode is p.SafetyMode.IDLE and torques_stopped(r.wam)
    r.wam.press("activate")
    r.backend.activate()
    assert tick(r.backend, np.ones(N_JOINTS)) is Status.OK


def test_a_clean_deactivate_leaves_the_safety_state_alone(rig):
    r = fault_rig(rig)
    r.backend.deactivate()
    time.sleep(0.02)
    assert r.wam.safety.mode is p.SafetyMode.ACTIVE
    r.backend.activate()                # no operator needed between two clean runs
    assert tick(r.backend) is Status.OK


def test_the_emulated_operator_never_answers_an_estop(rig):
    r = fault_rig(rig)
    r.wam.auto_activate = 0.0
    r.wam.press("estop")
    time.sleep(0.05)
    assert r.wam.safety.mode is p.SafetyMode.ESTOP and r.wam.stats.auto_activations == 0


def test_a_torque_the_pucks_cannot_deliver_is_refused_not_sent(rig):
    """150 N m on J1 needs 9643 units (150/42 N m x IPNM 2700), beyond TL2 = 8100: the
    backend refuses it (a clamp would deliver 126 N m without telling anyone), sends no
    torque but zero, and stops the torques."""
    r = fault_rig(rig)
    sniffer = can.Bus(interface="virtual", channel=r.buses[0].channel_info.split()[-1])
    try:
        r.backend.read()
        assert r.backend.write(np.array([150.0, 0, 0, 0, 0, 0, 0])) is Status.ERROR
        fault = r.backend.fault
        assert fault.kind == "torque_beyond_pucks" and fault.joint == 0
        assert "puck 1 (J1)" in fault.message and "-9643 units" in fault.message
        assert "J1 126.00" in fault.message            # what a clamp would have delivered
        assert wait_for(lambda: torques_stopped(r.wam))
        frames = []
        while (msg := sniffer.recv(timeout=0.05)) is not None:
            frames.append(msg)
        torque_frames = [m for m in frames if m.arbitration_id in (0x401, 0x402)]
        assert torque_frames and all(p.unpack_torques(m.data)[1] == (0, 0, 0, 0) for m in torque_frames)
    finally:
        sniffer.shutdown()


def test_after_a_fall_to_idle_the_arm_is_measured_where_it_lies_before_the_next_run(rig):
    """An idled WAM sinks (here: J2 0.3 rad, J4 0.2 rad while idle). Re-activated, the
    backend reads every puck anew with the start-up's deadline and restarts the velocity
    filter, so a first tick whose replies come late starts from where the arm lies, at rest,
    not from the counts before the fall (over CAN that gave J2 -540 N m at tick 0)."""
    r = fault_rig(rig)
    cts = np.array([r.backend.pucks[n].cts for n in p.WAM_PUCK_IDS])
    r.wam.press("idle")
    assert ticks_to_fault(r.backend) <= 2 and r.backend.fault.kind == "idle"
    r.backend.deactivate()
    fallen = r.backend.read().q.copy()
    fallen[1] += 0.3
    fallen[3] -= 0.2
    r.arm.place(fallen)
    activate(r)
    for node in p.WAM_PUCK_IDS:       # the first tick's replies miss their deadline
        r.wam.delay_replies(node, 0.1)
    state = r.backend.read()
    assert r.backend.stats.missed_replies > 0
    assert_within_one_count(state.q, fallen, cts)
    assert np.max(np.abs(state.dq)) < 0.5, state.dq


# -- garbage ----------------------------------------------------------------------------------
def category_sum(stats: CanStatistics) -> int:
    return sum(getattr(stats, name) for name in RECEIVE_CATEGORIES)


def test_garbage_on_the_bus_is_counted_and_harmless(rig):
    rng = np.random.default_rng(6)
    q = random_pose(rng)
    r = fault_rig(rig)
    r.arm.place(q)
    # the held arm jumps to q, which no motor can in one tick (whether the replies look
    # implausible would depend on how long the garbage takes to send): forget the counts
    r.backend._cycle.tracker.forget_counts()
    before = r.backend.stats.frames_received
    sent = r.wam.send_garbage(3000, seed=7)
    for _ in range(20):
        assert tick(r.backend) is Status.OK, r.backend.fault
    stats = r.backend.stats
    assert stats.frames_received - before >= sent
    assert category_sum(stats) == stats.frames_received
    assert stats.unexpected + stats.malformed >= sent - stats.property_replies
    assert stats.last_receive_error is None
    assert_within_one_count(r.backend.read().q, q, np.full(N_JOINTS, 4096))


def test_garbage_error_frames_fault_but_never_raise(rig):
    r = fault_rig(rig)
    r.wam.send_garbage(500, seed=8, error_frames=True)
    assert ticks_to_fault(r.backend) == 1 and r.backend.fault.kind == "error_frame"
    assert category_sum(r.backend.stats) == r.backend.stats.frames_received


def test_a_flood_cannot_stall_the_tick(rig):
    r = fault_rig(rig)
    r.wam.send_garbage(5000, seed=9)     # more than 5 ticks can take (2 x FRAME_BUDGET each)
    durations = []
    for _ in range(5):
        start = time.monotonic()
        tick(r.backend)
        durations.append(time.monotonic() - start)
    # each tick takes its budget of queued frames, then gives up at the deadline
    assert max(durations) < 1.0, durations
    assert category_sum(r.backend.stats) == r.backend.stats.frames_received


def test_an_impossible_safety_mode_is_malformed(opened_backend):
    backend = opened_backend
    before = backend.stats.malformed, backend.stats.property_replies
    backend._link.dispatch(can.Message(arbitration_id=p.reply_id(p.SAFETY_PUCK_ID, p.Group.PROPERTY_REPLY),
                                  data=p.encode_reply(8, 7, length=4), is_extended_id=False))
    assert (backend.stats.malformed, backend.stats.property_replies) == (before[0] + 1, before[1])
    assert backend.safety_mode is not None and backend.safety_mode != 7


frames = st.builds(
    lambda can_id, extended, remote, error, fd, data: can.Message(
        arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF), is_extended_id=extended,
        is_remote_frame=remote and not fd, is_error_frame=error, is_fd=fd,
        data=b"" if remote and not fd else data),
    st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(), st.booleans(), st.booleans(),
    st.binary(max_size=8))


@settings(max_examples=1000, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(frames, min_size=1, max_size=50))
def test_the_receive_path_never_raises_and_counts_every_frame(opened_backend, messages):
    """Direct fuzzing of the dispatcher: whatever arrives is counted exactly once."""
    backend = opened_backend
    stats_before = category_sum(backend.stats)
    for message in messages:
        backend._link.dispatch(message)
    assert category_sum(backend.stats) - stats_before == len(messages)
    assert backend.stats.last_receive_error is None


@pytest.fixture(scope="module")
def opened_backend():
    channel = f"wam-fuzz-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    wam = VirtualWam(buses[0], HeldArm()).start()
    backend = CanBackend(bus=buses[1], **TEST_OPTIONS)
    backend.open()
    yield backend
    backend.close()
    wam.stop()
    for bus in buses:
        bus.shutdown()


def test_max_missed_comes_from_the_argument_or_the_environment(monkeypatch):
    from wamctl.drivers.can.host.options import DEFAULT_MAX_MISSED, MAX_MISSED_VARIABLE
    from wamctl.errors import ConfigError
    monkeypatch.delenv(MAX_MISSED_VARIABLE, raising=False)
    assert CanBackend(interface="virtual", channel="x").max_missed == DEFAULT_MAX_MISSED == 2
    monkeypatch.setenv(MAX_MISSED_VARIABLE, "5")
    assert CanBackend(interface="virtual", channel="x").max_missed == 5
    assert CanBackend(interface="virtual", channel="x", max_missed=3).max_missed == 3
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(MAX_MISSED_VARIABLE, bad)
        with pytest.raises(ConfigError, match=MAX_MISSED_VARIABLE) as err:
            CanBackend(interface="virtual", channel="x")
        assert bad in str(err.value)
