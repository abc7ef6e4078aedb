"""One way onto a CAN bus: the guard, and errors a person understands.

Every python-can bus this project opens - the backend's, the emulator's,
``wamctl bench can``'s and the tools' - is opened by :func:`open_bus`, which

1. reads python-can's configuration the way ``can.Bus`` does (command line,
   then ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``/``CAN_CONFIG``, then
   python-can's files), naming the variable when one is malformed;
2. refuses a bus whose frames would leave the machine: python-can's
   ``udp_multicast`` interface, and a ``socketcand`` server that is not on
   loopback (unless ``WAMCTL_ALLOW_NETWORK_CAN=1``, for a network namespace
   of your own);
3. for an *emulated* WAM, refuses a bus that may have a real arm on it -
   anything but python-can's in-process ``virtual`` interface, a software
   SocketCAN interface (``vcan``: no device behind it in sysfs) and
   ``wamctl hub`` (it says so when asked, :func:`wamctl.drivers.can.hub_wire.probe`)
   - unless the caller states that no arm is on that bus;
4. checks that a socketcand server listens before python-can tries (python-can
   retries for 10 s, logging every attempt), and rate-limits python-can's
   reconnect messages to one a second (its "incomplete message" warnings, a
   normal condition of a TCP stream, are dropped);
5. turns every failure into one sentence naming the variable, interface,
   channel, host or port and what to do.

Exit codes follow from the error class, the same on every interface:
:class:`~wamctl.errors.ConfigError` (exit 2) when the bus as configured cannot
be opened here - an unknown interface, a malformed variable, a channel or
server that does not exist, a guard refusal -; :class:`~wamctl.errors.BackendError`
(exit 1) for a failure of a bus that exists (a full transmit queue, a
connection that drops).
"""
from __future__ import annotations

import errno
import json
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can

from wamctl.errors import BackendError, ConfigError

from .. import hub_wire
from .options import BusOptions

#: python-can interfaces that carry frames over the machine's network rather
#: than a CAN controller or loopback: ``udp_multicast`` joins a multicast group
#: on the default route, so its datagrams would leave the machine.
NETWORK_INTERFACES = ("udp_multicast",)
#: Set to 1 to allow them anyway (e.g. inside a network namespace of your own).
ALLOW_NETWORK_ENV = "WAMCTL_ALLOW_NETWORK_CAN"
#: python-can's JSON configuration variable.
CAN_CONFIG_VARIABLE = "CAN_CONFIG"
#: Where Linux lists network interfaces (a software CAN interface has no ``device`` link).
SYSFS_NET = Path("/sys/class/net")
#: The example a socketcand error shows.
HUB_EXAMPLE = '{"host": "127.0.0.1", "port": 29536, "tcp_tune": true}'
#: Opening errors that mean the named channel cannot exist here.
_NO_SUCH_CHANNEL = {
    errno.ENODEV: "no such network interface",
    errno.EAFNOSUPPORT: "this kernel has no SocketCAN (AF_CAN), so no CAN channel exists",
}
#: What to do when a bus of an interface cannot be opened.
_HINTS = {
    "socketcan": "bring the interface up first (tools/setup-can.sh vcan0 for a virtual one)",
    "socketcand": "start the bus first (wamctl hub) and export the CAN_CONFIG line it prints",
    "virtual": "the virtual interface needs no set-up: check the channel name",
}


class RateLimit(logging.Filter):
    """Pass a log record at most once per ``interval`` seconds per message text;
    the next one passed says how many were held back."""

    def __init__(self, interval: float = 1.0) -> None:
        super().__init__()
        self.interval = float(interval)
        self._last: dict[tuple[str, str], float] = {}
        self._held: dict[tuple[str, str], int] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        key = (record.name, str(record.msg))
        now = time.monotonic()
        if now - self._last.get(key, -1e18) < self.interval:
            self._held[key] = self._held.get(key, 0) + 1
            return False
        self._last[key] = now
        held = self._held.pop(key, 0)
        if held:
            record.msg = f"{record.msg} ({held} more like it in the last {self.interval:g} s)"
        return True


#: python-can's socketcand client logs each reconnect attempt, without a pause.
_SOCKETCAND_LOGGER = "can.interfaces.socketcand.socketcand"
#: ... and a warning whenever a TCP read ends inside a message, which a stream does, and
#: for the server's ``< ok >`` to a mode switch (the fail-safe handle's, see failsafe.py).
_SOCKETCAND_NORMAL = ("Got incomplete message", "Could not parse ascii message: < ok >",
                      "Invalid Frame: < ok >")


class _SocketcandLog(RateLimit):
    """python-can's socketcand messages: the normal ones dropped, the rest rate-limited."""

    def filter(self, record: logging.LogRecord) -> bool:
        if str(record.msg).startswith(_SOCKETCAND_NORMAL):
            return False
        return super().filter(record)


