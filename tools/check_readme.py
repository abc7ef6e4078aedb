#!/usr/bin/env python3
"""Run every command of the README's shell blocks, in order, as a new user would.

The README keeps changing, so the commands are read from it: every fenced block
marked ``sh``, ``bash``, ``shell`` or ``console`` holds one command per line
(``\\`` continues a line, ``#`` starts a comment). They run one after the other
in a single ``bash``, so ``. .venv/bin/activate`` and ``export`` carry over as
in a terminal, in a scratch copy of the repository (the files git tracks, plus
new ones it does not ignore), with no virtual environment active and nothing
but the system's Python on ``PATH``. The first failure stops the run.

A few commands cannot run here; :data:`SKIP` lists each with its reason (an arm,
a second terminal, minutes of compute, or a step ``.ci/run`` runs by itself). An
entry that matches no command any more is an error, so the list stays honest.

Usage::

    python tools/check_readme.py            # run them (prints a line per command)
    python tools/check_readme.py --list     # only show what would run or be skipped
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (pattern searched in the command, why it does not run here). Keep it short.
SKIP: tuple[tuple[str, str], ...] = (
    (r"^python -m pytest$", "the test suite: .ci/run runs it as a step of its own"),
    (r"run-in-vcan-vm\.sh", "the vcan tests in a QEMU VM: .ci/run runs them as a step of its own"),
    (r"^bash \.ci/run$", "CI itself"),
    (r"tools/check_readme\.py", "this checker"),
    (r"setup-can\.sh", "needs root and a kernel with the vcan module (this one has no CAN)"),
    (r"-i socketcan\b", "needs a SocketCAN interface (vcan0 or an arm) and `wamctl emulate` in another terminal"),
    (r"^wamctl emulate --serve\b", "the emulator serves the bus until stopped, in a terminal of its own"),
    (r"-i socketcand\b", "needs the emulator serving the bus (or the hub), in a terminal of its own"),
    (r"bench learning .*--runs 20\b", "minutes of compute (20 runs of each method)"),
    (r"bench learning .*--seeds 1-20\b", "about 75 CPU-minutes (20 runs x 200 rollouts of PoWER and blind sampling)"),
    (r"bench transfer --realities 10\b", "about an hour of compute (the full transfer measurement)"),
    (r"--randomize lab --rollouts 300\b", "several CPU-minutes (300 randomised rollouts); the tests run it small"),
    (r"--init runs/dr\b", "needs runs/dr of the skipped 300-rollout line above; tests/test_transfer*.py run --init"),
)

FENCE = re.compile(r"^```(\w*)\s*$")
SHELL_LANGUAGES = {"sh", "bash", "shell", "console"}


@dataclass(frozen=True)
class Command:
    line: int          # where it starts in the README (1-based)
    text: str
    skip: str | None   # the reason, if it does not run


def shell_commands(markdown: str) -> list[tuple[int, str]]:
    """The commands of the shell blocks of ``markdown``: (line number, command text)."""
    out: list[tuple[int, str]] = []
    in_shell = in_block = False
    pending, start = "", 0
    for number, line in enumerate(markdown.splitlines(), 1):
        fence = FENCE.match(line.strip())
        if fence:
            in_block = not in_block
            in_shell = in_block and fence.group(1) in SHELL_LANGUAGES
            continue
        if not in_shell:
            continue
        text = line.strip()
        if text.startswith("$ "):              # console blocks show a prompt
            text = text[2:]
        if not pending:
            start = number
        if text.endswith("\\"):
            pending += text[:-1].rstrip() + " "
            continue
        text = (pending + text).strip()
        pending = ""
        if text and not text.startswith("#"):
            out.append((start, text))
    return out


def _without_comment(command: str) -> str:
    """The command without a trailing ``# comment`` (outside quotes)."""
    quote = None
    for i, ch in enumerate(command):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or command[i - 1].isspace()):
            return command[:i].rstrip()
    return command


def plan(markdown: str, skip: tuple[tuple[str, str], ...] = SKIP) -> list[Command]:
    """Every command with its skip reason; raises ``ValueError`` for a stale skip entry."""
    commands, used = [], set()
    for number, text in shell_commands(markdown):
        reason = None
        for pattern, why in skip:
            if re.search(pattern, _without_comment(text)):
                reason = why
                used.add(pattern)
                break
        commands.append(Command(number, text, reason))
    stale = [pattern for pattern, _ in skip if pattern not in used]
    if stale:
        raise ValueError(f"skip entries that match no README command (remove them): {stale}")
    return commands


