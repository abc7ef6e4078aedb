"""``wamctl emulate``: a virtual WAM (7 motor pucks + safety puck) on a CAN bus.

Run it on one side of a bus and any CAN host on the other, e.g.::

    tools/setup-can.sh vcan0                         # once, on Linux
    wamctl emulate -i socketcan -c vcan0 --activate  # terminal 1
    wamctl move home --backend can -i socketcan -c vcan0   # terminal 2

Pendant: on a terminal, single keys: ``e`` E-stop, ``i`` Shift+Idle, ``a``
Shift+Activate, ``s`` status, ``q`` quit. With stdin not a terminal (scripts,
tests) one command per line: ``estop``, ``idle``, ``activate``, ``status``,
``quit``, or any fault spec below.

Faults (``--fault SPEC``, repeatable; ``@SECONDS`` delays it after start)::

    silent:PUCK            puck 1..7 or 10 stops answering
    answer:PUCK            ... answers again
    late:PUCK:MS           puck's position replies are sent MS milliseconds late
    duplicate:PUCK         puck 1..7 sends every position reply twice
    spoof:PUCK:RATE        RATE position replies per second with random counts on puck
                           1..7's ID (a second node using its ID)
    garbage:RATE           RATE random garbage frames per second from then on
    error_frame            one error frame (protocol violation)
    bus_off                a bus-off error frame, then silence
    estop | idle | activate   pendant buttons

The emulator says what happens on stderr, one line each: pendant keys, faults
injected, activations, falls to Shift-idle, requests the safety firmware
ignores, wake-ups and resets, the host defining the position.

Without ``vcan0`` the emulator can be the bus itself: ``--serve [PORT]`` serves
``wamctl hub``'s protocol on 127.0.0.1 with the pucks inside it
(:mod:`wamctl.drivers.can.emulator.on_hub`) and prints the ``CAN_CONFIG`` line a
host exports; a host's GET P then wakes one process, not a relay and then the
pucks. It asks for SCHED_FIFO just below the host loop's and locked memory
(``--no-rt`` not to), as the pucks of a real arm never wait for a CPU.

It answers as a WAM only on a bus that cannot have a real arm on it: python-can's
``virtual`` interface, a software SocketCAN interface (``vcan0``) or ``wamctl
hub``. On any other bus (``can0``, a PCAN adapter, a socketcand daemon) it
refuses unless ``--no-arm-on-bus`` says you know no arm is on that bus: the
pucks of a real WAM and the emulated ones would both answer.

With a ball in the scene (``--scene ballcup``) a lab assistant is emulated
(``--no-assistant`` to dismiss him): once the arm has stood still for 1.5 s
(``--assistant-wait``; longer than a rollout's final hold) he takes a caught
ball out of the cup and brakes the swinging ball to rest below it, as a
person does on the real robot between rollouts, and lets go as soon as the
arm moves (see ``wamctl.drivers.sim.arm.BallAssistant``).

The physics is the MuJoCo arm of ``wamctl.drivers.sim.arm`` (the same model and
scenes as ``--backend sim``); the emulator is a driver, reached by name.

A different arm (``--reality lab|FILE [--reality-seed K]``): the virtual WAM
applies a reality profile behind the bus, the same one ``--backend sim
--reality`` simulates in-process (masses, friction, torque constants, string,
encoder noise before the pucks count, the ball tracker); the host on the other
side of the bus never reads it. The actuation delay applies per torque pair
(``--pacing torque``); on the wall clock the delay is the bus's own.
"""
from __future__ import annotations

import argparse
import gc
import importlib
import json
import logging
import threading
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from . import StderrHandler
from .common import add_can_arguments, non_negative_float, number_in, period_seconds, positive_float
from .pendant import PendantSession, parse_fault
from .reality_options import add_reality_arguments, reality_options

#: ``--serve``'s port when none is given (wamctl hub's, socketcand's default).
DEFAULT_SERVE_PORT = 29536


#: The emulator's logger (its events, one line each on stderr).
EMULATOR_LOGGER = "wamctl.drivers.can.emulator"
#: The emulated arm's logger (the teaching person's steps).
ARM_LOGGER = "wamctl.drivers.sim.arm"
#: ``--hand`` names -> ``module:callable`` building a person's hand on a simulated arm
#: (``wamctl.drivers.sim.arm.Teacher``), and the scene it needs.
HANDS: dict[str, tuple[str, str]] = {
    "ballcup": ("wamctl.tasks.ballcup.teach:VirtualHand", "ballcup"),
}

