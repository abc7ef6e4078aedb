"""The Barrett WAM puck protocol as pure functions: no bus, no clock, no state.

Everything the host (:mod:`wamctl.drivers.can.host`) and the emulated pucks
(:mod:`wamctl.drivers.can.emulator`) put on or take off the wire goes through this
module, so both sides agree by construction. The facts come from Barrett's
libbarrett (``include/barrett/products/puck.h``, ``src/products/property_list.cpp``,
``motor_puck.cpp``, ``low_level_wam-inl.h``), the older btclient, the WAM User's Manual
(D1001 AH.00, section 7) and the Barrett support WIKI; what none of them states
outright is marked *unconfirmed* or *inferred*.

Frames
------
11-bit standard IDs ``G FFFFF TTTTT``: bit 10 says the destination is a group,
bits 9..5 are the sender's node ID (the host is 0), bits 4..0 the destination
node or group. Property messages::

    GET    DLC 1   [id]                      (bit 7 clear)
    SET    DLC 6   [id|0x80, 0, v0, v1, v2, v3]   (32-bit little-endian value)
    reply  DLC 4/6 [id|0x80, 0, v0, v1(, v2, v3)] to group 6, sign-extended

The cyclic position reply (to group 3) is a 22-bit two's-complement count, MSB
first, in 3 bytes (6 bytes when the puck also has a joint encoder). Torques go
as four 14-bit two's-complement values packed after a property byte into one
8-byte frame per torque group.

Units
-----
counts  <-> rad:    theta = 2 pi counts / CTS                 (motor side)
puck    <-> N m:    units = floor(sat(IPNM tau_m, +-8191))    (motor torque)
joint   <-> motor:  theta_m = J2MP q,  tau_m = J2MT tau_j,  J2MT = (J2MP^-1)^T
"""
from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from wamctl.errors import CommunicationError

# -- identifiers ---------------------------------------------------------------------------
#: Bit 10: the destination field is a group number, not a node ID.
GROUP_BIT = 0x400
FROM_MASK = 0x3E0
TO_MASK = 0x41F
NODE_MASK = 0x1F
FROM_SHIFT = 5
#: Largest standard (11-bit) identifier.
MAX_STANDARD_ID = 0x7FF

HOST_ID = 0
#: Node IDs of the WAM's joint pucks J1..J7 (puck i drives motor i).
WAM_PUCK_IDS: tuple[int, ...] = tuple(range(1, 8))
SAFETY_PUCK_ID = 10
MIN_NODE_ID, MAX_NODE_ID = 1, 31


class Group(enum.IntEnum):
    """Bus groups (libbarrett ``puck_group.h``); a puck joins three via GRPA/B/C."""

    WHOLE_BUS = 0          # every puck but the safety puck
    LOWER_TORQUE = 1       # packed torques for pucks 1-4
    UPPER_TORQUE = 2       # packed torques for pucks 5-7
    POSITION_REPLY = 3     # pucks send motor positions here
    WAM = 4                # pucks 1-7: the cyclic GET P and group SETs
    HAND = 5
    PROPERTY_REPLY = 6     # replies to property GETs
    SECONDARY_POSITION = 7  # joint-encoder positions


#: Torque group of each packed-torque frame, in joint order of its slots.
TORQUE_GROUPS: tuple[Group, Group] = (Group.LOWER_TORQUE, Group.UPPER_TORQUE)
#: Number of 14-bit torque slots in one packed frame.
TORQUE_SLOTS = 4


class BusId(NamedTuple):
    """A decoded 11-bit identifier."""

    source: int
    destination: int
    to_group: bool


def encode_id(source: int, destination: int, *, to_group: bool = False) -> int:
    """11-bit CAN ID ``G FFFFF TTTTT`` from sender node and destination node/group.

    Parameters
    ----------
    source : int
        Sending node, 0..31 (0 = host).
    destination : int
        Destination node 0..31, or group 0..31 when ``to_group``.
    to_group : bool
        Set the group bit.
    """
    if not (0 <= source <= NODE_MASK and 0 <= destination <= NODE_MASK):
        raise ValueError(f"CAN node/group numbers must be in 0..31, got source={source}, "
                         f"destination={destination}")
    return (GROUP_BIT if to_group else 0) | (source << FROM_SHIFT) | destination


