"""The one success summary: first success, consistent success of the mean, the blind baseline."""
from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from wamctl.summary import CONSISTENT_NEEDED, CONSISTENT_WINDOW, RunSummary, consistent_point


def test_first_success_counts_rollout_0_as_the_imitation():
    s = RunSummary(seed=3)
    for ret, ok in [(0.1, False), (0.9, True), (0.2, False), (0.95, True)]:
        s.add(ret, ok, failed=False)
    assert s.first_success == 1 and s.best == 3 and s.n_learning == 3
    assert s.recent_success_rate() == pytest.approx(2 / 3)   # rollouts 1-3, not the imitation
    assert "first success at rollout 1" in s.final_line()
    assert s.to_dict()["successes"] == 2


def test_consistent_success_needs_9_of_10_consecutive_evaluations():
    points = list(range(0, 100, 5))
    outcome = [False] * 4 + [True] * 3 + [False] + [True] * 12
    # windows of 10 starting at index 4: T T T F T T T T T T -> 9 of 10
    assert consistent_point(points, outcome) == 20
    assert consistent_point(points[:9], [True] * 9) is None          # no complete window
    assert consistent_point(points[:10], [True] * 8 + [False, False]) is None   # 8 of 10
    assert consistent_point(points[:10], [True] * 8 + [False, True]) == 0      # 9 of 10


@given(st.lists(st.booleans(), min_size=0, max_size=40))
def test_consistent_point_is_the_first_qualifying_window(outcomes):
    points = [5 * k for k in range(len(outcomes))]
    got = consistent_point(points, outcomes)
    windows = [sum(outcomes[i:i + CONSISTENT_WINDOW]) >= CONSISTENT_NEEDED
               for i in range(len(outcomes) - CONSISTENT_WINDOW + 1)]
    assert got == (points[windows.index(True)] if any(windows) else None)


def test_blind_first_success_is_zero_if_the_imitation_succeeds():
    s = RunSummary(seed=0)
    s.add(0.5, False, failed=False)
    s.add_blind(0.4, False)
    s.add_blind(0.99, True)
    assert s.blind_first_success == 2
    caught = RunSummary(seed=0)
    caught.add(0.99, True, failed=False)
    assert caught.blind_first_success == 0


def test_round_trip_recomputes_rather_than_trusts():
    s = RunSummary(seed=1)
    for k in range(12):
        s.add(k / 12, k > 8, failed=(k == 3))
        if k % 2 == 0:
            s.add_evaluation({"after": k, "value": k / 12, "success": k > 4})
    document = s.to_dict()
    document["first_success"] = 1   # a tampered file does not change the judgement
    back = RunSummary.from_dict(document)
    assert back.first_success == s.first_success == 9 and back.failed == [3]
    assert back.to_dict() == s.to_dict()


def test_a_task_without_a_criterion_reports_none():
    s = RunSummary(seed=0)
    for k in range(5):
        s.add(-100.0 + k, None, failed=False)
    document = s.to_dict()
    assert document["first_success"] is None and document["successes"] is None
    assert s.recent_success_rate() is None
