"""One Ball-in-a-Cup rollout on any backend: start pose, DMP through the loop, reward.

Per rollout (:meth:`BallCupEpisode.run_episode`):

1. **Start pose, ball at rest.** On a simulator (a backend with ``reset``):
   reset the whole simulation to the DMP's start ``y0`` (the string hangs
   straight and still). Otherwise (the real arm): a jerk-limited
   Ruckig move to ``y0``, then :class:`~wamctl.controllers.PoseHold` (PD with
   integral action, so the unmodelled cup, string and ball do not leave the
   arm a few mrad below ``y0``) until every joint is within
   :attr:`EpisodeSettings.start_tolerance` of ``y0`` and the ball has been
   still for :attr:`EpisodeSettings.ball_still_time` (or
   :attr:`EpisodeSettings.settle_timeout`). The movement starts from there
   with the integral dropped: the arm's state is then the simulator's reset.
2. **The movement.** The DMP stepper is the reference of
   :class:`~wamctl.controllers.JointTracking` (SL gains, inverse-dynamics
   feed-forward from the *arm-only* Pinocchio model: a real controller knows the
   arm, not the string, and feeding MuJoCo's whole ``qfrc_bias``, the string's
   reaction included, back as feed-forward makes the string diverge), under the loop's safety
   limits; then the DMP's goal is held for :attr:`EpisodeSettings.hold` so the
   ball can fly on into (or past) the cup.
3. **The reward** from the logged paths: the ball from ``backend.ball_position()``
   (the only thing read from the backend besides the joints, so a tracker on
   the real arm works the same), the cup from forward kinematics of the
   logged joint angles (:class:`~wamctl.tasks.ballcup.kinematics.CupKinematics`).

A rollout that stops early on a limit (a safety fault, an unstable
simulation) is **failed**: all its rewards are zero, it is never a success,
and its fault is in the result's ``info``. A rollout stopped by a fault that
says nothing about θ (:data:`~wamctl.safety.TRANSIENT_FAULTS`: the host ran
late, replies went missing, the pendant's Shift-idle) is **run again** with
the same θ and exploration, up to :attr:`EpisodeSettings.attempts` times in
all; the lost attempts are listed in ``info["lost_attempts"]``. A fault in the
start phase (the move to ``y0`` and the hold), which runs no parameters, is
retried whatever it was (but Ctrl-C). On the WAM the
fault demoted the safety puck, so each new attempt waits for the operator's
Shift+Activate. A rollout the operator stops (Ctrl-C: the loop brings the
arm to rest) raises ``KeyboardInterrupt`` instead: it is not stored.

Reward for the learner
----------------------
The policy has T = ``dmp.n_steps`` steps, the episode K = T + hold ticks. The
learner gets the T per-step rewards with everything earned during the hold
booked on the last step T − 1: a ball caught after the movement ended was
caused by all of it (its reward-to-go is the return at every step).
"""
from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from wamctl import robot
from wamctl.backend import Backend, JointState
from wamctl.controllers import Controller, JointTracking
from wamctl.dmp import DMP
from wamctl.dynamics import ArmDynamics
from wamctl.episodes import EpisodeResult
from wamctl.errors import BackendError, SafetyFault
from wamctl.loop import ControlLoop, EpisodeLog, LoopResult
from wamctl.safety import INTERRUPTED, TRANSIENT_FAULTS, Fault, SafetyLimits

from .kinematics import CupKinematics
from .reward import ALPHA, ball_in_cup, rewards, rim_crossing
from .scene import BallCupConfig
from .world import TorqueNoise, WorldNoise, perturb_start

if TYPE_CHECKING:
    from wamctl.store import Demonstration

#: Logged trajectories are stored in single precision (µrad resolution is plenty).
LOG_DTYPE = np.float32


log = logging.getLogger(__name__)


def _warn(message: str) -> None:
    """The operator's messages when nobody asked for them elsewhere: a warning of this module."""
    log.warning("%s", message)