def decode_id(can_id: int) -> BusId:
    """Split an 11-bit ID into (source, destination, to_group); inverse of :func:`encode_id`."""
    if not 0 <= can_id <= MAX_STANDARD_ID:
        raise ValueError(f"not an 11-bit CAN ID: {can_id:#x}")
    return BusId((can_id & FROM_MASK) >> FROM_SHIFT, can_id & NODE_MASK, bool(can_id & GROUP_BIT))


def reply_id(puck: int, group: int) -> int:
    """ID of a frame puck ``puck`` sends to group ``group`` (e.g. 0x423 = puck 1 -> group 3)."""
    return encode_id(puck, group, to_group=True)


# -- puck status, role and modes --------------------------------------------------------------
class PuckStatus(enum.IntEnum):
    """Property STAT."""

    RESET = 0      # monitor/boot loader: answers only a few properties
    ERROR = 1
    READY = 2


class PuckType(enum.IntEnum):
    """``ROLE & 0x1F``."""

    TATER = 0      # WAM motor puck
    GIMBALS = 1
    SAFETY = 2
    WRAPTOR = 3
    TRIGGER = 4
    BHAND = 5
    FORCE = 6


ROLE_TYPE_MASK = 0x1F
#: ROLE option bit: a joint encoder is present; P replies are 6 bytes.
ROLE_JOINT_ENCODER = 0x4000
#: ROLE option bit: absolute magnetic encoder on the serial port.
ROLE_MAG_ENCODER = 0x0100
#: Puck types that run the motor firmware (libbarrett's ``Puck::PT_Motor``).
MOTOR_TYPES = frozenset({PuckType.TATER, PuckType.WRAPTOR, PuckType.BHAND})


class MotorMode(enum.IntEnum):
    """Motor puck MODE (libbarrett ``motor_puck.h``)."""

    IDLE = 0
    DUTY = 1
    TORQUE = 2
    PID = 3
    VELOCITY = 4
    TRAPEZOIDAL = 5


class SafetyMode(enum.IntEnum):
    """Safety puck MODE: what the pendant shows. Software can only demote it."""

    ESTOP = 0
    IDLE = 1
    ACTIVE = 2


def puck_type(role: int) -> PuckType | None:
    """Type from a ROLE value, or None for an unknown type code."""
    try:
        return PuckType(role & ROLE_TYPE_MASK)
    except ValueError:
        return None


# -- property tables ----------------------------------------------------------------------
class UnsupportedFirmwareError(CommunicationError):
    """A puck runs a firmware version whose property numbers this driver does not know."""


#: Properties whose IDs are the same in every firmware version (libbarrett ``PL_Unknown``).
COMMON_PROPERTIES: Mapping[str, int] = {
    "VERS": 0, "ROLE": 1, "SN": 2, "ID": 3, "ERROR": 4, "STAT": 5, "ADDR": 6, "VALUE": 7,
}
#: What a puck in STAT = RESET (its monitor firmware) answers.
MONITOR_PROPERTIES: Mapping[str, int] = {**COMMON_PROPERTIES, "LOCK": 8, "SAVE": 9, "LOAD": 10}

#: Oldest motor firmware whose table is below (libbarrett ``PL_Motor``, fw >= 65).
MIN_MOTOR_FIRMWARE = 65
#: Oldest safety firmware whose table is below (libbarrett ``PL_Safety``, fw >= 61).
MIN_SAFETY_FIRMWARE = 61

