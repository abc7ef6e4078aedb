"""The pucks of a virtual WAM as state machines: a frame in, frames out. No bus, no thread, no clock.

:class:`PuckBoard` holds seven motor pucks and the safety puck and speaks the
puck side of :mod:`wamctl.drivers.can.protocol` (the same pure functions the
host uses):

* motor pucks (firmware ``motor_firmware``, default 200) and the safety puck
  (``safety_firmware``, default 150) with their property tables by version:
  STAT (RESET -> READY wake-up; a puck in RESET answers only the monitor
  properties), VERS, ROLE, CTS, IPNM, PIDX, MT, POLES (puck 7: 6 = the wrist),
  GRPA/B/C, MODE, writes of P (zeroing), the safety puck's
  MODE/ZERO/VL1/VL2/TL1/TL2/IFAULT/PEN;
* the cycle: a GET P to group 4 makes every ready puck answer on group 3 with
  its 22-bit count (6 bytes with joint encoders); packed torques to groups 1
  and 2 are picked by each puck's PIDX and clamped to its MT;
* the safety puck's state machine (libbarrett ``safety_module.h``, WIKI
  ``WAM/SafetyFeaturesPrecautions``): E-stop cuts motor power (the pucks fall
  silent and come back in RESET); only the pendant leaves it (Shift+Idle);
  Shift+Activate works only from Idle; the host may *demote* the mode, and a
  request to promote it (E-stop -> Idle, Idle -> Active) is ignored - and
  counted, so a test can see a host ask for what the firmware ignores; a puck
  torque above TL2 while active drops the arm to Shift-idle. Puck MODE follows
  the safety state: the safety module keeps the motors off unless it is active.

What happens is also said: :meth:`PuckBoard.take_events` returns one sentence
per pendant press, activation, fall to idle, ignored request, wake-up,
position definition and torque fault, for the emulator's log.
"""
from __future__ import annotations

import enum
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import can
import numpy as np

from .. import product
from .. import protocol as p

#: Defaults of the emulated pucks. IPNM of pucks 1-6 as in Barrett's
#: troubleshooting log; puck 7's is unpublished (4961 assumed, as pucks 5, 6).
DEFAULT_CTS = 4096
DEFAULT_IPNM = (2700, 2562, 2562, 2700, 4961, 4961, 4961)
#: MT a puck reports (its torque clamp): what a puck reports at power-up is
#: unpublished; 8191 makes the clamp the packed range (btclient sets per-puck
#: cable limits 4860, 4860, 4860, 4320, 3900, 3900, 1370: pass them as ``mt``).
DEFAULT_MT = p.MAX_PUCK_TORQUE
DEFAULT_MOTOR_FIRMWARE = 200
DEFAULT_SAFETY_FIRMWARE = 150
#: Joint-encoder counts per joint revolution (libbarrett ``wam7w.conf``), J1..J4.
JOINT_ENCODER_COUNTS = (1578399, 655360, 655360, 327680, 0, 0, 0)
#: Safety puck defaults at power-up (Barrett WIKI).
SAFETY_DEFAULTS = {"VL1": 2048, "VL2": 4096, "TL1": 4731, "TL2": 5204, "ZERO": 0, "IFAULT": 0,
                   "PEN": 0, "SAFE": 0, "VOLTL1": 0, "VOLTL2": 0, "VOLTH1": 0, "VOLTH2": 0,
                   "PWR": 0, "MAXPWR": 0, "VNOM": 0}
#: Properties answered with 32-bit (6-byte) replies: those that take two IDs.
LONG_PROPERTIES = frozenset({"P", "CTS", "MECH", "DP", "E", "OT", "CT", "M", "JP", "JOFST", "PEN",
                             "SN"})
#: POLES of the motor pucks other than 7 (any value: only puck 7's identifies the product).
MOTOR_POLES = 12


class PendantButton(enum.Enum):
    ESTOP = "estop"
    IDLE = "idle"
    ACTIVATE = "activate"


