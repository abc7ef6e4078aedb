"""Nothing in the project sends traffic beyond loopback; the ball stream binds 127.0.0.1."""
from __future__ import annotations

import ast
import socket
from pathlib import Path

import numpy as np
import pytest

from wamctl.campaign.network import SocketAudit, is_loopback

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("wamctl", "drivers", "tasks", "tools")
#: Modules allowed to create inet sockets, and why.
SOCKET_MODULES = {
    "drivers/can/ball_udp.py": "ball positions over loopback UDP (loopback enforced)",
    "drivers/can/hub.py": "software CAN bus over loopback TCP (binds 127.0.0.1 only, tested)",
    "drivers/can/hub_wire.py": "the hub probe: connects to loopback addresses only (refuses any other, tested)",
    "wamctl/campaign/network.py": "the audit itself (wraps socket methods, opens none)",
}
#: Network clients that have no business in this project.
FORBIDDEN_IMPORTS = {"urllib.request", "http.client", "requests", "httpx", "aiohttp",
                     "ftplib", "smtplib", "telnetlib", "xmlrpc.client"}


def _python_files():
    for package in PACKAGES:
        yield from sorted((ROOT / package).rglob("*.py")) if (ROOT / package).is_dir() else ()


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_only_the_listed_modules_use_sockets_and_none_is_a_network_client():
    seen = set()
    for path in _python_files():
        rel = str(path.relative_to(ROOT))
        imports = _imports(path)
        assert not imports & FORBIDDEN_IMPORTS, f"{rel} imports {imports & FORBIDDEN_IMPORTS}"
        if "socket" in imports:
            seen.add(rel)
            assert rel in SOCKET_MODULES, f"{rel} uses sockets; audit it and list it here"
        text = path.read_text()
        if rel != "wamctl/campaign/network.py":   # the audit names the wildcard it flags
            assert "0.0.0.0" not in text, f"{rel} mentions a wildcard address"
    assert seen <= set(SOCKET_MODULES)


@pytest.mark.parametrize("host, local", [("127.0.0.1", True), ("127.3.2.1", True), ("::1", True),
                                         ("localhost", True), ("0.0.0.0", False), ("", False),
                                         ("::", False), ("10.0.0.7", False), ("wam.lab", False)])
def test_loopback_classification(host, local):
    assert is_loopback(host) is local


def test_the_audit_records_binds_sends_and_connects():
    with SocketAudit() as audit:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a:
            a.bind(("127.0.0.1", 0))
            a.sendto(b"x", a.getsockname())
            a.connect(a.getsockname())
    ops = [use[0] for use in audit.uses]
    assert ops == ["bind", "sendto", "connect"] and audit.non_loopback == []
    with SocketAudit() as audit, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
        b.bind(("", 0))
    assert audit.non_loopback == [("bind", "", 0)]
    assert socket.socket.bind is not None and "wrapper" not in repr(socket.socket.bind)


def _free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_the_ball_stream_binds_and_sends_on_loopback_by_default():
    from wamctl.drivers.can import ball_udp

    assert ball_udp.parse_address(None) == ("127.0.0.1", ball_udp.DEFAULT_PORT)
    port = _free_loopback_port()
    with SocketAudit() as audit:
        source = ball_udp.BallPositionSource(f"127.0.0.1:{port}")
        sender = ball_udp.BallPositionSender(f"127.0.0.1:{port}")
        sender.send(0.0, np.zeros(3))
        sender.close()
        source.close()
    assert ("bind", "127.0.0.1", port) in audit.uses and ("sendto", "127.0.0.1", port) in audit.uses
    assert audit.non_loopback == [], audit.uses
    from wamctl.errors import ConfigError
    with pytest.raises(ConfigError, match="loopback"):
        ball_udp.BallPositionSource(f"0.0.0.0:{port}")
    with pytest.raises(ConfigError, match="loopback"):
        ball_udp.BallPositionSender("192.0.2.1:50555")


def test_the_audit_sink_keeps_each_use_for_other_processes(tmp_path):
    from wamctl.campaign.network import read_sink

    sink = tmp_path / "sockets.jsonl"
    with SocketAudit(sink=str(sink)), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.sendto(b"x", ("127.0.0.1", port))
    assert read_sink(str(sink)) == [("bind", "127.0.0.1", 0), ("sendto", "127.0.0.1", port)]
    assert read_sink(str(tmp_path / "none.jsonl")) == []
