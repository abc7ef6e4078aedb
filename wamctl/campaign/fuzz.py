"""Fuzzing the CAN backend's receive path: whatever arrives is counted, nothing raises.

Two stages, both on an opened and activated ``CanBackend`` talking to the
virtual WAM (``wamctl.drivers.can``, imported by name):

*bulk* (:func:`fuzz_dispatch`)
    ``n`` frames from a seeded :func:`numpy.random.default_rng` go straight
    into the backend's frame classifier (the link's ``dispatch``, the one
    function every received frame passes through). Each position cycle the
    backend runs is mimicked around them (the cycle open or closed, replies
    fresh or not), so late, duplicate and in-cycle paths are all exercised.
    The frame kinds (:data:`KINDS`) are chosen uniformly:

    - random standard IDs and random payloads of 0..8 bytes;
    - extended IDs, remote frames, CAN FD frames of up to 64 bytes;
    - error frames of random classes (bus-off included);
    - position replies from the seven pucks, of every length 0..8, the
      valid lengths with random counts;
    - property replies from any node, truncated (0..3 bytes), oversized
      (7, 8), with a wrong SET bit or byte 1, wrong property IDs;
    - the safety puck's MODE reply with any 32-bit value.

    A frame *crashes* when an exception escapes; it is *counted* when the
    seven receive categories of ``CanStatistics`` grow by exactly one.

*live* (:func:`fuzz_live`)
    The virtual WAM puts random data frames on the bus between ticks of a
    running read/write cycle, at a rate the bus could carry: the backend
    keeps running (no fault), and the categories still add up to
    ``frames_received``.
"""
from __future__ import annotations

import importlib
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .. import robot
from ..backend import Status
from .can_faults import CanRig

#: The receive categories of CanStatistics; each frame lands in exactly one.
RECEIVE_CATEGORIES = ("position_replies", "late_replies", "duplicate_replies", "implausible_replies",
                      "property_replies", "unexpected", "malformed", "error_frames")
#: The frame kinds of the bulk stage.
KINDS = ("random_standard", "extended", "remote", "fd", "error", "position_any_length",
         "position_valid_length", "property_malformed", "property_wrong_prop", "safety_mode")
#: Frames per mimicked position cycle in the bulk stage.
FRAMES_PER_CYCLE = 16


@dataclass
class FuzzReport:
    """Result of a fuzzing stage.

    Attributes
    ----------
    frames : int
        Frames fed in.
    crashes : int
        Frames for which an exception escaped the receive path.
    miscounted : int
        Frames after which the receive categories did not grow by exactly one.
    guarded : int
        Frames the receive path's last-resort guard had to catch (a bug that
        did not escape; 0 expected).
    counted : bool
        ``crashes == miscounted == 0``: every frame is in the statistics.
    by_kind : dict
        Frames per kind.
    by_category : dict
        How the backend classified them.
    examples : list of str
        The first few frames that crashed or were miscounted (hex).
    seconds : float
    """

    frames: int = 0
    crashes: int = 0
    miscounted: int = 0
    guarded: int = 0
    counted: bool = True
    by_kind: dict[str, int] = field(default_factory=dict)
    by_category: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    seconds: float = 0.0
    skipped: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def category_sum(stats: Any) -> int:
    return sum(getattr(stats, name) for name in RECEIVE_CATEGORIES)


def _describe(msg: Any) -> str:
    flags = "".join(f for f, on in (("X", msg.is_extended_id), ("R", msg.is_remote_frame),
                                    ("E", msg.is_error_frame), ("F", msg.is_fd)) if on)
    return f"{msg.arbitration_id:#x}{'/' + flags if flags else ''} [{bytes(msg.data).hex()}]"


