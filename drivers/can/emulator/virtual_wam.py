"""A virtual WAM on a python-can bus: the pucks' state machines, an arm, a thread, a clock.

:class:`VirtualWam` answers on any python-can bus: ``virtual`` in-process for
tests, ``socketcan``/``vcan0`` or ``wamctl hub`` across processes
(``wamctl emulate``). The pucks are a :class:`~.pucks.PuckBoard` (frame in,
frames out); this module gives them a bus, time and an arm
(:class:`~.physics.ArmPhysics`): received torques drive the arm after the
transmission (``tau_j = J2MP^T tau_m``, ``tau_m = units / IPNM``), and idle
pucks brake it as the real ones do (shorted windings,
:mod:`wamctl.drivers.can.product`): an idled WAM sinks slowly, it does not fall.

Two pacings:

``"torque"``
    One control period is simulated per received *pair* of packed-torque
    frames, so the emulated arm runs in lockstep with the host's loop: the
    same dynamics as ``--backend sim`` whatever the host's jitter. While no
    torques arrive, time stands still.
``"clock"`` (``wamctl emulate``'s default)
    The arm moves on the wall clock, like a real arm that never stops, and
    every frame is simulated *at its bus timestamp*: before a frame is handled
    the physics is advanced from the previous event to the frame's
    ``msg.timestamp``, under the torques held until then (zero after
    :data:`HOLD_TIMEOUT` without a torque frame, as a watchdog would). So a
    GET P is answered with the positions at the instant it was on the bus and
    torques act from the instant they were, however late this process gets to
    them. A GET P up to :data:`EXTRAPOLATION_LIMIT` ahead of the simulation is
    answered *before* the simulation is advanced to it (the host is waiting),
    from the state extrapolated to the request, ``q + h dq + h^2/2 ddq``; the
    simulation advances through it exactly with the next torque frame (or the
    clock). A plain read (a GET of any property
    but P) is handled without simulating first: it changes nothing the arm
    feels. Between frames the physics follows the wall clock :data:`CLOCK_LAG`
    behind, in pieces of :data:`MAX_CHUNK`, the bus looked at after each (a
    request never waits for more than one physics step); frames handled later
    than :data:`CLOCK_LAG` are counted (``late_events``).

Reported positions are ``floor(J2MP q CTS / 2 pi) + offset`` counts, where
``offset`` is set by the host's P writes; at power-up (``zeroed=False``) the
counters read 0 wherever the arm is, as incremental encoders do.

An optional operator (``auto_activate``): when the WAM has fallen from
Shift-activate to Shift-idle (a host's fault demotes it, or the torque limit),
he presses Shift+Activate ``auto_activate`` seconds later, as the person at the
pendant does between rollouts once he has looked at the arm: not before it has
come to rest (:data:`OPERATOR_REST_TIME`; an idled WAM sinks onto its stops, and a
host that starts while it still falls meets it at speed: on our 2-core VM that
turned one late reply into seven lost attempts, J2 torque rate at the first tick,
then J2 beyond its limit after the next sag). Never after an
E-stop: that needs a human (and the host to reopen). With ``activate_when_asked``
he also presses it when a host waits for it (it has read the safety puck's MODE
:data:`ASKED_READS` times while the WAM is in Shift-idle: the host polls it while
it says "press Shift+Activate"), as at the start of a session: the arm then
stays braked until a program is there to hold it, where pressing it at power-up
(``wamctl emulate --activate``) leaves it on zero torques until the host starts.

Every pendant press, activation, fall to idle, ignored request, wake-up,
position definition and torque fault is logged (``logging``, this module's
logger), one line each. When the scene has a ball its position is published on
the loopback UDP stream of :mod:`wamctl.drivers.can.ball_udp` after every
simulated period.
"""
from __future__ import annotations

import collections
import heapq
import itertools
import logging
import math
import threading
import time
from typing import Any

import can
import numpy as np

