"""The Barrett WAM on a CAN bus: :class:`CanBackend` (registry name ``"can"``).

Works over any python-can bus: ``socketcan`` on the real arm (``can0``) or on
``vcan0`` against ``wamctl emulate``, ``socketcand`` through ``wamctl hub``,
``virtual`` in-process for tests. Buses are opened through the guard
(:mod:`~wamctl.drivers.can.host.bus`); start-up is :mod:`~wamctl.drivers.can.host.startup`.

``activate()`` checks the pucks are still READY, waits for the pendant's
Shift+Activate (the operator is told; ``activate_timeout``), lets replies in
flight arrive, sends zero torques and MODE = TORQUE to group 4 (as
libbarrett's wrist programs do; the safety module itself keeps the motors off
unless it is active). ``deactivate()`` sends zero torques and MODE = IDLE to
group 4; ``close()`` does the same and shuts the bus down (unless it was
passed in).

After a fault the safety puck is *demoted* to Shift-idle as well (``idle()``,
which the control loop calls on every fault, and every backend fault below):
software can only demote the safety state, never promote it, so the arm
cannot be driven again until the operator has looked at it and pressed
Shift+Activate. The safety firmware ignores a request to go from E-stop to
Idle (libbarrett ``safety_module.h``), so after an E-stop nothing is asked of
it, nor of the pucks (they are unpowered, and come back in RESET): the
operator releases the E-stop and presses Shift+Idle, and the backend is
closed and opened again (the pucks are woken). A clean ``deactivate()`` at the
end of a run leaves the safety state alone.

One control tick (``read`` then ``write``)::

    read:  drain frames that arrived between ticks (late replies, the safety
           puck's MODE answer, error frames, duplicates)
           GET P -> group 4 (1 frame)  [+ GET MODE -> safety puck every k ticks]
           collect the 7 position replies (group 3), any order, until
           reply_timeout after the request; take what has already arrived
           behind them
           q = M2JP diag(2 pi / CTS) counts;  dq = low-pass(finite difference)
    write: units = IPNM J2MT tau  (every |units_i| inside the deliverable set)
           two packed-torque frames -> groups 1 (J1..J4) and 2 (J5..J7)

Replies are matched to the requests each puck owes, sampled at their own
request's instant, and velocities differenced over the true time between
requests (:mod:`~wamctl.drivers.can.host.sampling`). A reply that answers no
request, or moves further than the motor can turn, is never used: it is a
fault. Before a tick's q is returned every frame that has arrived is
accounted for; a duplicate that arrives after its twin was used is seen at the
next tick's drain, and the twin then moved q by no more than the motor could
have turned in that tick (the plausibility bound: 0.005 rad of J1, 0.07 rad of
J7 at 500 Hz).

A torque command outside the set the pucks deliver (IPNM, the packed
+-8191, MT, TL2 and the differentials,
:mod:`~wamctl.drivers.can.host.limits`) is a **fault, not a clamp**: clamping
one motor of a differential turns the torque vector of both its joints
(J2/J3, J5/J6), so the arm would not do what the controller computed, and
the controller would not know. The software limits
(``wamctl.robot.TORQUE_LIMIT``, checked at start-up to lie inside the set)
stop every command of a correct controller before it gets here; reaching it
means limits configured wider than the pucks.

Faults (never raised from ``read``/``write``: :attr:`fault` is set, torques are
zeroed, the pucks are put to IDLE and the safety puck demoted to Shift-idle at
once, the call returns ERROR):

=======================  ===============================================  ==========
kind                     cause                                            detected
=======================  ===============================================  ==========
``puck_silent``          a puck missed ``max_missed`` replies in a row    N ticks
``late_reply``           ... and its replies arrived, but after the       N ticks
                         deadline
``duplicate_reply``      a position reply that answers no request         <= 1 tick
``spoofed_reply``        a position reply no motor could have produced    at once
``torque_beyond_pucks``  a command outside the deliverable set            at once
``estop``                safety puck MODE = E-stop (the pucks fall        2 ticks
                         silent: a miss triggers an immediate MODE query)
``idle``                 safety puck MODE = Shift-idle while active       <= k + 1
``bus_off``              an error frame with CAN_ERR_BUSOFF, or the link  1 tick
                         down
``error_frame``          any other (non-informational) error frame        1 tick
``bus_error``            the bus refused a send or a receive              1 tick
``bad_command``          a non-finite or misshapen torque command         at once
=======================  ===============================================  ==========

(N = ``max_missed``, default 2; k = ``safety_poll_ticks``, default 1.)
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from wamctl.backend import Backend, BackendFault, JointState, Lifecycle, Status
from wamctl.errors import BackendError, CommunicationError
from wamctl.robot import N_JOINTS

from .. import protocol as p
from ..ball_udp import BallPositionSource
from .bus import open_bus
from .cycle import PositionCycle
from .limits import ROUNDING
from .link import CanStatistics, FaultLatch, PuckLink
from .options import CanOptions
from .startup import PuckInfo, StartUp, WamSetup, stderr_notice

#: How often activate() re-reads the safety MODE while waiting for the operator [s].
#: Shift+Activate puts the pucks in TORQUE mode at once, and with no torques yet an arm
#: falls from the moment it is pressed until the host notices and holds it: at 50 ms the
#: first tick met J2 at ~1 rad/s (traced over CAN: J2 -441 N m, J4 -122 N m at tick 0);
#: at 5 ms the fall is ~0.3 mrad (one MODE query of 2 frames per poll).
ACTIVATE_POLL = 0.005


class CanBackend(Backend):
    """A Barrett WAM (7 joint pucks + safety puck) on a python-can bus.

    Parameters
    ----------
    options : CanOptions, optional
        All options at once (:mod:`~wamctl.drivers.can.host.options`).
    bus : can.BusABC, optional
        Use this bus instead of opening one (tests, benchmarks); it is not shut
        down by :meth:`close`.
    notify : callable, optional
        Receives sentences for the operator (default: stderr).
    confirm : callable, optional
        Asks the operator a yes/no question (default: the terminal, if any).
    **settings
        Or the options by their flat names (``interface``, ``channel``,
        ``bitrate``, ``ball_udp``, ``period``, ``reply_timeout``, ``max_missed``,
        ``zeroing``, ...), as :func:`wamctl.backend.create_backend` passes them.

    Notes
    -----
    ``lockstep`` is False: the arm (or the emulator) runs on its own clock and
    ``JointState.t`` is ``time.monotonic()`` at the position request.
    """

    name = "can"

    def __init__(self, options: CanOptions | None = None, *, bus: can.BusABC | None = None,
                 notify: Callable[[str], None] | None = None,
                 confirm: Callable[[str], bool] | None = None, **settings: Any) -> None:
        if options is not None and settings:
            raise TypeError("give the CAN backend's options either as CanOptions or by name, not both")
        self.options = options if options is not None else CanOptions.from_settings(**settings)
        super().__init__(self.options.cycle.period)
        self.lockstep = False
        self._given_bus = bus
        self._notify, self._confirm = notify or stderr_notice, confirm
        self._latch = FaultLatch()
        self._link: PuckLink | None = None
        self._setup: WamSetup | None = None
        self._cycle: PositionCycle | None = None
        self._stats = CanStatistics()
        self.safety_mode: p.SafetyMode | None = None
        #: the safety puck was asked to demote since the last activation
        self._demoted = False
        self._ball: BallPositionSource | None = None
        self._state = JointState()
        # write(): preallocated
        self._units = np.zeros(N_JOINTS)
        self._magnitude = np.zeros(N_JOINTS)
        self._inside = np.zeros(N_JOINTS, dtype=bool)
        self._slots = [0, 0, 0, 0]

    # ------------------------------------------------------------ what it knows
    @property
    def reply_timeout(self) -> float:
        """The reply deadline in force [s] (resolved from the period if not given)."""
        return float(self.options.cycle.reply_timeout or 0.0)

    @property
    def max_missed(self) -> int:
        """Consecutive missed replies that make a fault (resolved from the environment if not given)."""
        return int(self.options.cycle.max_missed or 0)

    @property
    def stats(self) -> CanStatistics:
        return self._link.stats if self._link is not None else self._stats

    @property
    def pucks(self) -> dict[int, PuckInfo]:
        return self._setup.pucks if self._setup is not None else {}

    @property
    def zeroed_at_start(self) -> bool | None:
        return self._setup.zeroed_at_start if self._setup is not None else None

    @property
    def joint_encoder_counts(self) -> np.ndarray:
        """Raw joint-encoder counts of the last cycle, shape (7,) (0 for pucks without
        one, ROLE bit 0x4000; libbarrett's ``joint_encoder_counts`` give counts/rev)."""
        if self._cycle is None:
            return np.zeros(N_JOINTS, dtype=np.int64)
        return self._cycle.tracker.joint_counts.copy()

    def _require(self) -> tuple[PuckLink, WamSetup, PositionCycle]:
        if self._link is None or self._setup is None or self._cycle is None:
            raise CommunicationError("can: the backend is not open")
        return self._link, self._setup, self._cycle

    # --------------------------------------------------------------- lifecycle
    def _open(self) -> None:
        self.fault = None
        self._latch = FaultLatch()
        self._setup = self._cycle = None
        self._demoted = False
        bus = self._given_bus if self._given_bus is not None else open_bus(self.options.bus)
        self._link = PuckLink(bus, period=self.period, latch=self._latch, on_position=None,
                              error_frames_tolerated=self.options.cycle.error_frames_tolerated)
        self._link.on_safety_mode = self._on_safety_mode
        try:
            setup = StartUp(self._link, self.options.startup, notify=self._notify,
                            confirm=self._confirm).run()
            self._setup = setup
            self.safety_mode = setup.safety_mode
            self._link.safety_mode_prop = setup.safety_mode_prop
            self._cycle = PositionCycle(self._link, setup, self.options.cycle, self._trip)
            self._first_cycle()
        except BaseException:
            self._shutdown_bus()
            raise

    def _first_cycle(self) -> None:
        link, _, cycle = self._require()
        cycle.resync()
        complete = cycle.run(self.options.startup.query_timeout)
        link.drain()
        if self._fail_if_tripped() or not complete:
            missing = [j + 1 for j in range(N_JOINTS) if not cycle.fresh[j]]
            raise CommunicationError(self.fault.message if self.fault else
                                     f"can: no position reply from puck(s) {missing} to GET P")
        cycle.sampler.restart()
        cycle.sample(self._state)
        cycle.account(True)

    def _activate(self) -> None:
        link, setup, cycle = self._require()
        self._latch.armed = True
        self._latch.pending = None
        link.drain()
        status = self._query(p.WAM_PUCK_IDS, "STAT")
        asleep = [n for n in p.WAM_PUCK_IDS if status[n] != p.PuckStatus.READY]
        if asleep:
            raise BackendError(f"can: puck(s) {', '.join(map(str, asleep))} are not ready (STAT = "
                               f"{', '.join(str(status[n]) for n in asleep)}; after an E-stop the "
                               f"pucks reset): close and open the backend again")
        mode = self._read_safety_mode()
        if mode is p.SafetyMode.ESTOP:
            raise BackendError("can: the E-stop is engaged; release it and press Shift+Idle, "
                               "then close and open the backend again (the pucks must be woken)")
        if mode is not p.SafetyMode.ACTIVE:
            self._notify("press Shift+Activate on the pendant to activate the WAM")
            deadline = time.monotonic() + self.options.startup.activate_timeout
            while mode is not p.SafetyMode.ACTIVE:
                if time.monotonic() > deadline:
                    raise BackendError(f"can: the WAM was not activated within "
                                       f"{self.options.startup.activate_timeout:.0f} s (press "
                                       f"Shift+Activate)")
                if mode is p.SafetyMode.ESTOP:
                    raise BackendError("can: E-stop pressed while waiting for Shift+Activate")
                time.sleep(ACTIVATE_POLL)
                mode = self._read_safety_mode()
        link.error_frames_seen = 0
        self._demoted = False
        cycle.resync()
        # zero torques first, then torque mode (libbarrett's wrist programs set it per group)
        for frame in setup.torque_frames:
            link.send(frame.can_id, p.pack_torques([0, 0, 0, 0], setup.t_prop))
        link.set_group(p.Group.WAM, setup.mode_prop, p.MotorMode.TORQUE)
        self._latch.raise_if_tripped()
        # where the arm is now, from every puck (the start-up's generous deadline) and with
        # the velocity filter restarted: an idled WAM sinks, and a first loop tick whose
        # replies came late would otherwise start from the counts before the fall (traced
        # over CAN: J2 -540 N m, or J2 beyond its limit, at tick 0 of the next attempt)
        self._first_cycle()

    def _query(self, nodes: Any, name: str) -> dict[int, int]:
        link, setup, _ = self._require()
        return link.query(nodes, lambda node: setup.pucks[node].prop(name), name,
                          self.options.startup.query_timeout)

    def _read_safety_mode(self) -> p.SafetyMode:
        # an out-of-range MODE is dropped as malformed by the receive path
        self.safety_mode = p.SafetyMode(self._query([p.SAFETY_PUCK_ID], "MODE")[p.SAFETY_PUCK_ID])
        return self.safety_mode

    def _deactivate(self) -> None:
        self._stop_torques()

    def _close(self) -> None:
        try:
            self._stop_torques()
        finally:
            self._shutdown_bus()
            if self._ball is not None:
                self._ball.close()
                self._ball = None

    def _shutdown_bus(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            self._stats = link.stats
            if link.bus is not self._given_bus:
                link.bus.shutdown()

    # ----------------------------------------------------------------- faults
    def _fail_if_tripped(self) -> bool:
        """Turn a latched fault into :attr:`fault`, stopping torques at once."""
        fault = self._latch.take()
        if fault is None:
            return self.fault is not None
        self.fault = fault
        self._latch.armed = False
        self._stop_torques()
        self._demote_safety()
        return True

    def _trip(self, kind: str, message: str, joint: int | None = None) -> None:
        self._latch.trip(kind, message, joint)

    def _stop_torques(self) -> None:
        """Zero torques, then MODE = IDLE to group 4 (best effort; never raises). Not in an
        E-stop: the pucks are unpowered, and come back in RESET."""
        link, setup = self._link, self._setup
        if link is None or setup is None or self.safety_mode is p.SafetyMode.ESTOP:
            return
        for frame in setup.torque_frames:
            link.send_quietly(frame.can_id, p.pack_torques([0, 0, 0, 0], setup.t_prop))
        link.send_quietly(p.encode_id(p.HOST_ID, p.Group.WAM, to_group=True),
                          p.encode_set(setup.mode_prop, p.MotorMode.IDLE))

    def _demote_safety(self) -> None:
        """SET MODE = Shift-idle on the safety puck, if it was last seen active (best effort).

        Only the operator's Shift+Activate brings the arm back: the firmware
        ignores software promotions, and a demotion from E-stop (nothing is sent
        then) would be a request it ignores; from Idle there is nothing to ask,
        and it is asked once per activation.
        """
        link, setup = self._link, self._setup
        if link is None or setup is None or self._demoted \
                or self.safety_mode in (p.SafetyMode.ESTOP, p.SafetyMode.IDLE):
            return
        link.send_quietly(p.encode_id(p.HOST_ID, p.SAFETY_PUCK_ID),
                          p.encode_set(setup.safety_mode_prop, p.SafetyMode.IDLE))
        self._demoted = True   # once per activation: the next MODE read says where it is

    def idle(self) -> None:
        """Safe stop after a fault: zero torques, pucks IDLE, safety puck to Shift-idle.

        The loop calls this on every fault; the next :meth:`activate` then
        waits for the operator's Shift+Activate.
        """
        was_active = self._lifecycle is Lifecycle.ACTIVE
        self.deactivate()              # zero torques, pucks IDLE
        if was_active:
            self._demote_safety()

    def _on_safety_mode(self, mode: p.SafetyMode) -> None:
        self.safety_mode = mode
        if mode is p.SafetyMode.ESTOP:   # a fault in any state: the pucks are unpowered
            self._trip("estop", "can: E-STOP pressed (safety puck MODE = E-stop); motor power is "
                                "off and the pucks are silent. Release the E-stop, press Shift+Idle, "
                                "then reopen the backend (the pucks must be woken again)")
        elif mode is p.SafetyMode.IDLE and self._lifecycle is Lifecycle.ACTIVE:
            self._trip("idle", "can: the safety puck went to Shift-idle (pendant Idle, or a "
                               "velocity/torque fault: see the pendant); torques stopped. Press "
                               "Shift+Activate and activate again")

    def _where(self) -> str:
        if self._link is not None:
            return self._link.where()
        bus = self.options.bus
        return f"{bus.interface}/{bus.channel}"

    # ----------------------------------------------------------------- the tick
    def read(self) -> JointState:
        """Measure (t = monotonic time of the request [s], q [rad], dq [rad/s]).

        Never raises. On a fault the torques are stopped, :attr:`fault` says
        why and the last good state is returned.
        """
        if self.fault is not None:
            return self._state
        link, cycle = self._link, self._cycle
        if link is None or cycle is None or self._lifecycle is Lifecycle.CLOSED:
            self.fault = BackendFault("closed", "can: read() on a closed backend; call open() first")
            return self._state
        link.drain()
        if self._fail_if_tripped():
            return self._state
        complete = cycle.run(self.reply_timeout)
        link.drain()          # what already arrived behind the replies: duplicates, MODE
        cycle.account(complete)
        if self._fail_if_tripped():
            return self._state
        cycle.sample(self._state)
        return self._state

    def write(self, tau: np.ndarray) -> Status:
        """Send joint torques [N m], shape (7,), as two packed frames. Never raises.

        Outside ``ACTIVE`` zero torques are sent. A non-finite or misshapen
        command is refused (fault ``"bad_command"``), one the pucks cannot
        deliver too (``"torque_beyond_pucks"``, see the module docstring); the
        torques are then stopped.
        """
        if self.fault is not None:
            return Status.ERROR
        link, setup = self._link, self._setup
        if link is None or setup is None or self._lifecycle is Lifecycle.CLOSED:
            self.fault = BackendFault("closed", "can: write() on a closed backend; call open() first")
            return Status.ERROR
        units = self._units
        if self._lifecycle is Lifecycle.ACTIVE:
            try:
                command = np.asarray(tau, dtype=float).reshape(N_JOINTS)
            except (TypeError, ValueError):
                self._trip("bad_command", f"can: torque command must have shape ({N_JOINTS},), "
                                          f"got {np.shape(tau)}")
                self._fail_if_tripped()
                return Status.ERROR
            if not np.all(np.isfinite(command)):
                joint = int(np.flatnonzero(~np.isfinite(command))[0])
                self._trip("bad_command", f"can: non-finite torque for J{joint + 1}: "
                                          f"{command[joint]!r}", joint)
                self._fail_if_tripped()
                return Status.ERROR
            deliverable = setup.deliverable
            deliverable.units(command, out=units)
            np.abs(units, out=self._magnitude)
            np.less_equal(self._magnitude, deliverable.bound + ROUNDING, out=self._inside)
            if not self._inside.all():
                self._refuse_torque(command, units, setup)
                return Status.ERROR
            np.floor(units, out=units)
        else:
            units.fill(0.0)
        slots = self._slots
        frames = []
        for frame in setup.torque_frames:
            slots[:] = (0, 0, 0, 0)
            for j, s in zip(frame.joints, frame.slots):
                slots[s] = int(units[j])
            frames.append(can.Message(arbitration_id=frame.can_id, data=p.pack_torques(slots, setup.t_prop),
                                      is_extended_id=False))
        link.send_messages(frames)     # both in one write where the bus is a stream
        if self._fail_if_tripped():
            return Status.ERROR
        return Status.OK

    def _refuse_torque(self, command: np.ndarray, units: np.ndarray, setup: WamSetup) -> None:
        cycle = self._cycle
        motor, message = setup.deliverable.refusal(command, units, cycle.motor_name if cycle else str)
        self._trip("torque_beyond_pucks", message, motor)
        self._fail_if_tripped()

    # ------------------------------------------------------- when the loop process dies
    @classmethod
    def failsafe(cls, **options: Any) -> Any:
        """A bus handle of the calling (supervising) process that idles every puck and
        demotes the safety puck (:class:`~wamctl.drivers.can.host.failsafe.CanFailSafe`),
        opened now from the same options the backend's process got."""
        from .failsafe import CanFailSafe

        return CanFailSafe(options)

    # ------------------------------------------------------------ capabilities
    def ball_position(self) -> np.ndarray | None:
        """Latest ball position [m] from the UDP stream (see :mod:`wamctl.drivers.can.ball_udp`),
        or None when none arrived in the last 0.1 s. Opens the listener on first use."""
        if self._ball is None:
            self._ball = BallPositionSource(self.options.ball_udp)
        return self._ball.latest()

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        setup = self._setup
        bus = self.options.bus
        info.update({
            "bus": self._link.where() if self._link is not None else None,
            "interface": bus.interface, "channel": bus.channel, "bitrate": bus.bitrate,
            "reply_timeout_s": self.reply_timeout,
            "safety_mode": self.safety_mode.name if self.safety_mode is not None else None,
            "zeroed_at_start": self.zeroed_at_start,
            "product": "wam7w (7-DOF, wrist)" if setup is not None else None,
            "pucks": {node: {"firmware": puck.version, "role": f"{puck.role:#06x}", "cts": puck.cts,
                             "ipnm": puck.ipnm, "pidx": puck.pidx, "mt": puck.mt,
                             "groups": list(puck.groups)}
                      for node, puck in sorted(self.pucks.items())},
            "deliverable_torque_nm": None if setup is None else [
                round(float(v), 2) for v in setup.deliverable.joint_reach(
                    np.array(self.options.startup.torque_limit))],
            "fault": None if self.fault is None else {"kind": self.fault.kind,
                                                      "message": self.fault.message},
            "statistics": self.stats.as_dict(),
        })
        return info