class FrameGenerator:
    """Random and malformed frames for the receive path (see the module docstring).

    Parameters
    ----------
    seed : int
    mode_prop : int
        The safety puck's MODE property ID (firmware dependent).
    """

    def __init__(self, seed: int, mode_prop: int) -> None:
        self.can = importlib.import_module("can")
        self.p = importlib.import_module("wamctl.drivers.can.protocol")
        self.rng = np.random.default_rng(seed)
        self.mode_prop = int(mode_prop)

    def _bytes(self, n: int) -> bytes:
        return self.rng.integers(0, 256, n, dtype=np.uint8).tobytes()

    def frame(self, kind: str) -> Any:
        rng, p, Message = self.rng, self.p, self.can.Message
        if kind == "random_standard":
            return Message(arbitration_id=int(rng.integers(0, 0x800)),
                           data=self._bytes(int(rng.integers(0, 9))), is_extended_id=False)
        if kind == "extended":
            return Message(arbitration_id=int(rng.integers(0, 1 << 29)),
                           data=self._bytes(int(rng.integers(0, 9))), is_extended_id=True)
        if kind == "remote":
            return Message(arbitration_id=int(rng.integers(0, 0x800)), is_remote_frame=True,
                           dlc=int(rng.integers(0, 9)), is_extended_id=False)
        if kind == "fd":
            n = int(rng.choice([0, 8, 12, 16, 20, 24, 32, 48, 64]))
            puck = int(rng.integers(1, 8))
            can_id = p.reply_id(puck, int(rng.choice([p.Group.POSITION_REPLY, p.Group.PROPERTY_REPLY])))
            return Message(arbitration_id=can_id, data=self._bytes(n), is_fd=True,
                           is_extended_id=False)
        if kind == "error":
            return Message(arbitration_id=int(rng.integers(0, 0x200)), is_error_frame=True,
                           data=self._bytes(8), is_extended_id=False)
        if kind in ("position_any_length", "position_valid_length"):
            puck = int(rng.choice(p.WAM_PUCK_IDS))
            n = (int(rng.integers(0, 9)) if kind == "position_any_length"
                 else int(rng.choice([p.POSITION_LENGTH, p.COMBINED_POSITION_LENGTH])))
            return Message(arbitration_id=p.reply_id(puck, p.Group.POSITION_REPLY),
                           data=self._bytes(n), is_extended_id=False)
        if kind == "property_malformed":
            source = int(rng.integers(0, 32))
            n = int(rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 8]))
            return Message(arbitration_id=p.reply_id(source, p.Group.PROPERTY_REPLY),
                           data=self._bytes(n), is_extended_id=False)
        if kind == "property_wrong_prop":    # well-formed replies of any property, any node
            source = int(rng.integers(0, 32))
            prop = int(rng.integers(0, 128))
            length = int(rng.choice([p.SHORT_VALUE_LENGTH, p.LONG_VALUE_LENGTH]))
            bits = 8 * (length - 2)
            value = int(rng.integers(-(1 << (bits - 1)), 1 << (bits - 1)))
            return Message(arbitration_id=p.reply_id(source, p.Group.PROPERTY_REPLY),
                           data=p.encode_set(prop, value, length), is_extended_id=False)
        if kind == "safety_mode":            # the MODE reply with any value, valid or not
            value = int(rng.choice([0, 1, 2, int(rng.integers(-(1 << 31), 1 << 31))]))
            return Message(arbitration_id=p.reply_id(p.SAFETY_PUCK_ID, p.Group.PROPERTY_REPLY),
                           data=p.encode_set(self.mode_prop, value), is_extended_id=False)
        raise ValueError(f"unknown frame kind {kind!r}")


def _mimic_cycle(backend: Any, rng: np.random.Generator) -> None:
    """Put the receive state where a position cycle leaves it: open or closed, some
    replies already fresh, some owed (white-box: the fields ``_position_cycle`` sets)."""
    backend._cycle.cycle_open = bool(rng.integers(0, 2))
    backend._cycle.fresh[:] = rng.integers(0, 2, robot.N_JOINTS).astype(bool)
    backend._cycle.n_fresh = int(backend._cycle.fresh.sum())
    now = time.monotonic()
    for _ in range(int(rng.integers(0, 3))):     # requests outstanding, as after a GET P
        backend._cycle.tracker.request(now, now)


def dispatcher(backend: Any) -> Any:
    """The function every frame the backend receives passes through."""
    return backend._link.dispatch


