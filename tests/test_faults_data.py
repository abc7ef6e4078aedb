"""Data safety of `wamctl learn ballcup`: kill -9 then --resume, a full disk, a damaged record."""
from __future__ import annotations

import pytest

from wamctl.campaign import kill9

pytestmark = pytest.mark.skipif(kill9.learn_available() is not None,
                                reason=kill9.learn_available() or "")


@pytest.mark.slow
def test_kill9_trials_lose_nothing_and_resume_to_the_uninterrupted_run(tmp_path):
    report = kill9.run(trials=2, seed=3, rollouts=3, workdir=tmp_path)
    assert report.trials == 2 and report.rollouts_lost == 0 and report.records_changed == 0
    assert report.resumed_equal_uninterrupted == 2
    for trial in report.details:
        assert trial["problems"] == [] and trial["records_after"] == 3
    assert report.disk_full["ok"], report.disk_full
    assert report.disk_full["exit_code"] == 1 and "No space left" in report.disk_full["message"]
    assert report.damaged_record["ok"], report.damaged_record
    assert report.disk_full_tmpfs["ok"] in (True, None), report.disk_full_tmpfs   # None: not root
    assert report.fault_during_learning["ok"], report.fault_during_learning
    assert report.fault_during_learning["failed"] == [kill9.FAULTY_ROLLOUT]
    assert report.ok
    assert {"trials", "rollouts_lost"} <= set(report.as_dict())   # the bench's kill9 object
