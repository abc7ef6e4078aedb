"""The virtual WAM in its own real-time process, as hardware pucks are beside the host.

:class:`VirtualWam` in a thread of the host's process shares the host's
interpreter: every reply waits for the GIL, and one process's stall is both
ends' stall. For measurements across processes (``wamctl bench can
--emulator process``, the kill -9 row of ``wamctl bench faults``) and for
tests that run the host's real-time child against it, :class:`EmulatorProcess`
runs the pucks and their MuJoCo arm in a child process of their own (spawned:
a clean heap), on a bus that crosses processes (``wamctl hub``'s
``socketcand``, or ``vcan0``), opened through the bus guard as an emulator.
The child asks for SCHED_FIFO (``priority``, default just below the host
loop's 80: the pucks must answer within the host's reply deadline, and a
real WAM's pucks never compete with the host for a CPU), locked memory and a
frozen collector, then answers on the bus from :class:`VirtualWam`'s thread
while its main thread serves this handle over a pipe::

    with EmulatorProcess({"interface": "socketcand", "channel": "can0"}, activate=True) as wam:
        ...                                   # a host drives it over the bus
        wam.events("pucks_idle")              # [{"t": monotonic s, "kind", "text"}, ...]
        wam.snapshot()["pucks"]               # the pucks' modes and torques now

Event times are ``time.monotonic()`` of the emulator's process, the clock
every process on the machine shares, so they compare with the host's.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import importlib
import multiprocessing as mp
import os
from typing import Any

#: SCHED_FIFO priority of the emulator's process (the host loop runs at 80 by default).
DEFAULT_PRIORITY = 79
#: How long the emulator may take to come up (imports, MuJoCo model, bus) [s].
START_TIMEOUT = 120.0


def _serve(conn: Any, settings: dict[str, Any]) -> None:
    """The emulator process: build, go real time, answer the bus, serve the pipe."""
    host = importlib.import_module("wamctl.drivers.can.host")
    arms = importlib.import_module("wamctl.drivers.sim.arm")
    robot = importlib.import_module("wamctl.robot")
    from .virtual_wam import VirtualWam

    bus = wam = physics = None
    try:
        if settings.get("serve"):   # the emulator is the bus (on_hub): one hop from the host
            hub_module = importlib.import_module("wamctl.drivers.can.hub")
            on_hub = importlib.import_module("wamctl.drivers.can.emulator.on_hub")
            bus = on_hub.HubBus(hub_module.CanHub(0), settings.get("channel") or "can0")
        else:
            options = host.BusOptions(settings.get("interface"), settings.get("channel"), settings.get("bitrate"))
            bus = host.open_bus(options, emulator=True)
        scene = settings.get("scene")
        if isinstance(scene, str) and ":" in scene:
            module, _, attr = scene.partition(":")
            scene = getattr(importlib.import_module(module), attr)()
        q0 = robot.START if settings.get("pose", "start") == "start" else robot.HOME
        physics = arms.MujocoArm(scene=scene, period=settings["period"], q0=q0,
                                 assistant=arms.BallAssistant() if settings.get("assistant") else None)
        hand = settings.get("hand")
        if hand:   # "module:callable": the hand of a person who teaches the arm
            module, _, attr = str(hand).partition(":")
            physics.add_teacher(getattr(importlib.import_module(module), attr))
        wam = VirtualWam(bus, physics, pacing=settings["pacing"], auto_activate=settings.get("auto_activate"),
                         activate_when_asked=bool(settings.get("activate_when_asked")),
                         zeroed=settings.get("zeroed", True), awake=settings.get("awake", True))
        granted = _realtime(int(settings["priority"]))
        gc.collect()
        gc.freeze()
        wam.start()
        if settings.get("activate"):
            wam.press("activate", by="--activate")
        served = bus.python_can_config() if settings.get("serve") else None
        conn.send(("ready", {"pid": os.getpid(), "realtime": granted, "bus": served}))
    except BaseException as err:  # noqa: BLE001 - every failure goes to the parent
        with contextlib.suppress(Exception):
            conn.send(("error", f"{type(err).__name__}: {err}"))
        _close(wam, physics, bus)
        return
    try:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                break
            op = message[0]
            if op == "stop":
                break
            try:
                if op == "press":
                    reply: Any = wam.press(message[1], by="the test bench").name
                elif op == "snapshot":
                    reply = wam.snapshot()
                elif op == "events":
                    reply = wam.events(message[1])
                elif op == "fault":
                    getattr(wam, message[1])(*message[2])
                    reply = None
                else:
                    raise ValueError(f"unknown request {op!r}")
                conn.send(("ok", reply))
            except Exception as err:  # noqa: BLE001
                conn.send(("error", f"{type(err).__name__}: {err}"))
    except KeyboardInterrupt:
        pass
    finally:
        error = wam.error if wam is not None else None
        _close(wam, physics, bus)
        with contextlib.suppress(Exception):
            conn.send(("stopped", None if error is None else repr(error)))


def _realtime(priority: int) -> dict[str, Any]:
    """SCHED_FIFO for this process (threads started later inherit it) and locked memory."""
    out = {"sched_fifo": False, "mlockall": False, "priority": priority}
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        out["sched_fifo"] = True
    except (AttributeError, OSError):
        pass
    with contextlib.suppress(OSError):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        out["mlockall"] = libc.mlockall(1 | 2) == 0
    return out


def _close(wam: Any, physics: Any, bus: Any) -> None:
    for action in (getattr(wam, "stop", None), getattr(physics, "close", None), getattr(bus, "shutdown", None)):
        if action is not None:
            with contextlib.suppress(Exception):
                action()


class EmulatorProcess:
    """A handle on a virtual WAM running in its own process (see the module docstring).

    Parameters
    ----------
    bus : mapping
        ``interface``, ``channel`` (and ``bitrate``) as python-can names them; the
        rest (a socketcand server's host and port) from python-can's configuration
        (``CAN_CONFIG``), which the child inherits.
    period : float
        Simulated time per torque pair / clock tick [s].
    pacing : {"clock", "torque"}
        As ``wamctl emulate --pacing``.
    pose : {"start", "home"}
        Where the arm rests at power-up.
    scene : str, optional
        ``"module:callable"`` returning a scene for the MuJoCo arm (None: the stand).
    activate : bool
        Press Shift+Activate once up.
    auto_activate : float, optional
        The emulated operator's Shift+Activate after a fall to Shift-idle [s].
    priority : int
        SCHED_FIFO priority of the emulator's process.
    activate_when_asked : bool
        The emulated operator presses Shift+Activate when a host waits for it
        (:class:`~.virtual_wam.VirtualWam`).
    assistant : bool
        The lab assistant who steadies the ball (``wamctl.drivers.sim.arm.BallAssistant``).
    hand : str, optional
        ``"module:callable"``, the hand of a person who teaches the arm
        (``wamctl.drivers.sim.arm.Teacher``; ``wamctl emulate --hand``).
    serve : bool
        The emulator is the bus (``wamctl emulate --serve``, :mod:`~.on_hub`): it serves
        the hub's protocol on a free loopback port, ``bus`` gives only the channel, and
        :attr:`bus` is what hosts pass to python-can.
    """

    def __init__(self, bus: dict[str, Any], *, period: float = 0.002, pacing: str = "clock",
                 pose: str = "start", scene: str | None = None, activate: bool = False,
                 auto_activate: float | None = None, priority: int = DEFAULT_PRIORITY,
                 assistant: bool = False, hand: str | None = None, activate_when_asked: bool = False,
                 serve: bool = False) -> None:
        self.settings = {**{k: bus.get(k) for k in ("interface", "channel", "bitrate")}, "period": float(period),
                         "pacing": pacing, "pose": pose, "scene": scene, "activate": activate,
                         "auto_activate": auto_activate, "priority": int(priority), "assistant": assistant,
                         "hand": hand, "activate_when_asked": activate_when_asked, "serve": serve}
        self._ctx: Any = mp.get_context("spawn")
        self._proc: Any = None
        self._conn: Any = None
        self.ready: dict[str, Any] = {}
        self.error: str | None = None

    @property
    def bus(self) -> dict[str, Any] | None:
        """With ``serve``: the python-can configuration of the bus the emulator serves
        (``interface``, ``channel``, ``host``, ``port``, ``tcp_tune``); else None."""
        return self.ready.get("bus")

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else int(self._proc.pid)

    def start(self) -> EmulatorProcess:
        parent, child = self._ctx.Pipe(duplex=True)
        self._proc = self._ctx.Process(target=_serve, args=(child, self.settings), name="wamctl-emulator",
                                       daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent
        if not parent.poll(START_TIMEOUT):
            self.stop()
            raise RuntimeError(f"the emulator process did not come up within {START_TIMEOUT:.0f} s")
        kind, value = parent.recv()
        if kind != "ready":
            self.stop()
            raise RuntimeError(f"the emulator process failed to start: {value}")
        self.ready = value
        return self

    def _ask(self, *message: Any) -> Any:
        if self._conn is None:
            raise RuntimeError("the emulator process is not running")
        self._conn.send(message)
        kind, value = self._conn.recv()
        if kind != "ok":
            raise RuntimeError(f"the emulator process: {value}")
        return value

    def press(self, button: str) -> str:
        """Press a pendant button (``estop``, ``idle``, ``activate``); the new safety mode."""
        return str(self._ask("press", button))

    def snapshot(self) -> dict[str, Any]:
        """:meth:`VirtualWam.snapshot` of the emulator."""
        return dict(self._ask("snapshot"))

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        """:meth:`VirtualWam.events` of the emulator."""
        return list(self._ask("events", kind))

    def inject(self, method: str, *args: Any) -> None:
        """Call a fault-injection method of the :class:`VirtualWam` (``silence``, ``delay_replies``, ...)."""
        self._ask("fault", method, args)

    def stop(self) -> None:
        """Stop the emulator and wait for its process (idempotent)."""
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            with contextlib.suppress(OSError, ValueError, EOFError, BrokenPipeError):
                conn.send(("stop",))
                if conn.poll(10):
                    kind, value = conn.recv()
                    if kind == "stopped":
                        self.error = value
            conn.close()
        if proc is not None:
            proc.join(10)
            if proc.is_alive():
                proc.kill()
                proc.join(5)

    def __enter__(self) -> EmulatorProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextlib.contextmanager
def emulator_on_a_shared_bus(*, via: str = "emulator", vcan: str = "vcan0", **settings: Any) -> Any:
    """An :class:`EmulatorProcess` on a bus that crosses processes, for the ``with`` block.

    The kernel's ``vcan`` where it exists; else the bus the emulator serves itself
    (``via="emulator"``: :mod:`~.on_hub`, one hop from the host) or a ``wamctl hub``
    process (``via="hub"``). ``CAN_CONFIG`` points at a software bus for the block (child
    processes inherit it). Yields ``(bus, wam)``: ``bus`` is ``{"interface", "channel"}``
    as a host's options name it; ``settings`` go to :class:`EmulatorProcess`.
    """
    if via not in ("emulator", "hub"):
        raise ValueError(f"via must be 'emulator' or 'hub', got {via!r}")
    from pathlib import Path

    with contextlib.ExitStack() as stack:
        if via == "emulator" and not Path(f"/sys/class/net/{vcan}").exists():
            wam = stack.enter_context(EmulatorProcess({"channel": "can0"}, serve=True, **settings))
            bus = stack.enter_context(config_environment(wam.bus or {}))
        else:
            bus = stack.enter_context(shared_bus(vcan=vcan))
            wam = stack.enter_context(EmulatorProcess(bus, **settings))
        yield bus, wam


@contextlib.contextmanager
def config_environment(bus: dict[str, Any]) -> Any:
    """``CAN_CONFIG`` set to a socketcand server's address (``bus``'s ``host``, ``port``,
    ``tcp_tune``) for the ``with`` block, as ``wamctl hub`` prints it; children inherit
    it. Yields ``{"interface", "channel"}``, what the host's options name."""
    import json

    saved = os.environ.get("CAN_CONFIG")
    os.environ["CAN_CONFIG"] = json.dumps({k: bus[k] for k in ("host", "port", "tcp_tune") if k in bus})
    try:
        yield {"interface": bus["interface"], "channel": bus["channel"]}
    finally:
        if saved is None:
            os.environ.pop("CAN_CONFIG", None)
        else:
            os.environ["CAN_CONFIG"] = saved


