"""Options shared by several commands: backend choice, control period, CAN bus.

CAN options follow python-can's names; values not given on the command line
come from the environment (``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``)
and then python-can's own config files, in python-can's precedence order.
"""
from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

from ..backend import BACKENDS
from ..errors import ConfigError


def number_in(kind: type[int] | type[float], low: float | None = None, high: float | None = None,
              *, low_open: bool = False, unit: str = "") -> Callable[[str], Any]:
    """An argparse ``type=`` that parses a finite ``kind`` in ``[low, high]``.

    ``low_open`` makes the lower bound exclusive (``> low``). The error names the
    value and the range, and argparse adds the option's name.
    """
    name = "an integer" if kind is int else "a number"
    low_text = "" if low is None else (f"> {low:g}" if low_open else f">= {low:g}")
    high_text = "" if high is None else f"<= {high:g}"
    bounds = " and ".join(t for t in (low_text, high_text) if t)
    suffix = f" {unit}" if unit else ""
    what = "an integer" if kind is int else "a finite number"

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {name}: {text!r}") from None
        ok = math.isfinite(value)
        ok = ok and (low is None or (value > low if low_open else value >= low))
        ok = ok and (high is None or value <= high)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {what} {bounds}{suffix}, got {text}")
        return value

    parse.__name__ = f"{kind.__name__}_in_range"   # argparse shows it in some errors
    return parse


#: ``> 0``, finite.
positive_float = number_in(float, 0.0, low_open=True)
#: ``>= 0``, finite.
non_negative_float = number_in(float, 0.0)
#: ``>= 1``.
positive_int = number_in(int, 1)
#: A control period in seconds, 0.0005 .. 0.02 (2 kHz .. 50 Hz).
period_seconds = number_in(float, 0.0005, 0.02, unit="s")


def add_backend_arguments(parser: argparse.ArgumentParser, *, realtime_default: bool = False) -> None:
    """``--backend``, ``--period`` and (for ``can``) the python-can bus options."""
    group = parser.add_argument_group("backend")
    group.add_argument("--backend", choices=sorted(BACKENDS), default="sim",
                       help="sim: MuJoCo (default); can: a Barrett WAM (or `wamctl emulate`) on a CAN bus")
    group.add_argument("--period", type=period_seconds, default=0.002,
                       help="control period in seconds (default 0.002 = 500 Hz)")
    if realtime_default:
        group.add_argument("--lockstep", dest="realtime", action="store_false",
                           help="sim only: run as fast as possible instead of paced by the wall clock")
        parser.set_defaults(realtime=True)
    else:
        group.add_argument("--realtime", action="store_true",
                           help="sim only: pace the simulation by the wall clock (default: lockstep, as fast as possible)")
    add_can_arguments(parser)


def add_can_arguments(parser: argparse.ArgumentParser, *, host: bool = True) -> None:
    """python-can's bus options; ``host`` adds the CAN backend's own (not the emulator's)."""
    group = parser.add_argument_group("CAN bus (python-can names; --backend can)")
    group.add_argument("-i", "--interface", default=argparse.SUPPRESS,
                       help="python-can interface, e.g. socketcan, pcan, virtual (env CAN_INTERFACE)")
    group.add_argument("-c", "--channel", default=argparse.SUPPRESS,
                       help="channel, e.g. can0 or vcan0 (env CAN_CHANNEL)")
    group.add_argument("-b", "--bitrate", type=int, default=argparse.SUPPRESS,
                       help="bitrate in bit/s (the WAM uses 1000000; env CAN_BITRATE)")
    group.add_argument("--ball-udp", default=argparse.SUPPRESS, metavar="HOST:PORT",
                       help="where ball positions arrive over UDP for ball-in-a-cup on CAN "
                            "(default 127.0.0.1:50555)")
    if host:
        group.add_argument("--max-missed", type=positive_int, default=argparse.SUPPRESS, metavar="N",
                           help="consecutive missed position replies of a puck that make a fault "
                                "(default 2, or env WAMCTL_CAN_MAX_MISSED). Raise it only for an "
                                "emulator on a host with scheduling stalls: on the arm, N missed "
                                "ticks are N periods without control")
        group.add_argument("--reply-timeout", type=number_in(float, 0.0, low_open=True, unit="s"),
                           default=argparse.SUPPRESS, metavar="SECONDS",
                           help="deadline for the position replies after each request (default half "
                                "the period: 1 ms at 500 Hz; a real bus answers in ~0.9 ms). A "
                                "software bus between processes may need more; it must stay below "
                                "the period")
        group.add_argument("--velocity-cutoff", type=number_in(float, 1.0, unit="rad/s"),
                           default=argparse.SUPPRESS, metavar="RAD_S",
                           help="low-pass cut-off of the joint velocity from encoder counts "
                                "(default 1000; libbarrett's 180 lags 5.6 ms, which SL's "
                                "ball-in-a-cup D gains do not tolerate)")


def can_options(args: argparse.Namespace) -> dict[str, Any]:
    """The CAN options the user gave explicitly (python-can fills in the rest)."""
    return {k: getattr(args, k) for k in ("interface", "channel", "bitrate", "ball_udp", "max_missed",
                                         "reply_timeout", "velocity_cutoff")
            if hasattr(args, k)}


def backend_options(args: argparse.Namespace) -> dict[str, Any]:
    """Constructor options for :func:`wamctl.backend.create_backend` from parsed args."""
    options: dict[str, Any] = {"period": args.period}
    if args.backend == "sim":
        options["realtime"] = bool(getattr(args, "realtime", False))
        scene = getattr(args, "scene", None)
        if scene is not None:
            options["scene"] = scene
    elif args.backend == "can":
        options.update(can_options(args))
        timeout = options.get("reply_timeout")
        if timeout is not None and timeout >= args.period:
            raise ConfigError(f"the reply deadline must be shorter than the control period "
                              f"({args.period} s): the replies, the controller and the torques "
                              f"all fit in one tick", field="--reply-timeout", value=timeout)
    else:  # pragma: no cover - argparse choices guard this
        raise ConfigError("unknown backend", field="--backend", value=args.backend)
    return options