@dataclass(frozen=True)
class WamConfig:
    """What the emulated WAM is and reports.

    Attributes
    ----------
    motor_firmware, safety_firmware : int
        Firmware versions reported (VERS); select the property tables. A
        version without a known table answers only the common properties.
    joint_encoders : bool
        Pucks 1-4 report a joint encoder (ROLE bit 0x4000, 6-byte replies).
    ipnm, cts, mt : tuple of 7 int
        Per-puck IPNM, CTS and MT.
    poles : int
        Puck 7's POLES: 6 the wrist (the default), 8 the gimbals.
    zeroed : bool
        Start with the safety puck's ZERO flag set and the counters true (as if
        the host had defined the position); default: a fresh power-up.
    awake : bool
        Start with the pucks READY instead of in RESET.
    safety_mode : SafetyMode
        The pendant's state at start (default Shift-idle).
    """

    motor_firmware: int = DEFAULT_MOTOR_FIRMWARE
    safety_firmware: int = DEFAULT_SAFETY_FIRMWARE
    joint_encoders: bool = False
    ipnm: tuple[int, ...] = DEFAULT_IPNM
    cts: tuple[int, ...] = (DEFAULT_CTS,) * 7
    mt: tuple[int, ...] = (DEFAULT_MT,) * 7
    poles: int = product.WRIST_POLES
    zeroed: bool = False
    awake: bool = False
    safety_mode: p.SafetyMode = p.SafetyMode.IDLE

    def __post_init__(self) -> None:
        for name in ("ipnm", "cts", "mt"):
            values = tuple(int(v) for v in getattr(self, name))
            if len(values) != len(p.WAM_PUCK_IDS):
                raise ValueError(f"{name} needs {len(p.WAM_PUCK_IDS)} values, got {len(values)}")
            object.__setattr__(self, name, values)
        object.__setattr__(self, "safety_mode", p.SafetyMode(self.safety_mode))


@functools.lru_cache(maxsize=64)
def _property_names(role: int, firmware: int, status: int) -> dict[int, str]:
    """Property ID -> name for a puck in this state (what it answers to)."""
    try:
        table = p.property_table(role, firmware, status)
    except p.UnsupportedFirmwareError:   # an old puck: the common IDs are all we know
        table = dict(p.COMMON_PROPERTIES)
    return {pid: name for name, pid in table.items()}


@dataclass
class VirtualMotorPuck:
    """Puck-side state of one motor puck."""

    node: int
    firmware: int = DEFAULT_MOTOR_FIRMWARE
    role: int = p.PuckType.TATER
    cts: int = DEFAULT_CTS
    ipnm: int = 2700
    pidx: int = 1
    mt: int = DEFAULT_MT
    poles: int = MOTOR_POLES
    groups: tuple[int, int, int] = (0, 1, 4)
    status: p.PuckStatus = p.PuckStatus.RESET
    mode: p.MotorMode = p.MotorMode.IDLE
    #: Counts added to the true motor angle (set by P writes).
    offset: int = 0
    torque: int = 0
    powered: bool = True
    #: fault injection: no answers; answers ``reply_delay`` s late; every position reply twice
    silent: bool = False
    reply_delay: float = 0.0
    duplicate: bool = False
    extra: dict[str, int] = field(default_factory=dict)

    def value(self, name: str, true_counts: int) -> int:
        fixed = {"VERS": self.firmware, "ROLE": self.role, "SN": 1000 + self.node, "ID": self.node,
                 "STAT": int(self.status), "ERROR": 0, "MODE": int(self.mode), "CTS": self.cts,
                 "IPNM": self.ipnm, "PIDX": self.pidx, "MT": self.mt, "GRPA": self.groups[0],
                 "GRPB": self.groups[1], "GRPC": self.groups[2], "T": self.torque,
                 "P": true_counts + self.offset, "JIDX": self.node, "POLES": self.poles}
        if name in fixed:
            return fixed[name]
        return self.extra.get(name, 0)

    @property
    def answers(self) -> bool:
        return self.powered and not self.silent


