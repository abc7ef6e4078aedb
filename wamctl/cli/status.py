"""``wamctl status``: the backend, the measured joint state and the safety limits.

The backend is opened (communication up, state readable) but never activated:
nothing moves. Each joint's position is shown against its soft limits
(stops less ``POSITION_MARGIN``); ``--json`` prints one JSON object instead.
"""
from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .. import robot
from ..backend import create_backend
from .common import add_backend_arguments, backend_options


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "status", help="show the backend, joint state and limits (does not move the arm)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    add_backend_arguments(parser)
    parser.set_defaults(func=run)


def _joint_rows(q: np.ndarray, dq: np.ndarray) -> list[dict[str, Any]]:
    from ..safety import SafetyLimits

    limits = SafetyLimits()
    lo, hi = limits.soft_lower, limits.soft_upper
    rows = []
    for j in range(robot.N_JOINTS):
        inside = bool(lo[j] <= q[j] <= hi[j])
        rows.append({"joint": f"J{j + 1}", "q_rad": float(q[j]), "dq_rad_s": float(dq[j]),
                     "soft_lower_rad": float(lo[j]), "soft_upper_rad": float(hi[j]),
                     "inside_soft_limits": inside,
                     "velocity_limit_rad_s": float(limits.velocity[j]),
                     "torque_limit_nm": float(limits.torque[j]),
                     "torque_rate_limit_nm_s": float(limits.torque_rate[j])})
    return rows


def run(args: argparse.Namespace) -> int:
    with create_backend(args.backend, **backend_options(args)) as backend:
        state = backend.read()
        status = backend.read_status()
        info = backend.describe()
        fault = backend.fault
        rows = _joint_rows(state.q, state.dq)
        t = state.t
    report = {"backend": info, "status": status.name,
              "fault": None if fault is None else {"kind": fault.kind, "message": fault.message,
                                                   "joint": fault.joint},
              "t_s": t, "joints": rows}
    if args.json:
        print(json.dumps(report))
        return 0 if fault is None else 1
    out = Console()
    backend_table = Table(title="backend", show_header=False)
    for key, value in info.items():
        backend_table.add_row(escape(str(key)), escape(str(value)))
    backend_table.add_row("status", status.name if fault is None else f"{status.name}: {fault}")
    out.print(backend_table)
    joints = Table(title=f"joint state at t = {t:.3f} s and limits",
                   caption="rad, rad/s, N m, N m/s (torque rate); soft min/max = stops less the safety margin")
    for col in ("joint", "q", "dq", "soft min", "soft max", "|dq| max", "|tau| max",
                "rate max"):
        joints.add_column(escape(col), justify="right")
    for row in rows:
        q_text = f"{row['q_rad']:+.4f}"
        if not row["inside_soft_limits"]:
            q_text = f"[bold red]{q_text} (outside)[/bold red]"
        joints.add_row(row["joint"], q_text, f"{row['dq_rad_s']:+.4f}",
                       f"{row['soft_lower_rad']:+.3f}", f"{row['soft_upper_rad']:+.3f}",
                       f"{row['velocity_limit_rad_s']:g}", f"{row['torque_limit_nm']:g}",
                       f"{row['torque_rate_limit_nm_s']:g}")
    out.print(joints)
    return 0 if fault is None else 1
