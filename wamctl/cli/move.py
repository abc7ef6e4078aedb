"""``wamctl move home|start|--to Q1 ... Q7``: a jerk-limited joint move, tracked by the loop.

The move is planned (Ruckig, limits ``robot.MOVE_*`` scaled by ``--speed``)
from the *measured* state, shown, and then tracked by the control loop with
inverse-dynamics feed-forward + PD and the safety monitor in between. ``home``
is libbarrett's HOME clipped inside the soft joint limits (J4 3.13 -> 3.04 rad:
HOME sits on the J4 stop); ``start`` is the ball-in-a-cup start pose.

On the wall clock (``--backend can``, or the simulation with ``--realtime``)
the backend and the loop run in a real-time child process
(:mod:`wamctl.rtsession`: SCHED_FIFO, locked memory, no other thread; the CAN
start-up once; the host probe beside it, and a fault's cause, host or ours,
is printed); in lockstep everything runs in this process.

On the real arm (``--backend can``) the command asks for confirmation before
anything moves unless ``--yes`` is given. When the command ends the backend is
closed, which idles the pucks: the WAM has no brakes (idle pucks only brake the
motors, so the arm sinks slowly under its weight), so support the arm (or move
it to a resting pose such as ``home``) before the command returns.

From outside the soft joint limits (after a fault the idled arm sinks until it
rests on a stop, 0.05 rad beyond them; home is folded against the J2 and J4
stops) the move says which joints are out by how much, waits until the arm is
at rest, brings those joints just inside at 20 % of the move limits (or
``--speed``, if slower) while the others hold, then makes the move asked for
(the arm held in between). On the way the limits tighten as each joint comes in
(``wamctl.safety``).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .. import robot
from ..backend import create_backend
from ..errors import ConfigError, SafetyFault
from .common import add_backend_arguments, backend_options, number_in

#: ``--speed``: a number in (0, 1].
speed_factor = number_in(float, 0.0, 1.0, low_open=True)
#: ``--settle``: a finite number of seconds >= 0.
seconds_at_least_zero = number_in(float, 0.0, unit="s")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "move", help="move the arm to a joint pose (jerk-limited, tracked, with safety)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pose", nargs="?", choices=("home", "start"),
                        help="named pose: home (libbarrett zero pose, clipped inside the limits) "
                             "or start (the ball-in-a-cup start pose)")
    parser.add_argument("--to", nargs=robot.N_JOINTS, type=float, metavar="Q",
                        help="goal joint angles J1..J7 [rad]")
    parser.add_argument("--speed", type=speed_factor, default=1.0,
                        help="scale of the move limits in (0, 1]: velocity x s, acceleration x s^2, "
                             "jerk x s^3 (default 1)")
    parser.add_argument("--settle", type=seconds_at_least_zero, default=0.5,
                        help="keep holding the goal this long after the move [s] (default 0.5)")
    parser.add_argument("--yes", action="store_true",
                        help="do not ask for confirmation before moving a real arm")
    add_backend_arguments(parser)
    parser.set_defaults(func=run)


def _goal(args: argparse.Namespace) -> np.ndarray:
    from ..moves import check_target, named_pose

    if (args.pose is None) == (args.to is None):
        raise ConfigError("give exactly one of a pose name (home, start) or --to Q1 ... Q7",
                          source="wamctl move", field="pose", value=args.pose or args.to)
    if args.pose is not None:
        return named_pose(args.pose)
    return check_target(np.array(args.to), source="--to")


def run(args: argparse.Namespace) -> int:
    from ..rtsession import in_lockstep

    out = Console()
    err = Console(stderr=True)
    goal = _goal(args).tolist()
    options = backend_options(args)
    config = {"speed": args.speed, "settle": args.settle}
    if in_lockstep(args.backend, options):
        from ..movesession import MoveRunner

        with create_backend(args.backend, **options) as backend:
            return _move(MoveRunner(backend, config), goal, args, out, err, session=False)
    from ..rtsession import RealtimeRunner, SessionSpec

    spec = SessionSpec(args.backend, options, "wamctl.movesession:make_move_runner", config)
    with RealtimeRunner(spec, notify=lambda text: err.print(f"wamctl: {escape(text)}")) as runner:
        grant = runner.ready.get("realtime", {})
        if grant.get("errors"):
            err.print("real time: " + escape("; ".join(grant["errors"])), soft_wrap=True)
        return _move(runner, goal, args, out, err, session=True)


def _move(runner: Any, goal: list[float], args: argparse.Namespace, out: Console, err: Console, *,
          session: bool) -> int:
    """The command's steps on a :class:`~wamctl.movesession.MoveRunner`, in this process or
    in the real-time child (``session``: calls that move go through the host probe's window)."""
    def execute() -> Any:
        outcome = runner.call("execute") if session else runner.execute()
        _report_fault(err, outcome)
        return outcome

    outside = runner.outside()
    if outside:
        err.print(f"[bold]{escape(outside)}[/bold]", soft_wrap=True)
    plan = runner.prepare(None if outside else goal)
    _show(out, plan)
    if args.backend == "can" and not args.yes:
        if not sys.stdin.isatty():
            raise ConfigError("refusing to move a real arm without confirmation; pass --yes",
                              source="wamctl move", field="--yes")
        err.print("[bold]The arm will move. Keep the E-stop at hand. Press Enter to start, "
                  "Ctrl-C to abort.[/bold]")
        input()
        # the arm may have been moved while we waited: plan again from where it is now
        plan = runner.prepare(None if outside else goal)
        _show(out, plan)
    if outside:
        recovered = execute()
        if recovered.fault is not None:
            raise SafetyFault(recovered.fault, recovered.record)
        err.print("inside the soft limits: now the move to the goal")
        plan = runner.prepare(goal)
        _show(out, plan)
    outcome = execute()
    stats = outcome.stats
    table = Table(title="result: final error q_goal - q")
    for col in ("joint", "q [rad]", "error [rad]"):
        table.add_column(escape(col), justify="right")
    for j in range(robot.N_JOINTS):
        table.add_row(f"J{j + 1}", f"{outcome.final_q[j]:+.4f}", f"{outcome.final_error[j]:+.2e}")
    out.print(table)
    probe = outcome.info.get("host_probe")
    beside = "" if not probe or probe.get("tool") == "none" else \
        f" (host probe: late events {probe['late_events']}, p99 {probe['p99_us']} µs, max {probe['max_us']} µs)"
    out.print(f"{stats['ticks']} ticks, compute p50/p99 {stats['compute_us']['p50']:.1f}/"
              f"{stats['compute_us']['p99']:.1f} µs, lateness p99 {stats['lateness_us']['p99']:.1f} µs, "
              f"overruns {stats['overruns']}, late events {stats['late_events']}{beside}; "
              f"max |error| {outcome.max_error:.2e} rad", soft_wrap=True)
    if outcome.fault is not None:
        raise SafetyFault(outcome.fault, outcome.record)
    return 0


def _report_fault(err: Console, outcome: Any) -> None:
    """Say whose a fault was, when the host probe could tell (the error itself follows)."""
    fault = outcome.info.get("fault") or {}
    cause = fault.get("cause")
    if outcome.fault is None or cause is None:
        return
    why = {"host": f"the host probe was held up at that moment too ({fault.get('probe_late_us')} µs late): "
                   f"a stall of the host, not of wamctl",
           "ours": "the host probe ran on time throughout: not the host's stall",
           "unknown": "no probe covered that moment"}[cause]
    err.print(f"cause: {cause} ({why})", markup=False, soft_wrap=True)


def _show(out: Console, plan: Any) -> None:
    """The plan as a table: per joint from, to, peak speed and its limit."""
    table = Table(title=f"{plan.title}: {plan.duration:.3f} s on the {plan.backend} backend "
                        f"({'wall clock' if plan.realtime else 'lockstep'})")
    for col in ("joint", "from [rad]", "to [rad]", "peak |dq| [rad/s]", "limit [rad/s]"):
        table.add_column(escape(col), justify="right")
    for j in range(robot.N_JOINTS):
        table.add_row(f"J{j + 1}", f"{plan.q_start[j]:+.4f}", f"{plan.q_goal[j]:+.4f}",
                      f"{plan.peak_velocity[j]:.3f}", f"{plan.velocity_limit[j]:.3f}")
    out.print(table)