def _rate_limit_socketcand_log() -> None:
    logger = logging.getLogger(_SOCKETCAND_LOGGER)
    if not any(isinstance(f, RateLimit) for f in logger.filters):
        logger.addFilter(_SocketcandLog())


def _environment_config() -> None:
    """Check ``CAN_CONFIG`` is a JSON object, as python-can needs it.

    Raises
    ------
    ConfigError
        Naming the variable, its value and the JSON problem.
    """
    text = os.environ.get(CAN_CONFIG_VARIABLE)
    if text is None:
        return
    try:
        value = json.loads(text)
    except ValueError as err:
        raise ConfigError(f"not JSON ({err}); write it as one object, e.g. {HUB_EXAMPLE} "
                          f"(wamctl hub prints the line to export)", source=CAN_CONFIG_VARIABLE,
                          value=text[:80]) from None
    if not isinstance(value, dict):
        raise ConfigError(f"must be a JSON object, e.g. {HUB_EXAMPLE}", source=CAN_CONFIG_VARIABLE,
                          value=text[:80])


def resolve(options: BusOptions) -> dict[str, Any]:
    """python-can's configuration for ``options``, in python-can's precedence.

    Raises
    ------
    ConfigError
        An unknown interface, a malformed ``CAN_CONFIG`` or port.
    """
    _environment_config()
    given: dict[str, Any] = {"channel": options.channel}
    if options.interface is not None:
        given["interface"] = options.interface
    if options.bitrate is not None:   # a None entry would hide CAN_BITRATE / config files
        given["bitrate"] = options.bitrate
    try:
        config = dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError as err:
        if "None" in str(err):      # no interface anywhere: python-can names it "None"
            raise NoInterfaceError("no CAN interface given: pass -i/--interface (socketcan, "
                                   "socketcand, virtual, ...) or set CAN_INTERFACE",
                                   source="--interface") from None
        source = "--interface" if options.interface is not None else "CAN_INTERFACE / CAN_CONFIG"
        raise ConfigError(f"python-can knows no such interface ({err}); choose one of "
                          f"socketcan, socketcand, virtual, pcan, kvaser, ...", source=source,
                          value=options.interface) from None
    except (ValueError, TypeError) as err:     # python-can's own checks, e.g. of "port"
        raise ConfigError(f"{err}", source=CAN_CONFIG_VARIABLE, field="port",
                          value=os.environ.get(CAN_CONFIG_VARIABLE)) from None
    return config


class NoInterfaceError(ConfigError):
    """No interface is configured anywhere (command line, environment, python-can's files)."""


def refuse_network_interfaces(interface: str | None, channel: Any = None) -> None:
    """Refuse a bus whose frames would leave the machine, unless explicitly allowed.

    The interface may come from python-can's configuration (environment, config
    files), so it is resolved the way ``can.Bus`` resolves it.

    Raises
    ------
    ConfigError
        For an interface in :data:`NETWORK_INTERFACES` without
        ``WAMCTL_ALLOW_NETWORK_CAN=1``.
    """
    try:
        config = resolve(BusOptions(interface, channel))
    except NoInterfaceError:
        return               # nothing configured: nothing to refuse (opening it will say so)
    _refuse_network(config)


def _refuse_network(config: Mapping[str, Any]) -> None:
    if os.environ.get(ALLOW_NETWORK_ENV) == "1":
        return
    interface = config.get("interface")
    if interface in NETWORK_INTERFACES:
        raise ConfigError(
            f"python-can's {interface!r} interface sends UDP multicast over the network, beyond "
            f"this machine; use socketcan (vcan0), virtual, or wamctl hub (loopback), or run "
            f"it inside a network namespace of your own with {ALLOW_NETWORK_ENV}=1",
            source="--interface", value=interface)
    if interface == "socketcand":
        host = config.get("host")
        if host is not None and not hub_wire.is_loopback_host(str(host)):
            raise ConfigError(
                f"a socketcand server at {host} is beyond this machine, and CAN frames would "
                f"cross the network; use wamctl hub on 127.0.0.1, or set {ALLOW_NETWORK_ENV}=1 "
                f"inside a network namespace of your own", source=CAN_CONFIG_VARIABLE, field="host",
                value=host)


def _socketcand_address(config: Mapping[str, Any]) -> tuple[str, int]:
    host, port = config.get("host"), config.get("port")
    if host is None or port is None:
        missing = [name for name, value in (("host", host), ("port", port)) if value is None]
        raise ConfigError(f"the socketcand interface needs the server's {' and '.join(missing)}: "
                          f"export {CAN_CONFIG_VARIABLE}='{HUB_EXAMPLE}' (wamctl hub prints the "
                          f"line)", source=CAN_CONFIG_VARIABLE, field=missing[0])
    return str(host), int(port)


