"""One way onto a bus, and errors a person understands.

* Every python-can bus the project opens is opened by ``wamctl.drivers.can.host.bus``
  through the guard; the test lists every place a bus (or the hub's socket) is opened.
* Nothing goes beyond loopback unless told to; an emulated WAM answers only on a bus
  that cannot have a real arm on it, unless ``--no-arm-on-bus`` says so.
* Every socketcand, hub and configuration failure is one line naming the variable, host
  or port and what to do: exit 2 when the bus as configured cannot be opened, the same
  on every interface; python-can's reconnect messages are rate-limited.
* The host side imports neither the emulator, nor the MuJoCo driver, nor the tasks.
"""
from __future__ import annotations

import ast
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from wamctl.cli import main
from wamctl.drivers.can import CanBackend
from wamctl.drivers.can.host import bus as guard
from wamctl.drivers.can.host.bus import ALLOW_NETWORK_ENV, RateLimit, refuse_network_interfaces
from wamctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("wamctl", "drivers", "tasks", "tools")
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
for name in ("CAN_CONFIG", "CAN_INTERFACE", "CAN_CHANNEL", ALLOW_NETWORK_ENV):
    CHILD_ENV.pop(name, None)


# -- where buses are opened ----------------------------------------------------------------------
def _python_files():
    for top in SOURCES:
        for dirpath, _dirs, names in os.walk(ROOT / top):   # not through the wamctl/drivers links
            yield from (Path(dirpath) / n for n in sorted(names) if n.endswith(".py"))