from wamctl.robot import N_JOINTS

from .. import protocol as p
from ..ball_udp import BallPositionSender
from ..stream import burst_writer
from . import faults
from .physics import ArmPhysics
from .pucks import Event, Outgoing, PendantButton, PuckBoard, VirtualMotorPuck, VirtualSafetyPuck, WamConfig

log = logging.getLogger(__name__)

#: In "clock" pacing, torques older than this are dropped [s].
HOLD_TIMEOUT = 0.05
#: Simulated time the "clock" pacing catches up at most at once [s] (the
#: rest of a longer gap is dropped and counted: the emulator was stopped).
MAX_CATCH_UP = 0.1
#: "clock" pacing: between frames the physics trails the wall clock by this [s]: a frame
#: handled up to this long after its bus time is still simulated at that time. It was 4 ms:
#: then every torque frame found the physics 4-6 ms behind and simulated that first (with
#: the ball and string ~1 ms of CPU on our VM), and a GET P right behind it waited
#: (traced with ftrace: 1.4-3 ms replies at the start of every rollout). 1 ms covers the
#: emulator's own handling delay here (frames later than that are counted, ``late_events``).
CLOCK_LAG = 0.001
#: "clock" pacing: between frames the physics follows the clock in pieces of at most this
#: [s], one physics step of the scene: after each the bus is looked at again, so a GET P
#: that arrives while the emulator simulates waits for one step (~0.2 ms of CPU), not for
#: the whole catch-up (traced: 2.8-6.4 ms of simulated time, 0.6-1.2 ms of CPU, at once).
MAX_CHUNK = 0.001
#: "clock" pacing: a GET P this far ahead of the simulation at most is answered from the
#: state extrapolated to it, before simulating [s]. Between a host's cycles the physics
#: trails the clock by up to CLOCK_LAG + MAX_CHUNK, so a request finds it 1-2 ms behind
#: (after a stall of the emulator, more): simulating that first (with the ball and string,
#: ~0.2 ms of CPU per ms here) would delay the replies the host waits for. The error is the
#: third-order term, jerk h^3 / 6: at 100 rad/s^3 over 8 ms, 9e-6 rad, a quarter of a J1
#: encoder count (the acceleration is re-evaluated whenever the torques change).
EXTRAPOLATION_LIMIT = 0.008
#: "clock" pacing: a frame this soon after the last simulated instant is handled
#: there [s] (the second torque frame, the safety poll right after a GET P): it
#: saves a physics step per frame and moves an event by at most this much.
MIN_ADVANCE = 1e-4
#: "clock" pacing: a frame timestamp further than this from the wall clock is
#: not trusted (the interface gives none, or another clock); "now" is used [s].
TIMESTAMP_TRUST = 1.0
PACINGS = ("torque", "clock")
#: Reads of the safety puck's MODE in Shift-idle that mean a host waits for Shift+Activate.
ASKED_READS = 3
#: The emulated operator re-activates only an arm that has been at rest this long [s]
#: (no joint faster than OPERATOR_REST_SPEED [rad/s] on average over it).
OPERATOR_REST_TIME = 0.2
OPERATOR_REST_SPEED = 0.05
#: Events the emulator keeps for :meth:`VirtualWam.events`.
HISTORY = 1000


class _HubNode:
    """A :class:`VirtualWam` as the node inside the hub it serves
    (:class:`wamctl.drivers.can.hub.LocalNode`)."""

    def __init__(self, wam: VirtualWam) -> None:
        self.wam = wam

    def on_frame(self, msg: can.Message) -> None:
        if self.wam.error is None:
            try:
                self.wam.poll(msg)
            except Exception as err:   # noqa: BLE001 - reported through .error, the pucks fall silent
                self.wam.failed(err)

    def poll(self) -> float:
        if self.wam.error is not None:
            return 0.05
        try:
            return self.wam.poll(None)
        except Exception as err:   # noqa: BLE001
            self.wam.failed(err)
            return 0.05


