"""``wamctl learn TASK``: a learner improves a policy, every rollout stored, until the budget is spent.

For ``ballcup``: from a demonstration (default: the built-in one, whose
imitation misses the cup by several centimetres), PoWER (Kober & Peters 2008)
explores the 7 × 31 DMP weights, one rollout at a time on the chosen backend:
start pose with the ball at rest, the DMP through the control loop (tracking
with inverse-dynamics feed-forward, safety limits on), the final pose held
while the ball flies on, the reward of the ball passing the rim, the rollout
stored, then the update. The closed-form benchmark tasks (``reach``,
``viapoint``, ``swingup``, ``kober1d``) learn the same way, with any learner
(``--method``).

Every run follows Kober's loop: rollout 0 runs the initial parameters without
exploration and joins the learner's memory; the learner's mean is evaluated
after every ``--eval-every`` rollouts; then, for tasks with a success criterion,
the blind baseline (``--blind`` σ-perturbations of θ0, no learning) runs for
comparison. The run directory (``--run-dir``, default
``runs/TASK-<date>-<time>``) holds ``config.json``, ``rollouts/00000.npz`` …,
``evaluations.json``, ``summary.json`` (first success, consistent success of the
mean, the blind baseline's first success), ``learner.npz``, ``blind/`` and at
the end ``returns.png``. A run stopped in any way (Ctrl-C, kill -9, a power cut)
continues with ``--resume DIR``: the learner is rebuilt from the stored rollouts
and nothing completed is lost or changed.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import logging
import sys
from pathlib import Path
from typing import Any

from .. import __version__
from ..errors import ConfigError, RunDirectoryError, WamError
from .common import add_backend_arguments, backend_options, non_negative_float, positive_int
from .reality_options import add_reality_arguments, add_transfer_arguments, reality_options, transfer_config

#: Version tag of ``config.json``.
RUN_FORMAT = "wamctl.run/2"
#: Where new run directories go when --run-dir is not given.
RUNS_DIR = Path("runs")
#: The blind baseline's run directory inside a run.
BLIND_DIR = "blind"
#: Noisy starts per evaluation of the mean when the world is noisy.
DEFAULT_NOISY_STARTS = 3
#: Options that shape a run; with --resume they come from its config.json.
RUN_OPTIONS = ("method", "seed", "run_dir", "demo", "sigma", "hold", "attempts", "world_noise", "eval_every",
               "blind", "reality", "reality_seed", "init", "randomize")


def _sigma(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or a comma-separated list: {text!r}") from None
    if len(values) not in (1, 7) or not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"give one value or 7 (J1..J7), all > 0, got {text!r}")
    return values * 7 if len(values) == 1 else values


def register(subparsers: argparse._SubParsersAction) -> None:
    from wamctl.learners import LEARNERS
    from wamctl.tasks import TASKS

    parser = subparsers.add_parser(
        "learn", help="improve a policy with PoWER (or another learner), every rollout stored",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=sorted(TASKS), help="the skill to learn")
    parser.add_argument("--method", choices=sorted(LEARNERS), default=None,
                        help="the learner (default power; blind: perturb θ0, never learn)")
    add_backend_arguments(parser)
    add_reality_arguments(parser)
    add_transfer_arguments(parser)
    parser.add_argument("--rollouts", type=positive_int, default=None,
                        help="learning rollouts in total after rollout 0, counting resumed ones "
                             "(default: the task's, 100 for ballcup)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the exploration and the world (default 0)")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="new run directory (default runs/TASK-<date>-<time>)")
    parser.add_argument("--resume", type=Path, default=None, metavar="DIR",
                        help="continue the run in DIR (its config.json decides everything but "
                             "--rollouts and --view)")
    parser.add_argument("--eval-every", type=positive_int, default=None, metavar="K",
                        help="evaluate the learner's mean after every K rollouts (default: the task's, 5 for ballcup)")
    parser.add_argument("--blind", type=int, default=None, metavar="N",
                        help="draws of the blind baseline after learning (default: as many as rollouts "
                             "for tasks with a success criterion in simulation, none on the arm; 0: none)")
    group = parser.add_argument_group("ballcup")
    group.add_argument("--demo", type=Path, default=None,
                       help="demonstration from `wamctl teach` (default: the built-in one)")
    group.add_argument("--sigma", type=_sigma, default=None,
                       help="exploration std per joint in DMP-weight units, one value or 7 comma-separated "
                            "(PoWER and blind; default: the task's, see wamctl.tasks.ballcup)")
    group.add_argument("--hold", type=non_negative_float, default=None,
                       help="seconds the final pose is held while the ball flies on (default 1)")
    group.add_argument("--attempts", type=positive_int, default=None,
                       help="tries per rollout when faults that are not the motion's stop it (a "
                            "stall, missed replies, Shift-idle; on the WAM each waits for "
                            "Shift+Activate); then the run stops and can be resumed (default 3)")
    group.add_argument("--world-noise", choices=("off", "lab"), default=None,
                       help="sim only: a noisy lab (start jitter, a swaying ball, tracking noise), "
                            "seeded per rollout (default off: an exact world)")
    group.add_argument("--view", action="store_true",
                       help="sim only: watch in MuJoCo's viewer (needs a display)")
    parser.set_defaults(func=run)


# -- configuration ----------------------------------------------------------------------
def _ballcup_options(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """``task_options`` and the demonstration's provenance for a new ballcup run."""
    from wamctl.tasks.ballcup import DEFAULT_DEMO
    from wamctl.tasks.ballcup.task import BallCupTask
    from wamctl.tasks.ballcup.world import WorldNoise

    from ..store import Demonstration

    demo_path = args.demo or DEFAULT_DEMO
    demo = Demonstration.load(demo_path)
    if abs(demo.dmp["dt"] - args.period) > 1e-12:
        raise ConfigError(f"the demonstration's DMP step is {demo.dmp['dt']} s but the control period "
                          f"is {args.period} s; teach again at this period", source=str(demo_path),
                          field="--period", value=args.period)
    episode: dict[str, Any] = {}
    if args.hold is not None:
        episode["hold"] = args.hold
    if args.attempts is not None:
        episode["attempts"] = args.attempts
    noise = WorldNoise.profile(args.world_noise or "off")
    if noise is not None and args.backend != "sim":
        raise ConfigError("world noise is simulated; on the real arm the world is noisy by itself",
                          field="--world-noise", value=args.world_noise)
    task = BallCupTask(dmp=demo.dmp, scene=demo.meta.get("scene") or {}, episode=episode,
                       world_noise=None if noise is None else noise.to_dict())
    return task.options(), {"path": str(demo_path), "meta": demo.meta}


