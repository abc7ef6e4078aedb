"""The software CAN bus (:mod:`wamctl.drivers.can.hub`) against python-can's own socketcand client.

Fast tests: the wire format cross-checked with python-can's converters, the
handshake, relaying across processes (order, IDs, DLC, data), channels, error
frames. The slow test runs the user's three terminals: hub, ``wamctl emulate``
and ``wamctl status`` / ``wamctl move start`` over it.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.socketcand import socketcand as python_can_socketcand
from can_rig import assert_bus_off_within, run_cycles_at_home
from hypothesis import given
from hypothesis import strategies as st

from wamctl.drivers.can.hub import JOIN_GRACE, CanHub
from wamctl.drivers.can.hub_wire import LOOPBACK, format_frame, parse_send

PROJECT = Path(__file__).resolve().parents[1]
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(PROJECT), *filter(None, [os.environ.get("PYTHONPATH")])])}


def connect(hub: CanHub, channel: str = "can0") -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host=LOOPBACK, port=hub.port,
                   tcp_tune=True)


def random_frames(seed: int, n: int) -> list[can.Message]:
    """Standard and extended IDs over their whole range, DLC 0..8, random bytes."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        extended = bool(rng.integers(0, 2))
        can_id = int(rng.integers(0, (1 << 29) if extended else (1 << 11)))
        data = bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8))
        frames.append(can.Message(arbitration_id=can_id, is_extended_id=extended, data=data))
    return frames


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.dlc, bytes(a.data)) == \
        (b.arbitration_id, b.is_extended_id, b.dlc, bytes(b.data))


def receive(bus: can.BusABC, n: int, timeout: float = 5.0) -> list[can.Message]:
    received, deadline = [], time.monotonic() + timeout
    while len(received) < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=0.1)
        if msg is not None:
            received.append(msg)
    return received


@pytest.fixture
def hub():
    with CanHub(0) as running:
        yield running


# ----------------------------------------------------------------------------- wire format
frames = st.builds(
    lambda ext, ident, data: can.Message(arbitration_id=ident % ((1 << 29) if ext else (1 << 11)),
                                         is_extended_id=ext, data=data),
    st.booleans(), st.integers(0, (1 << 29) - 1), st.binary(max_size=8))