class VirtualWam:
    """Seven motor pucks and a safety puck on ``bus``, driven by ``physics``.

    Parameters
    ----------
    bus : can.BusABC
        The emulator's own bus object (on the same channel as the host's), or a
        :class:`~.on_hub.HubBus`: the emulator is then the bus, and the hub's
        thread is the one that answers (:meth:`start`).
    physics : ArmPhysics
        :class:`wamctl.drivers.sim.arm.MujocoArm` or :class:`~.physics.HeldArm`.
    pacing : {"torque", "clock"}
        See the module docstring.
    config : WamConfig, optional
        What the pucks are and report; or give its fields by name
        (``zeroed=True``, ``awake=True``, ``ipnm=...``, ...).
    ball_udp : str, optional
        ``HOST:PORT`` for ball positions (default 127.0.0.1:50555); only used
        when the scene has a ball.
    auto_activate : float, optional
        Seconds after a fall from Shift-activate to Shift-idle at which the
        emulated operator presses Shift+Activate (None: nobody does).
    activate_when_asked : bool
        The operator also presses Shift+Activate when a host waits for it (see
        the module docstring).
    """

    def __init__(self, bus: can.BusABC, physics: ArmPhysics, *, pacing: str = "torque",
                 config: WamConfig | None = None, ball_udp: str | None = None,
                 auto_activate: float | None = None, activate_when_asked: bool = False,
                 **settings: Any) -> None:
        if pacing not in PACINGS:
            raise ValueError(f"pacing must be 'torque' or 'clock', got {pacing!r}")
        if auto_activate is not None and not (math.isfinite(auto_activate) and auto_activate >= 0):
            raise ValueError(f"auto_activate must be >= 0 s or None, got {auto_activate!r}")
        if config is not None and settings:
            raise TypeError("give the emulated WAM as a WamConfig or by its fields, not both")
        self.bus = bus
        self.physics = physics
        self.pacing = pacing
        self.auto_activate = auto_activate
        self.activate_when_asked = bool(activate_when_asked)
        self._idle_reads: int | None = None   # mode_reads when the WAM was last seen active
        #: monotonic time the WAM fell from Shift-activate to Shift-idle (operator's cue)
        self._fell_idle_at: float | None = None
        #: the operator's look at the arm: (since when, the joint angles then)
        self._rest_reference: tuple[float, np.ndarray] | None = None
        #: while a GET P is answered before the simulation reached it: how far ahead [s]
        self._ahead = 0.0
        #: clock pacing: the torques changed since the physics last evaluated its acceleration
        self._accel_stale = False
        #: simulated time of the last ball position sent [s]
        self._ball_sent_at = -math.inf
        self.board = PuckBoard(config if config is not None else WamConfig(**settings), self._positions)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._scheduled: list[tuple[float, int, can.Message]] = []
        self._sequence = itertools.count()
        #: when each puck's last delayed reply goes out (a puck answers in order)
        self._reply_due: dict[int, float] = {}
        self._last_torque_time = -math.inf
        #: "clock" pacing: wall time (time.time(), the bus timestamps' clock) simulated up to
        self._t_sim = 0.0
        self._ball = BallPositionSender(ball_udp) if physics.ball_position() is not None else None
        self._burst = burst_writer(bus)
        self._garbage_rng = np.random.default_rng(0)
        self.error: BaseException | None = None
        #: the last :data:`HISTORY` events, each with its time (``Event.t``, monotonic)
        self.history: collections.deque[Event] = collections.deque(maxlen=HISTORY)
        self._report()

    # -- the pucks, as the tests and the CLI look at them --------------------------------
    @property
    def pucks(self) -> dict[int, VirtualMotorPuck]:
        return self.board.pucks

    @property
    def safety(self) -> VirtualSafetyPuck:
        return self.board.safety

    @property
    def stats(self) -> Any:
        return self.board.stats

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> VirtualWam:
        """Answer on the bus from a background thread. On a :class:`~.on_hub.HubBus`
        the thread is the hub's: the pucks answer in the thread that reads the frames."""
        if self._thread is None:
            self._stop.clear()
            self._t_sim = time.time()
            hub = getattr(self.bus, "hub", None)
            if hub is not None:
                hub.attach(_HubNode(self), self.bus.channel_info)
            target = self._run if hub is None else hub.serve_forever
            self._thread = threading.Thread(target=target, name="virtual-wam", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        hub = getattr(self.bus, "hub", None)
        if hub is not None:
            hub.close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._ball is not None:
            self._ball.close()
            self._ball = None

    def __enter__(self) -> VirtualWam:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.poll(self.bus.recv(timeout=self._next_timeout()))
        except Exception as err:   # noqa: BLE001 - reported through .error, the thread ends
            self.failed(err)

    def poll(self, msg: can.Message | None = None) -> float:
        """Handle ``msg`` (if any) and whatever is due (delayed replies, the clock's
        physics, the operator); seconds until something is due again."""
        with self._lock:
            if msg is not None:
                self.receive(msg)
            self._send_due()
            if self.pacing == "clock" and self._follow_clock(time.time()):
                self._publish_ball()
            self._operator()
        return self._next_timeout()

    def failed(self, err: BaseException) -> None:
        """The emulator stopped on ``err``: it answers no more (as a crashed puck board)."""
        self.error = err
        log.error("the emulator stopped: %r", err)

    def _next_timeout(self) -> float:
        now = time.monotonic()
        due = [now + 0.05]
        if self._scheduled:
            due.append(self._scheduled[0][0])
        if self.pacing == "clock":
            due.append(now + (self._t_sim + MAX_CHUNK + CLOCK_LAG - time.time()))
        if self._fell_idle_at is not None and self.auto_activate is not None:
            due.append(max(self._fell_idle_at + self.auto_activate, now + 0.02))   # he keeps looking
        return max(0.0, min(due) - now)

    def _operator(self) -> None:
        """The emulated operator re-activates a WAM that fell to Shift-idle (see class doc)."""
        if self.activate_when_asked:
            mode, reads = self.board.safety.mode, self.stats.mode_reads
            if mode is not p.SafetyMode.IDLE:
                self._idle_reads = None
            elif self._idle_reads is None:
                self._idle_reads = reads
            elif reads - self._idle_reads >= ASKED_READS:
                self._idle_reads = None
                self._fell_idle_at = None
                self.press(PendantButton.ACTIVATE, by="operator (the host asks for Shift+Activate)")
                return
        if self._fell_idle_at is None or self.auto_activate is None:
            return
        if self.board.safety.mode is not p.SafetyMode.IDLE:
            self._fell_idle_at = None
            return
        now = time.monotonic()
        if now >= self._fell_idle_at + self.auto_activate and self._arm_at_rest(now):
            since_fall = now - self._fell_idle_at
            self._fell_idle_at = None
            self.stats.auto_activations += 1
            self.press(PendantButton.ACTIVATE, by=f"operator ({since_fall:.1f} s after the fall, "
                                                  f"the arm at rest)")

    def _arm_at_rest(self, now: float) -> bool:
        """The operator's look at the arm: no joint has moved faster than
        :data:`OPERATOR_REST_SPEED` over the last :data:`OPERATOR_REST_TIME` (an idled
        WAM sinks onto its stops; he does not re-activate an arm that is still falling,
        and a host that starts while it falls meets it at speed)."""
        q = self.physics.joint_positions()
        if self._rest_reference is None or \
                np.max(np.abs(q - self._rest_reference[1])) > OPERATOR_REST_SPEED * OPERATOR_REST_TIME:
            self._rest_reference = (now, q.copy())
            return False
        return now - self._rest_reference[0] >= OPERATOR_REST_TIME

    def _report(self) -> None:
        """Log the board's events; the operator's cue is a fall from active to idle."""
        for event in self.board.take_events():
            self.history.append(event)
            if event.kind == "fell_idle":
                self._fell_idle_at = time.monotonic()
                self._rest_reference = None
            elif event.kind == "pendant" and self.board.safety.mode is p.SafetyMode.ESTOP:
                self._fell_idle_at = None
            if event.kind in ("pendant", "activated", "fell_idle", "torque_fault"):
                log.info("%s [safety mode %s]", event.text, self.board.safety.mode.name)
            else:
                log.info("%s", event.text)

    # -- the pendant and faults (thread-safe) --------------------------------------------
    def press(self, button: PendantButton | str, *, by: str = "pendant") -> p.SafetyMode:
        """Press a pendant button; returns the new safety MODE (see :meth:`PuckBoard.press`)."""
        with self._lock:
            mode = self.board.press(button, by=by)
            self._report()
            self._accel_stale = True
            return mode

    def silence(self, node: int, silent: bool = True) -> None:
        """Make puck ``node`` (1..7 or 10) stop answering, or answer again."""
        with self._lock:
            self.board.silence(node, silent)
        log.info("fault: puck %d %s", node, "silent" if silent else "answers again")

    def delay_replies(self, node: int, delay: float) -> None:
        """Send puck ``node``'s position replies ``delay`` seconds late (0: on time)."""
        with self._lock:
            self.board.delay_replies(node, delay)
        log.info("fault: puck %d position replies %g ms late", node, 1e3 * delay)

    def duplicate_replies(self, node: int, duplicate: bool = True) -> None:
        """Puck ``node`` sends every position reply twice."""
        with self._lock:
            self.board.duplicate_replies(node, duplicate)
        log.info("fault: puck %d %s", node, "sends every position reply twice" if duplicate
                 else "sends single replies again")

    def send_error_frame(self, error_class: int = p.CAN_ERR_PROT) -> None:
        """Put one SocketCAN error frame (class bits ``error_class``) on the bus."""
        self._send(faults.error_frame(error_class))
        log.info("fault: sent an error frame (class %#05x)", error_class)

    def bus_off(self) -> None:
        """Emulate the host controller going bus-off: the error frame a driver
        reports, then silence (nothing gets through any more)."""
        self._send(faults.error_frame(p.CAN_ERR_BUSOFF))
        with self._lock:
            for node in (*p.WAM_PUCK_IDS, p.SAFETY_PUCK_ID):
                self.board.silence(node)
        log.info("fault: bus off (error frame, then every puck silent)")

    def send_garbage(self, count: int, seed: int | None = None, *, error_frames: bool = False) -> int:
        """Send ``count`` random frames no real puck would (:func:`~.faults.garbage_frame`).
        Returns the number sent."""
        rng = self._garbage_rng if seed is None else np.random.default_rng(seed)
        sent = sum(self._send(faults.garbage_frame(rng, error_frames=error_frames)) for _ in range(count))
        self.stats.garbage_sent += sent
        return sent

    def send_spoof(self, puck: int, count: int = 1, seed: int | None = None) -> int:
        """Send ``count`` well-formed position replies with random counts on puck ``puck``'s ID
        (what a second node using that ID would send). Returns the number sent."""
        rng = self._garbage_rng if seed is None else np.random.default_rng(seed)
        return sum(self._send(faults.spoofed_reply(rng, puck)) for _ in range(count))

    # -- frame handling ------------------------------------------------------------------
    def receive(self, msg: can.Message) -> None:
        """One frame off the bus: in clock pacing the arm is first simulated up
        to the frame's timestamp, then the frame is handled (:meth:`handle`)."""
        with self._lock:
            if self.pacing != "clock":
                self.handle(msg)
                return
            t = self._event_time(msg)
            if self.board.is_position_request(msg) and 0.0 < t - self._t_sim < EXTRAPOLATION_LIMIT:
                # the replies first, from the state extrapolated to t (the host waits
                # for them); the simulation to t after, off the critical path
                if self._accel_stale:
                    self.physics.torques_changed(*self.board.joint_torques())
                    self._accel_stale = False
                self._ahead = t - self._t_sim
                try:
                    self.handle(msg)
                finally:
                    self._ahead = 0.0
                push = getattr(self.bus, "push", None)
                if push is not None:     # a bus that batches writes: the replies out now
                    push()
                # not simulated to t now: the torques that follow (~0.5 ms later) are, in
                # one go (a tick in two physics steps, not three: mj_step is most of the
                # pucks' CPU), or the clock is, if none follow
                advanced = False
            else:
                # a read changes nothing the arm feels, and its answer (other than P) does
                # not depend on where the arm is: no simulation before it
                advanced = not self.board.is_plain_read(msg) and self._advance_to(t)
                self.handle(msg)
            if advanced:
                self._publish_ball()

    def handle(self, msg: can.Message) -> None:
        """React to one frame from the host (or anyone). Never raises on bad input."""
        board = self.board
        version, frames, pairs = board.torque_version, board.stats.torque_frames, board.stats.torque_pairs
        self._send_all(board.handle(msg))
        self._report()
        if board.stats.torque_frames != frames:
            self._last_torque_time = self._t_sim    # clock pacing's watchdog (simulated wall time)
        if self.pacing == "clock":
            if board.stats.torque_pairs != pairs:
                # the tick's torques are complete: the acceleration the extrapolation of the
                # next GET P uses, now, off its critical path, once a tick (not per frame)
                self.physics.torques_changed(*board.joint_torques())
                self._accel_stale = False
            elif board.torque_version != version:
                self._accel_stale = True    # evaluated when a GET P needs it
        elif board.stats.torque_pairs != pairs:
            self._step()

    def _send_all(self, replies: list[Outgoing]) -> None:
        now = time.monotonic()
        immediate: list[can.Message] = []
        for reply in replies:
            node = (reply.message.arbitration_id & p.FROM_MASK) >> p.FROM_SHIFT
            due = self._reply_due.get(node, 0.0)
            if reply.delay > 0.0 or due > now:
                # in order: never before this puck's replies still waiting to go out
                due = max(now + reply.delay, due)
                self._reply_due[node] = due
                heapq.heappush(self._scheduled, (due, next(self._sequence), reply.message))
            else:
                immediate.append(reply.message)
        if len(immediate) > 1 and self._send_burst(immediate):
            return
        for msg in immediate:
            self._send(msg)

    def _send_burst(self, messages: list[can.Message]) -> bool:
        """The pucks' replies to one request in one write, where the bus is a socketcand
        stream (:mod:`wamctl.drivers.can.stream`: seven pucks answer a GET P within
        microseconds of each other on a real bus; seven TCP writes, each waking the
        other end, take hundreds). False: send one by one."""
        if self._burst is None:
            return False
        try:
            self._burst(messages)
        except (can.CanError, OSError):
            self.stats.send_failures += len(messages)
            return True
        self.stats.frames_sent += len(messages)
        return True

    # -- physics -------------------------------------------------------------------------
    def _positions(self) -> np.ndarray:
        """Joint angles now: at the request's instant while a GET P is answered ahead."""
        return self.physics.positions_ahead(self._ahead) if self._ahead else self.physics.joint_positions()

    def joint_torques(self) -> tuple[np.ndarray, np.ndarray]:
        """(joint torques [N m] the pucks apply now, the idle pucks' joint damping [N m s/rad])."""
        return self.board.joint_torques()

    def _step(self) -> None:
        """Torque pacing: one period under the pucks' torques."""
        self.board.new_instant()
        tau, damping = self.board.joint_torques()
        try:
            self.physics.step(tau, damping)
        except Exception as err:   # noqa: BLE001 - an unstable sim must not kill the pucks
            self.stats.physics_error = str(err)
        self.stats.steps += 1
        self._publish_ball()

    def _event_time(self, msg: can.Message) -> float:
        """A frame's bus time (time.time() clock), or now if its timestamp is unusable."""
        now = time.time()
        stamp = float(msg.timestamp or 0.0)
        if abs(stamp - now) <= TIMESTAMP_TRUST:
            return min(stamp, now)
        self.stats.unstamped += 1
        return now

    def _follow_clock(self, now: float) -> bool:
        """Clock pacing between frames: one piece (:data:`MAX_CHUNK`) towards ``now -
        CLOCK_LAG`` if the physics trails it by that much. False if nothing was simulated."""
        target = now - CLOCK_LAG
        if target - self._t_sim > MAX_CATCH_UP:   # the emulator itself was stopped: drop the excess
            self.stats.dropped_s += target - MAX_CATCH_UP - self._t_sim
            self._t_sim = target - MAX_CATCH_UP
        if target - self._t_sim < MAX_CHUNK:
            return False
        return self._advance_to(self._t_sim + MAX_CHUNK)

    def _advance_to(self, t: float) -> bool:
        """Clock pacing: simulate from the last event to wall time ``t`` under the
        torques held since (zero from :data:`HOLD_TIMEOUT` after the last torque
        frame). False if there was nothing to simulate."""
        gap = t - self._t_sim
        if gap < MIN_ADVANCE:
            if gap < -MIN_ADVANCE:
                self.stats.late_events += 1
            return False
        if gap > MAX_CATCH_UP:          # the emulator itself was stopped: drop the excess
            self.stats.dropped_s += gap - MAX_CATCH_UP
            self._t_sim = t - MAX_CATCH_UP
        self.board.new_instant()
        tau, damping = self.board.joint_torques()
        expiry = self._last_torque_time + HOLD_TIMEOUT
        try:
            if expiry < t and np.any(tau):
                if expiry > self._t_sim:
                    self.physics.advance(tau, damping, expiry - self._t_sim)
                    self._t_sim = expiry
                tau = np.zeros(N_JOINTS)
            self.physics.advance(tau, damping, t - self._t_sim)
        except Exception as err:   # noqa: BLE001 - an unstable sim must not kill the pucks
            self.stats.physics_error = str(err)
        self._t_sim = t
        self._accel_stale = False   # the physics' last step evaluated it under these torques
        self.stats.steps += 1
        return True

    def _publish_ball(self) -> None:
        """The ball's position on the UDP stream, once per simulated period (events split
        periods into pieces; a tracker samples at 100-240 Hz, and each datagram costs a
        system call in the pucks' thread)."""
        if self._ball is None:
            return
        now = self.physics.sim_time()
        if now - self._ball_sent_at < self.physics.period - 1e-9 and now >= self._ball_sent_at:
            return
        position = self.physics.ball_position()
        if position is not None:
            self._ball.send(now, position)
            self._ball_sent_at = now

    # -- sending --------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, timeout=0.01)
        except (can.CanError, OSError):
            self.stats.send_failures += 1
            return False
        self.stats.frames_sent += 1
        return True

    def _send_due(self) -> None:
        now = time.monotonic()
        while self._scheduled and self._scheduled[0][0] <= now:
            _, _, msg = heapq.heappop(self._scheduled)
            self._send(msg)

    # -- inspection ------------------------------------------------------------------------
    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        """The recent events (of ``kind``), oldest first: ``{"t", "kind", "text"}``
        (``t``: ``time.monotonic()`` when the pucks did it [s])."""
        with self._lock:
            return [{"t": e.t, "kind": e.kind, "text": e.text} for e in self.history
                    if kind is None or e.kind == kind]

    def snapshot(self) -> dict[str, Any]:
        """The emulator's state for displays and tests."""
        with self._lock:
            return {**self.board.snapshot(), "q": self.physics.joint_positions().tolist(),
                    "t": self.physics.sim_time()}