def fuzz_dispatch(frames: int = 100_000, seed: int = 0) -> FuzzReport:
    """The bulk stage: ``frames`` frames into the CAN backend's receive path."""
    report = FuzzReport()
    kinds: Counter[str] = Counter()
    categories: Counter[str] = Counter()
    start = time.perf_counter()
    rig = CanRig()
    try:
        backend = rig.backend
        generator = FrameGenerator(seed, backend._setup.safety_mode_prop)
        dispatch = dispatcher(backend)
        rng = generator.rng
        stats = backend.stats
        before = {name: getattr(stats, name) for name in RECEIVE_CATEGORIES}
        choice = rng.integers(0, len(KINDS), frames)
        for i in range(frames):
            if i % FRAMES_PER_CYCLE == 0:
                _mimic_cycle(backend, rng)
                # a fault tripped by an earlier frame is cleared as a new activation would
                backend._latch.pending = None
            kind = KINDS[int(choice[i])]
            kinds[kind] += 1
            msg = generator.frame(kind)
            total = category_sum(stats)
            guard = stats.last_receive_error
            try:
                dispatch(msg)
            except Exception as err:  # noqa: BLE001 - this is what the fuzzer looks for
                report.crashes += 1
                if len(report.examples) < 5:
                    report.examples.append(f"crash {type(err).__name__}: {err} on {_describe(msg)}")
                continue
            if category_sum(stats) != total + 1:
                report.miscounted += 1
                if len(report.examples) < 5:
                    report.examples.append(f"counted {category_sum(stats) - total} times: "
                                           f"{kind} {_describe(msg)}")
            if stats.last_receive_error is not guard:
                report.guarded += 1
                stats.last_receive_error = None
        backend._cycle.cycle_open = False
        categories.update({name: getattr(stats, name) - before[name] for name in RECEIVE_CATEGORIES})
    finally:
        rig.close()
    report.frames = frames
    report.counted = report.crashes == 0 and report.miscounted == 0
    report.by_kind = dict(sorted(kinds.items()))
    report.by_category = dict(categories)
    report.seconds = round(time.perf_counter() - start, 3)
    return report


def fuzz_live(frames: int = 2000, ticks: int = 100, seed: int = 1) -> FuzzReport:
    """The live stage: garbage data frames from the virtual WAM between real ticks.

    ``frames / ticks`` per tick (default 20): at the rig's 10 ms period a
    1 Mbit/s bus carries about 90 frames, so the garbage takes a fifth of it
    besides the regular traffic. (A flood beyond what the bus can carry makes
    the replies late, and the backend rightly stops with ``late_reply``.)
    """
    report = FuzzReport()
    start = time.perf_counter()
    rig = CanRig()
    try:
        backend = rig.backend
        per_tick = max(1, frames // ticks)
        sent = 0
        zero = np.zeros(robot.N_JOINTS)
        for k in range(ticks):
            sent += rig.wam.send_garbage(per_tick, seed=seed + k)
            try:
                backend.read()
                status = backend.read_status()
                if status is Status.OK:
                    status = backend.write(zero)
            except Exception as err:  # noqa: BLE001
                report.crashes += 1
                report.examples.append(f"crash {type(err).__name__}: {err}")
                break
            if status is not Status.OK:
                report.examples.append(f"tick {k}: the backend faulted on data garbage: "
                                       f"{backend.fault}")
                break
        stats = backend.stats
        report.frames = sent
        if category_sum(stats) != stats.frames_received:
            report.miscounted = abs(stats.frames_received - category_sum(stats))
        report.guarded = int(stats.last_receive_error is not None)
        report.by_category = {name: getattr(stats, name) for name in RECEIVE_CATEGORIES}
        received_garbage = stats.unexpected + stats.malformed
        if received_garbage < sent:
            report.examples.append(f"{sent} garbage frames sent, {received_garbage} classified "
                                   f"unexpected/malformed")
    finally:
        rig.close()
    report.counted = report.crashes == 0 and report.miscounted == 0 and not report.examples
    report.seconds = round(time.perf_counter() - start, 3)
    return report