#: Scene names -> ``module:callable`` returning a scene for the MuJoCo arm
#: (None, an MJCF path, an MjSpec or an MjModel). ``stand`` is the default.
SCENES: dict[str, str | None] = {
    "stand": None,
    "ballcup": "wamctl.tasks.ballcup.scene:build_spec",
}

log = logging.getLogger(__name__)


def resolve_scene(spec: str | None) -> Any:
    """A ``--scene`` value -> what the MuJoCo arm takes.

    ``None``/``"stand"``: the arm on a stand; a name in :data:`SCENES`; any
    ``package.module:callable`` (called without arguments); or an MJCF file path.

    Raises
    ------
    ConfigError
        Unknown name, missing file or a factory that cannot be imported.
    """
    if spec is None:
        return None
    target = SCENES.get(spec, spec)
    if target is None:
        return None
    path = Path(target)
    if path.suffix.lower() == ".xml" or path.exists():
        if not path.is_file():
            raise ConfigError("no such MJCF file", source="--scene", value=spec)
        return str(path)
    module_name, sep, attr = target.partition(":")
    if not sep:
        raise ConfigError(f"not a scene name ({', '.join(sorted(SCENES))}), an MJCF file or "
                          f"module:callable", source="--scene", value=spec)
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"cannot load the scene factory {target!r}: {err}",
                          source="--scene", value=spec) from err
    return factory()


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "emulate", help="a virtual WAM on a CAN bus (pucks + safety puck, MuJoCo physics)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_can_arguments(parser, host=False)
    group = parser.add_argument_group("emulation")
    group.add_argument("--no-arm-on-bus", action="store_true",
                       help="answer as a WAM on a bus with CAN hardware (can0, a PCAN adapter, a "
                            "socketcand daemon): only if you know that no arm is connected to it")
    group.add_argument("--scene", default=None,
                       help="scene: a name (stand = default, ballcup), module:callable or an MJCF file")
    group.add_argument("--period", type=period_seconds, default=0.002,
                       help="simulated time per torque pair / clock tick [s] (default 0.002)")
    group.add_argument("--pacing", choices=("torque", "clock"), default="clock",
                       help="clock (default): the arm moves on the wall clock, as a real one, and "
                            "every frame is simulated at its bus timestamp; torque: one period "
                            "per received torque pair (lockstep with the host, deterministic)")
    group.add_argument("--pose", choices=("home", "start"), default="home",
                       help="where the arm rests at power-up (default home, as a parked WAM)")
    group.add_argument("--zeroed", action="store_true",
                       help="start zeroed (ZERO = 1, true counters) instead of a fresh power-up")
    group.add_argument("--awake", action="store_true", help="start with the pucks READY, not in RESET")
    group.add_argument("--activate", action="store_true",
                       help="press Shift+Activate at start (for unattended runs)")
    group.add_argument("--auto-activate", type=non_negative_float, default=None, metavar="SECONDS",
                       help="emulate the operator between rollouts: SECONDS after the WAM fell to "
                            "Shift-idle (the host demotes it on every fault), press Shift+Activate; "
                            "never after an E-stop (default: nobody presses)")
    group.add_argument("--motor-firmware", type=int, default=None, metavar="VERS",
                       help="motor puck firmware version (default 200)")
    group.add_argument("--safety-firmware", type=int, default=None, metavar="VERS",
                       help="safety puck firmware version (default 150)")
    group.add_argument("--poles", type=int, default=None, metavar="N",
                       help="puck 7's POLES, which names the product (default 6: the wrist; 8: "
                            "the gimbals, which the host refuses)")
    group.add_argument("--joint-encoders", action="store_true",
                       help="pucks 1-4 report joint encoders (6-byte position replies)")
    group.add_argument("--fault", type=parse_fault, action="append", default=[], metavar="SPEC",
                       help="inject a fault, e.g. silent:3@5 or late:2:3@1 (see above); repeatable")
    group.add_argument("--assistant", action=argparse.BooleanOptionalAction, default=None,
                       help="emulate the lab assistant who empties the cup and steadies the "
                            "ball: once the arm has been still for --assistant-wait, a caught ball "
                            "is taken out and the string and ball are braked to rest below the cup "
                            "(~1 s); never while the arm moves (default: on for a scene with a "
                            "ball, e.g. ballcup)")
    group.add_argument("--assistant-wait", type=positive_float, default=None, metavar="SECONDS",
                       help="how long the arm must be still before the assistant touches the ball "
                            "(default 1.5; keep it longer than `wamctl learn --hold`, or he "
                            "touches the ball while a rollout is still scored)")
    group.add_argument("--activate-when-asked", action="store_true",
                       help="the emulated operator presses Shift+Activate when a host waits for it "
                            "(instead of --activate at power-up, which leaves the arm on zero torques "
                            "until a host holds it)")
    group.add_argument("--hand", choices=sorted(HANDS), default=None,
                       help="a person who teaches the arm (for `wamctl teach --backend can`): once it "
                            "stands at the start pose they take hold of the cup and, 1 s later, move it "
                            "as the simulated teach-in's virtual hand does; they let go when the pucks "
                            "brake the arm (wamctl.drivers.sim.arm.TeachingPerson). Needs --scene ballcup")
    group.add_argument("--serve", type=number_in(int, 0, 65535), nargs="?", const=DEFAULT_SERVE_PORT, default=None,
                       metavar="PORT",
                       help="be the bus: serve wamctl hub's protocol on 127.0.0.1:PORT (default "
                            f"{DEFAULT_SERVE_PORT}) with the pucks inside, so a host reaches them in one "
                            "hop, as on a real bus, instead of through a wamctl hub process (on our shared "
                            "VM the cycle's median ~200 us shorter). Prints the CAN_CONFIG line hosts "
                            "export; -i does not apply")
    group.add_argument("--no-rt", dest="rt", action="store_false",
                       help="do not ask for SCHED_FIFO and locked memory (default: ask, as the loop "
                            "does; the pucks answer within the host's deadline)")
    group.add_argument("--seconds", type=positive_float, default=None,
                       help="stop after this many seconds (default: until q / Ctrl-C)")
    add_reality_arguments(parser, "reality (behind the bus; the host never reads it)")
    parser.set_defaults(func=run)