_MOTOR_FW65: Mapping[str, int] = {
    **COMMON_PROPERTIES,
    "MODE": 8, "TEMP": 9, "PTEMP": 10, "OTEMP": 11, "BAUD": 12, "LOCK": 13,
    "FET0": 16, "FET1": 17, "VBUS": 21, "IMOTOR": 22, "VLOGIC": 23, "ILOGIC": 24,
    "GRPA": 26, "GRPB": 27, "GRPC": 28, "CMD": 29, "SAVE": 30, "LOAD": 31, "DEF": 32,
    "T": 42, "MT": 43, "V": 44, "MV": 45, "P": 48, "P2": 49, "DP": 50, "E": 52, "OT": 54,
    "CT": 56, "M": 58, "MOFST": 61, "IOFST": 62, "MECH": 66, "CTS": 68, "PIDX": 70,
    "MPE": 76, "TSTOP": 78, "KP": 79, "KD": 80, "KI": 81, "ACCEL": 82, "TENST": 83,
    "TENSO": 84, "JIDX": 85, "IPNM": 86, "HALLS": 87, "HALLH": 88, "POLES": 90,
    "IKP": 91, "IKI": 92, "IKCOR": 93,
}
#: libbarrett's synonyms: ``AP = P``, ``TORQ = T``, ``B = FET0``, ``TENSION = FET1``.
PROPERTY_SYNONYMS: Mapping[str, str] = {"AP": "P", "TORQ": "T", "B": "FET0", "TENSION": "FET1"}

_SAFETY_FW61: Mapping[str, int] = {
    **COMMON_PROPERTIES,
    "MODE": 8, "ZERO": 42, "PEN": 43, "SAFE": 44, "VL1": 45, "VL2": 46, "TL1": 47, "TL2": 48,
    "VOLTL1": 49, "VOLTL2": 50, "VOLTH1": 51, "VOLTH2": 52, "PWR": 53, "MAXPWR": 54,
    "IFAULT": 55, "VNOM": 56,
}


def motor_properties(version: int) -> dict[str, int]:
    """Property name -> ID for a motor puck running firmware ``version`` (>= 65).

    The version-dependent entries of libbarrett's ``PL_Motor``: HOLD and EN swap
    IDs at 132; JP/JOFST exist from 125; ECMAX/ECMIN from 132; V is 106 on
    114..118 (a quirk of that table).

    Raises
    ------
    UnsupportedFirmwareError
        For versions below 65, whose numbering differs (libbarrett's
        ``src/products/property_list.cpp`` has those tables).
    """
    if version < MIN_MOTOR_FIRMWARE:
        raise UnsupportedFirmwareError(
            f"motor puck firmware version {version} is not supported: property numbers are "
            f"known for motor firmware >= {MIN_MOTOR_FIRMWARE} only (libbarrett PL_Motor); "
            f"update the puck firmware or add its table to drivers/can/protocol.py")
    table = dict(_MOTOR_FW65)
    if version >= 132:
        table.update(HOLD=77, EN=94, ECMAX=101, ECMIN=102)
    else:
        table.update(HOLD=94, EN=77)
    if version >= 125:
        table.update(JP=96, JOFST=98)
    if 114 <= version <= 118:
        table["V"] = 106
    return table


def safety_properties(version: int) -> dict[str, int]:
    """Property name -> ID for the safety puck running firmware ``version`` (>= 61).

    Raises
    ------
    UnsupportedFirmwareError
        For versions below 61 (IDs there are roughly 40 higher).
    """
    if version < MIN_SAFETY_FIRMWARE:
        raise UnsupportedFirmwareError(
            f"safety puck firmware version {version} is not supported: property numbers are "
            f"known for safety firmware >= {MIN_SAFETY_FIRMWARE} only (libbarrett PL_Safety)")
    return dict(_SAFETY_FW61)


def property_table(role: int, version: int, status: int) -> dict[str, int]:
    """The property table a puck answers to, from its ROLE, VERS and STAT.

    A puck in RESET runs its monitor and answers only :data:`MONITOR_PROPERTIES`,
    whatever its role.

    Raises
    ------
    UnsupportedFirmwareError
        Unknown puck type or unsupported firmware version.
    """
    if status == PuckStatus.RESET:
        return dict(MONITOR_PROPERTIES)
    kind = puck_type(role)
    if kind in MOTOR_TYPES:
        return motor_properties(version)
    if kind is PuckType.SAFETY:
        return safety_properties(version)
    raise UnsupportedFirmwareError(
        f"puck role {role:#06x} (type {role & ROLE_TYPE_MASK}) has no property table here: "
        f"only motor (types 0, 3, 5) and safety (type 2) pucks are supported")


