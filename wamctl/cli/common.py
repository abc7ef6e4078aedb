"""Options shared by several commands: backend choice, control period, CAN bus.

One name per concept across commands: ``--backend``, ``--period``,
``--realtime``/``--no-realtime`` (the simulation paced by the wall clock or in
lockstep), and the CAN options below.

CAN options follow python-can's names; values not given on the command line
come from the environment (``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``)
and then python-can's own config files, in python-can's precedence order.
"""
from __future__ import annotations

import argparse
import logging
import math
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..backend import BACKENDS
from ..errors import ConfigError

log = logging.getLogger(__name__)


def progress_shown() -> bool:
    """Whether progress bars are wanted: notices (INFO) of ``wamctl`` are shown.

    ``wamctl -q`` hides the bars with the notices; results (JSON, tables) stay.
    """
    return logging.getLogger("wamctl").isEnabledFor(logging.INFO)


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


class _DeprecatedAlias(argparse.Action):
    """An old option name kept working: sets ``const`` and warns once with the new name."""

    def __init__(self, option_strings: list[str], dest: str, *, const: Any, replacement: str,
                 help: str | None = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, const=const, help=help, **kwargs)
        self.replacement = replacement

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        log.warning("%s is deprecated and will be removed: use %s", option_string, self.replacement)
        setattr(namespace, self.dest, self.const)


def add_backend_arguments(parser: argparse.ArgumentParser, *, realtime_default: bool = False) -> None:
    """``--backend``, ``--period``, ``--realtime`` and (for ``can``) the python-can bus options.

    ``realtime_default`` is the default of ``--realtime`` (the simulation paced by
    the wall clock); ``--no-realtime`` runs it in lockstep, as fast as possible.
    ``--lockstep`` is the deprecated name of ``--no-realtime``.
    """
    group = parser.add_argument_group("backend")
    group.add_argument("--backend", choices=sorted(BACKENDS), default="sim",
                       help="sim: MuJoCo (default); can: a Barrett WAM (or `wamctl emulate`) on a CAN bus")
    group.add_argument("--period", type=period_seconds, default=0.002,
                       help="control period in seconds (default 0.002 = 500 Hz)")
    default = "on" if realtime_default else "off: lockstep, as fast as possible"
    group.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=realtime_default,
                       help=f"sim only: pace the simulation by the wall clock (default {default})")
    group.add_argument("--lockstep", dest="realtime", action=_DeprecatedAlias, const=False,
                       replacement="--no-realtime")
    add_can_arguments(parser)


@dataclass(frozen=True)
class _CanOption:
    flags: tuple[str, ...]
    help: str
    host_only: bool = False
    metavar: str | None = None
    type: Callable[[str], Any] | None = None


#: python-can's bus options and the CAN backend's own, in the order ``wamctl help can`` lists them.
CAN_OPTIONS = (
    _CanOption(("-i", "--interface"), "python-can interface, e.g. socketcan, pcan, virtual (env CAN_INTERFACE)"),
    _CanOption(("-c", "--channel"), "channel, e.g. can0 or vcan0 (env CAN_CHANNEL)"),
    _CanOption(("-b", "--bitrate"), "bitrate in bit/s (the WAM uses 1000000; env CAN_BITRATE)", type=int),
    _CanOption(("--ball-udp",), "where ball positions arrive over UDP for ball-in-a-cup on CAN "
                                "(default 127.0.0.1:50555)", metavar="HOST:PORT"),
    _CanOption(("--max-missed",), "consecutive missed position replies of a puck that make a fault "
                                  "(default 2, or env WAMCTL_CAN_MAX_MISSED). Raise it only for an "
                                  "emulator on a host with scheduling stalls: on the arm, N missed "
                                  "ticks are N periods without control",
               host_only=True, metavar="N", type=positive_int),
    _CanOption(("--reply-timeout",), "deadline for the position replies after each request (default half "
                                     "the period: 1 ms at 500 Hz; a real bus answers in ~0.9 ms). A "
                                     "software bus between processes may need more; it must stay below "
                                     "the period",
               host_only=True, metavar="SECONDS", type=number_in(float, 0.0, low_open=True, unit="s")),
    _CanOption(("--velocity-cutoff",), "low-pass cut-off of the joint velocity from encoder counts "
                                       "(default 1000; libbarrett's 180 lags 5.6 ms, which SL's "
                                       "ball-in-a-cup D gains do not tolerate)",
               host_only=True, metavar="RAD_S", type=number_in(float, 1.0, unit="rad/s")),
)

#: How the CAN options are explained once, by ``wamctl help can``.
CAN_HELP = """\
CAN bus options, for --backend can (and wamctl emulate, which takes the first four).

The names follow python-can. A value not given on the command line comes from the
environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE), then from python-can's
configuration files (~/can.conf, ~/.canrc, ./can.ini; CAN_CONFIG may hold a JSON
object of further bus options, e.g. host and port for socketcand)."""


def add_can_arguments(parser: argparse.ArgumentParser, *, host: bool = True, full: bool = False) -> None:
    """python-can's bus options; ``host`` adds the CAN backend's own (not the emulator's).

    Every command that talks CAN takes the same options, but its ``--help`` lists
    them in one short line with a pointer to ``wamctl help can``, which shows them
    in full (``full=True``).
    """
    options = [o for o in CAN_OPTIONS if host or not o.host_only]
    short = ", ".join("/".join(o.flags) + (f" {o.metavar}" if o.metavar else "") for o in options)
    summary = textwrap.fill(f"{short}. Details: wamctl help can", width=76)   # some formatters keep it raw
    group = parser.add_argument_group("CAN bus (python-can names; --backend can)", None if full else summary)
    for option in options:
        kwargs: dict[str, Any] = {"default": argparse.SUPPRESS,
                                  "help": option.help if full else argparse.SUPPRESS}
        if option.metavar:
            kwargs["metavar"] = option.metavar
        if option.type is not None:
            kwargs["type"] = option.type
        group.add_argument(*option.flags, **kwargs)


def can_help_parser(prog: str = "wamctl help can") -> argparse.ArgumentParser:
    """A parser that only documents the CAN options in full (for ``wamctl help can``)."""
    parser = argparse.ArgumentParser(prog=prog, description=CAN_HELP, add_help=False,
                                     usage=argparse.SUPPRESS,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_can_arguments(parser, full=True)
    return parser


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
    # any other registered backend (wamctl.backend.BACKENDS) gets the period only
    return options
