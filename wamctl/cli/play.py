"""``wamctl play``: run a learned (or imitated) Ball-in-a-Cup policy once, watch or film it.

SOURCE is one of

* a run directory of ``wamctl learn ballcup``: ``--policy best`` (default)
  replays the rollout with the highest return, ``--policy final`` the learner's
  mean after the last update (``learner.npz``);
* one rollout record of a run (``RUN/rollouts/00042.npz``): that rollout;
* a demonstration file of ``wamctl teach``: the imitated DMP, unchanged.

A stored rollout is replayed exactly as it ran: the same parameters, the same
per-step exploration, the same world seed, in the simulation of the run's own
scene, in lockstep. The replay is then compared with the record (return and
ball path, to the float32 precision of the log); the JSON says
``"bit_exact": true``, or the command refuses with exit 1 and says where the
two part. A rollout recorded on the real arm (``--backend can``) cannot be
replayed: the simulation is not that world.

On the wall clock (``--backend can``: the arm; or the simulation with
``--realtime``) the policy is *played*, not replayed: the same parameters and
per-step exploration run once through the real-time session
(:func:`wamctl.rtsession.episode_runner`: backend and loop in a real-time child
process, the host probe beside it, a fault told with its cause), and the JSON
says ``"bit_exact": null`` (a wall-clock world is never the record's). On the
arm the rollout moves to its start pose first; the ball comes from the tracker
(``--ball-udp``), and a simulated lab's noise is left out (the real world is
noisy by itself). ``--view`` and ``--video`` show the lockstep simulation only.

``--view`` opens MuJoCo's viewer (needs a display) on the run's camera and
plays the simulation at wall-clock speed: the simulation still runs in
lockstep (a paced viewer that let the wall clock decide the periods would show
another rollout), and each tick waits until its time has come.

``--video OUT.gif`` (or ``.mp4``) renders the scene camera offscreen with
``mujoco.Renderer`` (``MUJOCO_GL=egl`` is set for this process when it is not
set already; it must be set before MuJoCo is first imported) and writes the
frames with imageio: GIF always works, MP4 needs imageio's ffmpeg plugin
(``pip install imageio[ffmpeg]``). Every frame names the rollout, its return
and whether the ball is in the cup; the cup is translucent, so a caught ball
can be seen. Progress goes to stderr. Prints one JSON object: return, success,
miss distance, whether the replay equals the record.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, MissingExtraError, RunDirectoryError, WamError
from .common import add_backend_arguments, non_negative_float, positive_int

log = logging.getLogger(__name__)

#: Frames per second of a video.
VIDEO_FPS = 30
#: Video size [pixels].
VIDEO_WIDTH, VIDEO_HEIGHT = 640, 480


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "play", help="replay the best or final policy of a run (or a demonstration), watch or film it",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path, help="run directory, rollout record or demonstration file")
    add_backend_arguments(parser)
    parser.add_argument("--policy", choices=("best", "final"), default="best",
                        help="run directories: the best rollout or the final mean (default best)")
    parser.add_argument("--view", action="store_true", help="watch in MuJoCo's viewer at wall-clock speed")
    parser.add_argument("--video", type=Path, default=None, metavar="OUT",
                        help="render to OUT.gif or OUT.mp4")
    parser.add_argument("--fps", type=positive_int, default=VIDEO_FPS, help=f"video frame rate (default {VIDEO_FPS})")
    parser.add_argument("--hold", type=non_negative_float, default=None,
                        help="seconds to hold the final pose (default: as in the run, else 1); another "
                             "hold than the record's is not a replay of it")
    parser.set_defaults(func=run)


# -- what to play ---------------------------------------------------------------------------
def _run_config(store: Any) -> dict[str, Any]:
    from .learn import RUN_FORMAT

    config = store.config
    if config.get("format") != RUN_FORMAT:
        raise RunDirectoryError(f"{store.path / 'config.json'}: field 'format' is {config.get('format')!r}, "
                                f"expected {RUN_FORMAT!r}")
    if config.get("task") != "ballcup":
        raise ConfigError("play shows Ball-in-a-Cup runs; this run learned another task",
                          source=str(store.path / "config.json"), field="task", value=config.get("task"))
    return config


def _record_plan(store: Any, config: dict[str, Any], index: int) -> dict[str, Any]:
    record = store.read_rollout(index)
    meta = record.meta
    backend = (config.get("backend") or {}).get("name")
    return {"task_options": config["task_options"], "params": record.params,
            "noise": record.arrays.get("noise"), "eps_t": record.arrays.get("eps_t"),
            "world_seed": meta.get("world_seed"), "label": f"rollout {index}", "record": record,
            "recorded_on": backend}


def resolve(source: Path, policy: str) -> dict[str, Any]:
    """The task options, parameters, world seed and (for a stored rollout) the record to play.

    Raises
    ------
    RunDirectoryError, ConfigError
        The source is not a run directory, record or demonstration (named).
    """
    from wamctl.tasks.ballcup.task import BallCupTask

    from ..store import DEMONSTRATION_FORMAT, Demonstration, RunStore, read_npz
    from ..summary import RunSummary

    if source.is_dir():
        store = RunStore.open(source)
        config = _run_config(store)
        if policy == "final":
            saved = store.read_learner()
            if saved is None or "mean" not in saved[0]:
                raise RunDirectoryError(f"{store.file('learner.npz')}: missing; the run has no final "
                                        f"policy yet (use --policy best)")
            return {"task_options": config["task_options"], "params": saved[0]["mean"], "world_seed": None,
                    "label": f"final mean after {saved[1].get('n_told')} rollouts", "record": None}
        best = RunSummary.from_dict(store.read_summary()).best
        if best is None:
            raise RunDirectoryError(f"{source}: no rollouts stored yet")
        plan = _record_plan(store, config, best)
        plan["label"] = f"best rollout ({best})"
        return plan
    if not source.is_file():
        raise ConfigError("no such file or run directory", source=str(source))
    arrays, meta = read_npz(source)
    if meta.get("format") == DEMONSTRATION_FORMAT:
        demo = Demonstration.load(source)   # checks shapes and values, names what is wrong
        options = BallCupTask(dmp=demo.dmp, scene=demo.meta.get("scene") or {}).options()
        return {"task_options": options, "params": None, "world_seed": None,
                "label": "imitation (demonstration)", "record": None}
    if "params" in arrays and source.parent.name == "rollouts":
        store = RunStore.open(source.parent.parent)
        config = _run_config(store)
        try:
            index = int(source.stem)
        except ValueError:
            raise ConfigError("a record is named like 00042.npz", source=str(source)) from None
        return _record_plan(store, config, index)
    raise ConfigError("neither a demonstration nor a rollout record of a run directory", source=str(source))


# -- watching and filming -------------------------------------------------------------------
def _check_video_target(path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ConfigError("the video must end in .gif or .mp4", field="--video", value=str(path))
    from ..extras import available, require  # hook (packaging): one message naming the extra

    require("imageio", "video", "writing a video", field="--video", value=str(path))
    if suffix == ".mp4" and not (available("imageio_ffmpeg") or available("av")):
        raise MissingExtraError("writing .mp4 (or write a .gif)", "imageio_ffmpeg", "video",
                                field="--video", value=str(path))
    # Headless rendering: EGL, unless the user chose a GL backend. MuJoCo reads the
    # variable when it is first imported, so it only helps if that is still to come.
    if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
        os.environ["MUJOCO_GL"] = "egl"


class WallClockPacer:
    """``observer`` that lets a lockstep simulation run no faster than the wall clock (for the viewer)."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.start: float | None = None

    def __call__(self, tick: int, _: Any) -> None:
        now = time.monotonic()
        if self.start is None:
            self.start = now - tick * self.period
        delay = self.start + (tick + 1) * self.period - now
        if delay > 0:
            time.sleep(delay)


