"""The ``wamctl`` command line.

Each sub-command lives in its own module under :mod:`wamctl.cli` (or
:mod:`wamctl.bench` for ``wamctl bench ...``) exposing ``register(subparsers)``;
the module's ``register`` adds a parser whose ``func`` default is called with
the parsed arguments and returns the exit code.

Output: a command's result (JSON, tables) goes to stdout; everything else
(progress, notices, warnings, the final error) goes through :mod:`logging` to
stderr, one plain line each. ``-v`` shows debug messages and which module
logged each line, ``-q`` only warnings and errors, ``-qq`` only errors.

Help texts come from docstrings: :class:`PlainHelpFormatter` strips their
reStructuredText markup (double backticks, roles such as ``:class:`~a.b.C```),
so ``--help`` reads as plain words.

Exit codes: 0 success, 1 a run failed (safety fault, backend error, an
operating-system error such as a full disk), 2 bad input (the message names
the file, field and value), 130 interrupted.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys
from collections.abc import Sequence
from typing import Any, TextIO

from ..errors import ConfigError, RunDirectoryError, SafetyFault, WamError

log = logging.getLogger(__name__)

#: Sub-command modules, in the order ``--help`` lists them.
COMMANDS = (
    "wamctl.cli.teach",
    "wamctl.cli.learn",
    "wamctl.cli.play",
    "wamctl.cli.move",
    "wamctl.cli.status",
    "wamctl.cli.emulate",
    "wamctl.cli.hub",
    "wamctl.cli.bench",
)

#: Help topics that are not commands: ``wamctl help TOPIC``.
TOPICS = ("can",)


# -- plain help text -----------------------------------------------------------------------
_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`(~?)([^`<]*?)(?:\s*<([^`>]*)>)?`")
_LITERAL = re.compile(r"``([^`]+?)``")
_STRONG = re.compile(r"\*\*(\S(?:.*?\S)?)\*\*")


def _role(match: re.Match[str]) -> str:
    tilde, text, target = match.groups()
    if target is not None:          # :ref:`words <target>` -> words
        return text.strip()
    if tilde:                       # :class:`~a.b.C` -> C
        return text.rsplit(".", 1)[-1]
    return text


def plain(text: str) -> str:
    """reStructuredText markup of a docstring turned into plain words.

    >>> plain("``wamctl status``: see :class:`~wamctl.backend.Backend` and :mod:`wamctl.cli`")
    'wamctl status: see Backend and wamctl.cli'
    >>> plain(":func:`the loop <wamctl.loop.ControlLoop.run>` prints **one** JSON object::")
    'the loop prints one JSON object:'
    """
    text = _ROLE.sub(_role, text)
    text = _LITERAL.sub(r"\1", text)
    text = _STRONG.sub(r"\1", text)
    text = re.sub(r"(?m)^(\s*)::\s*$", "", text)      # a lone literal-block marker
    return re.sub(r"(?<=\S)::(?=\s|$)", ":", text)     # "as follows::" -> "as follows:"


class _PlainText:
    """Mixed into an argparse formatter: descriptions, epilogs and option help in plain words."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain(text))  # type: ignore[misc]

    def _expand_help(self, action: argparse.Action) -> str:
        return plain(super()._expand_help(action))  # type: ignore[misc]


_FORMATTERS: dict[type, type] = {}


def plain_formatter(base: type[argparse.HelpFormatter]) -> type[argparse.HelpFormatter]:
    """``base`` (e.g. :class:`argparse.RawDescriptionHelpFormatter`) with plain text."""
    if issubclass(base, _PlainText):
        return base
    if base not in _FORMATTERS:
        _FORMATTERS[base] = type(f"Plain{base.__name__}", (_PlainText, base), {})
    return _FORMATTERS[base]


#: The default formatter of every wamctl parser.
PlainHelpFormatter = plain_formatter(argparse.HelpFormatter)


class WamArgumentParser(argparse.ArgumentParser):
    """The parser class of ``wamctl`` and all its sub-commands.

    Whatever formatter a command asks for gets plain text (:func:`plain`), and
    every sub-command also takes ``-v``/``-q`` (so ``wamctl learn -v`` works as
    ``wamctl -v learn`` does). They are added when the parser is first used, after
    the command has added its own options, and only where the command has not
    taken the names itself.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["formatter_class"] = plain_formatter(kwargs.get("formatter_class", argparse.HelpFormatter))
        super().__init__(*args, **kwargs)
        self._verbosity_default: Any = argparse.SUPPRESS   # the top level sets 0
        self._verbosity_added = False

    def _ensure_verbosity(self) -> None:
        if self._verbosity_added:
            return
        self._verbosity_added = True
        group = self.add_argument_group("output")
        for flags, help_text in (
                (("-v", "--verbose"), "more messages on stderr (debug; each line names its module)"),
                (("-q", "--quiet"),
                 "fewer messages on stderr: -q warnings and errors (no progress bars), -qq errors only")):
            free = [f for f in flags if f not in self._option_string_actions]
            if free:
                group.add_argument(*free, dest=flags[1][2:], action="count", default=self._verbosity_default,
                                   help=help_text)

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        self._ensure_verbosity()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self._ensure_verbosity()
        return super().format_usage()

    def format_help(self) -> str:
        self._ensure_verbosity()
        return super().format_help()


# -- logging ---------------------------------------------------------------------------------
class StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of each record.

    ``logging.StreamHandler(sys.stderr)`` keeps the stream of the moment it was made:
    a thread that logs after that stream was replaced and closed (a redirect that
    ended, pytest's capture after a test) gets "I/O operation on closed file". Every
    handler wamctl installs is this one.
    """

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, _: TextIO) -> None:
        pass