def property_id(table: Mapping[str, int], name: str) -> int:
    """Look up ``name`` (or a libbarrett synonym) in a property table.

    Raises
    ------
    KeyError
        With a message naming the property when the firmware lacks it.
    """
    key = PROPERTY_SYNONYMS.get(name, name)
    try:
        return table[key]
    except KeyError:
        raise KeyError(f"property {name!r} does not exist in this puck firmware") from None


# -- property frames ----------------------------------------------------------------------
class MalformedFrameError(CommunicationError, ValueError):
    """A frame's payload does not have the format its ID promises."""


SET_FLAG = 0x80
PROPERTY_ID_MASK = 0x7F
#: Payload lengths of property values: 16-bit (4 bytes) and 32-bit (6 bytes).
SHORT_VALUE_LENGTH, LONG_VALUE_LENGTH = 4, 6
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1


class PropertyMessage(NamedTuple):
    """A decoded property frame. ``value`` is None for a GET."""

    prop: int
    value: int | None

    @property
    def is_get(self) -> bool:
        return self.value is None


def encode_get(prop: int) -> bytes:
    """GET payload: one byte, the property ID with bit 7 clear."""
    _check_prop(prop)
    return bytes((prop,))


def encode_set(prop: int, value: int, length: int = LONG_VALUE_LENGTH) -> bytes:
    """SET (or reply) payload ``[prop|0x80, 0, value little-endian]``.

    Parameters
    ----------
    prop : int
        Property ID 0..127.
    value : int
        Signed value; 32-bit for ``length`` 6, 16-bit for ``length`` 4.
    length : {6, 4}
        Payload length. Hosts always send 6 (libbarrett, btclient); pucks answer
        16-bit properties with 4.
    """
    _check_prop(prop)
    if length == LONG_VALUE_LENGTH:
        low, high = INT32_MIN, INT32_MAX
    elif length == SHORT_VALUE_LENGTH:
        low, high = INT16_MIN, INT16_MAX
    else:
        raise ValueError(f"property value length must be 4 or 6 bytes, got {length}")
    if not low <= value <= high:
        raise ValueError(f"property {prop}: value {value} does not fit in {8 * (length - 2)} bits")
    width = length - 2
    return bytes((prop | SET_FLAG, 0)) + int(value).to_bytes(width, "little", signed=True)


#: A reply has the same layout as a SET (libbarrett's ``StandardParser``).
encode_reply = encode_set


def decode_property(data: bytes | bytearray) -> PropertyMessage:
    """Decode a GET, SET or reply payload.

    A GET is one byte with bit 7 clear. A SET/reply is 4 or 6 bytes, bit 7 of
    byte 0 set, byte 1 zero, then a little-endian value sign-extended from the
    last byte's bit 7 (libbarrett's checks, all four).

    Raises
    ------
    MalformedFrameError
        Anything else.
    """
    n = len(data)
    if n == 1:
        if data[0] & SET_FLAG:
            raise MalformedFrameError(f"1-byte property frame with the SET bit: {bytes(data).hex()}")
        return PropertyMessage(data[0], None)
    if n not in (SHORT_VALUE_LENGTH, LONG_VALUE_LENGTH):
        raise MalformedFrameError(f"property frame of {n} bytes (expected 1, 4 or 6): "
                                  f"{bytes(data).hex()}")
    if not data[0] & SET_FLAG:
        raise MalformedFrameError(f"property value frame without the SET bit: {bytes(data).hex()}")
    if data[1] != 0:
        raise MalformedFrameError(f"property value frame with byte 1 = {data[1]:#04x} "
                                  f"(must be 0): {bytes(data).hex()}")
    return PropertyMessage(data[0] & PROPERTY_ID_MASK,
                           int.from_bytes(bytes(data[2:]), "little", signed=True))


