"""``wamctl teach``: kinesthetic teach-in, then imitation with DMPs.

The arm runs gravity compensation through the control loop (safety limits
on) while a person moves it; the joint positions are recorded at the loop
rate, the movement is cut at zero velocity and one DMP per joint (31 basis
functions, Kober & Peters 2008) is fitted by locally weighted regression.
Demonstration and primitive go to one ``.npz`` file
(:class:`wamctl.store.Demonstration` documents the format), which
``wamctl learn ballcup --demo FILE`` starts from.

On ``--backend can`` the arm first moves to the start pose, then you have
``--seconds`` to demonstrate. On ``--backend sim`` nobody can hold the arm, so
a virtual hand (:mod:`wamctl.tasks.ballcup.teach`) pulls the cup of the Ball-in-a-Cup
scene along a scripted, human-like swing-up, and then, watching the falling
ball a human reaction time late, brings the cup under it, while the arm is
compliant; the recorded joints are the demonstration. The built-in
demonstration ``tasks/ballcup/demo.npz`` is exactly what ``wamctl teach
--backend sim`` writes.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .. import robot
from ..backend import Backend, JointState, create_backend
from ..errors import ConfigError
from ..store import Demonstration
from .common import add_backend_arguments, backend_options, positive_float, positive_int

log = logging.getLogger(__name__)

#: Teach-in length on the real arm when --seconds is not given [s].
DEFAULT_SECONDS_CAN = 10.0
#: Basis functions per joint (Kober & Peters: 31, found by cross-validation).
DEFAULT_N_BASIS = 31


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "teach", help="record a kinesthetic demonstration and fit DMPs to it",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_backend_arguments(parser)
    parser.add_argument("--seconds", type=positive_float, default=None,
                        help=f"recording length [s] (default: sim the hand script's length, "
                             f"can {DEFAULT_SECONDS_CAN:g})")
    parser.add_argument("--out", type=Path, default=None,
                        help="demonstration file to write (default teach-<date>-<time>.npz)")
    parser.add_argument("--n-basis", type=positive_int, default=DEFAULT_N_BASIS,
                        help=f"basis functions per joint (default {DEFAULT_N_BASIS})")
    parser.add_argument("--script", type=Path, default=None,
                        help="sim only: a JSON hand script (wamctl.tasks.ballcup.teach.HandScript.to_dict "
                             "format) instead of the built-in Ball-in-a-Cup swing")
    parser.add_argument("--no-move", action="store_true",
                        help="can only: start recording where the arm is (no move to the start pose)")
    parser.set_defaults(func=run)


def record(backend: Backend, seconds: float, *, on_tick: Callable[[int, JointState], None] | None = None,
           loop: Any = None) -> dict[str, np.ndarray]:
    """Run gravity compensation for ``seconds`` and record the arm (and the ball).

    Parameters
    ----------
    backend : Backend
        Opened.
    seconds : float
        Recording length [s].
    on_tick : callable, optional
        Extra per-tick callback (the simulated person).
    loop : wamctl.loop.ControlLoop, optional

    Returns
    -------
    dict
        ``times`` (N,) from 0 [s], ``q``/``dq`` (N, 7), ``ball`` (N, 3) (NaN if none).

    Raises
    ------
    wamctl.errors.SafetyFault
        The arm hit a safety limit during the teach-in (nothing is returned).
    """
    result, recording = record_run(backend, seconds, on_tick=on_tick, loop=loop)
    result.raise_for_fault()
    return recording


def record_run(backend: Backend, seconds: float, *, on_tick: Callable[[int, JointState], None] | None = None,
               loop: Any = None) -> tuple[Any, dict[str, np.ndarray]]:
    """As :func:`record`, returning the loop's result (statistics, fault) beside the recording
    instead of raising (the recording is then what was logged up to the fault)."""
    from ..controllers import GravityCompensation
    from ..loop import ControlLoop, EpisodeLog

    loop = loop or ControlLoop(backend)
    n = max(3, int(round(seconds / backend.period)))
    log = EpisodeLog.allocate(n)
    ball = np.full((n + 1, 3), np.nan)
    lockstep = backend.lockstep
    first = backend.ball_position()
    if first is not None:
        ball[0] = first

    def tick(k: int, state: JointState) -> None:
        if on_tick is not None:
            on_tick(k, state)
        position = backend.ball_position()
        if position is not None:
            ball[k + 1 if lockstep else k] = position

    result = loop.run(GravityCompensation(loop.dynamics), n, on_tick=tick, log=log)
    start = log.t[0] if log.n else 0.0
    return result, {"times": log.t[: log.n] - start, "q": log.q[: log.n].copy(),
                    "dq": log.dq[: log.n].copy(), "ball": ball[: log.n].copy()}


def fit(recording: dict[str, np.ndarray], period: float, n_basis: int = DEFAULT_N_BASIS,
        meta: dict[str, Any] | None = None) -> Demonstration:
    """Cut the recording at zero velocity and fit one DMP per joint."""
    from ..dmp import DMP

    try:
        dmp = DMP.imitate(recording["times"], recording["q"], n_basis=n_basis, dt=period)
        first, last = DMP.find_movement(recording["q"], period)
    except ValueError as err:
        raise ConfigError(f"cannot fit a DMP to the demonstration: {err}", source="teach-in") from None
    meta = dict(meta or {})
    meta.update(cut=[int(first), int(last)], duration_s=dmp.duration, n_basis=n_basis,
                period_s=period, created=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    return Demonstration(recording["times"], recording["q"], recording["dq"], recording["ball"],
                         dmp.to_dict(), meta)


def imitation_rms(demo: Demonstration) -> np.ndarray:
    """RMS per joint [rad], shape (7,), between the demonstrated movement and its DMP's reproduction.

    The recording is resampled onto the DMP's grid and cut where
    :meth:`~wamctl.dmp.DMP.imitate` cuts it (the same velocity threshold and
    smoothing), so row k of the reproduction is compared with the demonstrated
    joint angles k periods after the movement began.
    """
    from ..dmp import CUT_SMOOTHING, CUT_VELOCITY_FRACTION, DMP

    dmp = DMP.from_dict(demo.dmp)
    times, q = demo.times, demo.q
    grid = np.arange(times[0], times[-1] + 0.5 * dmp.dt, dmp.dt)
    grid = grid[grid <= times[-1] + 1e-12]
    resampled = np.column_stack([np.interp(grid, times, q[:, j]) for j in range(q.shape[1])])
    first, _ = DMP.find_movement(resampled, dmp.dt, CUT_VELOCITY_FRACTION, CUT_SMOOTHING)
    demonstrated = resampled[first:]
    reproduced = dmp.rollout().q[: demonstrated.shape[0]]
    return np.asarray(np.sqrt(np.mean((reproduced - demonstrated[: reproduced.shape[0]]) ** 2, axis=0)))


def teach_in_simulation(script: Any = None, *, period: float = 0.002, seconds: float | None = None,
                        n_basis: int = DEFAULT_N_BASIS, config: Any = None) -> Demonstration:
    """The simulated teach-in: the virtual hand moves the compliant arm in the Ball-in-a-Cup scene."""
    from wamctl.tasks.ballcup.scene import BallCupConfig, build_spec
    from wamctl.tasks.ballcup.teach import BALLCUP_SCRIPT, VirtualHand

    script = script or BALLCUP_SCRIPT
    config = config or BallCupConfig()
    backend: Any = create_backend("sim", period=period, realtime=False, scene=build_spec(config))
    with backend:
        backend.reset(robot.START)
        hand = VirtualHand(backend, script)
        recording = record(backend, seconds or script.duration, on_tick=hand)
    return fit(recording, period, n_basis, {"backend": "sim", "source": "virtual hand",
                                             "script": script.to_dict(), "scene": config.to_dict()})


def _load_script(path: Path) -> Any:
    from wamctl.tasks.ballcup.teach import HandScript

    try:
        return HandScript.from_dict(json.loads(path.read_text()))
    except FileNotFoundError:
        raise ConfigError("no such file", source=str(path), field="--script") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"not a hand script ({err})", source=str(path), field="--script") from None


def run(args: argparse.Namespace) -> int:
    out = args.out or Path(f"teach-{_dt.datetime.now():%Y%m%d-%H%M%S}.npz")
    if out.suffix != ".npz":
        raise ConfigError("the demonstration file must end in .npz", field="--out", value=str(out))
    if args.backend == "sim":
        if args.realtime:
            raise ConfigError("the simulated teach-in runs in lockstep (the virtual hand is scripted)",
                              field="--realtime", value=True)
        script = _load_script(args.script) if args.script else None
        log.info("teach: simulated teach-in (virtual hand on the cup, arm in gravity compensation)")
        demo = teach_in_simulation(script, period=args.period, seconds=args.seconds, n_basis=args.n_basis)
    else:
        if args.script:
            raise ConfigError("a hand script only drives the simulated teach-in", field="--script",
                              value=str(args.script))
        demo = _teach_on_robot(args)
    demo.save(out)
    dmp = demo.dmp
    rms = imitation_rms(demo)
    log.info("teach: the DMP reproduces the demonstration to an RMS of %s mrad (J1 … J7)",
                " ".join(f"{1e3 * value:.1f}" for value in rms))
    print(json.dumps({"out": str(out), "samples": int(demo.times.size), "duration_s": round(dmp["duration"], 4),
                      "cut": demo.meta["cut"], "n_basis": dmp["n_basis"], "n_params": dmp["n_dims"] * dmp["n_basis"],
                      "imitation_rms_rad": [round(float(value), 6) for value in rms]}))
    return 0


def _teach_on_robot(args: argparse.Namespace) -> Demonstration:
    """The teach-in on the arm: backend and loop in the real-time child of a session
    (:mod:`wamctl.teachsession`), the messages and the countdown here."""
    from ..errors import SafetyFault
    from ..rtsession import RealtimeRunner, SessionSpec

    seconds = args.seconds or DEFAULT_SECONDS_CAN
    spec = SessionSpec(args.backend, backend_options(args), "wamctl.teachsession:make_teach_runner")
    with RealtimeRunner(spec, notify=lambda text: log.warning("%s", text), explain=True) as runner:
        grant = runner.ready.get("realtime", {})
        if grant.get("errors"):
            log.warning("real time: %s", "; ".join(grant["errors"]))
        if not args.no_move:
            log.info("teach: moving to the start pose ...")
            moved = runner.call("to_start")
            if moved.fault is not None:     # its cause was told (explain=True); the stop itself:
                raise SafetyFault(moved.fault, moved.record)
        log.info("teach: gravity compensation ON - move the arm now (%g s)", seconds)
        with _Countdown(seconds):
            taken = runner.call("record", seconds)
        if taken.fault is not None:     # its cause was told (explain=True); the stop itself:
            raise SafetyFault(taken.fault, taken.record)
        log.info("teach: recording done")
    meta = {"backend": args.backend, "source": "kinesthetic", "host_probe": taken.info.get("host_probe"),
            "stats": taken.info.get("stats")}
    return fit(taken.recording, args.period, args.n_basis, meta)


class _Countdown:
    """Seconds left of the recording on stderr, once a second, from a thread of this
    process (the loop runs in the real-time child: nothing here can delay a tick)."""

    def __init__(self, seconds: float) -> None:
        import threading

        self.seconds = seconds
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="teach-countdown", daemon=True)

    def _run(self) -> None:
        left = int(math.ceil(self.seconds))
        while left > 0:
            print(f"\rteach: {left:3d} s left", end="", file=sys.stderr, flush=True)
            if self._done.wait(1.0):
                break
            left -= 1
        print(file=sys.stderr, flush=True)

    def __enter__(self) -> _Countdown:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join(2.0)