class PlainFormatter(logging.Formatter):
    """``wamctl: message``, with ``warning:``/``error:`` before warnings and errors.

    CRITICAL is for the lines that say why a command stopped (``SAFETY STOP: ...``,
    ``interrupted``): no level word. With ``verbose`` each line names the logger.
    """

    LABELS = {logging.DEBUG: "debug: ", logging.WARNING: "warning: ", logging.ERROR: "error: "}

    def __init__(self, verbose: bool = False) -> None:
        super().__init__()
        self.verbose = verbose

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.exc_info:
            text = f"{text}\n{self.formatException(record.exc_info)}"
        source = record.name if self.verbose else "wamctl"
        return f"{source}: {self.LABELS.get(record.levelno, '')}{text}"


def configure_logging(verbose: int = 0, quiet: int = 0) -> logging.Logger:
    """Send the ``wamctl`` loggers to stderr at the level ``-v``/``-q`` ask for.

    INFO by default (progress and notices), DEBUG with ``-v``, WARNING with
    ``-q``, ERROR with ``-qq``. Idempotent: calling it again replaces the
    handler. Libraries using wamctl are left alone unless they call this.
    """
    level = min(max(logging.INFO + 10 * (quiet - verbose), logging.DEBUG), logging.ERROR)
    root = logging.getLogger("wamctl")
    for handler in list(root.handlers):
        if isinstance(handler, StderrHandler):
            root.removeHandler(handler)
    handler = StderrHandler()
    handler.setFormatter(PlainFormatter(verbose=verbose > 0))
    root.addHandler(handler)
    root.setLevel(level)
    # Records still propagate to the root logger (pytest's caplog, an application's own
    # handlers); the command line itself configures nothing there, so each line shows once.
    return root


# -- the parser --------------------------------------------------------------------------------
def _register_all(subparsers: argparse._SubParsersAction, modules: Sequence[str]) -> None:
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:  # not written yet: the command simply is not there
                continue
            raise
        module.register(subparsers)


def _register_help(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "help", help="help on a command (wamctl help learn) or a topic (wamctl help can)",
        description="Show the help of a command (e.g. wamctl help bench loop) or of a topic: "
                    + ", ".join(TOPICS) + ".")
    parser.add_argument("topic", nargs="*", metavar="COMMAND|TOPIC")
    parser.set_defaults(func=_help)


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _help(args: argparse.Namespace) -> int:
    from .common import can_help_parser

    words = list(args.topic)
    if words == ["can"]:
        can_help_parser().print_help()
        return 0
    parser: argparse.ArgumentParser = build_parser()
    for depth, word in enumerate(words):
        choices = _subcommands(parser)
        if word not in choices:
            known = [*sorted(choices), *(TOPICS if depth == 0 else ())]
            raise ConfigError(f"no such command or topic; known: {', '.join(known) or 'none'}",
                              field="wamctl help", value=" ".join(words))
        parser = choices[word]
    parser.print_help()
    return 0


def build_parser() -> WamArgumentParser:
    parser = WamArgumentParser(
        prog="wamctl",
        description=("Teach a Barrett WAM a motion, imitate it with dynamic movement primitives "
                     "and improve it with PoWER (Kober & Peters 2008) - in MuJoCo or on the real "
                     "arm over CAN. Start with: wamctl learn ballcup"),
        epilog="wamctl help COMMAND shows a command's options; wamctl help can the CAN bus options.",
    )
    parser._verbosity_default = 0      # the top level's -v/-q counts are 0 when not given
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"wamctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _register_all(sub, COMMANDS)
    _register_help(sub)
    return parser


# -- errors and the entry point -------------------------------------------------------------------
def report_error(err: BaseException) -> int:
    """Log ``err`` for the operator (stderr) and return the command's exit code.

    Raises ``err`` again if it is not one the command line handles (a bug).
    """
    if not any(isinstance(h, StderrHandler) for h in logging.getLogger("wamctl").handlers):
        configure_logging()       # called outside main(): the message must still be seen
    if isinstance(err, (ConfigError, RunDirectoryError)):  # bad input: a file, field, value
        log.error("%s", err)
        return 2
    if isinstance(err, SafetyFault):
        log.critical("SAFETY STOP: %s", err)
        return 1
    if isinstance(err, WamError):
        log.error("%s", err)
        return 1
    if isinstance(err, KeyboardInterrupt):
        log.critical("interrupted")
        return 130
    if isinstance(err, OSError):  # the disk is full, a device vanished: say so, no traceback
        where = f" ({err.filename})" if err.filename else ""
        log.error("%s%s", err.strerror or err, where)
        return 1
    raise err


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose, args.quiet)
    try:
        return int(args.func(args) or 0)
    except (WamError, KeyboardInterrupt, OSError) as err:
        return report_error(err)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