def _say(message: str) -> None:
    log.info("%s", message)


class _StderrLog:
    """While the command runs: its and the emulator's lines on stderr, ``wamctl emulate: ...``."""

    def __enter__(self) -> _StderrLog:
        self.handler = StderrHandler()   # sys.stderr at each record: the command may run in a thread
        self.handler.setFormatter(logging.Formatter("wamctl emulate: %(message)s"))
        self.saved = []
        for name in (__name__, EMULATOR_LOGGER, ARM_LOGGER):
            logger = logging.getLogger(name)
            self.saved.append((logger, logger.level, logger.propagate))
            logger.addHandler(self.handler)
            logger.setLevel(logging.INFO)
            logger.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        for logger, level, propagate in self.saved:
            logger.removeHandler(self.handler)
            logger.setLevel(level)
            logger.propagate = propagate


def run(args: argparse.Namespace) -> int:
    # the emulator, its arm and the bus guard are drivers: the CLI reaches them by name
    try:
        emulator = importlib.import_module("wamctl.drivers.can.emulator")
        host = importlib.import_module("wamctl.drivers.can.host")
        arms = importlib.import_module("wamctl.drivers.sim.arm")
    except ImportError as err:
        raise ConfigError(f"the CAN emulator is not available: {err}", source="wamctl emulate") from err
    with _StderrLog():
        return _emulate(args, emulator, host, arms)


