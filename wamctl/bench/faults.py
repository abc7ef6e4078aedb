"""``wamctl bench faults``: the reliability and security campaign, as one JSON object.

Sections (:mod:`wamctl.campaign`):

faults
    Every injected fault: NaN from the controller, each safety limit
    (position, velocity, torque, torque rate), an overrun burst on the wall
    clock, a MuJoCo instability (sim backend); a silent puck, late replies,
    E-stop, Shift-idle, bus-off and a garbage burst (CAN backend against the
    virtual WAM). Each row: detected, ticks from injection to the fault
    (acceptance: <= 2), whether any executed tick is missing from the log
    (``data_lost``), the operator's message. The row ``loop_killed_can``
    sends ``kill -9`` to the real-time loop process in the middle of a CAN
    motion (the emulator and the bus in processes of their own) and reports
    ``latency_ms``, kill to every puck IDLE on the emulator, each trial
    (acceptance: <= 10 ms; :mod:`wamctl.campaign.loop_kill`).
fuzz
    ``--fuzz-frames`` random and malformed frames into the CAN receive path
    (crashes, and whether every frame was counted in the statistics), plus
    garbage on a live bus.
kill9
    ``--kill9-trials`` runs of ``wamctl learn ballcup`` killed with SIGKILL at
    random moments and resumed: completed rollouts lost, records changed,
    and whether the resumed run equals an uninterrupted one.
bad_input
    Bad options, demonstrations, model files, run directories, CAN channels:
    exit code, message, nothing written.
network
    Every inet address a socket bound, connected or sent to during the
    campaign, in this process and in its ``wamctl`` subprocesses (including
    one datagram through the UDP ball stream at its default host); all must
    be loopback.

Rows that cannot run here (no CAN driver, no ``learn`` command) carry
``"detected": null`` and a ``"skipped"`` reason. Prints ONE JSON object on
stdout, the tables on stderr; exits 1 if an acceptance criterion fails.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..cli.common import positive_int

SECTIONS = ("faults", "fuzz", "kill9", "bad_input")
#: Acceptance bounds of the campaign: at least this many fuzzed frames and kill -9 trials.
MIN_FUZZ_FRAMES = 100_000
MIN_KILL9_TRIALS = 10


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "faults", help="fault injection, fuzzing, kill -9 and bad-input campaign (JSON)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fuzz-frames", type=positive_int, default=MIN_FUZZ_FRAMES,
                        help=f"frames fed to the CAN receive path (default {MIN_FUZZ_FRAMES})")
    parser.add_argument("--kill9-trials", type=positive_int, default=MIN_KILL9_TRIALS,
                        help=f"kill -9 / resume trials of `wamctl learn ballcup` (default "
                             f"{MIN_KILL9_TRIALS})")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: 10^4 fuzz frames, 3 kill -9 trials of learn and 2 of the loop "
                             "process (the acceptance criteria on counts are then reported as not met)")
    parser.add_argument("--seed", type=int, default=0, help="seed of fuzzing and kill moments")
    parser.add_argument("--skip", action="append", choices=SECTIONS, default=[],
                        help="leave a section out (repeatable)")
    parser.set_defaults(func=run)


def _faults(err: Console, quick: bool = False) -> list[dict[str, Any]]:
    import functools

    from ..campaign import can_faults, loop_faults, loop_kill
    from ..dynamics import ArmDynamics

    dynamics = ArmDynamics()
    rows = []
    killed = functools.partial(loop_kill.loop_killed_can, trials=2 if quick else loop_kill.TRIALS)
    scenarios: list[Callable[[ArmDynamics], Any]] = [*loop_faults.SCENARIOS, *can_faults.SCENARIOS, killed]
    for scenario in scenarios:
        outcome = scenario(dynamics)
        rows.append(outcome.as_dict())
        err.print(f"  {outcome.name}: " + (f"skipped ({outcome.skipped})" if outcome.skipped else
                                           "ok" if outcome.passed else f"FAILED {outcome.problems}"),
                  markup=False)
    return rows


def _fuzz(args: argparse.Namespace, frames: int) -> dict[str, Any]:
    from ..campaign import fuzz

    bulk = fuzz.fuzz_dispatch(frames, seed=args.seed)
    if bulk.skipped:
        return {"frames": 0, "crashes": None, "counted": None, "skipped": bulk.skipped}
    live = fuzz.fuzz_live(seed=args.seed + 1)
    return {"frames": bulk.frames + live.frames, "crashes": bulk.crashes + live.crashes,
            "counted": bulk.counted and live.counted,
            "bulk": bulk.as_dict(), "live": live.as_dict()}


def _kill9(args: argparse.Namespace, trials: int) -> dict[str, Any]:
    from ..campaign import kill9

    return kill9.run(trials, seed=args.seed).as_dict()


def run(args: argparse.Namespace) -> int:
    from ..campaign import bad_input
    from ..campaign.network import SocketAudit, exercise_ball_stream

    err = Console(stderr=True)
    frames = 10_000 if args.quick else args.fuzz_frames
    trials = 3 if args.quick else args.kill9_trials
    report: dict[str, Any] = {"bench": "faults"}
    start = time.perf_counter()
    with SocketAudit() as audit:
        if "faults" not in args.skip:
            err.print("[bold]faults[/bold]: injected on the sim and CAN backends")
            report["faults"] = _faults(err, args.quick)
        if "fuzz" not in args.skip:
            err.print(f"[bold]fuzz[/bold]: {frames} frames into the CAN receive path")
            report["fuzz"] = _fuzz(args, frames)
        if "kill9" not in args.skip:
            err.print(f"[bold]kill9[/bold]: {trials} trials of learn ballcup killed and resumed")
            report["kill9"] = _kill9(args, trials)
        if "bad_input" not in args.skip:
            err.print("[bold]bad input[/bold]")
            report["bad_input"] = [r.as_dict() for r in bad_input.run_all()]
        ball_stream = exercise_ball_stream()
    from ..campaign.network import is_loopback

    # this process, and every `wamctl` subprocess of the kill -9 section
    uses = [list(u) for u in audit.uses] + list((report.get("kill9") or {}).get("network_uses", []))
    report["network"] = {"uses": uses, "ball_stream": ball_stream,
                         "non_loopback": [u for u in uses if not is_loopback(str(u[1]))]}
    report["acceptance"] = acceptance(report, frames, trials)
    report["seconds"] = round(time.perf_counter() - start, 1)
    _tables(err, report)
    print(json.dumps(report))
    sys.stdout.flush()
    return 0 if all(v is not False for v in report["acceptance"].values()) else 1


def acceptance(report: dict[str, Any], frames: int, trials: int) -> dict[str, bool | None]:
    """The campaign's acceptance criteria; ``None`` where a section was skipped or could not run."""
    out: dict[str, bool | None] = {}
    rows = [r for r in report.get("faults", []) if not r.get("skipped")]
    if "faults" in report:
        out["every_fault_detected_within_2_ticks"] = bool(rows) and all(r["passed"] for r in rows)
        out["no_fault_row_skipped"] = all(not r.get("skipped") for r in report["faults"])
        out["no_data_lost"] = bool(rows) and not any(r["data_lost"] for r in rows)
        killed = [r for r in rows if r.get("latency_target_ms") is not None]
        if killed:
            out["loop_killed_pucks_idle_within_10ms"] = all(r["passed"] for r in killed)
    fuzz = report.get("fuzz")
    if fuzz is not None:
        ran = fuzz.get("crashes") is not None
        out["fuzz_frames_ge_1e5"] = (fuzz["frames"] >= MIN_FUZZ_FRAMES) if ran else None
        out["fuzz_no_crash_all_counted"] = (fuzz["crashes"] == 0 and bool(fuzz["counted"])) if ran else None
    kill = report.get("kill9")
    if kill is not None:
        ran = kill.get("rollouts_lost") is not None
        out["kill9_trials_ge_10"] = (kill["trials"] >= MIN_KILL9_TRIALS) if ran else None
        out["kill9_no_rollout_lost"] = (kill["rollouts_lost"] == 0 and kill["records_changed"] == 0
                                        and all(not t["problems"] for t in kill["details"])) if ran else None
        out["disk_full_damaged_record_fault_recorded"] = (
            all(bool(kill.get(k) and kill[k]["ok"])
                for k in ("disk_full", "damaged_record", "fault_during_learning"))
            and (kill.get("disk_full_tmpfs") or {}).get("ok") is not False if ran else None)
    cases = report.get("bad_input", [])
    if "bad_input" in report:
        out["bad_input_exit_2_named_nothing_written"] = bool(cases) and all(c["passed"] for c in cases)
    network = report["network"]
    out["network_loopback_only"] = (not network["non_loopback"]
                                    and network.get("ball_stream", {}).get("default_is_loopback",
                                                                           True) is not False)
    return out