def _scratch_copy(destination: Path) -> None:
    """The files of this checkout (tracked, and untracked but not ignored), symlinks kept."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                            cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for raw in filter(None, listed):
        rel = Path(os.fsdecode(raw))
        source = ROOT / rel
        if not source.exists() and not source.is_symlink():   # deleted in the work tree
            continue
        (destination / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, destination / rel, follow_symlinks=False)


def _clean_environment() -> dict[str, str]:
    """This environment without an active venv: the system's Python only, as a new user has."""
    env = dict(os.environ)
    venv = env.pop("VIRTUAL_ENV", None)
    paths = env.get("PATH", "").split(os.pathsep)
    if venv:
        paths = [p for p in paths if Path(p).resolve() != (Path(venv) / "bin").resolve()]
    here = Path(sys.executable).parent        # python3 of this checker may be a venv's
    if (here.parent / "pyvenv.cfg").exists():
        paths = [p for p in paths if Path(p).resolve() != here.resolve()]
    env["PATH"] = os.pathsep.join(paths)
    env.setdefault("MPLBACKEND", "Agg")
    env.setdefault("MUJOCO_GL", "egl")
    env.pop("PYTHONPATH", None)
    return env


def run(commands: list[Command], workdir: Path, timeout: float) -> int:
    """Run the commands that are not skipped in one bash; returns the number that failed."""
    status = workdir / ".check_readme_status"
    script = ["set -o pipefail", f"cd {sh_quote(str(workdir))}"]
    for i, command in enumerate(commands):
        if command.skip:
            continue
        script += [f"printf '%s %s\\n' {i} \"$(date +%s.%N)\" >> {sh_quote(str(status))}",
                   command.text,
                   f"rc=$?; printf '%s %s %s\\n' {i} \"$(date +%s.%N)\" \"$rc\" >> {sh_quote(str(status))}",
                   "[ \"$rc\" -eq 0 ] || exit \"$rc\""]
    started = time.monotonic()
    try:
        subprocess.run(["bash", "-c", "\n".join(script)], env=_clean_environment(), stdin=subprocess.DEVNULL,
                       timeout=timeout)
    except subprocess.TimeoutExpired:
        print(f"check_readme: stopped after {timeout:.0f} s", file=sys.stderr)
    began: dict[int, float] = {}
    ended: dict[int, tuple[float, int]] = {}
    for line in status.read_text().splitlines() if status.exists() else []:
        parts = line.split()
        if len(parts) == 2:
            began[int(parts[0])] = float(parts[1])
        else:
            ended[int(parts[0])] = (float(parts[1]), int(parts[2]))
    failed = ran = 0
    for i, command in enumerate(commands):
        where = f"README.md:{command.line}"
        if command.skip:
            print(f"skip  {where}: {command.text}\n        ({command.skip})")
        elif i in ended:
            t, rc = ended[i]
            ran += 1
            failed += rc != 0
            print(f"{'ok  ' if rc == 0 else 'FAIL'}  {where} ({t - began[i]:.1f} s, exit {rc}): {command.text}")
        else:
            failed += i in began
            print(f"{'FAIL' if i in began else 'not run'}  {where}: {command.text}")
    print(f"check_readme: {ran - failed} passed, {failed} failed, {sum(bool(c.skip) for c in commands)} skipped "
          f"in {time.monotonic() - started:.0f} s")
    return failed


def sh_quote(text: str) -> str:
    return "'" + text.replace("'", "'\\''") + "'"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--list", action="store_true", help="show the plan, run nothing")
    parser.add_argument("--keep", action="store_true", help="keep the scratch copy (its path is printed)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="for all commands together, in s")
    args = parser.parse_args(argv)
    try:
        commands = plan(args.readme.read_text(encoding="utf-8"))
    except ValueError as err:
        print(f"check_readme: {err}", file=sys.stderr)
        return 2
    if args.list:
        for command in commands:
            print(f"{'skip' if command.skip else 'run '}  README.md:{command.line}: {command.text}"
                  + (f"  ({command.skip})" if command.skip else ""))
        return 0
    scratch = Path(tempfile.mkdtemp(prefix="wamctl-readme-"))
    try:
        _scratch_copy(scratch)
        print(f"check_readme: running in {scratch}", flush=True)
        failed = run(commands, scratch, args.timeout)
    finally:
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
