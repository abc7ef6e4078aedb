"""The virtual WAM as the bus itself (:mod:`wamctl.drivers.can.emulator.on_hub`,
``wamctl emulate --serve``): the pucks inside the hub's process, one hop from the host.

Cross-checks: the same CAN backend, start-up and cycle as over ``wamctl hub``;
every other client still hears the whole bus (a sniffer sees the host's requests
and the pucks' replies); error frames from the emulator reach python-can as
error frames; the command line refuses what cannot work, naming the option.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from can_rig import assert_bus_off_within, run_cycles_at_home

from wamctl.drivers.can import CanBackend, HeldArm, VirtualWam
from wamctl.drivers.can import protocol as p
from wamctl.drivers.can.emulator.on_hub import HubBus
from wamctl.drivers.can.hub import CanHub
from wamctl.drivers.can.hub_wire import LOOPBACK
from wamctl.robot import HOME

PROJECT = Path(__file__).resolve().parents[1]
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(PROJECT), *filter(None, [os.environ.get("PYTHONPATH")])])}


def connect(port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", channel="can0", host=LOOPBACK, port=port, tcp_tune=True)


@pytest.fixture
def served():
    """A VirtualWam (held arm) serving its own bus on a free loopback port."""
    bus = HubBus(CanHub(0))
    wam = VirtualWam(bus, HeldArm(HOME), zeroed=True, awake=True).start()
    try:
        yield wam, bus.hub.port
    finally:
        wam.stop()
        bus.shutdown()


def test_the_can_backend_runs_the_virtual_wam_on_the_bus_it_serves_and_a_sniffer_hears_it_all(served):
    wam, port = served
    wam.press("activate")
    sniffer = connect(port)
    # generous deadlines: host and pucks share this interpreter (and its GIL) here
    backend = CanBackend(bus=connect(port), reply_timeout=0.05, query_timeout=0.5, zeroing="refuse")
    try:
        run_cycles_at_home(backend, 50)
        assert wam.stats.torque_pairs >= 50          # the host's torques reached the pucks
        heard = []
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            msg = sniffer.recv(timeout=0.2)
            if msg is None:
                break
            heard.append(msg.arbitration_id)
        get_p = p.encode_id(p.HOST_ID, p.Group.WAM, to_group=True)
        replies = {p.reply_id(node, p.Group.POSITION_REPLY) for node in p.WAM_PUCK_IDS}
        assert heard.count(get_p) >= 50, "the host's requests reach every client"
        assert replies <= set(heard) and sum(i in replies for i in heard) >= 7 * 50, \
            "the pucks' replies reach every client, not only the host"
        wam.send_error_frame(p.CAN_ERR_BUSOFF)
        assert_bus_off_within(backend)
    finally:
        backend.close()
        backend._given_bus.shutdown()
        sniffer.shutdown()


def test_a_frame_reaches_the_pucks_with_the_kernels_receive_time(served):
    """The node hears a frame stamped when its bytes arrived (as over the hub), which the
    clock pacing simulates it at."""
    wam, port = served
    host = connect(port)
    seen: list[can.Message] = []
    original = wam.receive
    wam.receive = lambda msg: (seen.append(msg), original(msg))[1]
    try:
        sent = time.time()
        host.send(can.Message(arbitration_id=p.encode_id(p.HOST_ID, p.Group.WAM, to_group=True),
                              data=p.encode_get(wam.board.position_prop), is_extended_id=False))
        deadline = time.monotonic() + 2.0
        while not seen and time.monotonic() < deadline:
            time.sleep(0.005)
        assert seen, "the frame reached the pucks"
        assert abs(seen[0].timestamp - sent) < 0.05
    finally:
        wam.receive = original
        host.shutdown()


def test_stopping_the_emulator_closes_the_bus_it_serves():
    """The bus goes with the pucks: after ``stop()`` its port refuses connections, and a
    connected client reads end-of-stream."""
    import socket

    bus = HubBus(CanHub(0))
    port = bus.hub.port
    wam = VirtualWam(bus, HeldArm(HOME), zeroed=True, awake=True).start()
    raw = socket.create_connection((LOOPBACK, port), timeout=2.0)
    assert raw.recv(64) == b"< hi >"
    wam.stop()
    bus.shutdown()
    assert raw.recv(64) == b""
    raw.close()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection((LOOPBACK, port), timeout=2.0)


# ----------------------------------------------------------------------------- the command line
def _emulate(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "wamctl", "emulate", *args], env=CHILD_ENV,
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("args, named", [
    (["--serve", "70000"], "--serve"),
    (["--serve", "0", "-i", "virtual"], "--interface"),
])
def test_emulate_serve_refuses_what_cannot_work_naming_the_option(args, named):
    result = _emulate(*args)
    assert result.returncode == 2, result
    assert named in result.stderr


def test_emulate_serve_refuses_a_port_in_use():
    with CanHub(0) as taken:
        result = _emulate("--serve", str(taken.port), "--seconds", "1")
    assert result.returncode == 2, result
    assert "--serve" in result.stderr and str(taken.port) in result.stderr


@pytest.mark.slow
def test_status_reaches_wamctl_emulate_serve_with_the_config_line_it_prints(tmp_path):
    """Two terminals: ``wamctl emulate --serve 0`` prints the CAN_CONFIG line; ``wamctl status``
    with it finds the pucks, as it does through ``wamctl hub``."""
    emulator = subprocess.Popen([sys.executable, "-m", "wamctl", "emulate", "--serve", "0", "--zeroed",
                                 "--activate", "--seconds", "60"], env=CHILD_ENV, cwd=tmp_path,
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    try:
        line = emulator.stdout.readline()
        assert line.startswith("export CAN_CONFIG='"), emulator.stderr.read()
        config = json.loads(line.split("=", 1)[1].strip().strip("'"))
        env = {**CHILD_ENV, "CAN_CONFIG": json.dumps(config)}
        status = subprocess.run([sys.executable, "-m", "wamctl", "status", "--backend", "can", "-i",
                                 "socketcand", "-c", "can0", "--json"],
                                env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, status.stderr
        report = json.loads(status.stdout)
        assert report["backend"]["safety_mode"] == "ACTIVE"
    finally:
        emulator.terminate()
        emulator.wait(timeout=30)


@pytest.mark.slow
@pytest.mark.wallclock
@pytest.mark.parametrize("server", ["emulator", "hub"])
def test_bench_can_across_processes_reports_the_cycle_beside_the_host_probe(server):
    """``wamctl bench can --emulator process`` over either software bus: one JSON object with
    the cycle's percentiles, the frames per cycle and the host probe of the same window
    (timing is what it measures, so nothing here asserts a figure)."""
    result = subprocess.run([sys.executable, "-m", "wamctl", "bench", "can", "--emulator", "process",
                             "--bus-server", server, "--seconds", "1"], env=CHILD_ENV, capture_output=True,
                            text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert result.returncode in (0, 1), result.stderr      # 1: a fault was counted (reported)
    report = json.loads(result.stdout)
    assert report["bench"] == "can" and report["emulator"] == "process"
    expected = "vcan0" if Path("/sys/class/net/vcan0").exists() else \
        {"emulator": "the bus the emulator serves", "hub": "a wamctl hub process"}[server]
    assert report["bus"].startswith(expected)
    # how many cycles a second gives depends on the host (faults stop and restart the hold)
    assert report["cycles"] > 0 and set(report["cycle_us"]) >= {"p50", "p99", "max"}
    assert report["frames_per_cycle"]["received"] > 0
    assert set(report["host_probe"]) == {"late_events", "p99_us", "max_us"}