def software_bus(config: Mapping[str, Any], server: hub_wire.Server | None = None) -> str | None:
    """Why the configured bus certainly has no CAN hardware on it (None: it may have).

    python-can's ``virtual`` interface (in-process); a SocketCAN interface with
    no device behind it (``vcan``, ``vxcan``); a socketcand server that answers
    as ``wamctl hub`` (``server``: what :func:`wamctl.drivers.can.hub_wire.probe` found, if known).
    """
    interface, channel = config.get("interface"), config.get("channel")
    if interface == "virtual":
        return "python-can's in-process virtual bus"
    if interface == "socketcan" and channel:
        node = SYSFS_NET / str(channel)
        if node.is_dir() and not (node / "device").exists():
            return f"{channel} is a software CAN interface (no device behind it)"
    if interface == "socketcand" and config.get("host") is not None and config.get("port") is not None:
        host, port = _socketcand_address(config)
        if server is None and hub_wire.is_loopback_host(host):
            server = hub_wire.probe(host, port)
        if server is hub_wire.Server.HUB:
            return f"{host}:{port} is wamctl hub"
    return None


def open_bus(options: BusOptions, *, emulator: bool = False, no_arm_on_bus: bool = False) -> can.BusABC:
    """Open the bus ``options`` names, through the guard (see the module docstring).

    Parameters
    ----------
    options : BusOptions
    emulator : bool
        The bus is for an emulated WAM: refuse one that may have a real arm on
        it unless ``no_arm_on_bus``.
    no_arm_on_bus : bool
        The caller (the user, with ``--no-arm-on-bus``) states that no arm is
        on this bus.

    Raises
    ------
    ConfigError
        The bus cannot be opened as configured, or the guard refuses it (exit 2).
    BackendError
        The bus exists but failed to open (exit 1).
    """
    config = resolve(options)
    _refuse_network(config)
    interface, channel = config.get("interface"), config.get("channel")
    server = None
    if interface == "socketcand":
        host, port = _socketcand_address(config)
        _rate_limit_socketcand_log()
        if hub_wire.is_loopback_host(host):
            server = hub_wire.probe(host, port)
            if server in (hub_wire.Server.REFUSED, hub_wire.Server.SILENT, hub_wire.Server.OTHER):
                raise ConfigError(f"{server.value} at {host}:{port}: {_HINTS['socketcand']}",
                                  source=CAN_CONFIG_VARIABLE, field="port", value=port)
    # a SocketCAN channel that does not exist has nothing on it: opening it says so
    absent = interface == "socketcan" and channel is not None and not (SYSFS_NET / str(channel)).exists()
    if emulator and not no_arm_on_bus and not absent and software_bus(config, server) is None:
        raise ConfigError(
            f"wamctl emulate would answer as a WAM on {interface} {channel or ''}, a bus that may "
            f"have real CAN hardware (and an arm) on it: its pucks and the emulated ones would both "
            f"answer a host. Use a software bus (virtual, vcan0, wamctl hub), or pass "
            f"--no-arm-on-bus if you know that no arm is on it", source="--interface",
            value=f"{interface}/{channel}")
    return _construct(config)


def _construct(config: dict[str, Any]) -> can.BusABC:
    interface, channel = config.get("interface"), config.get("channel")
    where = f"interface {interface}, channel {channel if channel is not None else '(none)'}"
    if interface == "socketcand":
        where += f", server {config.get('host')}:{config.get('port')}"
    hint = _HINTS.get(str(interface), "check the interface's own set-up")
    try:
        return can.Bus(**config)
    except can.CanInterfaceNotImplementedError as err:   # a known name whose driver is missing
        raise ConfigError(f"python-can cannot use this interface here ({err})",
                          source="--interface", value=interface) from None
    except TimeoutError as err:                           # socketcand: nobody answered in 10 s
        raise ConfigError(f"cannot reach the socketcand server ({err}): {hint}",
                          source=CAN_CONFIG_VARIABLE, field="port", value=config.get("port")) from None
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as err:
        code = getattr(err, "errno", None) or getattr(err, "error_code", None)
        if code in _NO_SUCH_CHANNEL:      # the user named a channel that cannot exist here
            raise ConfigError(f"cannot open the CAN bus ({where}): {_NO_SUCH_CHANNEL[code]}; "
                              f"{hint}", source="--channel", value=channel) from None
        if isinstance(err, (TypeError, ValueError)):   # a bad option for this interface
            raise ConfigError(f"cannot open the CAN bus ({where}): {err}",
                              source="--interface/--channel", value=f"{interface}/{channel}") from None
        raise BackendError(f"can: cannot open the CAN bus ({where}): {err}; {hint}") from None
