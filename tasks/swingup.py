"""The underactuated (torque-limited) pendulum swing-up (Atkeson 1994; Kober & Peters 2008, §3.3).

A single joint carries a heavy pendulum that hangs down at θ = 0 and must be
brought to the upright θ = π and held there, quickly and with little torque.
The motor cannot lift the pendulum directly: its torque limit is below the
largest gravity torque m g l, so the policy has to swing away from the target
first and pump energy (a mountain-car-like problem that must stop on top).

Plant (a point mass on a massless rod, viscous joint friction)::

    m l² θ̈ = u − b θ̇ − m g l sin θ,      |u| ≤ u_max

with m = 1 kg, l = 0.5 m, b = 0.05 N m s/rad, g = 9.81 m/s² and
u_max = 3 N m ≈ 0.61 m g l (Atkeson's torque limits were not recovered: these are
the project's choice, with the same property; with this limit a bang-bang swing
needs one swing away, to −1.4 rad, and reaches the top after 1.6 s). Integrated by semi-implicit
Euler at :data:`SIM_DT` (two substeps per control step).

Policy: a 1-DoF DMP on the joint angle with 9 shape parameters and 1 goal
parameter (θ = [w_1 … w_9, g], 10 parameters, as the paper), duration
:data:`DURATION` = 3 s at dt = 0.01 s (T = 300 steps, the whole episode). It is
initialised by imitation (:meth:`wamctl.dmp.DMP.imitate`) of a human-like
demonstration (:func:`demonstration`): swing back to −0.9 rad in 0.6 s, then up
to π by 1.7 s, then hold, built from minimum-jerk segments without regard to the
pendulum's dynamics, so under the torque limit it does not reach the top.
The DMP's reference (q_d, q̇_d, q̈_d), exploration included, is tracked by
inverse-dynamics feed-forward plus PD, clipped to ±u_max::

    u = clip(m l² q̈_d + b q̇_d + m g l sin q_d + K_p (q_d − θ) + K_d (q̇_d − θ̇), ±u_max)

Reward (after Atkeson 1994: penalise the distance from upright, the speed and
the torque), per control step k = 0 … T−1 with e the angle error wrapped to
(−π, π]::

    r_k = −(Δt / D) · (e_{k+1}² + β θ̇_{k+1}² + γ (u_k / u_max)²),   β = 0.05 s², γ = 0.1

so the native return R = Σ_k r_k ∈ [−(π² + …), 0] is minus the time-averaged
cost. As in the paper, "the complete return of the trajectory was transformed
by an exp(·) to ensure positivity": PoWER and RWR get exp(R) (at the last
step, zero before, so every reward-to-go equals it), and the learning curves
plot exp(R) ∈ (0, 1] for every method (1 would be upright and still from t = 0).
"""
from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from wamctl.dmp import DMP
from wamctl.learners.base import PolicyStructure, Sample

from . import EpisodicTask, RolloutResult

#: Plant constants.
MASS = 1.0  # kg
LENGTH = 0.5  # m
DAMPING = 0.05  # N m s / rad
GRAVITY = 9.81  # m / s²
INERTIA = MASS * LENGTH ** 2  # kg m²
GRAVITY_TORQUE = MASS * GRAVITY * LENGTH  # N m, the largest static torque
TORQUE_LIMIT = 3.0  # N m  (≈ 0.61 m g l < GRAVITY_TORQUE: no direct lift)
#: Tracking gains (PD on top of the inverse-dynamics feed-forward).
KP = 30.0  # N m / rad
KD = 2.0  # N m s / rad
#: Episode timing.
DURATION = 3.0  # s
DT = 0.01  # s, DMP and control step
SUBSTEPS = 2  # plant steps per control step
SIM_DT = DT / SUBSTEPS
#: Reward weights.
VELOCITY_WEIGHT = 0.05  # s²
TORQUE_WEIGHT = 0.1
#: Shape parameters of the DMP (plus one goal).
N_BASIS = 9
UPRIGHT = math.pi
#: A swing-up succeeds if it ends this close to upright [rad].
UPRIGHT_TOLERANCE = 0.1


def demonstration(dt: float = DT, duration: float = DURATION) -> tuple[np.ndarray, np.ndarray]:
    """A human-like swing-up demonstration of joint angles, ignoring the dynamics.

    Minimum-jerk from 0 to −0.9 rad in 0.6 s, minimum-jerk from −0.9 rad to π in
    1.1 s, then holding π until ``duration``.

    Returns
    -------
    times : ndarray, shape (N,)
        s.
    angles : ndarray, shape (N,)
        rad.
    """
    times = np.arange(int(round(duration / dt)) + 1) * dt
    segments = [(0.0, 0.6, 0.0, -0.9), (0.6, 1.7, -0.9, UPRIGHT)]
    angles = np.full_like(times, UPRIGHT)
    for t0, t1, q0, q1 in segments:
        inside = (times >= t0) & (times <= t1)
        s = (times[inside] - t0) / (t1 - t0)
        angles[inside] = q0 + (q1 - q0) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)
    return times, angles


