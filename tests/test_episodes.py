"""Episode manager: Kober's rollout 0, store before tell, evaluations, world seeds, resume by replay."""
from __future__ import annotations

import numpy as np
import pytest

from wamctl.episodes import (
    EVALUATION_STREAM,
    ROLLOUT_STREAM,
    EpisodeManager,
    EpisodeResult,
    EvaluationPlan,
    NullStore,
    run_blind,
    world_seed,
)
from wamctl.errors import LearningError, RunDirectoryError
from wamctl.learners import make_learner
from wamctl.report import plot_run
from wamctl.store import RunStore, npz_bytes
from wamctl.summary import RunSummary

N_PARAMS = 5
STEPS = 20


class BowlRunner:
    """A real, analytic runner: reward exp(−‖θ − θ*‖²) on the last of 20 steps,
    success inside a ball of radius 0.3 around θ*; a world seed shifts θ* by a
    seeded 0.05. It checks the manager's order and records every call."""

    def __init__(self, store: RunStore | None = None, learner=None) -> None:
        self.target = np.linspace(-1.0, 1.0, N_PARAMS)
        self.store, self.learner = store, learner
        self.calls: list[tuple[np.ndarray, int | None]] = []
        self.rollouts = 0

    def run_episode(self, params, *, noise=None, eps_t=None, world_seed=None) -> EpisodeResult:
        self.calls.append((np.array(params), world_seed))
        target = self.target
        if world_seed is not None:
            target = target + 0.05 * np.random.default_rng(world_seed).standard_normal(N_PARAMS)
        d2 = float(np.sum((params - target) ** 2))
        r = np.zeros(STEPS)
        r[-1] = np.exp(-d2)
        return EpisodeResult(rewards=r, learner_rewards=r, success=d2 < 0.09,
                             arrays={"q": np.tile(params, (STEPS, 1))}, info={"d2": d2})

    def positive_rewards(self, rewards):
        return rewards


class OrderCheckingRunner(BowlRunner):
    """Rollout n runs only after rollouts 0 … n−1 are stored and told (evaluations aside)."""

    def run_episode(self, params, *, noise=None, eps_t=None, world_seed=None) -> EpisodeResult:
        stored = len(self.store)
        told = self.learner.n_told + (1 if stored else 0)      # rollout 0 is observed, not told
        assert told == stored, (told, stored)
        return super().run_episode(params, noise=noise, eps_t=eps_t, world_seed=world_seed)


def _learner(seed: int = 7):
    return make_learner("power", np.zeros(N_PARAMS), seed=seed, sigma=0.5)


def _run(path, n: int, seed: int = 7, **kw) -> tuple[EpisodeManager, RunSummary]:
    store = RunStore.create(path, {"seed": seed})
    learner = _learner(seed)
    manager = EpisodeManager(OrderCheckingRunner(store, learner), learner, store, seed=seed, **kw)
    return manager, manager.run(n)


def test_rollout_0_is_the_noise_free_mean_and_joins_the_memory(tmp_path):
    manager, summary = _run(tmp_path / "run", 3)
    store = RunStore.open(tmp_path / "run")
    assert store.record_indices() == [0, 1, 2, 3] and summary.n_learning == 3 and len(summary.returns) == 4
    first = store.read_rollout(0)
    np.testing.assert_array_equal(first.params, np.zeros(N_PARAMS))
    assert first.meta["sample_info"] == {"initial": True}
    assert manager.learner.n_told == 3 and len(manager.learner.memory) == 4   # 0 observed, 1-3 told
    # the evaluation after rollout 0 reused rollout 0 (an exact world): one call fewer
    evaluated = [e["after"] for e in summary.evaluations]
    assert evaluated == [0] and len(manager.runner.calls) == 4


def test_every_rollout_is_stored_before_the_update_and_evaluations_never_feed_it(tmp_path):
    manager, summary = _run(tmp_path / "run", 12, plan=EvaluationPlan(every=4))
    store = RunStore.open(tmp_path / "run")
    records = store.rollouts()
    assert [r.index for r in records] == list(range(13))
    assert [float(r.rewards.sum()) for r in records] == summary.returns
    assert store.read_summary() == summary.to_dict()
    assert [e["after"] for e in store.read_evaluations()] == [0, 4, 8, 12]
    arrays, meta = store.read_learner()
    np.testing.assert_array_equal(arrays["mean"], manager.learner.mean)
    assert meta["n_told"] == 12
    # an evaluation runs the mean itself, noise-free
    runner = manager.runner
    evaluation_calls = [p for p, _ in runner.calls[1:] if not any(np.array_equal(p, r.params) for r in records)]
    assert len(evaluation_calls) == 3


def test_resume_replays_records_into_an_identical_learner(tmp_path):
    _, full = _run(tmp_path / "full", 30, plan=EvaluationPlan(every=5))
    _run(tmp_path / "part", 11, plan=EvaluationPlan(every=5))   # "killed" after 11 rollouts
    store = RunStore.open(tmp_path / "part")
    learner = _learner()
    manager = EpisodeManager(BowlRunner(), learner, store, seed=7, plan=EvaluationPlan(every=5))
    assert manager.resume() == 11
    resumed = manager.run(30)
    assert resumed.returns == full.returns and resumed.evaluations == full.evaluations
    assert resumed.first_success == full.first_success
    assert RunStore.open(tmp_path / "part").read_summary() == RunStore.open(tmp_path / "full").read_summary()


