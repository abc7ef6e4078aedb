"""CAN rows of the campaign and fuzzing of the receive path."""
from __future__ import annotations

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wamctl.campaign import MAX_TICKS_TO_DETECT, can_faults, fuzz
from wamctl.drivers.can import protocol as p
from wamctl.dynamics import ArmDynamics

DYN = ArmDynamics()


@pytest.mark.parametrize("scenario", can_faults.SCENARIOS, ids=lambda s: s.__name__)
def test_every_can_fault_is_detected_stopped_at_the_pucks_and_reported(scenario):
    outcome = scenario(DYN)
    assert outcome.skipped is None
    assert outcome.problems == [], outcome.problems
    assert outcome.detected and 0 <= outcome.ticks_to_detect <= MAX_TICKS_TO_DETECT
    assert outcome.stopped and outcome.exit_code == 1 and outcome.data_lost is False
    if outcome.name == "unknown_wrist":      # refused at start-up: no loop, no backend fault
        assert "puck 7 reports POLES = 8" in outcome.message and "gimbals" in outcome.message
    else:
        assert f"backend fault {outcome.expected!r}" in outcome.message


def test_bulk_fuzzing_never_raises_and_counts_every_frame():
    report = fuzz.fuzz_dispatch(frames=20_000, seed=3)
    assert report.crashes == 0, report.examples
    assert report.miscounted == 0, report.examples
    assert report.guarded == 0 and report.counted
    assert sum(report.by_category.values()) == report.frames == 20_000
    assert set(report.by_kind) == set(fuzz.KINDS)


def test_live_garbage_between_ticks_is_counted_and_harmless():
    report = fuzz.fuzz_live(frames=600, ticks=30)
    assert report.crashes == 0 and report.counted, report.examples


@pytest.fixture(scope="module")
def rig():
    r = can_faults.CanRig()
    yield r
    r.close()


def _reply(source, group, data, **flags):
    return can.Message(arbitration_id=p.reply_id(source, group), data=data,
                       is_extended_id=False, **flags)


frames = st.one_of(
    st.builds(lambda s, d: _reply(s, p.Group.POSITION_REPLY, d),
              st.sampled_from(p.WAM_PUCK_IDS), st.binary(max_size=8)),
    st.builds(lambda s, d: _reply(s, p.Group.PROPERTY_REPLY, d),
              st.integers(0, 31), st.binary(max_size=8)),
    st.builds(lambda v: _reply(p.SAFETY_PUCK_ID, p.Group.PROPERTY_REPLY, p.encode_set(
        fuzz_mode_prop[0], v)), st.integers(-(1 << 31), (1 << 31) - 1)),
    st.builds(lambda s, d: _reply(s, p.Group.POSITION_REPLY, d, is_fd=True),
              st.sampled_from(p.WAM_PUCK_IDS), st.binary(min_size=9, max_size=64)),
    st.builds(lambda c, d: can.Message(arbitration_id=c, is_error_frame=True, data=d,
                                       is_extended_id=False),
              st.integers(0, 0x1FF), st.binary(max_size=8)),
    st.builds(lambda i, n: can.Message(arbitration_id=i, is_remote_frame=True, dlc=n,
                                       is_extended_id=False),
              st.integers(0, 0x7FF), st.integers(0, 8)),
)
fuzz_mode_prop = [0]


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(frames, st.booleans()), min_size=1, max_size=30))
def test_structured_frames_are_each_counted_exactly_once(rig, batch):
    backend = rig.backend
    fuzz_mode_prop[0] = backend._setup.safety_mode_prop
    stats = backend.stats
    for message, cycle_open in batch:
        backend._cycle.cycle_open = cycle_open
        before = fuzz.category_sum(stats)
        backend._link.dispatch(message)
        assert fuzz.category_sum(stats) == before + 1, fuzz._describe(message)
    backend._cycle.cycle_open = False
    backend._latch.pending = None
    assert stats.last_receive_error is None