def new_config(args: argparse.Namespace) -> dict[str, Any]:
    """``config.json`` of a new run from the command line (checked; nothing is written)."""
    from wamctl.learners import make_learner
    from wamctl.tasks import load_task

    ballcup = args.task == "ballcup"
    for name in ("demo", "sigma", "hold", "attempts", "world_noise"):
        if not ballcup and getattr(args, name) is not None:
            raise ConfigError("is a Ball-in-a-Cup option", field=f"--{name.replace('_', '-')}", value=args.task)
    if args.view and not ballcup:
        raise ConfigError("the viewer shows the Ball-in-a-Cup simulation", field="--view", value=args.task)
    demo_meta = None
    if ballcup:
        task_options, demo_meta = _ballcup_options(args)
    else:
        if args.backend != "sim":
            raise ConfigError(f"task {args.task!r} is computed in closed form; it runs on no robot",
                              field="--backend", value=args.backend)
        task_options = {}
    task = load_task(args.task, **task_options)
    method = args.method or task.default_method
    hyper = task.default_hyper(method)
    if args.sigma is not None:
        if method not in ("power", "blind"):
            raise ConfigError("sets PoWER's (and blind sampling's) exploration; "
                              f"{method} explores otherwise (tasks/tuning.json)", field="--sigma", value=method)
        from wamctl.tasks.ballcup import power_hyper

        hyper = dict(hyper, sigma=power_hyper(task.structure().n_basis, tuple(args.sigma))["sigma"])
    try:  # a learner that cannot be made from this is bad input, before anything runs
        make_learner(method, task.initial_params(), structure=task.structure(), seed=0, **hyper)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"the learner cannot be built: {err}", field="--method", value=method) from None
    world_noise = bool(task_options.get("world_noise"))
    has_success = task.name in ("ballcup", "swingup")
    rollouts = args.rollouts or task.default_rollouts
    # the baseline in simulation by default; on the real arm every draw is a real trial
    blind = args.blind if args.blind is not None else (rollouts if has_success and args.backend == "sim" else 0)
    if blind < 0:
        raise ConfigError("must be >= 0", field="--blind", value=blind)
    backend = None
    if not task.needs_backend and getattr(args, "reality", None) is not None:
        raise ConfigError(f"task {args.task!r} is computed in closed form; it has no arm to differ",
                          field="--reality", value=args.reality)
    if task.needs_backend:
        options = {**backend_options(args), **reality_options(args)}
        if args.backend == "sim":
            options.update(task.backend_options(), period=args.period,
                           realtime=bool(getattr(args, "realtime", False)))
        backend = {"name": args.backend, **options}
    config = {
        "format": RUN_FORMAT, "task": args.task, "method": method, "wamctl": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "seed": 0 if args.seed is None else args.seed, "rollouts": rollouts, "hyper": hyper,
        "evaluation": {"every": args.eval_every or task.eval_every, "at": [],
                       "noisy": DEFAULT_NOISY_STARTS if world_noise else 0},
        "world_noise": world_noise, "blind": blind, "backend": backend, "task_options": task_options,
    }
    if demo_meta is not None:
        config["demo"] = demo_meta
    config = transfer_config(args, json.loads(json.dumps(config, default=_json_default)))
    return json.loads(json.dumps(config, default=_json_default))