def _yes(value: Any) -> str:
    return "-" if value is None else ("yes" if value else "NO")


def _tables(console: Console, report: dict[str, Any]) -> None:
    notes: list[str] = []
    if report.get("faults"):
        table = Table(title="injected faults")
        for col in ("fault", "detected", "ticks", "stopped", "exit", "data lost"):
            table.add_column(col, no_wrap=True)
        for r in report["faults"]:
            table.add_row(r["name"], _yes(r["detected"]),
                          "-" if r["ticks_to_detect"] is None else str(r["ticks_to_detect"]),
                          _yes(r["stopped"]), "-" if r["exit_code"] is None else str(r["exit_code"]),
                          "-" if r["data_lost"] is None else ("YES" if r["data_lost"] else "no"))
            if r["skipped"] or r["problems"]:
                notes.append(f"{r['name']}: {r['skipped'] or '; '.join(r['problems'])}")
            if r.get("latency_ms"):
                notes.append(f"{r['name']}: kill -> pucks IDLE " + ", ".join(f"{v:.2f}" for v in r["latency_ms"])
                             + f" ms (target {r['latency_target_ms']:g} ms)")
            for message in r.get("preempted") or []:
                notes.append(f"{r['name']}: run again, a fault came before the injection: {message}")
        console.print(table)
    fuzz = report.get("fuzz")
    if fuzz:
        console.print(f"fuzz: {fuzz['frames']} frames, crashes {fuzz['crashes']}, "
                      f"all counted {_yes(fuzz['counted'])}" + (f" ({fuzz['skipped']})"
                                                               if fuzz.get("skipped") else ""),
                      markup=False)
    kill = report.get("kill9")
    if kill:
        console.print(f"kill -9: {kill['trials']} trials, rollouts lost {kill['rollouts_lost']}"
                      + (f" ({kill['skipped']})" if kill.get("skipped") else
                         f", records changed {kill['records_changed']}, resumed = uninterrupted "
                         f"{kill['resumed_equal_uninterrupted']}/{kill['trials']}"), markup=False)
        for key in ("disk_full", "disk_full_tmpfs", "fault_during_learning", "damaged_record"):
            part = kill.get(key)
            if part and part.get("skipped"):
                console.print(f"  {key}: skipped ({part['skipped']})", markup=False)
            elif part:
                console.print(f"  {key}: {'ok' if part['ok'] else 'FAILED'} (exit {part['exit_code']}: "
                              f"{part.get('message') or part.get('fault')})"
                              + (f" {part['problems']}" if part["problems"] else ""), markup=False)
    if report.get("bad_input"):
        table = Table(title="bad input")
        for col in ("case", "exit", "named", "nothing written"):
            table.add_column(col, no_wrap=True)
        for c in report["bad_input"]:
            table.add_row(escape(c["name"]), "-" if c["exit_code"] is None else str(c["exit_code"]),
                          _yes(c["named"]), _yes(c["nothing_written"]))
            if c["problems"]:
                notes.append(f"{c['name']}: {'; '.join(c['problems'])}")
        console.print(table)
    for note in notes:
        console.print(f"  {note}", markup=False)
    table = Table(title="acceptance")
    table.add_column("criterion", no_wrap=True)
    table.add_column("met")
    for key, value in report["acceptance"].items():
        table.add_row(key, _yes(value))
    console.print(table)
