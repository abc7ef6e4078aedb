"""Episode manager: store before tell, resume by replay equals an uninterrupted run."""
from __future__ import annotations

import numpy as np
import pytest

from wamctl.episodes import EpisodeManager, EpisodeResult, RunSummary, plot_returns
from wamctl.errors import LearningError, RunDirectoryError
from wamctl.learners import make_learner
from wamctl.store import RunStore, npz_bytes

N_PARAMS = 5
STEPS = 20


class BowlRunner:
    """A real, analytic runner: reward exp(−‖θ − θ*‖²) on the last of 20 steps,
    success inside a ball of radius 0.3 around θ*; checks the manager's order."""

    def __init__(self, store: RunStore | None = None, learner=None) -> None:
        self.target = np.linspace(-1.0, 1.0, N_PARAMS)
        self.store, self.learner = store, learner
        self.calls = 0

    def run_episode(self, params: np.ndarray) -> EpisodeResult:
        self.calls += 1
        if self.store is not None:  # rollout n runs after n-1 records exist and were told
            assert len(self.store) == self.calls - 1
            assert self.learner.n_told == self.calls - 1
        d2 = float(np.sum((params - self.target) ** 2))
        r = np.zeros(STEPS)
        r[-1] = np.exp(-d2)
        return EpisodeResult(rewards=r, learner_rewards=r, success=d2 < 0.09,
                             arrays={"q": np.tile(params, (STEPS, 1))}, info={"d2": d2})


def _learner(seed: int = 7):
    return make_learner("power", np.zeros(N_PARAMS), seed=seed, sigma=0.5)


def _run(path, n: int, seed: int = 7) -> tuple[EpisodeManager, RunSummary]:
    store = RunStore.create(path, {"seed": seed})
    learner = _learner(seed)
    manager = EpisodeManager(BowlRunner(store, learner), learner, store, seed=seed)
    return manager, manager.run(n)


def test_every_rollout_is_stored_before_the_update(tmp_path):
    manager, summary = _run(tmp_path / "run", 12)  # the runner asserts the order
    store = RunStore.open(tmp_path / "run")
    records = store.rollouts()
    assert [r.index for r in records] == list(range(1, 13))
    assert [float(r.rewards.sum()) for r in records] == summary.returns
    assert store.read_summary() == summary.to_dict()
    arrays, meta = store.read_learner()
    np.testing.assert_array_equal(arrays["mean"], manager.learner.mean)
    assert meta["n_told"] == 12


def test_resume_replays_records_into_an_identical_learner(tmp_path):
    _, full = _run(tmp_path / "full", 30)
    _run(tmp_path / "part", 11)  # "killed" after 11 rollouts
    store = RunStore.open(tmp_path / "part")
    learner = _learner()
    manager = EpisodeManager(BowlRunner(), learner, store, seed=7)
    assert manager.resume() == 11
    resumed = manager.run(30)
    assert resumed.returns == full.returns
    assert resumed.first_success == full.first_success
    assert RunStore.open(tmp_path / "part").read_summary() == RunStore.open(tmp_path / "full").read_summary()


def test_resume_with_other_settings_is_refused(tmp_path):
    _run(tmp_path / "run", 4, seed=7)
    store = RunStore.open(tmp_path / "run")
    other_seed = EpisodeManager(BowlRunner(), _learner(seed=8), store)
    with pytest.raises(RunDirectoryError, match="00001.npz"):
        other_seed.resume()


def test_a_tampered_saved_policy_is_detected(tmp_path):
    _run(tmp_path / "run", 3)
    (tmp_path / "run" / "learner.npz").write_bytes(npz_bytes({"mean": np.ones(N_PARAMS)}, {"n_told": 3}))
    with pytest.raises(RunDirectoryError, match="learner.npz"):
        EpisodeManager(BowlRunner(), _learner(), RunStore.open(tmp_path / "run")).resume()


class FailingRunner(BowlRunner):
    def __init__(self, honest: bool) -> None:
        super().__init__()
        self.honest = honest

    def run_episode(self, params: np.ndarray) -> EpisodeResult:
        result = super().run_episode(params)
        if not self.honest:
            return EpisodeResult(result.rewards, result.learner_rewards, failed=True)
        zero = np.zeros(STEPS)
        return EpisodeResult(zero, zero, failed=True, info={"fault": {"kind": "unstable"}})


def test_failed_rollouts_are_reported_and_must_carry_zero_reward(tmp_path):
    store = RunStore.create(tmp_path / "run", {})
    summary = EpisodeManager(FailingRunner(honest=True), _learner(), store).run(3)
    assert summary.failed == [1, 2, 3] and summary.returns == [0.0, 0.0, 0.0]
    assert all(r.meta["failed"] and r.meta["fault"]["kind"] == "unstable" for r in store.rollouts())
    assert "3 failed" in summary.final_line()
    store2 = RunStore.create(tmp_path / "run2", {})
    with pytest.raises(LearningError, match="nonzero rewards"):
        EpisodeManager(FailingRunner(honest=False), _learner(), store2).run(1)
    assert len(store2) == 0  # nothing half-written


def test_summary_counts_first_success_and_recent_rate():
    s = RunSummary(seed=3)
    for ret, ok in [(0.1, False), (0.9, True), (0.2, False), (0.95, True)]:
        s.add(ret, ok, failed=False)
    assert s.first_success == 2 and s.best == 4
    assert s.recent_success_rate() == 0.5
    assert "first success at rollout 2" in s.final_line()
    assert s.to_dict()["successes"] == 2


def test_plot_is_a_png(tmp_path):
    s = RunSummary(seed=0)
    for k in range(15):
        s.add(k / 15, k > 10, failed=False)
    path = plot_returns(s, tmp_path / "returns.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