def simulate(q_ref: np.ndarray, dq_ref: np.ndarray, ddq_ref: np.ndarray,
             torque_limit: float = TORQUE_LIMIT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track a joint reference on the torque-limited pendulum, from rest hanging down.

    Parameters
    ----------
    q_ref, dq_ref, ddq_ref : ndarray, shape (T+1,)
        Reference angle (rad), velocity (rad/s), acceleration (rad/s²) per
        control step; step k's reference is held over [t_k, t_{k+1}).
    torque_limit : float
        |u| ≤ torque_limit, N m.

    Returns
    -------
    theta, dtheta : ndarray, shape (T+1,)
        The pendulum's angle (rad) and velocity (rad/s) at the control steps.
    torque : ndarray, shape (T,)
        The (clipped) torque applied during each control step, N m.
    """
    steps = len(q_ref) - 1
    theta = np.empty(steps + 1)
    dtheta = np.empty(steps + 1)
    torque = np.empty(steps)
    th, om = 0.0, 0.0
    theta[0], dtheta[0] = th, om
    # Feed-forward per step at once; the PD and the plant are a scalar loop (cheap, sequential).
    feedforward = INERTIA * ddq_ref[:steps] + DAMPING * dq_ref[:steps] + GRAVITY_TORQUE * np.sin(q_ref[:steps])
    qr, dqr, ff = q_ref.tolist(), dq_ref.tolist(), feedforward.tolist()
    sin, h = math.sin, SIM_DT
    for k in range(steps):
        u = ff[k] + KP * (qr[k] - th) + KD * (dqr[k] - om)
        u = torque_limit if u > torque_limit else (-torque_limit if u < -torque_limit else u)
        for _ in range(SUBSTEPS):
            om += h * (u - DAMPING * om - GRAVITY_TORQUE * sin(th)) / INERTIA
            th += h * om
        theta[k + 1], dtheta[k + 1], torque[k] = th, om, u
    return theta, dtheta, torque


def step_rewards(theta: np.ndarray, dtheta: np.ndarray, torque: np.ndarray,
                 torque_limit: float = TORQUE_LIMIT) -> np.ndarray:
    """Native per-step rewards r_k, shape (T,), from a simulated swing (module docstring)."""
    steps = len(torque)
    error = np.angle(np.exp(1j * (np.asarray(theta[1:]) - UPRIGHT)))  # wrapped to (−π, π]
    cost = error ** 2 + VELOCITY_WEIGHT * np.asarray(dtheta[1:]) ** 2 \
        + TORQUE_WEIGHT * (np.asarray(torque) / torque_limit) ** 2
    return -cost / steps


class SwingUpTask(EpisodicTask):
    """The torque-limited swing-up; see the module docstring.

    Parameters
    ----------
    torque_limit : float
        u_max in N m (default :data:`TORQUE_LIMIT`); must stay below m g l for the
        task to be underactuated.
    """

    name: ClassVar[str] = "swingup"
    is_reaching: ClassVar[bool] = False
    default_rollouts: ClassVar[int] = 500

    def __init__(self, torque_limit: float = TORQUE_LIMIT) -> None:
        if not 0 < torque_limit:
            raise ValueError(f"torque_limit must be > 0 N m, got {torque_limit}")
        self.torque_limit = float(torque_limit)
        times, angles = demonstration()
        self.dmp = DMP.imitate(times, angles, n_basis=N_BASIS, dt=DT, cut=False)

    def simulate_params(self, theta: np.ndarray, noise: np.ndarray | None = None,
                        eps_t: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Roll the DMP out with θ (and exploration) and track it; all signals, for plots and tests."""
        ref = self.dmp.rollout(params=theta, noise=noise, eps_t=eps_t, include_goal=True)
        q, dq, ddq = ref.q[:, 0], ref.dq[:, 0], ref.ddq[:, 0]
        th, om, u = simulate(q, dq, ddq, self.torque_limit)
        return {"t": ref.t, "q_ref": q, "theta": th, "dtheta": om, "torque": u,
                "rewards": step_rewards(th, om, u, self.torque_limit)}

    def initial_params(self) -> np.ndarray:
        return self.dmp.get_params(include_goal=True)

    def structure(self) -> PolicyStructure:
        return self.dmp.structure(include_goal=True)

    def rollout(self, sample: Sample) -> RolloutResult:
        """Success: the pendulum ends within :data:`UPRIGHT_TOLERANCE` of upright."""
        signals = self.simulate_params(sample.params, sample.noise, sample.eps_t)
        final_error = abs(float(np.angle(np.exp(1j * (signals["theta"][-1] - UPRIGHT)))))
        upright = final_error < UPRIGHT_TOLERANCE
        return RolloutResult(rewards=signals["rewards"], info={"upright_at_end": upright}, success=upright)

    def positive_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """exp(R) at the last step and 0 before (the paper's transformation of the complete return)."""
        out = np.zeros_like(np.asarray(rewards, dtype=float))
        out[-1] = math.exp(float(np.sum(rewards)))
        return out

    def score(self, rewards: np.ndarray) -> float:
        """exp(R), in (0, 1]: what the paper's Fig. 3 plots."""
        return math.exp(float(np.sum(rewards)))


TASK = SwingUpTask