@contextlib.contextmanager
def shared_bus(channel: str = "can0", *, vcan: str = "vcan0") -> Any:
    """A CAN bus that crosses processes, for the duration of the ``with`` block.

    Yields the bus as python-can names it (``{"interface", "channel"}``): the
    kernel's ``vcan`` interface where it exists, else a ``wamctl hub`` in a
    process of its own (``socketcand``; ``CAN_CONFIG`` is set in this process's
    environment, which child processes inherit, and restored afterwards).
    """
    import json
    import subprocess
    import sys
    from pathlib import Path

    if Path(f"/sys/class/net/{vcan}").exists():
        yield {"interface": "socketcan", "channel": vcan}
        return
    hub = subprocess.Popen([sys.executable, "-m", "wamctl", "hub", "--port", "0", "--quiet"],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    saved = os.environ.get("CAN_CONFIG")
    try:
        assert hub.stdout is not None
        line = hub.stdout.readline()
        if "CAN_CONFIG=" not in line:
            raise RuntimeError(f"wamctl hub did not start (it printed {line!r})")
        config = line.split("=", 1)[1].strip().strip("'")
        json.loads(config)
        os.environ["CAN_CONFIG"] = config
        yield {"interface": "socketcand", "channel": channel}
    finally:
        if saved is None:
            os.environ.pop("CAN_CONFIG", None)
        else:
            os.environ["CAN_CONFIG"] = saved
        hub.terminate()
        try:
            hub.wait(10)
        except subprocess.TimeoutExpired:
            hub.kill()
            hub.wait(5)