class Observers:
    """Several ``observer`` callbacks as one."""

    def __init__(self, *callbacks: Any) -> None:
        self.callbacks = [c for c in callbacks if c is not None]

    def __call__(self, tick: int, state: Any) -> None:
        for callback in self.callbacks:
            callback(tick, state)


def _play(plan: dict[str, Any], args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """Run the plan once in the run's simulated scene; returns the result and facts for the JSON."""
    from wamctl.tasks.ballcup.task import BallCupTask

    from ..backend import create_backend
    from .video import FrameGrabber, VideoProgress

    options = dict(plan["task_options"])
    if args.hold is not None:
        options["episode"] = dict(options.get("episode") or {}, hold=args.hold)
    task = BallCupTask(**options)
    backend_options = task.backend_options()
    backend_options["period"] = args.period if args.period != 0.002 else backend_options["period"]
    backend: Any = create_backend("sim", **backend_options)   # the sim backend, with its viewer
    params = task.initial_params() if plan["params"] is None else np.asarray(plan["params"], dtype=float)
    with backend:
        runner = task.make_runner(backend)
        viewer = backend.open_viewer() if args.view else None
        if viewer is not None:
            _aim_viewer(viewer, backend)
        grabber = FrameGrabber(backend, args.fps, VIDEO_WIDTH, VIDEO_HEIGHT) if args.video else None
        progress = VideoProgress(runner.n_ticks) if grabber is not None else None
        observer = Observers(grabber, progress, WallClockPacer(backend.period) if args.view else None)
        if grabber is not None:
            grabber.caption = plan["label"]
        try:
            result = runner.run_episode(params, noise=plan.get("noise"), eps_t=plan.get("eps_t"),
                                        world_seed=plan.get("world_seed"), observer=observer)
        finally:
            if progress is not None:
                progress.close()
    facts: dict[str, Any] = {}
    if grabber is not None:
        grabber.finish(result)
        facts["video"] = str(grabber.write(args.video, args.fps))
        facts["frames"] = len(grabber.frames)
    return result, facts


def _aim_viewer(viewer: Any, backend: Any) -> None:
    """Point the viewer at the scene's camera (arm, string, ball and cup in view)."""
    import mujoco

    from wamctl.tasks.ballcup.scene import VIDEO_CAMERA

    camera = mujoco.mj_name2id(backend.model, mujoco.mjtObj.mjOBJ_CAMERA, VIDEO_CAMERA)
    if camera >= 0:
        with viewer.lock():
            viewer.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            viewer.cam.fixedcamid = camera


def compare_with_record(result: Any, record: Any) -> str | None:
    """None if the replay reproduces the record, else where they part (a sentence)."""
    stored_return = float(np.sum(record.rewards))
    if result.ret != stored_return:
        return f"the replay's return is {result.ret!r}, the record's {stored_return!r}"
    for name in ("q", "ball"):
        if name not in record.arrays:
            continue
        stored = record.arrays[name]
        replay = result.arrays[name]
        if stored.shape != replay.shape:
            return f"the replay logged {replay.shape[0]} ticks of {name}, the record {stored.shape[0]}"
        mismatch = ~((stored == replay) | (np.isnan(stored) & np.isnan(replay)))
        if mismatch.any():
            tick = int(np.argwhere(mismatch)[0][0])
            return f"{name} differs from tick {tick} on"
    return None


# -- the command ------------------------------------------------------------------------------
def _wall_clock(args: argparse.Namespace) -> bool:
    from ..rtsession import in_lockstep

    return not in_lockstep(args.backend, {"realtime": bool(getattr(args, "realtime", False))})


def _play_on_the_wall_clock(plan: dict[str, Any], args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """Run the plan once on the wall-clock backend, through the real-time session."""
    from wamctl.tasks.ballcup.task import BallCupTask

    from ..rtsession import episode_runner
    from .common import backend_options

    options = dict(plan["task_options"])
    if args.hold is not None:
        options["episode"] = dict(options.get("episode") or {}, hold=args.hold)
    simulated = args.backend == "sim"
    if not simulated:
        options["world_noise"] = None     # the arm's world is noisy by itself
    task = BallCupTask(**options)
    backend = dict(backend_options(args))
    if simulated:
        backend.update(task.backend_options(), realtime=True)
        if args.period != 0.002:
            backend["period"] = args.period
    config = {"task": "ballcup", "task_options": task.options(), "backend": {"name": args.backend, **backend}}
    params = task.initial_params() if plan["params"] is None else np.asarray(plan["params"], dtype=float)
    with episode_runner(config, lambda text: log.warning("%s", text)) as runner:
        result = runner.run_episode(params, noise=plan.get("noise"), eps_t=plan.get("eps_t"),
                                    world_seed=plan.get("world_seed") if simulated else None)
    return result, {"backend": args.backend, "clock": "wall", "host_probe": result.info.get("host_probe")}


def run(args: argparse.Namespace) -> int:
    wall_clock = _wall_clock(args)
    if wall_clock and (args.view or args.video is not None):
        option = "--view" if args.view else "--video"
        raise ConfigError("shows the lockstep simulation; on the wall clock the episode runs in a real-time "
                          "process of its own (drop --realtime, or on the arm use a camera)", field=option,
                          value=args.backend if args.backend != "sim" else "--realtime")
    if args.video is not None:
        _check_video_target(args.video)
    plan = resolve(args.source, args.policy)
    record = plan.get("record")
    if not wall_clock and record is not None and plan.get("recorded_on") not in (None, "sim"):
        raise ConfigError(f"{plan['label']} ran on the real arm (--backend {plan['recorded_on']}); the "
                          f"simulation cannot replay that world (play --policy final runs its mean in simulation; "
                          f"--backend {plan['recorded_on']} plays it on the arm)", source=str(args.source))
    result, facts = _play_on_the_wall_clock(plan, args) if wall_clock else _play(plan, args)
    out: dict[str, Any] = {"source": str(args.source), "policy": plan["label"], "return": result.ret,
                           "success": result.success, "failed": result.failed,
                           "miss_m": result.info.get("miss_m"), "world_seed": plan.get("world_seed")}
    if record is not None:
        if wall_clock:
            out["bit_exact"] = None
            out["note"] = "played on the wall clock: the same parameters, not a replay of the record"
        elif args.hold is not None:
            out["bit_exact"] = None
            out["note"] = "--hold differs from the record's episode: not a replay"
        else:
            problem = compare_with_record(result, record)
            if problem is not None:
                raise WamError(f"the replay of {plan['label']} does not reproduce the record ({problem}); "
                               f"it was made by another version of wamctl or MuJoCo, so it is not shown as it was")
            out["bit_exact"] = True
    if result.failed:
        out["fault"] = result.info.get("fault")
    out.update(facts)
    print(json.dumps(out))
    return 0
