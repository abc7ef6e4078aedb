"""Few-rollout adaptation on the real arm: identify the reality from the logs, re-plan in simulation.

The method (:func:`identify_then_replan`)
-----------------------------------------
1. *Transfer*: execute the simulation policy's mean on the real arm once
   (one real rollout, counted); log ``q`` (as the host measures it), the
   commanded ``tau`` and the tracked ball.
2. *Identify the arm* (:func:`.identify.identify_arm`): equation-error
   regression of the command residual on Pinocchio's torque regressor (link
   masses and centres of mass, added Coulomb and viscous friction, torque
   constants), with the profile's ranges as Gaussian priors.
3. *Identify the string*: before the swing the ball hangs still under the
   cup, so the tracked distance from the ball to the rim at the first tick,
   against the same distance in the nominal simulation at the same pose, gives
   the string length error, ``e_L = (d_real - d_nominal) / L``.
4. *Re-plan*: PoWER in simulation randomised over what is still uncertain
   (:func:`posterior_profile`: the identified values within two posterior
   deviations, the profile's ranges for what one rollout does not identify:
   ball mass, sensors, delay, centres of mass), every simulated rollout on a
   new draw, from the transferred policy, until its mean succeeds in 9 of 10
   simulated executions (each on another draw) or the budget is spent.
5. *Execute*: PoWER continues on the real arm from the re-planned policy (the
   protocol of every condition, :func:`power_protocol`), the rollout of step 1
   counted.

Why this and not the alternatives
---------------------------------
* The gap here is *parametric and structured*: a reality differs from the
  nominal model by masses, friction, motor constants, the string, the sensors,
  all of which the simulator can represent. Grey-box identification is then
  well specified (the model class contains the real arm), and it is what made
  Ball-in-a-Cup work on a real WAM from about 4 minutes of data: Lutter,
  Silberbauer, Watson & Peters (ICRA 2021, arXiv 2011.01734) identified the
  arm's dynamics, the string length and the cup pose with a differentiable
  physics model and planned offline in it, where black-box models failed.
* BayRn (Muratore et al., RA-L 2021) optimises the *randomisation* by Bayesian
  optimisation, one real evaluation per full policy optimisation in
  simulation; its Ball-in-a-Cup experiments used 700 real rollouts across the
  compared methods. With a budget of ~10 real rollouts a GP over tens of
  distribution parameters is not informed. What it contributes here is the
  prior: the ranges of the randomisation (``profiles/lab.json``).
* PoWER on the real arm (Kober & Peters 2008: ~75 rollouts from imitation)
  gets one scalar per rollout and a sparse reward: it stays as the last step,
  not the method.

What is not (yet) done of the phase-1 design: an output-error refinement of
the ball mass and the tracker's latency by CMA-ES through the simulator, and
re-identification from every later real rollout.

The protocol (:func:`power_protocol`), the same for every condition
------------------------------------------------------------------
Rollout 0 executes the initial mean. Then PoWER rollouts; after every
``eval_every`` of them the mean is executed once; whenever an execution of the
mean succeeds, nine more follow, and nine or ten successes of the ten are
*consistent success* at the count of real rollouts so far. Every execution on
the real arm is counted (exploration, mean, confirmation). ``first`` is the
count at the first rollout whose ball ended in the cup. At ``cap`` rollouts the
protocol stops; a criterion not met by then is None (counted as failure).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .identify import EpisodeLog, identify_arm
from .profile import Reality, resolve_reality
from .randomize import RealityDraws

#: Consistent success: this many successes of the mean ...
CONFIRM_NEEDED = 9
#: ... in this many executions of it.
CONFIRM_WINDOW = 10


@dataclass
class World:
    """One simulated world for a policy (the "real" arm, or a simulator to learn in), counting rollouts.

    Parameters
    ----------
    task : BallCupTask
        The task (its DMP, scene, episode settings).
    reality : reality JSON, RealityDraws JSON or None
        What the sim backend plays (None: the nominal model).
    """

    task: Any
    reality: Any = None
    rollouts: int = 0
    cpu_s: float = 0.0
    _runner: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        from wamctl.backend import create_backend

        backend = create_backend("sim", **self.task.backend_options(), reality=self.reality)
        self._runner = self.task.make_runner(backend, notify=lambda _: None)

    def run(self, params: np.ndarray, noise: Any = None, eps_t: Any = None) -> Any:
        """One rollout of ``params``; returns the episode result."""
        cpu = time.process_time()
        result = self._runner.run_episode(params, noise=noise, eps_t=eps_t)
        self.cpu_s += time.process_time() - cpu
        self.rollouts += 1
        return result

    def close(self) -> None:
        self._runner.backend.close()


@dataclass
class ProtocolResult:
    """Counts of one :func:`power_protocol` run (1-based rollout counts; None: not reached)."""

    first: int | None
    consistent: int | None
    rollouts: int
    mean: np.ndarray
    cpu_s: float
    first_log: Any = None

    def to_dict(self) -> dict[str, Any]:
        return {"first": self.first, "consistent": self.consistent, "rollouts": self.rollouts,
                "cpu_s": round(self.cpu_s, 2)}


def power_protocol(world: World, theta0: np.ndarray, hyper: dict[str, Any], seed: int, cap: int,
                   eval_every: int = 5) -> ProtocolResult:
    """PoWER from ``theta0`` in ``world`` until consistent success or ``cap`` rollouts (module doc)."""
    from wamctl.learners import make_learner

    learner = make_learner("power", np.asarray(theta0, dtype=float), structure=world.task.structure(),
                           seed=seed, **hyper)
    count = _Count()

    def run(params: np.ndarray, noise: Any = None, eps_t: Any = None) -> Any:
        result = world.run(params, noise, eps_t)
        count.n += 1
        if result.success and count.first is None:
            count.first = count.n
        return result

    def confirmed() -> bool:
        """The mean just succeeded: nine more of it; True with >= CONFIRM_NEEDED of CONFIRM_WINDOW."""
        wins, runs = 1, 1
        while runs < CONFIRM_WINDOW and count.n < cap:
            wins += bool(run(learner.mean).success)
            runs += 1
            if runs - wins > CONFIRM_WINDOW - CONFIRM_NEEDED:
                return False
        return runs == CONFIRM_WINDOW and wins >= CONFIRM_NEEDED

    sample = learner.initial_sample()
    first_log = result = run(sample.params)
    learner.observe(sample, np.asarray(world.task.positive_rewards(result.learner_rewards)))
    consistent = count.n if result.success and confirmed() else None
    learning = 0
    while consistent is None and count.n < cap:
        sample = learner.ask()
        result = run(sample.params, sample.noise, sample.eps_t)
        learner.tell(sample, np.asarray(world.task.positive_rewards(result.learner_rewards)))
        learning += 1
        if learning % eval_every == 0 and count.n < cap:
            if run(learner.mean).success and confirmed():
                consistent = count.n
    return ProtocolResult(count.first, consistent, count.n, np.array(learner.mean), world.cpu_s, first_log)


@dataclass
class _Count:
    n: int = 0
    first: int | None = None


def string_length_error(real_first: Any, nominal_first: Any, string_length: float) -> float:
    """``e_L`` from the hanging ball at the first tick of a real and a nominal rollout (module doc)."""
    def hang(result: Any) -> float:
        return float(np.linalg.norm(result.arrays["ball"][0] - result.arrays["rim"][0]))

    return (hang(real_first) - hang(nominal_first)) / float(string_length)


def within_ranges(profile: Reality, values: dict[str, Any]) -> dict[str, Any]:
    """``values`` clipped to the profile's ranges where it states one (the support of the
    prior: an estimate outside it is the fit absorbing what it does not model)."""
    out = {}
    for path, value in values.items():
        if path in profile.ranges:
            low, high = profile.ranges[path]
            value = np.clip(np.asarray(value, dtype=float), low, high)
            value = float(value) if value.ndim == 0 else value
        out[path] = value
    return out


#: Identified fields whose posterior narrows the re-planning's randomisation (per joint or
#: scalar); the centres of mass keep the profile's range (one swing hardly informs them).
NARROWED = ("links.mass_rel", "friction.coulomb_delta_Nm", "friction.viscous_rel", "motors.torque_constant_rel",
            "string.length_rel")
#: Half-width of a narrowed range, in posterior standard deviations.
POSTERIOR_WIDTH = 2.0
#: Standard deviation of the string length estimate (the tracker's noise over the hanging
#: distance, ~1-2 mm of 0.4 m; measured 3e-4 on drawn realities).
STRING_STD = 0.005


def posterior_profile(base: Reality, values: dict[str, Any], std: dict[str, Any]) -> Reality:
    """The re-planning's randomisation: the identified ``values`` as the profile's values,
    ranges of +-POSTERIOR_WIDTH posterior deviations around them (inside the profile's
    ranges) for :data:`NARROWED` fields, the profile's own ranges for everything else
    (ball mass, sensors, delay, centres of mass: what one rollout does not identify)."""
    ranges = dict(base.ranges)
    for path in NARROWED:
        if path not in values or path not in base.ranges:
            continue
        low, high = base.ranges[path]
        centre = np.asarray(values[path], dtype=float)
        half = POSTERIOR_WIDTH * np.asarray(std.get(path, STRING_STD), dtype=float)
        lo = np.clip(centre - half, low, high)
        hi = np.clip(centre + half, low, high)
        ranges[path] = (np.broadcast_to(lo, np.shape(low)).copy(), np.broadcast_to(hi, np.shape(high)).copy())
    identified = base.with_values(values, None)
    return Reality(f"{base.name}-identified", identified.values, ranges, None,
                   f"{base.name} with the arm and string identified from a real rollout", base.sources, base.origin)


@dataclass
class Adapted:
    """What :func:`identify_then_replan` found and spent."""

    reality: Reality
    theta: np.ndarray
    sim: ProtocolResult
    identified: dict[str, Any]


def identify_then_replan(task: Any, first_real: Any, nominal_first: Any, theta: np.ndarray,
                         profile: Any, hyper: dict[str, Any], seed: int, sim_budget: int) -> Adapted:
    """Steps 2-4 of the method: the identified reality and the policy re-planned on it.

    Parameters
    ----------
    task : BallCupTask
    first_real : EpisodeResult
        The real rollout of ``theta`` (step 1; its ``q``, ``tau``, ``ball``, ``rim`` logs).
    nominal_first : EpisodeResult
        A rollout in the nominal simulation from the same start (its hanging ball).
    theta : ndarray
        The transferred policy.
    profile : reality profile
        Priors of the identification and the values of what is not identified.
    sim_budget : int
        Simulated rollouts the re-planning may use.
    """
    base = resolve_reality(profile)
    assert base is not None
    period = float(task.backend_options()["period"])
    log = EpisodeLog(period, first_real.arrays["q"], first_real.arrays["tau"])
    fit = identify_arm([log], profile=base, delay_ticks=int(base["actuation.delay_ticks"]))
    e_length = string_length_error(first_real, nominal_first, task.config.string_length)
    values = {**{k: v for k, v in fit.values.items() if k in base.values}, "string.length_rel": e_length}
    values = within_ranges(base, values)
    reality = base.with_values(values, None)
    posterior = posterior_profile(base, values, fit.std)
    world = World(task, RealityDraws(posterior, int(seed)).to_dict())
    try:
        sim = power_protocol(world, theta, hyper, seed, sim_budget)
    finally:
        world.close()
    identified = {k: np.asarray(v).round(4).tolist() for k, v in fit.values.items()}
    identified["string.length_rel"] = round(float(e_length), 4)
    return Adapted(reality, sim.mean, sim, identified)


__all__ = ["CONFIRM_NEEDED", "CONFIRM_WINDOW", "NARROWED", "POSTERIOR_WIDTH", "Adapted", "ProtocolResult", "World",
           "identify_then_replan", "posterior_profile", "power_protocol", "string_length_error", "within_ranges"]