def test_an_evaluation_lost_by_a_kill_is_run_again_at_its_place(tmp_path):
    _, full = _run(tmp_path / "full", 12, plan=EvaluationPlan(every=5))
    _run(tmp_path / "part", 10, plan=EvaluationPlan(every=5))
    store = RunStore.open(tmp_path / "part")
    store.write_evaluations([e for e in store.read_evaluations() if e["after"] != 10])   # killed before it
    manager = EpisodeManager(BowlRunner(), _learner(), store, seed=7, plan=EvaluationPlan(every=5))
    manager.resume()
    assert manager.summary.evaluations == full.evaluations[:3]
    assert manager.run(12).evaluations == full.evaluations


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


def test_world_seeds_are_per_rollout_reproducible_and_off_without_noise(tmp_path):
    noisy, summary = _run(tmp_path / "noisy", 4, world_noise=True, plan=EvaluationPlan(every=2, noisy=2))
    seeds = [s for _, s in noisy.runner.calls]
    rollout_seeds = [world_seed(7, ROLLOUT_STREAM, n) for n in range(5)]
    assert [s for s in seeds if s in rollout_seeds] == rollout_seeds
    assert world_seed(7, EVALUATION_STREAM, 2, 1) in seeds and None in seeds   # noisy and noise-free evaluations
    assert [len(e["noisy"]) for e in summary.evaluations] == [2, 2, 2]
    again, _ = _run(tmp_path / "again", 4, world_noise=True, plan=EvaluationPlan(every=2, noisy=2))
    assert again.summary.returns == summary.returns
    exact, _ = _run(tmp_path / "exact", 4)
    assert all(s is None for _, s in exact.runner.calls)
    assert exact.summary.returns != summary.returns     # the noise acts


class FailingRunner(BowlRunner):
    def __init__(self, honest: bool) -> None:
        super().__init__()
        self.honest = honest

    def run_episode(self, params, **kw) -> EpisodeResult:
        result = super().run_episode(params, **kw)
        if not self.honest:
            return EpisodeResult(result.rewards, result.learner_rewards, failed=True)
        zero = np.zeros(STEPS)
        return EpisodeResult(zero, zero, failed=True, info={"fault": {"kind": "unstable"}})


def test_failed_rollouts_are_reported_and_must_carry_zero_reward(tmp_path):
    store = RunStore.create(tmp_path / "run", {})
    summary = EpisodeManager(FailingRunner(honest=True), _learner(), store).run(3)
    assert summary.failed == [0, 1, 2, 3] and summary.returns == [0.0] * 4
    assert all(r.meta["failed"] and r.meta["fault"]["kind"] == "unstable" for r in store.rollouts())
    assert "4 failed" in summary.final_line()
    store2 = RunStore.create(tmp_path / "run2", {})
    with pytest.raises(LearningError, match="nonzero rewards"):
        EpisodeManager(FailingRunner(honest=False), _learner(), store2).run(1)
    assert len(store2) == 0  # nothing half-written


def test_blind_baseline_perturbs_theta0_never_learns_and_resumes(tmp_path):
    def blind():
        return make_learner("blind", np.zeros(N_PARAMS), seed=11, sigma=0.5)

    summary = RunSummary(seed=7)
    summary.add(0.1, False, False)
    store = RunStore.create(tmp_path / "blind", {"m": "blind"})
    run_blind(BowlRunner(), blind(), store, summary, 6, seed=7)
    assert store.record_indices() == list(range(1, 7)) and len(summary.blind_returns) == 6
    assert not any("q" in r.arrays for r in store.rollouts())          # no logs kept
    full = RunSummary(seed=7)
    full.add(0.1, False, False)
    run_blind(BowlRunner(), blind(), RunStore.create(tmp_path / "full", {"m": "blind"}), full, 9, seed=7)
    again = RunSummary(seed=7)
    again.add(0.1, False, False)
    run_blind(BowlRunner(), blind(), RunStore.open(tmp_path / "blind"), again, 9, seed=7)   # resumed 6 → 9
    assert again.blind_returns == full.blind_returns


def test_a_null_store_runs_the_same_run_without_files(tmp_path):
    _, stored = _run(tmp_path / "run", 10, plan=EvaluationPlan(every=5))
    learner = _learner()
    memory = EpisodeManager(BowlRunner(), learner, NullStore(), seed=7, plan=EvaluationPlan(every=5)).run(10)
    assert memory.returns == stored.returns and memory.evaluations == stored.evaluations


def test_plot_is_a_png(tmp_path):
    s = RunSummary(seed=0)
    for k in range(15):
        s.add(k / 15, k > 10, failed=False)
    s.add_evaluation({"after": 0, "value": 0.1, "success": False})
    s.add_evaluation({"after": 10, "value": 0.9, "success": True})
    s.add_blind(0.2, False)
    path = plot_run(s, tmp_path / "returns.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
