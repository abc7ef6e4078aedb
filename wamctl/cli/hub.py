"""``wamctl hub``: a software CAN bus over loopback TCP, for machines without SocketCAN.

Where the kernel has no SocketCAN (no ``vcan0``), programs still share one CAN
bus through the hub: each connects with python-can's ``socketcand``
interface, as it would to a socketcand daemon bridging a real bus, and every
frame one client sends reaches every other client on the same channel::

    wamctl hub                                                 # terminal A
    export CAN_CONFIG='{"host": "127.0.0.1", "port": 29536, "tcp_tune": true}'
    wamctl emulate -i socketcand -c can0 --activate            # terminal B
    wamctl status --backend can -i socketcand -c can0          # terminal C

The hub binds 127.0.0.1 only: nothing it relays leaves the machine. It prints
the ``CAN_CONFIG`` line for the other terminals on stdout and runs until
Ctrl-C or SIGTERM, then prints its statistics (JSON) on stderr (stdout is the
line other programs read). Its notices (where it listens, each client coming
and going, ignored input) are log lines on stderr: ``wamctl hub -q`` (or
``--quiet``, as every command) keeps only warnings and errors, ``--quiet-clients``
leaves out only the clients' lines. Lines
``error CHANNEL CLASS`` on its stdin put an error frame of SocketCAN class
CLASS (hex, e.g. 040 = bus-off) on a channel. See
``wamctl.drivers.can.hub`` for the protocol.
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import signal
import sys
import threading
from typing import Any

from ..errors import ConfigError
from .common import number_in

log = logging.getLogger(__name__)
#: Clients coming and going (``--quiet-clients`` leaves them out).
clients = log.getChild("clients")

#: SCHED_FIFO priority asked for (libbarrett's control loop runs at 50): a bus
#: must not be what makes a reply miss its deadline on a busy machine.
RT_PRIORITY = 50
#: socketcand's own default port.
DEFAULT_PORT = 29536
#: ``--port``: 0 (any free port) .. 65535.
port_number = number_in(int, 0, 65535)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "hub", help="a software CAN bus on loopback TCP (socketcand protocol) for machines without vcan",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", type=port_number, default=DEFAULT_PORT,
                        help=f"TCP port on 127.0.0.1 (default {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--channel", default="can0",
                        help="channel named in the printed config (any name opens its own bus; "
                             "default can0)")
    # -q/--quiet are every command's: only warnings and errors (the statistics stay)
    parser.add_argument("--quiet-clients", action="store_true",
                        help="do not log clients coming and going (the other notices stay)")
    parser.add_argument("--no-rt", dest="rt", action="store_false",
                        help=f"do not ask for SCHED_FIFO {RT_PRIORITY} (default: ask, as the control "
                             f"loop does)")
    parser.set_defaults(func=run)


def _request_fifo(priority: int) -> str:
    """SCHED_FIFO for this process (inherited by the threads it starts), when permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, PermissionError, OSError):
        return "SCHED_OTHER (SCHED_FIFO not permitted: run as root or with CAP_SYS_NICE)"
    return f"SCHED_FIFO {priority}"


def _stdin_commands(hub: Any) -> None:
    """``error CHANNEL CLASS`` lines on stdin inject error frames (CLASS in hex)."""
    for line in sys.stdin:
        words = line.split()
        if len(words) == 3 and words[0] == "error":
            try:
                hub.inject_error(words[1], int(words[2], 16))
                log.info("error frame %s on %s", words[2], words[1])
            except ValueError:
                log.warning("ignored %r: CLASS must be hex, e.g. 040", line.strip())
        elif words:
            log.warning("ignored %r: the only command is 'error CHANNEL CLASS'", line.strip())


def run(args: argparse.Namespace) -> int:
    hub_module = importlib.import_module("wamctl.drivers.can.hub")   # a driver: reached by name
    if not hub_module.CHANNEL_NAME.match(args.channel):
        raise ConfigError("use letters, digits and _.:- (at most 32)", source="--channel",
                          value=args.channel)
    try:
        hub = hub_module.CanHub(args.port, log=None if args.quiet_clients else clients.info)
    except OSError as err:
        raise ConfigError(f"cannot listen on {hub_module.LOOPBACK}:{args.port} ({err.strerror or err}); "
                          f"is another hub running there? Choose another --port (0 = any free one)",
                          source="--port", value=args.port) from None
    scheduling = _request_fifo(RT_PRIORITY) if args.rt else "SCHED_OTHER (--no-rt)"
    config = hub.python_can_config(args.channel)
    connection = {k: config[k] for k in ("host", "port", "tcp_tune")}
    # stop cleanly (and print the statistics) on Ctrl-C or kill, also when started in the
    # background, where the shell makes SIGINT ignored; set before the config line is
    # printed: whoever reads it may stop the hub at once
    main_thread = threading.current_thread() is threading.main_thread()
    previous = (signal.signal(signal.SIGINT, signal.default_int_handler),
                signal.signal(signal.SIGTERM, signal.default_int_handler)) if main_thread else None
    try:
        log.info("a CAN bus on %s:%d (socketcand protocol, %s); in each other terminal:",
                 hub_module.LOOPBACK, hub.port, scheduling)
        print(f"export CAN_CONFIG='{json.dumps(connection)}'", flush=True)
        log.info("then -i socketcand -c %s (or put \"interface\"/\"channel\" in CAN_CONFIG: %s)",
                 args.channel, json.dumps(config))
        threading.Thread(target=_stdin_commands, args=(hub,), name="hub-stdin", daemon=True).start()
        hub.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous[0])
            signal.signal(signal.SIGTERM, previous[1])
        hub.close()
        print(json.dumps(hub.stats.as_dict()), file=sys.stderr, flush=True)   # the result
    return 0