def _calls(path: Path):
    """(enclosing function, dotted callee) of every call in a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    stack: list[str] = []

    def dotted(node: ast.AST) -> str:
        if isinstance(node, ast.Name):
            return node.id
        if isinstance(node, ast.Attribute):
            return f"{dotted(node.value)}.{node.attr}"
        return "?"

    def visit(node: ast.AST):
        named = isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
        if named:
            stack.append(node.name)
        if isinstance(node, ast.Call):
            yield ".".join(stack), dotted(node.func)
        for child in ast.iter_child_nodes(node):
            yield from visit(child)
        if named:
            stack.pop()

    yield from visit(tree)


#: Every place the project opens a bus, and why each is guarded.
BUS_OPENINGS = {
    # python-can buses: the only constructor call, behind open_bus's guard
    ("drivers/can/host/bus.py", "_construct", "can.Bus"),
    # the hub's listening socket: bound to 127.0.0.1 only (test_can_hub)
    ("drivers/can/hub.py", "CanHub.__init__", "socket.socket"),
    # the hub probe: refuses any host but loopback before connecting
    ("drivers/can/hub_wire.py", "probe", "socket.create_connection"),
    # the bus the emulator serves itself: a CanHub (above: 127.0.0.1 only) with the pucks inside
    ("drivers/can/emulator/process.py", "_serve", "on_hub.HubBus"),
    ("wamctl/cli/emulate.py", "_serve_bus", "on_hub.HubBus"),
}
BUS_CONSTRUCTORS = ("can.Bus", "can.interface.Bus", "can.ThreadSafeBus", "interface.Bus",
                    "socket.socket", "socket.create_connection", "SocketcanBus", "VirtualBus",
                    "SocketCanDaemonBus", "UdpMulticastBus", "HubBus")


def test_every_place_a_bus_is_opened_is_listed_and_guarded():
    found = set()
    for path in _python_files():
        rel = str(path.relative_to(ROOT))
        if rel in ("drivers/can/ball_udp.py", "wamctl/campaign/network.py"):
            continue    # UDP ball stream (loopback enforced) and the audit itself: no CAN bus
        for where, callee in _calls(path):
            if callee in BUS_CONSTRUCTORS or callee.endswith((".Bus", ".HubBus")):
                found.add((rel, where, callee))
    assert found == BUS_OPENINGS


def test_the_host_side_imports_no_emulator_no_simulator_and_no_task():
    forbidden = ("wamctl.drivers.can.emulator", "wamctl.drivers.sim", "wamctl.tasks")
    for path in sorted((ROOT / "drivers" / "can" / "host").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] if node.level == 0 else \
                    [("..emulator" if (node.module or "").startswith("emulator") else "")]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                names = [node.value]
            assert not any(n.startswith(forbidden) or n == "..emulator" for n in names), (path, names)
    probe = ("import sys, wamctl.drivers.can.host, wamctl.drivers.can; "
             f"print([m for m in sys.modules if m.startswith({forbidden!r})])")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=CHILD_ENV,
                         check=True)
    assert out.stdout.strip() == "[]", out.stdout


# -- nothing beyond loopback ---------------------------------------------------------------------
def test_udp_multicast_is_refused_before_any_socket_is_opened(monkeypatch):
    monkeypatch.delenv(ALLOW_NETWORK_ENV, raising=False)
    backend = CanBackend(interface="udp_multicast", channel="239.74.163.2")
    with pytest.raises(ConfigError, match="--interface.*udp_multicast.*beyond this machine"):
        backend.open()


def test_the_interface_from_python_can_config_is_checked_too(monkeypatch):
    monkeypatch.delenv(ALLOW_NETWORK_ENV, raising=False)
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    with pytest.raises(ConfigError, match="udp_multicast"):
        refuse_network_interfaces(None, "239.74.163.2")


@pytest.mark.parametrize("interface", ["virtual", "socketcan", "socketcand", None])
def test_local_interfaces_pass(monkeypatch, interface):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    refuse_network_interfaces(interface, "vcan0")


def test_explicit_permission_lets_it_through(monkeypatch):
    monkeypatch.setenv(ALLOW_NETWORK_ENV, "1")
    refuse_network_interfaces("udp_multicast", "239.74.163.2")


def test_a_socketcand_server_beyond_loopback_is_refused_before_connecting(monkeypatch):
    monkeypatch.delenv(ALLOW_NETWORK_ENV, raising=False)
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"host": "10.0.0.5", "port": 29536}))
    connects = []
    monkeypatch.setattr(socket, "create_connection", lambda *a, **k: connects.append(a))
    with pytest.raises(ConfigError, match="CAN_CONFIG.*'host'.*10.0.0.5.*beyond this machine"):
        guard.open_bus(guard.BusOptions("socketcand", "can0"))
    assert connects == []


# -- an emulated WAM only where no arm can be ------------------------------------------------------
def test_an_emulator_on_a_bus_with_hardware_is_refused_unless_told(monkeypatch, tmp_path, capsys):
    """can0 with a device behind it (sysfs, faked here): the guard refuses before anything
    opens, and says how to insist; insisting gets as far as this kernel allows (no AF_CAN)."""
    monkeypatch.setattr(guard, "SYSFS_NET", tmp_path)
    (tmp_path / "can0" / "device").mkdir(parents=True)
    assert main(["emulate", "-i", "socketcan", "-c", "can0", "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "--no-arm-on-bus" in err and "socketcan/can0" in err and "Traceback" not in err
    assert main(["bench", "can", "-i", "socketcan", "-c", "can0", "--seconds", "0.1"]) == 2
    assert "--no-arm-on-bus" in capsys.readouterr().err
    code = main(["emulate", "-i", "socketcan", "-c", "can0", "--seconds", "0.1", "--no-arm-on-bus"])
    err = capsys.readouterr().err
    assert "--no-arm-on-bus" not in err
    if not Path("/sys/class/net/can0").exists():        # no such interface on this machine
        assert code == 2 and "--channel" in err


def test_software_buses_are_told_from_hardware(monkeypatch, tmp_path):
    monkeypatch.setattr(guard, "SYSFS_NET", tmp_path)
    (tmp_path / "vcan0").mkdir()
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "device").mkdir()     # a driver behind it: real hardware
    assert guard.software_bus({"interface": "socketcan", "channel": "vcan0"})
    assert guard.software_bus({"interface": "socketcan", "channel": "can0"}) is None
    assert guard.software_bus({"interface": "virtual", "channel": "x"})
    assert guard.software_bus({"interface": "pcan", "channel": "PCAN_USBBUS1"}) is None


class FakeSocketcand:
    """A loopback server that greets as socketcand but is not the hub (it could bridge a real bus)."""

    def __init__(self) -> None:
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(4)
        self.port = self.listener.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            with conn:
                conn.sendall(b"< hi >")
                try:
                    conn.recv(64)
                    conn.sendall(b"< error unknown command >")
                except OSError:
                    pass

    def close(self) -> None:
        self.listener.close()


def test_the_hub_says_it_is_a_software_bus_and_socketcand_does_not(monkeypatch):
    from wamctl.drivers.can.hub import CanHub
    from wamctl.drivers.can.hub_wire import Server, probe

    with CanHub(0) as hub:
        assert probe("127.0.0.1", hub.port) is Server.HUB
        assert guard.software_bus({"interface": "socketcand", "host": "127.0.0.1", "port": hub.port})
    fake = FakeSocketcand()
    try:
        assert probe("127.0.0.1", fake.port) is Server.SOCKETCAND
        monkeypatch.setenv("CAN_CONFIG", json.dumps({"host": "127.0.0.1", "port": fake.port}))
        with pytest.raises(ConfigError, match="--no-arm-on-bus"):
            guard.open_bus(guard.BusOptions("socketcand", "can0"), emulator=True)
    finally:
        fake.close()
    with pytest.raises(ValueError, match="loopback"):
        probe("10.0.0.5", 29536)


# -- errors a person understands -------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wamctl(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wamctl", *args], capture_output=True, text=True,
                          env={**CHILD_ENV, **(env or {})}, timeout=60)


@pytest.mark.parametrize("interface, channel, config, needles", [
    ("socketcand", "can0", None, ("CAN_CONFIG", "host", "wamctl hub")),
    ("socketcand", "can0", "FREE_PORT", ("nothing listening at 127.0.0.1:", "wamctl hub")),
    ("socketcand", "can0", '{"host": "127.0.0.1", ', ("CAN_CONFIG", "not JSON")),
    ("socketcand", "can0", "[1, 2]", ("CAN_CONFIG", "a JSON object")),
    ("socketcand", "can0", '{"host": "127.0.0.1", "port": "x"}', ("CAN_CONFIG", "port")),
    ("socketcan", "nosuch0", None, ("--channel", "nosuch0", "tools/setup-can.sh")),
    ("nosuchbus", "x", None, ("--interface", "nosuchbus")),
])
def test_a_bus_that_cannot_be_opened_is_one_line_and_exit_2_on_every_interface(interface, channel,
                                                                                config, needles):
    env = {}
    if config == "FREE_PORT":
        port = _free_port()
        env["CAN_CONFIG"] = json.dumps({"host": "127.0.0.1", "port": port})
        needles = (*needles, str(port))
    elif config is not None:
        env["CAN_CONFIG"] = config
    start = time.monotonic()
    for command in (["status", "--backend", "can"], ["emulate", "--seconds", "0.1"]):
        result = _wamctl(*command, "-i", interface, "-c", channel, env=env)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr and len(lines) <= 2, result.stderr
        for needle in needles:
            assert needle in result.stderr, (needle, result.stderr)
    assert time.monotonic() - start < 40      # no 10 s of python-can retrying per command


def test_reconnect_messages_are_rate_limited(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(guard.time, "monotonic", lambda: now[0])
    logger = logging.getLogger("test-rate-limit")
    records = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    logger.addHandler(Keep())
    logger.addFilter(RateLimit(1.0))
    logger.propagate = False
    for _ in range(1000):
        now[0] += 1e-4            # 1000 attempts in 0.1 s, as python-can's socketcand loop
        logger.warning("Failed to connect to server")
    now[0] += 1.0
    logger.warning("Failed to connect to server")
    assert records == ["Failed to connect to server",
                       "Failed to connect to server (999 more like it in the last 1 s)"]


# -- the benchmark runs the path that drives the arm ------------------------------------------------
def test_bench_can_runs_through_the_control_loop_and_its_safety_monitor(monkeypatch, capsys):
    """``wamctl bench can`` measures ControlLoop + SafetyMonitor + the backend with its own
    defaults (2 missed replies make a fault). With torque limits no hold can keep, every
    tick is a safety fault: reported, not hidden."""
    assert main(["bench", "can", "--seconds", "0.2", "--period", "0.01", "--no-rt"]) in (0, 1)
    result = json.loads(capsys.readouterr().out)
    assert "ControlLoop + SafetyMonitor" in result["loop"] and result["backend"]["max_missed"] == 2
    assert result["cycles"] > 0 and result["cycle_us"]["p50"] > 0
    from wamctl import robot
    monkeypatch.setattr(robot, "TORQUE_LIMIT", robot.TORQUE_LIMIT * 1e-6)
    assert main(["bench", "can", "--seconds", "0.05", "--period", "0.01", "--no-rt"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["faults"] and {f["quantity"] for f in result["faults"]} == {"torque"}
    assert result["host_probe"] is not None and {"late_events", "p99_us", "max_us"} <= set(result["host_probe"])