def _check_prop(prop: int) -> None:
    if not 0 <= prop <= PROPERTY_ID_MASK:
        raise ValueError(f"property IDs are 7-bit (0..127), got {prop}")


# -- positions ---------------------------------------------------------------------------
POSITION_BITS = 22
POSITION_MODULUS = 1 << POSITION_BITS
POSITION_SIGN = 1 << (POSITION_BITS - 1)
POSITION_MAX = POSITION_SIGN - 1
POSITION_MIN = -POSITION_SIGN
#: Bits of byte 0 that carry the position (bits 7, 6 are flags, masked off).
POSITION_TOP_MASK = 0x3F
POSITION_LENGTH = 3
COMBINED_POSITION_LENGTH = 6


def wrap_position(counts: int) -> int:
    """``counts`` reduced to the 22-bit two's-complement range (what the wire carries)."""
    return ((int(counts) + POSITION_SIGN) % POSITION_MODULUS) - POSITION_SIGN


def encode_position(counts: int, *, flag: bool = True) -> bytes:
    """3-byte position reply, MSB first, 22-bit two's complement.

    Counts outside +-2^21 wrap, as the 22-bit field does. ``flag`` sets bit 7 of
    byte 0, which pucks are *inferred* to set (btclient tests it); decoders
    must ignore it.
    """
    raw = int(counts) & (POSITION_MODULUS - 1)
    return bytes(((raw >> 16) | (SET_FLAG if flag else 0), (raw >> 8) & 0xFF, raw & 0xFF))


def decode_position(data: bytes | bytearray, offset: int = 0) -> int:
    """Counts from a 3-byte 22-bit position field starting at ``offset``.

    ``value = (d0 & 0x3F) << 16 | d1 << 8 | d2``, sign-extended from bit 21.
    The top two bits of ``d0`` are masked off (flags, libbarrett does the same).
    """
    raw = ((data[offset] & POSITION_TOP_MASK) << 16) | (data[offset + 1] << 8) | data[offset + 2]
    return raw - POSITION_MODULUS if raw & POSITION_SIGN else raw


def encode_combined_position(motor_counts: int, joint_counts: int, *, flag: bool = True) -> bytes:
    """6-byte reply of a puck with a joint encoder: motor then joint encoder."""
    return encode_position(motor_counts, flag=flag) + encode_position(joint_counts, flag=flag)


def decode_position_reply(data: bytes | bytearray) -> tuple[int, int | None]:
    """(motor counts, joint-encoder counts or None) from a 3- or 6-byte reply.

    Raises
    ------
    MalformedFrameError
        Any other length.
    """
    n = len(data)
    if n == POSITION_LENGTH:
        return decode_position(data), None
    if n == COMBINED_POSITION_LENGTH:
        return decode_position(data), decode_position(data, 3)
    raise MalformedFrameError(f"position reply of {n} bytes (expected 3 or 6): {bytes(data).hex()}")


# -- packed torques ----------------------------------------------------------------------
#: Saturation of one packed torque [puck units] (libbarrett ``MAX_PUCK_TORQUE``).
MAX_PUCK_TORQUE = 8191
TORQUE_BITS = 14
TORQUE_MASK = (1 << TORQUE_BITS) - 1
PACKED_TORQUE_LENGTH = 8


def saturate_torque(value: float) -> int:
    """``floor(sat(value, +-8191))``: the puck-unit integer libbarrett sends."""
    if value != value:  # NaN: never send garbage to a motor
        raise ValueError("torque is NaN")
    return int(math.floor(min(max(value, -MAX_PUCK_TORQUE), MAX_PUCK_TORQUE)))