@given(frames, st.floats(0, 4e9))
def test_the_wire_format_round_trips_through_python_cans_own_converters(msg, timestamp):
    """python-can's ``< send >`` parses back to the frame; our ``< frame >`` parses in
    python-can to the same frame, with the timestamp to the microsecond."""
    sent = python_can_socketcand.convert_can_message_to_ascii_message(msg)
    can_id, extended, data = parse_send(sent[1:-1].split())
    assert (can_id, extended, data) == (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
    text = format_frame(can_id, extended, data, timestamp).decode("ascii")
    back = python_can_socketcand.convert_ascii_message_to_can_message(text)
    assert same_frame(back, msg)
    assert abs(back.timestamp - timestamp) <= 1e-6 + 1e-15 * timestamp


@pytest.mark.parametrize("tokens, problem", [
    (["send", "800", "0"], "out of range"),            # 3 digits: a standard ID, max 7FF
    (["send", "123", "9"] + ["0"] * 9, "DLC"),
    (["send", "123", "2", "1"], "data bytes"),
    (["send", "123", "1", "100"], "byte"),
    (["send", "12x", "0"], "invalid literal"),
    (["send", "123"], "needs"),
])
def test_malformed_sends_are_refused_with_the_reason(tokens, problem):
    with pytest.raises(ValueError, match=problem):
        parse_send(tokens)


# ----------------------------------------------------------------------------- protocol
def _raw_client(hub: CanHub) -> socket.socket:
    sock = socket.create_connection(hub.address, timeout=2.0)
    assert sock.recv(64) == b"< hi >"
    return sock


def test_handshake_and_refusals_before_raw_mode(hub):
    sock = _raw_client(hub)
    try:
        sock.sendall(b"< rawmode >")                        # no channel yet
        assert sock.recv(256).startswith(b"< error ")
        sock.sendall(b"< open bad/name >")
        assert sock.recv(256).startswith(b"< error ")
        sock.sendall(b"< open can0 >")
        assert sock.recv(64) == b"< ok >"
        sock.sendall(b"< echo >")
        assert sock.recv(64) == b"< echo >"
        sock.sendall(b"< rawmode >")
        assert sock.recv(64) == b"< ok >"
    finally:
        sock.close()
    assert hub.stats.malformed == 2


def test_hub_listens_on_loopback_only():
    with CanHub(0) as running:
        assert running.address[0] == "127.0.0.1"
        assert running._listener.getsockname()[0] == "127.0.0.1"


# ----------------------------------------------------------------------------- relaying
RELAY = textwrap.dedent("""
    import sys, can
    bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1",
                  port=int(sys.argv[1]), tcp_tune=True)
    n = int(sys.argv[2])
    bus.send(can.Message(arbitration_id=0x7FF, data=b"ready", is_extended_id=False))
    for _ in range(n):   # echo every frame back unchanged
        msg = bus.recv(timeout=10.0)
        if msg is None:
            sys.exit("timed out")
        bus.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                             data=msg.data))
    bus.shutdown()
""")


def test_frames_cross_processes_in_order_with_ids_dlc_and_data(hub):
    """A child process echoes N random frames: every one comes back, in order, unchanged;
    a bystander on the bus hears every frame of both directions, one on another channel
    nothing."""
    sent = random_frames(seed=7, n=400)
    host = connect(hub)
    bystander = connect(hub)
    elsewhere = connect(hub, "can1")
    child = subprocess.Popen([sys.executable, "-c", RELAY, str(hub.port), str(len(sent))],
                             env=CHILD_ENV, stderr=subprocess.PIPE, text=True)
    try:
        ready = receive(host, 1, timeout=30.0)
        assert ready and bytes(ready[0].data) == b"ready", child.stderr
        for msg in sent:
            host.send(msg)
        echoed = receive(host, len(sent))
        assert child.wait(timeout=10) == 0, child.stderr.read()
        assert len(echoed) == len(sent)
        mismatched = [i for i, (a, b) in enumerate(zip(sent, echoed)) if not same_frame(a, b)]
        assert not mismatched, f"first difference at frame {mismatched[0]}"
        heard = receive(bystander, 1 + 2 * len(sent))
        key = lambda m: (m.arbitration_id, m.is_extended_id, m.dlc, bytes(m.data))  # noqa: E731
        assert sorted(map(key, heard)) == sorted(map(key, [ready[0], *sent, *sent]))
        assert elsewhere.recv(timeout=0.05) is None
        assert host.recv(timeout=0.05) is None          # nobody hears its own frames
    finally:
        if child.poll() is None:
            child.kill()
        for bus in (host, bystander, elsewhere):
            bus.shutdown()


def test_frames_for_a_client_still_in_its_handshake_are_held_not_lost(hub):
    early = connect(hub)
    listener = connect(hub)                       # has not sent anything: not joined yet
    t0 = time.monotonic()
    early.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    got = listener.recv(timeout=2.0)
    assert got is not None and bytes(got.data) == b"\x01"
    assert time.monotonic() - t0 <= JOIN_GRACE + 1.0
    early.shutdown()
    listener.shutdown()


def test_injected_error_frames_reach_python_can_as_error_frames(hub):
    a, b = connect(hub), connect(hub)
    other = connect(hub, "can1")
    try:
        a.send(can.Message(arbitration_id=1, is_extended_id=False))   # join
        b.send(can.Message(arbitration_id=2, is_extended_id=False))
        assert receive(a, 1) and receive(b, 1)
        hub.inject_error("can0", 0x040)           # SocketCAN's CAN_ERR_BUSOFF
        for bus in (a, b):
            msg = bus.recv(timeout=2.0)
            assert msg is not None and msg.is_error_frame and msg.arbitration_id == 0x040
        assert other.recv(timeout=0.05) is None
    finally:
        for bus in (a, b, other):
            bus.shutdown()


def test_the_cli_prints_a_config_python_can_accepts():
    process = subprocess.Popen([sys.executable, str(PROJECT / "tools" / "canhub.py"), "--port", "0",
                                "--quiet"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
    try:
        line = process.stdout.readline()
        assert line.startswith("export CAN_CONFIG='"), process.stderr.read()
        config = json.loads(line.split("=", 1)[1].strip().strip("'"))
        os.environ["CAN_CONFIG"] = json.dumps(config)
        try:   # python-can merges CAN_CONFIG into what the command line gave
            bus = can.Bus(interface="socketcand", channel="can0")
        finally:
            del os.environ["CAN_CONFIG"]
        assert f"127.0.0.1:{config['port']}" in bus.channel_info
        bus.shutdown()
    finally:
        process.terminate()
        _, err = process.communicate(timeout=10)
    assert process.returncode == 0
    assert '"clients_connected": 1' in err        # stopped cleanly and said what it did


# ----------------------------------------------------------------------------- end to end

def _fifo_if_permitted() -> None:
    """preexec_fn: SCHED_FIFO 50 for an emulator child when permitted (the pucks are
    hardware; the hub asks for it itself, ``wamctl move`` too), else as it was."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (AttributeError, PermissionError, OSError):
        pass


@pytest.mark.slow
@pytest.mark.wallclock
def test_two_terminals_emulate_and_move_over_the_hub(tmp_path):
    """``wamctl hub`` + ``wamctl emulate`` + ``wamctl status`` and ``wamctl move start``,
    each its own process, as a user runs them in three terminals.

    The move's loop runs in its own real-time child. On a loaded machine a scheduling
    stall of a few ms can trip the backend's deadline (two missed ticks); an attempt is
    retried (after the emulated operator's Shift+Activate: the fault demoted the safety
    puck) only when ``wamctl move`` says the host probe saw that stall (``cause: host``),
    never blindly.
    """
    hub = subprocess.Popen([sys.executable, "-m", "wamctl", "hub", "--port", "0",
                            "--quiet"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True, env=CHILD_ENV)
    emulator = None
    try:
        line = hub.stdout.readline()
        env = {**CHILD_ENV, "CAN_CONFIG": line.split("=", 1)[1].strip().strip("'")}
        # 200 Hz: the reply deadline scales with the period, so a CI machine's
        # scheduling stall of a few ms does not decide the test; the protocol,
        # the processes and the hub are the same as at 500 Hz.
        period = ["--period", "0.005"]
        can_args = ["--backend", "can", "-i", "socketcand", "-c", "can0", *period]
        log_path = tmp_path / "emulate.log"
        with open(log_path, "w") as log:
            emulator = subprocess.Popen(
                [sys.executable, "-m", "wamctl", "emulate", "-i", "socketcand", "-c", "can0",
                 "--zeroed", "--activate", "--auto-activate", "0.5", *period],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                stderr=log, env=env, cwd=tmp_path, text=True, preexec_fn=_fifo_if_permitted)
        deadline = time.monotonic() + 120
        while "virtual WAM on" not in log_path.read_text():
            assert emulator.poll() is None, log_path.read_text()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        status = subprocess.run([sys.executable, "-m", "wamctl", "status", *can_args],
                                env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, status.stderr
        assert "socketcand on can0@127.0.0.1" in status.stdout
        for _ in range(3):
            move = subprocess.run([sys.executable, "-m", "wamctl", "move", "start", *can_args,
                                   "--yes"], env=env, cwd=tmp_path, capture_output=True,
                                  text=True, timeout=180)
            if move.returncode == 0 or "cause: host" not in move.stderr:
                break   # run again only what the host probe saw as the host's stall
        assert move.returncode == 0, move.stderr
        emulator.stdin.write("quit\n")
        emulator.stdin.flush()
        assert emulator.wait(timeout=30) == 0, log_path.read_text()
    finally:
        for process in (emulator, hub):
            if process is not None and process.poll() is None:
                process.terminate()
                process.wait(timeout=10)


# ----------------------------------------------------------------------------- the WAM over it
def test_the_can_backend_runs_the_virtual_wam_over_the_hub_and_sees_injected_bus_off(hub):
    """CanBackend and VirtualWam (held arm) on two socketcand connections: start-up,
    cycles with every reply, and a bus-off error frame from the hub trips ``bus_off``."""
    from wamctl.drivers.can import CanBackend, HeldArm, VirtualWam
    from wamctl.robot import HOME

    wam_bus = connect(hub)
    wam = VirtualWam(wam_bus, HeldArm(HOME), zeroed=True, awake=True).start()
    wam.press("activate")
    # generous deadlines: host and pucks share this interpreter (and its GIL) here
    backend = CanBackend(bus=connect(hub), reply_timeout=0.05, query_timeout=0.5, zeroing="refuse")
    try:
        run_cycles_at_home(backend, 50)
        hub.inject_error("can0", 0x040)
        assert_bus_off_within(backend)
    finally:
        backend.close()
        backend._given_bus.shutdown()
        wam.stop()
        wam_bus.shutdown()


def test_frames_are_stamped_when_the_kernel_got_them_not_when_the_hub_did(hub):
    """A hub held up by the scheduler does not shift the timestamps: a frame carries
    the time its sender's bytes arrived (SO_TIMESTAMP), within a millisecond."""
    sender, receiver = connect(hub), connect(hub)
    try:
        sender.send(can.Message(arbitration_id=0x1, data=b"\x00", is_extended_id=False))
        receive(receiver, 1)                    # both past the handshake
        original = hub._on_readable

        def late(client):
            time.sleep(0.05)                    # the hub gets to the bytes 50 ms late
            original(client)

        hub._on_readable = late
        sent = time.time()
        sender.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        (msg,) = receive(receiver, 1)
        arrived = time.time()
        assert arrived - sent >= 0.05
        assert abs(msg.timestamp - sent) < 1e-3, (msg.timestamp - sent, arrived - sent)
    finally:
        sender.shutdown()
        receiver.shutdown()


# ----------------------------------------------------------------------------- the fail-safe's handle
def test_a_client_in_bcm_mode_hears_nothing_but_may_still_send(hub):
    """socketcand's ``< bcmmode >`` (no subscriptions here): the hub delivers nothing to it,
    so a handle kept open for hours fills no buffer and holds up nobody; its frames still
    go out; ``< rawmode >`` puts it back on the bus."""
    quiet, other = connect(hub), connect(hub)
    try:
        quiet._tcp_send("< bcmmode >")
        time.sleep(JOIN_GRACE + 0.05)
        dropped = hub.stats.dropped_not_raw
        for msg in random_frames(1, 20):
            other.send(msg)
        deadline = time.monotonic() + 2
        while hub.stats.dropped_not_raw < dropped + 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert hub.stats.dropped_not_raw == dropped + 20      # none of them was queued for it
        quiet.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        got = receive(other, 1)
        assert len(got) == 1 and got[0].arbitration_id == 0x123
        quiet._tcp_send("< rawmode >")
        quiet.send(can.Message(arbitration_id=0x124, data=b"", is_extended_id=False))   # joins at once
        receive(other, 1)
        sent = random_frames(2, 5)
        for msg in sent:
            other.send(msg)
        heard = receive(quiet, 5)
        assert [m.arbitration_id for m in heard] == [m.arbitration_id for m in sent]
    finally:
        quiet.shutdown()
        other.shutdown()


@pytest.mark.wallclock
def test_the_can_fail_safe_idles_an_active_wam_over_the_hub_from_its_quiet_handle(hub, monkeypatch):
    """CanFailSafe (the CAN backend's Backend.failsafe) opened on the hub, muted while the
    pucks talk, then engaged: every puck IDLE, the safety puck (read as ACTIVE) demoted."""
    from wamctl.drivers.can import CanBackend, HeldArm, VirtualWam
    from wamctl.robot import START

    monkeypatch.setenv("CAN_CONFIG", json.dumps({"host": LOOPBACK, "port": hub.port, "tcp_tune": True}))
    # pucks, hub and fail-safe share this interpreter here: the safety puck's answer must
    # not wait 5 ms for the GIL (the fail-safe waits 5 ms for it)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    wam_bus = connect(hub)
    wam = VirtualWam(wam_bus, HeldArm(START), zeroed=True, awake=True).start()
    wam.press("activate")
    failsafe = CanBackend.failsafe(interface="socketcand", channel="can0", period=0.002)
    talker = connect(hub)
    time.sleep(JOIN_GRACE + 0.05)       # the emulator, silent so far, hears the bus from now on
    try:
        before = hub.stats.dropped_not_raw
        for _ in range(50):
            talker.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))   # nobody answers
        deadline = time.monotonic() + 2
        while hub.stats.dropped_not_raw < before + 50 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert hub.stats.dropped_not_raw >= before + 50       # the quiet handle got none
        assert all(p["mode"] == "TORQUE" for p in wam.snapshot()["pucks"].values())
        engaged_at = time.monotonic()
        said = failsafe.engage()
        report = failsafe.report
        assert report.safety_mode == "ACTIVE" and report.safety_demoted and not report.failures
        assert "idled every puck" in said and "Shift+Activate" in said
        deadline = time.monotonic() + 2
        while not wam.events("pucks_idle") and time.monotonic() < deadline:
            time.sleep(0.005)
        idle = wam.events("pucks_idle")
        assert idle and idle[0]["t"] >= engaged_at
        while wam.snapshot()["safety_mode"] != "IDLE" and time.monotonic() < deadline:
            time.sleep(0.005)
        snapshot = wam.snapshot()
        assert {p["mode"] for p in snapshot["pucks"].values()} == {"IDLE"} and snapshot["safety_mode"] == "IDLE"
    finally:
        sys.setswitchinterval(switch)
        failsafe.close()
        talker.shutdown()
        wam.stop()
        wam_bus.shutdown()