@dataclass
class VirtualSafetyPuck:
    node: int = p.SAFETY_PUCK_ID
    firmware: int = DEFAULT_SAFETY_FIRMWARE
    role: int = p.PuckType.SAFETY
    status: p.PuckStatus = p.PuckStatus.READY
    mode: p.SafetyMode = p.SafetyMode.IDLE
    props: dict[str, int] = field(default_factory=lambda: dict(SAFETY_DEFAULTS))
    silent: bool = False

    def value(self, name: str) -> int:
        fixed = {"VERS": self.firmware, "ROLE": self.role, "SN": 1010, "ID": self.node,
                 "STAT": int(self.status), "ERROR": 0, "MODE": int(self.mode)}
        return fixed.get(name, self.props.get(name, 0))


@dataclass
class EmulatorStatistics:
    frames_received: int = 0
    position_requests: int = 0
    torque_frames: int = 0
    torque_pairs: int = 0
    property_gets: int = 0
    #: the host's reads of the safety puck's MODE (it polls it while it waits for Shift+Activate)
    mode_reads: int = 0
    property_sets: int = 0
    ignored: int = 0
    malformed: int = 0
    #: requests the safety firmware ignores (a software promotion of its MODE)
    ignored_requests: int = 0
    frames_sent: int = 0
    send_failures: int = 0
    garbage_sent: int = 0
    steps: int = 0
    auto_activations: int = 0
    #: "clock" pacing: frames handled after the simulation had passed their timestamp
    late_events: int = 0
    #: "clock" pacing: frames without a usable timestamp (simulated at arrival)
    unstamped: int = 0
    #: "clock" pacing: simulated time dropped after the emulator stalled [s]
    dropped_s: float = 0.0
    physics_error: str | None = None


class Outgoing(NamedTuple):
    """A frame a puck sends, ``delay`` seconds after the frame that caused it."""

    message: can.Message
    delay: float = 0.0


class Event(NamedTuple):
    """Something worth a line in the emulator's log."""

    kind: str          # "pendant", "fell_idle", "ignored", "wake", "zeroed", "torque_fault", "activated",
    #                    "pucks_idle" (a host's SET MODE = IDLE took the last puck out of TORQUE)
    text: str
    #: when the pucks did it (``time.monotonic()`` [s], the clock of every process on the machine)
    t: float = 0.0