def _json_default(value: Any) -> Any:
    from ..store import jsonable

    return jsonable(value)


def _field(config: dict[str, Any], source: str, name: str) -> Any:
    try:
        return config[name]
    except KeyError:
        raise RunDirectoryError(f"{source}: field {name!r} is missing") from None


def build(config: dict[str, Any], source: str = "config.json", view: bool = False,
          notify: Any = None) -> tuple[contextlib.ExitStack[Any], Any, Any]:
    """The episode runner and learner described by a run's ``config.json``, and what closes the runner.

    The runner comes from :func:`wamctl.rtsession.episode_runner`: the lockstep
    simulation (and a task without a robot) runs in this process, exactly as
    fast as without a session; a wall-clock backend (``--backend can``, the
    simulation with ``--realtime``) runs backend, controllers and loop in a
    real-time child process (start-up and zeroing once), and this process
    keeps the learner, the run store, the progress bar and the plots. Close
    the returned stack when the run ends (it closes the backend, or the child).

    Raises
    ------
    RunDirectoryError
        A field is missing or malformed (named in the message).
    """
    from wamctl.learners import make_learner
    from wamctl.tasks import load_task

    from ..rtsession import episode_runner, in_lockstep

    if _field(config, source, "format") != RUN_FORMAT:
        raise RunDirectoryError(f"{source}: field 'format' is {config.get('format')!r}, expected {RUN_FORMAT!r} "
                                f"(a run of an older wamctl: continue it with that version)")
    try:
        task = load_task(_field(config, source, "task"), **dict(_field(config, source, "task_options")))
        learner = make_learner(_field(config, source, "method"), task.initial_params(), structure=task.structure(),
                               seed=_field(config, source, "seed"), **dict(_field(config, source, "hyper")))
        backend_spec = config.get("backend")
        backend_spec = None if backend_spec is None else dict(backend_spec)
    except ConfigError as err:
        raise RunDirectoryError(f"{source}: {err}") from None
    except (TypeError, ValueError, KeyError) as err:
        raise RunDirectoryError(f"{source}: malformed ({type(err).__name__}: {err})") from None
    if view and (backend_spec is None or backend_spec.get("name") != "sim"):
        raise ConfigError("the viewer shows the simulation only", field="--view", value=True)
    if view and backend_spec is not None and not in_lockstep("sim", backend_spec):
        raise ConfigError("the viewer watches the lockstep simulation; the paced one (--realtime) runs in "
                          "a real-time process of its own", field="--view", value=True)

    def open_viewer(backend: Any) -> None:
        backend.open_viewer()    # the sim backend (checked above) has a viewer

    stack = contextlib.ExitStack()
    try:
        runner = stack.enter_context(episode_runner(config, notify, on_backend=open_viewer if view else None))
    except BaseException:
        stack.close()
        raise
    return stack, runner, learner