@dataclass(frozen=True)
class EpisodeSettings:
    """How a rollout is run.

    Attributes
    ----------
    hold : float
        Time the DMP's goal is held after the movement [s] (the ball flies on).
    kp, kd : tuple of 7 floats or None
        Tracking gains [N m/rad], [N m s/rad] (None: SL's ``KP_SL``/``KD_SL``).
    ball_still_speed : float
        Hardware start: the ball counts as still below this mean speed [m/s]
        over ``ball_still_time`` (:func:`ball_is_still`).
    ball_still_time : float
        Hardware start: ... for this long [s].
    settle_timeout : float
        Hardware start: give up waiting for a still ball after this long [s].
    start_tolerance : float
        Hardware start: every joint within this of ``y0`` before the movement [rad].
    attempts : int
        Tries per rollout when transient faults stop it (1: never retry).
    alpha : float
        Reward scaling α [1/m²] (Kober & Peters: 100).
    """

    hold: float = 1.0
    kp: tuple[float, ...] | None = None
    kd: tuple[float, ...] | None = None
    ball_still_speed: float = 0.02
    ball_still_time: float = 0.5
    settle_timeout: float = 15.0
    start_tolerance: float = 1e-3
    attempts: int = 3
    alpha: float = ALPHA

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hold) and self.hold >= 0):
            raise ValueError(f"EpisodeSettings.hold must be >= 0 s, got {self.hold!r}")
        if not (isinstance(self.attempts, int) and self.attempts >= 1):
            raise ValueError(f"EpisodeSettings.attempts must be an integer >= 1, got {self.attempts!r}")
        if not (math.isfinite(self.start_tolerance) and self.start_tolerance > 0):
            raise ValueError(f"EpisodeSettings.start_tolerance must be > 0 rad, got {self.start_tolerance!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def ball_is_still(positions: np.ndarray, speed: float, duration: float) -> bool:
    """Whether a ball tracked at ``positions`` (n, 3) [m], evenly over ``duration`` [s],
    hangs still: the mean positions of four consecutive quarters of the window move
    slower than ``speed`` [m/s] from one quarter to the next.

    Averaging is the point: a real tracker's noise (0.5-2 mm per sample, the ``lab``
    reality) differentiated over one 2 ms tick reads as ~0.5 m/s of "speed", and the
    old per-tick test never let a noisy start begin; over a quarter of the default
    0.5 s window (62 ticks, or 12 readings of a 100 Hz tracker) 2 mm of noise moves
    the mean by ~0.6 mm, ~0.01 m/s. A 40 cm string pendulum (period 1.27 s) swinging
    at a peak speed v moves a quarter's mean by up to ~0.9 v x 0.125 s, so one swinging
    faster than about 0.022 m/s is not still at the default 0.02 m/s.
    """
    points = np.asarray(positions, dtype=float).reshape(-1, 3)
    if points.shape[0] < 8 or not np.all(np.isfinite(points)):
        return False
    means = np.array([block.mean(axis=0) for block in np.array_split(points, 4)])
    step = duration / 4.0
    return float(np.max(np.linalg.norm(np.diff(means, axis=0), axis=1))) / step < speed


class BallCupEpisode:
    """Runs Ball-in-a-Cup rollouts of a DMP on an opened backend.

    Parameters
    ----------
    backend : Backend
        Opened; must report the ball (``ball_position()`` not None).
    dmp : DMP
        The imitated primitive (7 joints, ``dt`` = the backend's period).
    config : BallCupConfig, optional
        The cup geometry (must match the scene the backend simulates, or the
        real cup on the arm).
    settings : EpisodeSettings, optional
    dynamics : ArmDynamics, optional
        Arm-only model for the feed-forward and the cup kinematics.
    limits : SafetyLimits, optional
        The loop's safety limits (default from :mod:`wamctl.robot`).
    notify : callable, optional
        Receives a sentence for the operator when an attempt is lost (default: a
        warning through this module's logger, ``logging.getLogger(__name__)``).
    world_noise : WorldNoise, optional
        The simulated lab's noise (:mod:`~wamctl.tasks.ballcup.world`), applied to
        rollouts that get a ``world_seed``; needs a simulator (``reset``).
    """

    def __init__(self, backend: Backend, dmp: DMP, config: BallCupConfig | None = None,
                 settings: EpisodeSettings | None = None, dynamics: ArmDynamics | None = None,
                 limits: SafetyLimits | None = None,
                 notify: Callable[[str], None] | None = None,
                 world_noise: WorldNoise | None = None) -> None:
        if dmp.n_dims != robot.N_JOINTS:
            raise ValueError(f"the Ball-in-a-Cup DMP needs {robot.N_JOINTS} dimensions, got {dmp.n_dims}")
        if not math.isclose(dmp.dt, backend.period, rel_tol=1e-9):
            raise ValueError(f"DMP step {dmp.dt} s differs from the control period {backend.period} s")
        self.backend = backend
        self.dmp = dmp
        self.config = config or BallCupConfig()
        self.settings = settings or EpisodeSettings()
        self.dynamics = dynamics or ArmDynamics()
        self.cup = CupKinematics(self.config, self.dynamics)
        self.limits = limits
        self.loop = ControlLoop(backend, self.dynamics, limits)
        self.hold_ticks = int(round(self.settings.hold / backend.period))
        self.n_ticks = dmp.n_steps + self.hold_ticks
        self._gains: dict[str, Any] = {k: np.asarray(v, dtype=float) for k, v in
                                       (("kp", self.settings.kp), ("kd", self.settings.kd)) if v is not None}
        self._ball = np.full((self.n_ticks + 1, 3), np.nan)
        self.notify = notify or _warn
        if world_noise is not None and not callable(getattr(backend, "reset", None)):
            raise ValueError(f"world noise is simulated; backend {backend.name!r} is a real world "
                             f"(it has no reset)")
        self.world_noise = world_noise

    # -- start ------------------------------------------------------------------------------
    def go_to_start(self, rng: np.random.Generator | None = None) -> dict[str, Any]:
        """Bring the arm to ``dmp.y0`` with the ball hanging still; returns what was done.

        With world noise and a generator ``rng`` (a simulator only), the start is
        jittered and the ball sways (:func:`~wamctl.tasks.ballcup.world.perturb_start`).
        """
        backend = self.backend
        backend.open()
        reset = getattr(backend, "reset", None)
        if callable(reset):  # a simulator: start afresh
            # A fresh start: the arm is limp for no time while the simulation is
            # reset, and a new loop is made, so nothing of the previous rollout (the
            # last command the torque-rate check compares with) carries over.
            backend.deactivate()
            if rng is not None and self.world_noise is not None:
                perturb_start(backend, self.dmp.y0, self.world_noise, rng)
            else:
                reset(self.dmp.y0)
            self.loop = ControlLoop(backend, self.dynamics, self.limits)
            return {"start": "reset"}
        from wamctl.moves import move_to

        moved = move_to(backend, self.dmp.y0, loop=self.loop)
        moved.loop.raise_for_fault()
        waited = self._wait_for_still_ball()
        return {"start": "move", "move_s": round(moved.move.duration, 3), "settle_s": round(waited, 3)}

    def _wait_for_still_ball(self) -> float:
        """Hold y0 (with integral action) until the arm is there and the ball is
        still; returns the time waited [s]."""
        from wamctl.controllers import PoseHold

        period, s = self.backend.period, self.settings
        hold = PoseHold(self.dynamics, self.dmp.y0, **self._gains)
        needed = max(1, int(round(s.ball_still_time / period)))
        limit = int(math.ceil(s.settle_timeout / period))
        state: dict[str, Any] = {"last": None, "still": 0, "q": None}   # still: ticks in a row
        window: collections.deque[np.ndarray] = collections.deque(maxlen=needed)

        def watch(tick: int, joints: JointState) -> None:
            state["q"] = joints.q
            position = self.backend.ball_position()
            if position is None or not np.all(np.isfinite(position)):
                window.clear()
            else:
                window.append(np.array(position, dtype=float))
            full = len(window) == needed
            state["still"] = needed if full and ball_is_still(np.asarray(window), s.ball_still_speed,
                                                              s.ball_still_time) else 0
            state["last"] = None if position is None else np.array(position, dtype=float)

        # run in chunks so the wait can end as soon as the ball is still; the
        # integral carries over the chunks (one controller, reset only once)
        chunk = needed
        waited = 0
        told = False
        depth = 0.0
        while waited < limit:
            self.loop.run(hold, chunk, on_tick=watch).raise_for_fault()
            hold.keep_integral = True
            waited += chunk
            depth = self._ball_depth(state["q"], state["last"])
            hanging = depth >= 0.5 * self.config.string_length
            if not hanging and not told and math.isfinite(depth):
                self.notify(f"the ball is not hanging below the cup (it is {100 * -depth:+.1f} cm above "
                            f"the cup's bottom): take it out of the cup and let it hang")
                told = True
            if state["still"] >= needed and hanging and \
                    float(np.max(np.abs(hold.error))) <= s.start_tolerance:
                return waited * period
        worst = int(np.argmax(np.abs(hold.error)))
        raise BackendError(f"the arm did not settle at the start pose within {s.settle_timeout} s: "
                           f"J{worst + 1} is {1e3 * hold.error[worst]:+.2f} mrad from y0 (tolerance "
                           f"{1e3 * s.start_tolerance:.2f} mrad), the ball "
                           f"{'still' if state['still'] >= needed else 'moving'} (still below "
                           f"{s.ball_still_speed} m/s for {s.ball_still_time} s needed) and "
                           f"{100 * depth:.1f} cm below the cup's bottom (at least "
                           f"{50 * self.config.string_length:.0f} cm needed); take the ball out of "
                           f"the cup, steady it by hand, check the ball tracker or raise start_tolerance")

    def _ball_depth(self, q: np.ndarray | None, ball: np.ndarray | None) -> float:
        """How far the ball is below the cup's bottom [m] (negative: above; -inf: unknown)."""
        if q is None or ball is None or not np.all(np.isfinite(ball)):
            return -math.inf
        bottom = self.cup.path(np.asarray(q, dtype=float)[None, :]).bottom[0]
        return float(bottom[2] - ball[2])

    # -- one rollout -------------------------------------------------------------------------
    def run_episode(self, params: np.ndarray, *, noise: np.ndarray | None = None,
                    eps_t: np.ndarray | None = None, world_seed: int | None = None,
                    observer: Callable[[int, JointState], None] | None = None) -> EpisodeResult:
        """Execute DMP weights ``params``, shape (7 · n_basis,), once; see the module docstring.

        ``noise`` (T, 7) and ``eps_t`` (T, n_params) are per-step exploration of
        learners that use it (see :meth:`wamctl.dmp.DMP.rollout`). ``world_seed``
        seeds the world noise (if the runner has any; None: an exact world). An
        attempt that is repeated repeats its world too. ``observer`` is called after
        every tick of the movement and the hold (e.g. to render frames; a lost
        attempt's ticks included).

        Raises
        ------
        SafetyFault
            The start (move, hold) was stopped in every attempt.
        BackendError
            Transient faults stopped the movement in every attempt; the
            operator did not re-activate; no ball position.
        KeyboardInterrupt
            The operator stopped the rollout (Ctrl-C).
        """
        settings = self.settings
        lost: list[dict[str, Any]] = []
        noisy = world_seed is not None and self.world_noise is not None
        for attempt in range(1, settings.attempts + 1):
            rng = np.random.default_rng(world_seed) if noisy else None
            try:
                start_info = self.go_to_start(rng)
            except SafetyFault as err:
                # the start (move, hold) runs no parameters: whatever stopped it says
                # nothing about θ (a limit tripped there, e.g. by a glitch, is retried too)
                if err.fault.quantity == INTERRUPTED or attempt == settings.attempts:
                    raise
                self._lose(lost, "start", err.fault, attempt)
                continue
            result, log = self._movement(params, noise, eps_t, observer, rng)
            fault = result.fault
            if fault is None or fault.quantity not in TRANSIENT_FAULTS:
                break
            self._lose(lost, "movement", fault, attempt)
            if attempt == settings.attempts:
                raise BackendError(f"the rollout was stopped {settings.attempts} times in a row by "
                                   f"faults that are not the motion's (last: {fault.message}); "
                                   f"check the host's real-time setup and the bus, then resume")
        if result.fault is not None and result.fault.quantity == INTERRUPTED:
            # the operator stopped the arm (Ctrl-C): not an outcome of θ, never data
            raise KeyboardInterrupt(result.fault.message)
        n = log.n
        q = log.q[:n]
        ball_path = self._ball[:n].copy()
        cup = self.cup.path(q)
        info: dict[str, Any] = {"ticks": n, "stats": result.stats.as_dict(), **start_info,
                                "world_seed": world_seed if noisy else None}
        if lost:
            info["lost_attempts"] = lost
        failed = result.fault is not None
        if result.fault is not None:
            info["fault"] = result.fault.as_dict()
            info["fault_record"] = result.record.to_dict()
            per_tick = np.zeros(self.n_ticks)
            success = False
            crossing = None
        else:
            per_tick = rewards(ball_path, cup.rim, self.settings.alpha)
            crossing = rim_crossing(ball_path, cup.rim)
            success = ball_in_cup(ball_path[-1], cup.bottom[-1], cup.axis[-1],
                                  self.config.cup_depth, self.config.cup_inner_radius)
        if crossing is not None:
            info.update(crossing_tick=crossing.tick, miss_m=round(crossing.miss_distance, 5))
        info["ball_above_rim_max_m"] = (round(float(np.nanmax(ball_path[:, 2] - cup.rim[:, 2])), 4)
                                        if n and np.isfinite(ball_path[:, 2]).any() else None)
        rewards_full = np.zeros(self.n_ticks)
        rewards_full[: per_tick.size] = per_tick[: self.n_ticks]
        learner = self.learner_rewards(rewards_full)
        arrays = {"t": log.t[:n].copy(), "q": q.astype(LOG_DTYPE), "dq": log.dq[:n].astype(LOG_DTYPE),
                  "tau": log.tau[:n].astype(LOG_DTYPE), "ball": ball_path.astype(LOG_DTYPE),
                  "rim": cup.rim.astype(LOG_DTYPE)}
        return EpisodeResult(rewards=rewards_full, learner_rewards=learner, success=bool(success),
                             arrays=arrays, info=info, failed=failed)

    def _movement(self, params: np.ndarray, noise: np.ndarray | None, eps_t: np.ndarray | None,
                  observer: Callable[[int, JointState], None] | None,
                  rng: np.random.Generator | None = None) -> tuple[LoopResult, EpisodeLog]:
        """The DMP through the loop, then the goal held; the ball logged every tick."""
        backend = self.backend
        if backend.ball_position() is None:
            raise BackendError(f"backend {backend.name!r} reports no ball position; Ball-in-a-Cup "
                               f"needs one (sim: a scene with a body 'ball'; can: --ball-udp)")
        reference = self.dmp.stepper(np.asarray(params, dtype=float), noise=noise, eps_t=eps_t)
        controller: Controller = JointTracking(self.dynamics, reference, **self._gains)
        if rng is not None and self.world_noise is not None:
            controller = TorqueNoise(controller, self.world_noise.torque, rng)
        log = EpisodeLog.allocate(self.n_ticks)
        ball = self._ball
        ball[:] = np.nan
        lockstep = backend.lockstep
        # A lockstep write() advances the state to tick k+1 before on_tick(k) runs,
        # so the ball read there belongs to row k+1; on a free-running backend it is
        # the latest tracker sample, i.e. row k.
        ball[0] = backend.ball_position()

        def record_ball(tick: int, state: JointState) -> None:
            ball[tick + 1 if lockstep else tick] = backend.ball_position()
            if observer is not None:
                observer(tick, state)

        return self.loop.run(controller, self.n_ticks, on_tick=record_ball, log=log), log

    def _lose(self, lost: list[dict[str, Any]], phase: str, fault: Fault, attempt: int) -> None:
        """Note an attempt lost to a transient fault and tell the operator."""
        lost.append({"attempt": attempt, "phase": phase, **fault.as_dict()})
        self.notify(f"attempt {attempt}/{self.settings.attempts} of this rollout lost in the {phase} "
                    f"({fault.message}); running the same parameters again")

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """The identity: Kober's reward is already in [0, 1] (an improper probability)."""
        return np.asarray(rewards, dtype=float)

    def learner_rewards(self, per_tick: np.ndarray) -> np.ndarray:
        """(K,) episode rewards → (T,) policy-step rewards, the hold booked on step T − 1."""
        T = self.dmp.n_steps
        out = np.array(per_tick[:T], dtype=float)
        out[-1] += float(np.sum(per_tick[T:]))
        return out





def simulated_episode(demo: str | Path | Demonstration | None = None, hold: float = 1.0,
                      physics_dt: float | None = None, world_noise: WorldNoise | None = None,
                      ) -> tuple[BallCupEpisode, Demonstration]:
    """A lockstep simulator of the demonstration's scene and its episode runner.

    Parameters
    ----------
    demo : path or wamctl.store.Demonstration, optional
        Default: the built-in demonstration (``tasks/ballcup/demo.npz``).
    hold : float
        [s], see :class:`EpisodeSettings`.
    physics_dt : float, optional
        MuJoCo step [s] (default the scene's).
    world_noise : WorldNoise, optional

    Returns
    -------
    episode : BallCupEpisode
        On an opened sim backend (``episode.backend``; close it when done).
    demonstration : wamctl.store.Demonstration
    """
    from wamctl.backend import create_backend
    from wamctl.store import Demonstration

    from . import DEFAULT_DEMO
    from .scene import scene_options

    if not isinstance(demo, Demonstration):
        demo = Demonstration.load(Path(demo) if demo is not None else DEFAULT_DEMO)
    dmp = DMP.from_dict(demo.dmp)
    scene = dict(demo.meta.get("scene") or {})
    if physics_dt is not None:
        scene["physics_dt"] = physics_dt
    config = BallCupConfig.from_dict(scene) if scene else BallCupConfig()
    backend = create_backend("sim", period=dmp.dt, realtime=False, scene=scene_options(config))
    backend.open()
    return BallCupEpisode(backend, dmp, config, EpisodeSettings(hold=hold), world_noise=world_noise), demo


__all__ = ["BallCupEpisode", "EpisodeSettings", "simulated_episode"]