class PuckBoard:
    """Seven motor pucks and a safety puck (see the module docstring).

    Parameters
    ----------
    config : WamConfig
    positions : callable () -> ndarray, shape (7,)
        The arm's joint angles now [rad] (what every puck's encoder reads).
    """

    def __init__(self, config: WamConfig, positions: Callable[[], np.ndarray]) -> None:
        self.config = config
        self.positions = positions
        self.transmission = p.WAM7_TRANSMISSION
        self.stats = EmulatorStatistics()
        self._events: list[Event] = []
        self._woken: list[int] = []        # woken since the last wake event
        self._counts_now: np.ndarray | None = None
        try:   # the ID of P shared by all motor pucks (None: firmware without a table)
            self.position_prop: int | None = p.motor_properties(config.motor_firmware)["P"]
        except p.UnsupportedFirmwareError:
            self.position_prop = None
        status = p.PuckStatus.READY if config.awake else p.PuckStatus.RESET
        self.pucks: dict[int, VirtualMotorPuck] = {}
        for j, node in enumerate(p.WAM_PUCK_IDS):
            lower = node <= 4
            role = int(p.PuckType.TATER) | (p.ROLE_JOINT_ENCODER if config.joint_encoders and lower else 0)
            self.pucks[node] = VirtualMotorPuck(
                node, config.motor_firmware, role, config.cts[j], config.ipnm[j],
                pidx=node if lower else node - 4, mt=config.mt[j],
                poles=config.poles if node == 7 else MOTOR_POLES,
                groups=(p.Group.WHOLE_BUS, p.Group.LOWER_TORQUE if lower else p.Group.UPPER_TORQUE,
                        p.Group.WAM), status=status)
        self.safety = VirtualSafetyPuck(firmware=config.safety_firmware, mode=config.safety_mode)
        self._torque_groups_seen: set[int] = set()
        #: bumped whenever the torques the pucks apply may have changed
        self.torque_version = 0
        if config.zeroed:
            self.safety.props["ZERO"] = 1
        else:   # incremental encoders: the counters read 0 at power-up, wherever the arm is
            counts = self.true_counts()
            for j, puck in enumerate(self.pucks.values()):
                puck.offset = -int(counts[j])

    # -- events --------------------------------------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        self._events.append(Event(kind, text, time.monotonic()))

    def take_events(self) -> list[Event]:
        """The events since the last call, oldest first."""
        events, self._events = self._events, []
        return events

    # -- the pendant ---------------------------------------------------------------------
    def press(self, button: PendantButton | str, *, by: str = "pendant") -> p.SafetyMode:
        """Press a pendant button; returns the new safety MODE.

        ``estop`` cuts motor power (pucks silent, back in RESET when power
        returns); ``idle`` (Shift+Idle) leaves E-stop or demotes Active;
        ``activate`` (Shift+Activate) works only from Idle.
        """
        button = PendantButton(button)
        safety = self.safety
        before = safety.mode
        if button is PendantButton.ESTOP:
            safety.mode = p.SafetyMode.ESTOP
            for puck in self.pucks.values():
                puck.powered, puck.status, puck.mode, puck.torque = False, p.PuckStatus.RESET, \
                    p.MotorMode.IDLE, 0
            self._event("pendant", f"{by}: E-stop - motor power off, pucks 1-7 silent (back in RESET "
                                   f"when power returns)")
        elif button is PendantButton.IDLE:
            safety.mode = p.SafetyMode.IDLE
            for puck in self.pucks.values():
                puck.powered = True
                puck.mode = p.MotorMode.IDLE
            if before is p.SafetyMode.ACTIVE:
                self._event("fell_idle", f"{by}: Shift+Idle - pucks idle, motors braked")
            elif before is p.SafetyMode.ESTOP:
                self._event("pendant", f"{by}: Shift+Idle - E-stop released, power back, pucks 1-7 "
                                       f"in RESET")
        elif safety.mode is p.SafetyMode.IDLE:
            safety.mode = p.SafetyMode.ACTIVE
            ready = [puck for puck in self.pucks.values() if puck.status is p.PuckStatus.READY]
            for puck in ready:
                puck.mode = p.MotorMode.TORQUE
            self._event("activated", f"{by}: Shift+Activate - WAM active, " +
                        (f"pucks {_nodes(ready)} in TORQUE mode" if ready else "no puck awake yet"))
        else:
            self._event("pendant", f"{by}: Shift+Activate ignored in {safety.mode.name} (release "
                                   f"the E-stop and press Shift+Idle first)")
        self.torque_version += 1
        return safety.mode

    # -- frames --------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> list[Outgoing]:
        """React to one frame from the host (or anyone); the frames the pucks send back.
        Never raises on bad input."""
        self.stats.frames_received += 1
        self._counts_now = None   # all pucks sample the encoders at the same instant
        if (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id
                or msg.arbitration_id > p.MAX_STANDARD_ID):
            self.stats.ignored += 1
            return []
        source, destination, to_group = p.decode_id(msg.arbitration_id)
        if source != p.HOST_ID:
            self.stats.ignored += 1   # puck-to-group traffic (our own replies on a shared bus)
            return []
        data = bytes(msg.data)
        if to_group and destination in (p.Group.LOWER_TORQUE, p.Group.UPPER_TORQUE) \
                and len(data) == p.PACKED_TORQUE_LENGTH:
            self._on_torques(destination, data)
            return []
        try:
            message = p.decode_property(data)
        except p.MalformedFrameError:
            self.stats.malformed += 1
            return []
        if to_group and message.value is None and message.prop == self.position_prop:
            return self._reply_positions(destination)   # the cyclic GET P: the hot path
        addressed = self._addressed(destination, to_group)
        if not addressed:
            self.stats.ignored += 1
            return []
        out: list[Outgoing] = []
        torque = self._in_torque() if message.value is not None else 0
        for node in addressed:
            if message.value is None:
                out += self._on_get(node, message.prop)
            else:
                self.stats.property_sets += 1
                self._on_set(node, message.prop, message.value)
        if torque and not self._in_torque():
            self._event("pucks_idle", f"the host set MODE = IDLE: pucks {_nodes_of(sorted(self.pucks))} "
                                      f"idle, motors braked")
        return out

    def _in_torque(self) -> int:
        """How many motor pucks drive their motors (TORQUE mode)."""
        return sum(puck.mode is p.MotorMode.TORQUE for puck in self.pucks.values())

    def is_position_request(self, msg: can.Message) -> bool:
        """A GET P to a group (the host's cyclic position request)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id \
                or msg.arbitration_id > p.MAX_STANDARD_ID or len(msg.data) != 1:
            return False
        source, _, to_group = p.decode_id(msg.arbitration_id)
        return source == p.HOST_ID and to_group and msg.data[0] == self.position_prop

    def is_plain_read(self, msg: can.Message) -> bool:
        """A GET (one byte, no SET flag) of any property but P, from anyone: its answer
        does not depend on the arm's state and it changes nothing (clock pacing handles
        it without simulating up to it first)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or len(msg.data) != 1:
            return False
        prop = msg.data[0]
        return not prop & p.SET_FLAG and prop != self.position_prop

    def _addressed(self, destination: int, to_group: bool) -> list[int]:
        if not to_group:
            if destination in self.pucks or destination == p.SAFETY_PUCK_ID:
                return [destination]
            return []
        return [node for node, puck in self.pucks.items() if destination in puck.groups]

    def _answers(self, node: int) -> bool:
        if node == p.SAFETY_PUCK_ID:
            return not self.safety.silent
        return self.pucks[node].answers

    def _name(self, node: int, prop: int) -> str | None:
        puck: Any = self.safety if node == p.SAFETY_PUCK_ID else self.pucks[node]
        return _property_names(puck.role, puck.firmware, int(puck.status)).get(prop)

    def _on_get(self, node: int, prop: int) -> list[Outgoing]:
        if not self._answers(node):
            return []
        name = self._name(node, prop)
        if name is None:
            return []   # the firmware lacks it: real pucks stay quiet too
        self.stats.property_gets += 1
        if node == p.SAFETY_PUCK_ID:
            value = self.safety.value(name)
            if name == "MODE":
                self.stats.mode_reads += 1
        else:
            puck = self.pucks[node]
            if name == "P" and puck.status is p.PuckStatus.READY:
                self.stats.position_requests += 1
                return self._position_reply(puck)
            value = puck.value(name, int(self.true_counts()[node - 1]))
        length = p.LONG_VALUE_LENGTH if (name in LONG_PROPERTIES or not
                                         p.INT16_MIN <= value <= p.INT16_MAX) else p.SHORT_VALUE_LENGTH
        value = max(p.INT32_MIN, min(p.INT32_MAX, int(value)))
        return [Outgoing(can.Message(arbitration_id=p.reply_id(node, p.Group.PROPERTY_REPLY),
                                     data=p.encode_reply(prop, value, length), is_extended_id=False))]

    def _reply_positions(self, group: int) -> list[Outgoing]:
        """Every ready puck of ``group`` answers a group GET P on group 3."""
        out: list[Outgoing] = []
        for puck in self.pucks.values():
            if group in puck.groups and puck.status is p.PuckStatus.READY and puck.answers:
                self.stats.property_gets += 1
                self.stats.position_requests += 1
                out += self._position_reply(puck)
        if not out:
            self.stats.ignored += 1
        return out

    def _position_reply(self, puck: VirtualMotorPuck) -> list[Outgoing]:
        j = puck.node - 1
        counts = int(self.true_counts()[j]) + puck.offset
        if puck.role & p.ROLE_JOINT_ENCODER:
            q = self.positions()[j]
            joint_counts = int(math.floor(q * JOINT_ENCODER_COUNTS[j] / (2 * math.pi)))
            data = p.encode_combined_position(counts, joint_counts)
        else:
            data = p.encode_position(counts)
        msg = can.Message(arbitration_id=p.reply_id(puck.node, p.Group.POSITION_REPLY), data=data,
                          is_extended_id=False)
        reply = Outgoing(msg, puck.reply_delay)
        return [reply, reply] if puck.duplicate else [reply]

    def _on_set(self, node: int, prop: int, value: int) -> None:
        if node == p.SAFETY_PUCK_ID:
            self._on_safety_set(prop, value)
            return
        puck = self.pucks[node]
        if not puck.powered:
            return
        name = self._name(node, prop)
        if name is None:
            return
        if name == "STAT":
            if value == p.PuckStatus.READY and puck.status is not p.PuckStatus.READY:
                puck.status = p.PuckStatus.READY   # woken (a real puck takes < 1 s)
                self._woken.append(node)
                if all(pk.status is p.PuckStatus.READY for pk in self.pucks.values()):
                    self._event("wake", f"puck(s) {_nodes_of(sorted(self._woken))} woken from RESET")
                    self._woken.clear()
        elif puck.status is not p.PuckStatus.READY:
            return    # the monitor ignores everything else
        elif name == "P":
            puck.offset = int(value) - int(self.true_counts()[node - 1])
            if node == p.WAM_PUCK_IDS[-1]:
                self._event("zeroed", "the host defined the joint positions (SET P on pucks 1-7)")
        elif name == "MODE":
            try:
                mode = p.MotorMode(value)
            except ValueError:
                self.stats.malformed += 1
                return
            # the safety module keeps the motors off unless it is active
            puck.mode = mode if self.safety.mode is p.SafetyMode.ACTIVE else p.MotorMode.IDLE
            self.torque_version += 1
        elif name == "T":
            puck.torque = _clamp(p.saturate_torque(value), puck.mt)
            self.torque_version += 1
        elif name in ("CTS", "IPNM", "PIDX", "MT"):
            setattr(puck, name.lower(), int(value))
        elif name in ("GRPA", "GRPB", "GRPC"):
            groups = list(puck.groups)
            groups["ABC".index(name[-1])] = int(value)
            puck.groups = tuple(groups)  # type: ignore[assignment]
        else:
            puck.extra[name] = int(value)

    def _on_safety_set(self, prop: int, value: int) -> None:
        name = self._name(p.SAFETY_PUCK_ID, prop)
        if name is None:
            return
        safety = self.safety
        if name == "MODE":
            if value == safety.mode:
                return      # no change asked for
            if 0 <= value < safety.mode:
                self.press(PendantButton.ESTOP if value == p.SafetyMode.ESTOP else PendantButton.IDLE,
                           by="host")
            else:   # the firmware ignores promotions (E-stop -> Idle, Idle -> Active)
                self.stats.ignored_requests += 1
                wanted = p.SafetyMode(value).name if value in tuple(int(m) for m in p.SafetyMode) \
                    else str(value)
                self._event("ignored", f"the safety puck ignored a host request to go from "
                                       f"{safety.mode.name} to {wanted} (software can only demote)")
        elif name not in ("VERS", "ROLE", "SN", "ID", "STAT", "ERROR"):
            safety.props[name] = int(value)

    def _on_torques(self, group: int, data: bytes) -> None:
        try:
            prop, slots = p.unpack_torques(data)
        except p.MalformedFrameError:
            self.stats.malformed += 1
            return
        for puck in self.pucks.values():
            if group in puck.groups and puck.powered and puck.status is p.PuckStatus.READY \
                    and self._name(puck.node, prop) == "T":
                puck.torque = _clamp(slots[puck.pidx - 1], puck.mt)
        self.torque_version += 1
        self.stats.torque_frames += 1
        tl2 = self.safety.props.get("TL2", 0)
        if self.safety.mode is p.SafetyMode.ACTIVE and tl2 > 0:
            over = [puck for puck in self.pucks.values()
                    if puck.mode is p.MotorMode.TORQUE and abs(puck.torque) > tl2]
            if over:
                self._event("torque_fault", f"torque fault: puck {over[0].node} commanded "
                                            f"{over[0].torque} units > TL2 = {tl2}")
                self.press(PendantButton.IDLE, by="safety puck")
        self._torque_groups_seen.add(group)
        if len(self._torque_groups_seen) == 2:
            self._torque_groups_seen.clear()
            self.stats.torque_pairs += 1

    # -- what the pucks do to the arm ----------------------------------------------------
    def true_counts(self) -> np.ndarray:
        """Motor encoder counts of the arm's pose (before the pucks' offsets)."""
        if self._counts_now is None:
            theta_m = self.transmission.joint_to_motor_position(self.positions())
            self._counts_now = p.radians_to_counts(theta_m, [puck.cts for puck in self.pucks.values()])
        return self._counts_now

    def new_instant(self) -> None:
        """The arm moved: the encoders are read anew at the next frame."""
        self._counts_now = None

    def joint_torques(self) -> tuple[np.ndarray, np.ndarray]:
        """(joint torques [N m] the pucks apply now, the idle pucks' joint damping [N m s/rad]).

        A puck drives its motor only in TORQUE mode with the safety puck active;
        otherwise it brakes: its windings shorted, ``tau_m = -(k^2 / R) w``
        (:func:`wamctl.drivers.can.product.idle_brake_motor`), which the joints
        feel through the transmission as ``J2MP^T diag(b) J2MP``.
        """
        active = self.safety.mode is p.SafetyMode.ACTIVE
        tau_motor = np.zeros(len(self.pucks))
        brake = product.idle_brake_motor().copy()
        for j, puck in enumerate(self.pucks.values()):
            if active and puck.powered and puck.mode is p.MotorMode.TORQUE:
                tau_motor[j] = puck.torque / puck.ipnm
                brake[j] = 0.0
        j2mp = self.transmission.j2mp
        damping = np.einsum("mj,m,mj->j", j2mp, brake, j2mp)
        return self.transmission.motor_to_joint_torque(tau_motor), damping

    # -- fault injection -----------------------------------------------------------------
    def silence(self, node: int, silent: bool = True) -> None:
        """Make puck ``node`` (1..7 or 10) stop answering, or answer again."""
        if node == p.SAFETY_PUCK_ID:
            self.safety.silent = silent
        else:
            self.pucks[node].silent = silent

    def delay_replies(self, node: int, delay: float) -> None:
        """Send puck ``node``'s position replies ``delay`` seconds late (0: on time)."""
        self.pucks[node].reply_delay = float(delay)

    def duplicate_replies(self, node: int, duplicate: bool = True) -> None:
        """Puck ``node`` sends every position reply twice (a bus that duplicates frames)."""
        self.pucks[node].duplicate = bool(duplicate)

    def snapshot(self) -> dict[str, Any]:
        return {"safety_mode": self.safety.mode.name, "zeroed": self.safety.props.get("ZERO") == 1,
                "pucks": {n: {"status": pk.status.name, "mode": pk.mode.name, "torque": pk.torque,
                              "silent": pk.silent, "powered": pk.powered}
                          for n, pk in self.pucks.items()},
                "stats": dict(vars(self.stats))}


def _clamp(units: int, mt: int) -> int:
    """A puck's torque clamped to its MT (MT <= 0: no clamp)."""
    return max(-mt, min(mt, units)) if mt > 0 else units


def _nodes(pucks: list[VirtualMotorPuck]) -> str:
    return _nodes_of([puck.node for puck in pucks])


def _nodes_of(nodes: list[int]) -> str:
    if nodes and nodes == list(range(nodes[0], nodes[-1] + 1)) and len(nodes) > 2:
        return f"{nodes[0]}-{nodes[-1]}"
    return ", ".join(map(str, nodes))