def _emulate(args: argparse.Namespace, emulator: Any, host: Any, arms: Any) -> int:
    interface, channel = getattr(args, "interface", None), getattr(args, "channel", None)
    scene = resolve_scene(args.scene)
    reality = reality_options(args).get("reality")   # validated before the bus is opened
    robot = importlib.import_module("wamctl.robot")
    q0 = robot.HOME if args.pose == "home" else robot.START
    if args.serve is not None:
        bus = _serve_bus(args.serve, interface, channel)
    else:
        bus = host.open_bus(host.BusOptions(interface, channel, getattr(args, "bitrate", None)),
                            emulator=True, no_arm_on_bus=args.no_arm_on_bus)
    try:
        helper = (arms.BallAssistant() if args.assistant_wait is None
                  else arms.BallAssistant(arm_still_time=args.assistant_wait))
        physics = arms.MujocoArm(scene=scene, period=args.period, q0=q0, assistant=helper, reality=reality)
        if not (args.assistant if args.assistant is not None else physics.ball_position() is not None):
            physics.assistant = None
    except (ValueError, FileNotFoundError, TypeError) as err:
        bus.shutdown()
        raise ConfigError(f"cannot simulate this scene: {err}", source="--scene",
                          value=args.scene) from err
    if args.hand is not None:
        recipe, needs = HANDS[args.hand]
        if args.scene != needs:
            physics.close()
            bus.shutdown()
            raise ConfigError(f"the {args.hand} hand holds the cup of --scene {needs}", field="--hand",
                              value=args.hand)
        module, _, attr = recipe.partition(":")
        physics.add_teacher(getattr(importlib.import_module(module), attr))
    config: dict[str, Any] = dict(zeroed=args.zeroed, awake=args.awake, joint_encoders=args.joint_encoders)
    for option, name in (("motor_firmware", "motor_firmware"), ("safety_firmware", "safety_firmware"),
                         ("poles", "poles")):
        if getattr(args, option) is not None:
            config[name] = getattr(args, option)
    wam = emulator.VirtualWam(bus, physics, pacing=args.pacing, ball_udp=getattr(args, "ball_udp", None),
                              auto_activate=args.auto_activate, activate_when_asked=args.activate_when_asked,
                              **config)
    session = PendantSession(wam, args.fault, args.seconds)
    where = getattr(bus, "channel_info", f"{interface}/{channel}")
    if args.serve is not None:
        where = f"the bus it serves, 127.0.0.1:{bus.hub.port} channel {where}"
    _say(f"virtual WAM on {where}: pucks 1-7 + safety puck 10, {args.pacing} pacing, scene "
         f"{args.scene or 'stand'}, {'zeroed' if args.zeroed else 'not zeroed'}, pucks "
         f"{'ready' if args.awake else 'in reset'}"
         f"{', assistant steadies the ball' if physics.assistant is not None else ''}"
         f"{'' if args.hand is None else f', a person teaches it ({args.hand} hand)'}"
         f"{'' if reality is None else _reality_label(reality)}"
         f"{'' if args.auto_activate is None else f', operator re-activates after {args.auto_activate:g} s'}")
    if interface == "virtual":
        _say("note: the 'virtual' interface reaches only this process; use socketcan/vcan0 "
             "or wamctl hub to talk to another program")
    # The pucks answer within the host's reply deadline (1 ms at 500 Hz), so no
    # collection may scan the ~50 000 objects of MuJoCo, numpy and the scene
    # (a full one took 13-19 ms): they are frozen; what the cycle allocates stays
    # collectable and cheap to scan.
    gc.collect()
    gc.freeze()
    if args.rt and threading.current_thread() is threading.main_thread():
        _real_time()    # a command run in a thread (the tests) leaves its process as it is
    try:
        wam.start()
        if args.activate:
            wam.press("activate", by="--activate")
        session.run()
    except KeyboardInterrupt:
        pass
    finally:
        wam.stop()
        physics.close()
        bus.shutdown()
    _say(json.dumps(wam.snapshot()["stats"]))
    if wam.error is not None:
        _say(f"the emulator stopped on an error: {wam.error!r}")
        return 1
    return 0


def _real_time() -> None:
    """SCHED_FIFO just below the host loop's, locked memory and a short GIL switch interval
    (the pendant's thread shares the interpreter), as :class:`EmulatorProcess` asks: the
    pucks of a real WAM are hardware and never wait for a CPU. Said on stderr either way."""
    rt = importlib.import_module("wamctl.rt")
    process = importlib.import_module("wamctl.drivers.can.emulator.process")
    grant = rt.request_realtime(process.DEFAULT_PRIORITY, freeze_gc=False, switch_interval=rt.SWITCH_INTERVAL)
    if grant.sched_fifo:
        _say(f"real time: SCHED_FIFO {grant.priority}{', memory locked' if grant.mlockall else ''}")
    else:
        _say(f"not real time ({'; '.join(grant.errors)}): on a busy host the replies may miss the "
             f"host's deadline (run as root, or give the user rtprio in /etc/security/limits.conf)")


def _serve_bus(port: int, interface: str | None, channel: str | None) -> Any:
    """``--serve``: a hub in this process with the pucks inside it; prints its CAN_CONFIG line."""
    if interface is not None:
        raise ConfigError("--serve makes the emulator the bus itself; -i/--interface does not apply",
                          field="--interface", value=interface)
    hub_module = importlib.import_module("wamctl.drivers.can.hub")
    on_hub = importlib.import_module("wamctl.drivers.can.emulator.on_hub")
    try:
        hub = hub_module.CanHub(port)
    except OSError as err:
        raise ConfigError(f"cannot serve the bus on 127.0.0.1:{port}: {err.strerror or err}",
                          field="--serve", value=str(port)) from err
    bus = on_hub.HubBus(hub, channel or "can0")
    config = {k: v for k, v in hub.python_can_config().items() if k in ("host", "port", "tcp_tune")}
    print(f"export CAN_CONFIG='{json.dumps(config)}'", flush=True)
    return bus


def _reality_label(reality: dict[str, Any]) -> str:
    seed = reality.get("seed")
    return f", reality {reality.get('name')}" + ("" if seed is None else f" (seed {seed})")