def _resume_config(args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The stored run and its configuration, after checking that the command line asks nothing else."""
    from ..store import RunStore

    given = [name for name in RUN_OPTIONS if getattr(args, name, None) is not None]
    if given:
        flags = ", ".join(f"--{n.replace('_', '-')}" for n in given)
        raise ConfigError(f"--resume continues a run as its config.json says; do not combine it with {flags}",
                          field="--resume", value=str(args.resume))
    store = RunStore.open(args.resume)
    config = dict(store.config)
    source = str(store.path / "config.json")
    if config.get("task") != args.task:
        raise ConfigError(f"the run in {store.path} learns {config.get('task')!r}, not {args.task!r}",
                          field="task", value=args.task)
    done = max(0, len(store.record_indices()) - 1)
    if args.rollouts is not None:
        if args.rollouts < done:
            raise ConfigError(f"the run has {done} learning rollouts already; --rollouts {args.rollouts} would "
                              f"drop some (give at least {done})", field="--rollouts", value=args.rollouts)
        if config.get("blind") == config.get("rollouts"):   # the baseline kept pace with the budget
            config["blind"] = args.rollouts
        config["rollouts"] = args.rollouts
    _field(config, source, "rollouts")
    return store, config


# -- the command ---------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    from ..episodes import PLOT_FILE, EpisodeManager, EvaluationPlan, run_blind
    from ..report import RichProgress, plot_run
    from ..store import RunStore

    if args.resume is not None:
        store, config = _resume_config(args)
        source = str(store.path / "config.json")
        run_dir = store.path
    else:
        config = new_config(args)
        run_dir = args.run_dir or RUNS_DIR / f"{args.task}-{_dt.datetime.now():%Y%m%d-%H%M%S}"
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise RunDirectoryError(f"{run_dir}: already exists and is not empty; pass it to --resume "
                                    f"to continue that run, or choose another --run-dir")
        source = "the command line"
    total = int(_field(config, source, "rollouts"))
    messages: list[str] = []
    progress_ref: list[RichProgress] = []

    def notify(message: str) -> None:
        (progress_ref[0].notify if progress_ref else messages.append)(message)

    # everything is checked and the robot is up before the run directory appears
    session, runner, learner = build(config, source, view=args.view, notify=notify)
    try:
        try:
            plan = EvaluationPlan.from_dict(dict(_field(config, source, "evaluation")))
        except (TypeError, ValueError) as err:
            raise RunDirectoryError(f"{source}: field 'evaluation' is malformed ({err})") from None
        if args.resume is None:
            store = RunStore.create(run_dir, config)
        seed = config.get("seed")
        world_noise = bool(config.get("world_noise"))
        manager = EpisodeManager(runner, learner, store, seed=seed, plan=plan, world_noise=world_noise)
        done = manager.resume() if args.resume is not None else 0
        n_blind = int(config.get("blind") or 0)
        progress = RichProgress(total, done, description=f"{config['task']} {config['method']} seed {seed}",
                                blind=n_blind)
        progress_ref.append(progress)
        for message in messages:
            progress.notify(message)
        manager.on_rollout = progress.update
        manager.on_evaluation = progress.evaluated
        summary = manager.summary
        try:
            with progress:
                summary = manager.run(total)
                if n_blind:
                    blind_store = store.sub(BLIND_DIR, _blind_config(config))
                    blind_learner = _blind_learner(config)
                    run_blind(runner, blind_learner, blind_store, summary, n_blind, seed, world_noise=world_noise,
                              on_draw=lambda k, episode: progress.blind(k, episode, summary))
                    store.write_summary(summary.to_dict())
        except KeyboardInterrupt:
            print(f"wamctl learn: interrupted after {manager.n_done} rollouts; continue with "
                  f"--resume {store.path}", file=sys.stderr)
            return 130
        except WamError:
            # every finished rollout is stored before the learner moves on: the run can go on
            logging.getLogger(__name__).warning("the run stopped after %d rollouts and is kept; once the cause "
                                                "below is fixed, continue with --resume %s",
                                                manager.n_done, store.path)
            raise
    finally:
        session.close()
    label = {"ballcup": "Ball-in-a-Cup"}.get(config["task"], config["task"])
    plot = plot_run(summary, store.file(PLOT_FILE), title=f"{label}, {config['method']}, seed {config.get('seed')}")
    progress.final(summary)
    document = summary.to_dict()
    print(json.dumps({"run_dir": str(store.path), "task": config["task"], "method": config["method"],
                      "rollouts": summary.n_learning, "first_success": summary.first_success,
                      "consistent_success": summary.consistent_success,
                      "blind_first_success": summary.blind_first_success,
                      "successes": document["successes"],
                      "success_rate_last_10": summary.recent_success_rate(),
                      "best_return": document["best_return"], "final_mean_value":
                          summary.evaluations[-1]["value"] if summary.evaluations else None,
                      "failed": len(summary.failed), "lost_attempts": summary.lost_attempts,
                      "plot": str(plot)}))
    return 0


def _blind_config(config: dict[str, Any]) -> dict[str, Any]:
    """The blind baseline's own ``config.json`` (inside the run's directory)."""
    return {"format": RUN_FORMAT, "task": config["task"], "method": "blind", "seed": config.get("seed"),
            "hyper": _blind_hyper(config), "world_noise": bool(config.get("world_noise")),
            "of": "the blind baseline of the run one directory up: draws 1 … N of θ0 + σ ε, no updates"}


def _blind_hyper(config: dict[str, Any]) -> dict[str, Any]:
    """Blind sampling explores as the run's learner if that is PoWER, else as the task's PoWER."""
    from wamctl.tasks import load_task

    if config["method"] in ("power", "blind") and "sigma" in config["hyper"]:
        return {"sigma": config["hyper"]["sigma"]}
    return load_task(config["task"], **dict(config["task_options"])).default_hyper("blind")


def _blind_learner(config: dict[str, Any]) -> Any:
    import numpy as np

    from wamctl.learners import make_learner
    from wamctl.tasks import load_task

    from ..episodes import BLIND_STREAM, world_seed

    task = load_task(config["task"], **dict(config["task_options"]))
    rng = np.random.default_rng(world_seed(config.get("seed"), BLIND_STREAM))
    return make_learner("blind", task.initial_params(), structure=task.structure(), seed=rng,
                        **_blind_hyper(config))