def pack_torques(values: Sequence[float], prop: int) -> bytes:
    """One packed-torque frame payload for up to four pucks.

    ``values[k]`` goes to slot k, which the puck with ``PIDX = k + 1`` reads;
    missing slots are 0. Each value is saturated to +-8191 and floored. Layout
    (big-endian bit stream after the property byte)::

        [prop|0x80] a13..a6 | a5..a0 b13..b12 | b11..b4 | b3..b0 c13..c10
                    c9..c2  | c1..c0 d13..d8  | d7..d0

    Parameters
    ----------
    values : sequence of float, length <= 4
        Torques in puck units.
    prop : int
        The torque property ID (T = 42 on firmware >= 65: byte 0 = 0xAA).
    """
    if len(values) > TORQUE_SLOTS:
        raise ValueError(f"a packed-torque frame has {TORQUE_SLOTS} slots, got {len(values)} values")
    _check_prop(prop)
    a, b, c, d = (saturate_torque(v) & TORQUE_MASK for v in
                  (*values, *(0,) * (TORQUE_SLOTS - len(values))))
    # the four 14-bit fields form one 56-bit big-endian integer
    stream = (a << 42) | (b << 28) | (c << 14) | d
    return bytes((prop | SET_FLAG,)) + stream.to_bytes(7, "big")


def unpack_torques(data: bytes | bytearray) -> tuple[int, tuple[int, int, int, int]]:
    """(property ID, four signed slot values) from a packed-torque payload.

    Raises
    ------
    MalformedFrameError
        Not 8 bytes, or the SET bit of byte 0 is clear.
    """
    if len(data) != PACKED_TORQUE_LENGTH:
        raise MalformedFrameError(f"packed-torque frame of {len(data)} bytes (expected 8): "
                                  f"{bytes(data).hex()}")
    if not data[0] & SET_FLAG:
        raise MalformedFrameError(f"packed-torque frame without the SET bit: {bytes(data).hex()}")
    stream = int.from_bytes(bytes(data[1:]), "big")
    slots = tuple(_signed14((stream >> shift) & TORQUE_MASK) for shift in (42, 28, 14, 0))
    return data[0] & PROPERTY_ID_MASK, slots  # type: ignore[return-value]


def _signed14(raw: int) -> int:
    return raw - (1 << TORQUE_BITS) if raw & (1 << (TORQUE_BITS - 1)) else raw


# -- units ------------------------------------------------------------------------------
def counts_to_radians(counts: np.ndarray | int, cts: np.ndarray | int) -> np.ndarray:
    """Motor angle [rad] = 2 pi counts / CTS (CTS = encoder counts per motor revolution)."""
    return np.asarray(counts, dtype=float) * (2.0 * np.pi) / np.asarray(cts, dtype=float)


def radians_to_counts(theta: np.ndarray | float, cts: np.ndarray | int | Sequence[int]) -> np.ndarray:
    """Encoder counts ``floor(theta CTS / 2 pi)`` of a motor angle [rad] (libbarrett's
    ``definePosition`` floors too), as int64."""
    return np.floor(np.asarray(theta, dtype=float) * np.asarray(cts, dtype=float)
                    / (2.0 * np.pi)).astype(np.int64)


def motor_torque_to_puck(tau_motor: np.ndarray, ipnm: np.ndarray) -> np.ndarray:
    """Puck torque units ``floor(sat(IPNM tau_m, +-8191))`` of motor torques [N m], int64.

    Raises
    ------
    ValueError
        If a torque is not finite (NaN would become an arbitrary integer).
    """
    scaled = np.asarray(tau_motor, dtype=float) * np.asarray(ipnm, dtype=float)
    if not np.all(np.isfinite(scaled)):
        raise ValueError(f"non-finite motor torque: {tau_motor!r}")
    return np.floor(np.clip(scaled, -MAX_PUCK_TORQUE, MAX_PUCK_TORQUE)).astype(np.int64)


def puck_to_motor_torque(units: np.ndarray, ipnm: np.ndarray) -> np.ndarray:
    """Motor torque [N m] of puck units (``units / IPNM``)."""
    return np.asarray(units, dtype=float) / np.asarray(ipnm, dtype=float)


