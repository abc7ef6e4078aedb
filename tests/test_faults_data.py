"""Data safety of `wamctl learn ballcup`: kill -9 then --resume, a full disk, a damaged record."""
from __future__ import annotations

import pytest

from wamctl.campaign import kill9


@pytest.mark.slow
def test_kill9_trials_lose_nothing_and_resume_to_the_uninterrupted_run(tmp_path):
    report = kill9.run(trials=2, seed=3, rollouts=3, workdir=tmp_path)
    assert report.trials == 2 and report.rollouts_lost == 0 and report.records_changed == 0
    assert report.resumed_equal_uninterrupted == 2
    for trial in report.details:
        assert trial["problems"] == [] and trial["records_after"] == 4   # rollouts 0 … 3
    assert report.disk_full["ok"], report.disk_full
    assert report.disk_full["exit_code"] == 1 and "No space left" in report.disk_full["message"]
    assert report.damaged_record["ok"], report.damaged_record
    assert report.disk_full_tmpfs["ok"] in (True, None), report.disk_full_tmpfs   # None: not root
    assert report.fault_during_learning["ok"], report.fault_during_learning
    assert report.fault_during_learning["failed"] == [kill9.FAULTY_ROLLOUT]
    assert report.ok
    assert {"trials", "rollouts_lost"} <= set(report.as_dict())   # the bench's kill9 object


def test_a_run_directory_appears_whole_or_not_at_all(tmp_path, monkeypatch):
    """A crash while a run directory is created leaves nothing at its path (no skeleton
    that could neither be resumed nor created again), and a second try succeeds."""
    from wamctl import store

    def crash(path, document):
        raise OSError(28, "No space left on device")

    target = tmp_path / "runs" / "r1"
    with monkeypatch.context() as patch:
        patch.setattr(store, "atomic_write_json", crash)
        with pytest.raises(OSError):
            store.RunStore.create(target, {"format": "x"})
    assert not target.exists() and list((tmp_path / "runs").iterdir()) == []
    created = store.RunStore.create(target, {"format": "x"})
    assert (target / "config.json").is_file() and (target / "rollouts").is_dir()
    assert store.RunStore.open(target).config == created.config == {"format": "x"}
    (tmp_path / "empty").mkdir()   # an existing empty directory may be the target
    store.RunStore.create(tmp_path / "empty", {"format": "y"})
    assert (tmp_path / "empty" / "config.json").is_file()


def test_kill9_of_a_closed_form_task_with_a_batch_learner_loses_nothing(tmp_path):
    """`wamctl learn reach --method enac` killed with SIGKILL anywhere, then resumed,
    ends with the uninterrupted run's records and returns (the same episode stack as
    Ball-in-a-Cup)."""
    report = kill9.run(trials=3, seed=5, rollouts=300, workdir=tmp_path, task="reach", method="enac")
    assert report.trials == 3 and report.rollouts_lost == 0 and report.records_changed == 0
    assert report.resumed_equal_uninterrupted == 3, report.details
    assert all(t["problems"] == [] and t["records_after"] == 301 for t in report.details)
    assert report.damaged_record["ok"], report.damaged_record
    assert report.disk_full is None and report.ok