# -- transmission ------------------------------------------------------------------------
#: Joint -> motor angles of the 7-DOF WAM with wrist (libbarrett ``wam7w.conf``):
#: theta_m = J2MP q. Shoulder J2/J3 and wrist J5/J6 are differentials; J1, J4, J7
#: turn opposite to their motors. Check per robot: older arms use 9.48 for the
#: wrist and some have M4 reversed.
WAM7_J2MP = np.array([
    [-42.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [0.0, 28.25, -16.8155, 0.0, 0.0, 0.0, 0.0],
    [0.0, -28.25, -16.8155, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, -18.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 9.7, -9.7, 0.0],
    [0.0, 0.0, 0.0, 0.0, 9.7, 9.7, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -14.93],
])


@dataclass(frozen=True)
class Transmission:
    """Cable transmission between joint and motor space.

    With ``J2MP`` (joint -> motor position) the other three maps follow from
    kinematics and power conservation (``tau_m^T dtheta_m = tau_j^T dq``)::

        q       = M2JP theta_m,   M2JP = J2MP^-1
        tau_m   = J2MT tau_j,     J2MT = M2JP^T
        tau_j   = M2JT tau_m,     M2JT = J2MP^T

    Attributes
    ----------
    j2mp : ndarray, shape (n, n)
    """

    j2mp: np.ndarray

    def __post_init__(self) -> None:
        j2mp = np.array(self.j2mp, dtype=float)
        if j2mp.ndim != 2 or j2mp.shape[0] != j2mp.shape[1]:
            raise ValueError(f"j2mp must be square, got shape {j2mp.shape}")
        if abs(np.linalg.det(j2mp)) < 1e-9:
            raise ValueError("j2mp is singular: joint and motor angles would not map one to one")
        j2mp.setflags(write=False)
        m2jp = np.linalg.inv(j2mp)
        m2jp.setflags(write=False)
        object.__setattr__(self, "j2mp", j2mp)
        object.__setattr__(self, "_m2jp", m2jp)

    @property
    def m2jp(self) -> np.ndarray:
        """Motor -> joint positions, ``J2MP^-1``."""
        return self._m2jp  # type: ignore[attr-defined]

    @property
    def j2mt(self) -> np.ndarray:
        """Joint -> motor torques, ``M2JP^T``."""
        return self.m2jp.T

    @property
    def m2jt(self) -> np.ndarray:
        """Motor -> joint torques, ``J2MP^T``."""
        return self.j2mp.T

    def joint_to_motor_position(self, q: np.ndarray) -> np.ndarray:
        """theta_m [rad] = J2MP q."""
        return self.j2mp @ np.asarray(q, dtype=float)

    def motor_to_joint_position(self, theta_m: np.ndarray) -> np.ndarray:
        """q [rad] = M2JP theta_m."""
        return self.m2jp @ np.asarray(theta_m, dtype=float)

    def joint_to_motor_torque(self, tau_j: np.ndarray) -> np.ndarray:
        """tau_m [N m] = J2MT tau_j."""
        return self.j2mt @ np.asarray(tau_j, dtype=float)

    def motor_to_joint_torque(self, tau_m: np.ndarray) -> np.ndarray:
        """tau_j [N m] = J2MP^T tau_m."""
        return self.m2jt @ np.asarray(tau_m, dtype=float)


WAM7_TRANSMISSION = Transmission(WAM7_J2MP)


# -- the safety puck's units -------------------------------------------------------------
#: Velocity limits are Q4.12 fixed point [m/s] (1.0 m/s = 4096).
VELOCITY_LIMIT_SCALE = 4096
#: IPNM libbarrett assumes when converting safety torque limits to puck units.
DEFAULT_IPNM = 2700
#: Warning thresholds are this fraction of the fault thresholds (libbarrett).
WARNING_FRACTION = 0.9
#: IFAULT value that makes the safety puck ignore the next velocity faults
#: (the length of its velocity history, libbarrett ``ignoreNextVelocityFault``).
IGNORE_VELOCITY_FAULTS = 5


def velocity_limits(fault: float) -> tuple[int, int]:
    """(VL2, VL1) for an elbow speed fault threshold [m/s] (warning at 90 %)."""
    if not fault >= 0:
        raise ValueError(f"velocity fault limit must be >= 0 m/s, got {fault}")
    return int(fault * VELOCITY_LIMIT_SCALE), int(WARNING_FRACTION * fault * VELOCITY_LIMIT_SCALE)


def torque_limits(fault: float, ipnm: int = DEFAULT_IPNM) -> tuple[int, int]:
    """(TL2, TL1) [puck units] for a motor torque fault threshold [N m] (warning at 90 %)."""
    if not fault >= 0:
        raise ValueError(f"torque fault limit must be >= 0 N m, got {fault}")
    return int(fault * ipnm), int(WARNING_FRACTION * fault * ipnm)


# -- SocketCAN error frames ------------------------------------------------------------------
#: Error-frame classes carried in the ID of an error frame (``linux/can/error.h``).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
#: ``data[1]`` of a ``CAN_ERR_CRTL`` frame: "back to error active" (informational).
CAN_ERR_CRTL_ACTIVE = 0x40
#: Mask of the error class bits in an error frame's ID.
CAN_ERR_MASK = 0x1FFFFFFF
ERROR_CLASS_NAMES: Mapping[int, str] = {
    CAN_ERR_TX_TIMEOUT: "TX timeout", CAN_ERR_LOSTARB: "lost arbitration",
    CAN_ERR_CRTL: "controller problem", CAN_ERR_PROT: "protocol violation",
    CAN_ERR_TRX: "transceiver status", CAN_ERR_ACK: "no ACK received",
    CAN_ERR_BUSOFF: "bus off", CAN_ERR_BUSERROR: "bus error", CAN_ERR_RESTARTED: "controller restarted",
}


class ErrorFrame(enum.Enum):
    """What an error frame means for a host driving an arm."""

    BUS_OFF = "bus_off"              # the controller stopped transmitting: nothing gets out
    ERROR = "error_frame"            # a transmission or bus problem
    INFORMATIONAL = "informational"  # restarted / back to error-active: nothing lost


def classify_error_frame(error_class: int, data: bytes | bytearray) -> ErrorFrame:
    """The meaning of an error frame of class bits ``error_class`` with payload ``data``.

    Bus-off is its own kind; a frame that only reports a restart or a
    controller back in error-active state (``CAN_ERR_CRTL`` with ``data[1] ==
    CAN_ERR_CRTL_ACTIVE``) is informational; anything else is an error.
    """
    if error_class & CAN_ERR_BUSOFF:
        return ErrorFrame.BUS_OFF
    controller = data[1] if len(data) > 1 else 0
    quiet = (error_class & ~(CAN_ERR_RESTARTED | CAN_ERR_CRTL) == 0
             and (not error_class & CAN_ERR_CRTL or controller == CAN_ERR_CRTL_ACTIVE))
    return ErrorFrame.INFORMATIONAL if quiet else ErrorFrame.ERROR


def error_class_names(error_class: int) -> list[str]:
    """Names of the class bits set in ``error_class`` (``["unknown"]`` if none is known)."""
    return [name for bit, name in ERROR_CLASS_NAMES.items() if error_class & bit] or ["unknown"]


# -- frame lengths on the wire -------------------------------------------------------------
def worst_case_frame_bits(dlc: int) -> int:
    """Bits a classic standard-ID frame with ``dlc`` data bytes occupies on the bus,
    with worst-case bit stuffing and the 3-bit interframe space.

    ``47 + 8 n`` unstuffed bits, of which ``34 + 8 n`` are subject to stuffing,
    giving at most ``floor((34 + 8 n - 1) / 4)`` stuff bits (Davis et al. 2007).
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be 0..8, got {dlc}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def nominal_frame_bits(dlc: int) -> int:
    """Bits of a classic standard-ID frame without stuffing (``47 + 8 n``)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be 0..8, got {dlc}")
    return 47 + 8 * dlc

