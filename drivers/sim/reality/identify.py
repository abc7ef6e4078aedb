"""Identifying a few reality parameters from logged joint trajectories (pure functions).

The host logs, per control tick, the measured joint angles ``q`` and the
commanded torques ``tau`` (the CAN episode log has ``t/q/dq/tau/ball``). The
arm's nominal model (:class:`wamctl.dynamics.ArmDynamics`, Pinocchio) predicts
the torque each measured motion needs; the *residual* between command and
prediction is, to first order, linear in the errors a reality profile states:

.. math::

    \\tau_{cmd}(t - d) - \\tau_{nom}(q, \\dot q, \\ddot q)
      = \\sum_k e_k\\, Y_k \\pi_k
      + \\sum_{k,a} \\delta_{k,a}\\, Y_k \\frac{\\partial \\pi_k}{\\partial c_a}
      + F_c \\circ \\operatorname{sign}(\\dot q) + \\Delta b \\circ \\dot q
      - \\sum_i \\epsilon_i\\, M2JT_{:,i} (J2MT\\, \\tau_{cmd})_i

with ``tau_nom`` the nominal model's inverse dynamics including its viscous
and dry friction (``D dq + F_0 sign(dq)``, the MJCF ``damping`` and ``frictionloss``),
``Y_k`` the columns of link *k* in Pinocchio's joint-torque regressor,
``pi_k`` its nominal inertial parameters (m, m c, I_O), ``e_k`` the relative
mass error (``pi_k' = (1 + e_k) pi_k``), ``delta_k`` the COM offset, ``F_c`` and
``Delta b`` the added Coulomb and viscous friction, ``epsilon_i`` the torque
constant errors of the pucks, and ``d`` the (known) actuation delay in ticks. (The
torque-constant term is exact when multiplying the *applied* torque; on the
left it is the command, so the fit sees ``tau' = (I + E) tau``, first order.)

:func:`identify_arm` solves this for all parameters at once as a Bayesian
linear regression: a Gaussian prior per parameter with the mean and standard
deviation of a uniform draw from the profile's range (so a parameter the data
do not inform stays at what the profile expects instead of absorbing noise:
the mass of a link and the torque constant of the motor that lifts it are
nearly collinear under gravity, and on the light wrist the command is mostly
friction, which a torque-constant error scales alike), and white torque noise
of a deviation estimated per joint. A joint's equation is used only while it
moves (``min_speed``): at rest its friction is the unknown static force.
Velocities and accelerations come from the measured angles by a zero-phase
Savitzky-Golay filter (local quadratic fits over ``window`` ticks), which
suppresses encoder quantisation before it is differentiated twice; the
commands pass through the same filter, so both sides of the equation see the
same band.

This is the identification step of the adaptation design in
:mod:`wamctl.drivers.sim.reality.adapt`; its inputs are exactly what the
host logs on the real arm.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from wamctl.drivers.can.protocol import WAM7_TRANSMISSION, Transmission
from wamctl.dynamics import ArmDynamics
from wamctl.robot import N_JOINTS

from .profile import Reality

#: Parameter blocks, in the order of the regression's columns.
BLOCKS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("links.mass_rel", (N_JOINTS,)),
    ("links.com_offset_m", (N_JOINTS, 3)),
    ("friction.coulomb_delta_Nm", (N_JOINTS,)),
    ("friction.viscous_delta_Nms", (N_JOINTS,)),
    ("motors.torque_constant_rel", (N_JOINTS,)),
)
#: Prior standard deviation of a parameter without a range in the profile.
DEFAULT_PRIOR_STD = {"links.mass_rel": 0.1, "links.com_offset_m": 0.01, "friction.coulomb_delta_Nm": 0.2,
                     "friction.viscous_delta_Nms": 0.5, "motors.torque_constant_rel": 0.05}


@dataclass(frozen=True)
class EpisodeLog:
    """One logged trajectory: control period [s], measured angles ``q`` (K, 7) [rad]
    and commanded torques ``tau`` (K, 7) [N m], one row per tick."""

    period: float
    q: np.ndarray
    tau: np.ndarray

    @classmethod
    def from_record(cls, record: Any, period: float) -> EpisodeLog:
        """From anything with ``q`` and ``tau`` arrays (a rollout record's log)."""
        return cls(float(period), np.asarray(record["q"], dtype=float), np.asarray(record["tau"], dtype=float))


@dataclass(frozen=True)
class Identified:
    """Result of :func:`identify_arm`.

    Attributes
    ----------
    values : dict
        ``path -> estimate`` in reality-profile units (``friction.viscous_rel``
        relative to the nominal damping, plus the absolute
        ``friction.viscous_delta_Nms``).
    std : dict
        Posterior standard deviations, same keys and shapes.
    residual_rms : ndarray, shape (7,)
        Torque residual per fitted joint after the fit [N m] (NaN: not fitted).
    prior_rms : ndarray, shape (7,)
        ... before it (the nominal model) [N m].
    samples : int
        Equations used.
    """

    values: dict[str, Any]
    std: dict[str, Any]
    residual_rms: np.ndarray
    prior_rms: np.ndarray
    samples: int

    def to_reality(self, base: Reality) -> Reality:
        """``base`` with the identified fields replaced (for re-planning in simulation)."""
        keep = {k: v for k, v in self.values.items() if k in base.values}
        return base.with_values(keep, base.seed)


def savitzky_golay(x: np.ndarray, dt: float, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed ``x``, its first and second derivative, by local quadratic least squares.

    Parameters
    ----------
    x : ndarray, shape (K, n)
    dt : float
        Sample spacing [s].
    window : int
        Odd number of samples per local fit; the ``window // 2`` samples at each
        end have no centred fit and are returned as NaN.

    Returns
    -------
    x_s, dx, ddx : ndarray, shape (K, n)
    """
    if window < 5 or window % 2 == 0:
        raise ValueError(f"window must be odd and >= 5, got {window}")
    half = window // 2
    s = np.arange(-half, half + 1, dtype=float)
    basis = np.vander(s, 3, increasing=True)            # 1, s, s^2
    coef = np.linalg.pinv(basis)                        # (3, window): polynomial coefficients
    out = []
    for order, scale in ((0, 1.0), (1, 1.0 / dt), (2, 2.0 / dt ** 2)):
        kernel = coef[order][::-1] * scale
        y = np.full_like(x, np.nan, dtype=float)
        for j in range(x.shape[1]):
            y[half:len(x) - half, j] = np.convolve(x[:, j], kernel, mode="valid")
        out.append(y)
    return out[0], out[1], out[2]


def _com_columns(inertia: pin.Inertia, step: float = 1e-6) -> np.ndarray:
    """d pi / d c (10, 3): how the inertial parameters about the link frame move with the COM."""
    cols = np.empty((10, 3))
    for a in range(3):
        shift = np.zeros(3)
        shift[a] = step
        plus = pin.Inertia(inertia.mass, inertia.lever + shift, inertia.inertia).toDynamicParameters()
        minus = pin.Inertia(inertia.mass, inertia.lever - shift, inertia.inertia).toDynamicParameters()
        cols[:, a] = (plus - minus) / (2 * step)
    return cols


def _prior(profile: Reality | None, damping: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean and standard deviation of every parameter: those of a uniform draw
    from the profile's range (its midpoint; width / sqrt 12), else zero and
    :data:`DEFAULT_PRIOR_STD`."""
    means, stds = [], []
    for path, shape in BLOCKS:
        source = "friction.viscous_rel" if path == "friction.viscous_delta_Nms" else path
        if profile is not None and source in profile.ranges:
            low, high = profile.ranges[source]
            mean, std = 0.5 * (low + high), (high - low) / np.sqrt(12.0)
            if path == "friction.viscous_delta_Nms":
                mean, std = mean * damping, std * damping
        else:
            mean, std = np.zeros(shape), np.full(shape, DEFAULT_PRIOR_STD[path])
        means.append(np.broadcast_to(mean, shape).ravel())
        stds.append(np.broadcast_to(std, shape).ravel())
    return np.concatenate(means), np.maximum(np.concatenate(stds), 1e-9)


def identify_arm(logs: Sequence[EpisodeLog], *, profile: Reality | None = None, window: int = 31,
                 delay_ticks: int = 0, joints: Sequence[int] = (0, 1, 2, 3),
                 dynamics: ArmDynamics | None = None, transmission: Transmission = WAM7_TRANSMISSION,
                 stride: int = 2, min_speed: float = 0.05) -> Identified:
    """Fit mass, COM, friction and torque-constant errors to logged trajectories.

    Parameters
    ----------
    logs : sequence of EpisodeLog
        Trajectories that excite the arm (the more poses, speeds and
        accelerations, the better conditioned; a ball-in-a-cup swing is one).
    profile : Reality, optional
        Its ranges set the prior standard deviations (see module doc).
    window : int
        Savitzky-Golay window [ticks] (31 = 62 ms at 500 Hz).
    delay_ticks : int
        The actuation delay [ticks] (known from the bus timing; a one-tick shift
        is invisible through a 62 ms filter, so it is not fitted).
    joints : sequence of int
        Joints whose torque equations are fitted (0-based). Default J1..J4: the
        wrist's commands are mostly friction whose transition through zero speed
        a sign() model misfits, which a fit then blames on the torque constants;
        the wrist links still enter as loads of J1..J4, and the wrist's own
        friction and torque constants stay at their prior.
    dynamics : ArmDynamics, optional
        The nominal arm model (default: the packaged WAM).
    stride : int
        Use every ``stride``-th sample (neighbours are strongly correlated).
    min_speed : float
        A joint's equation is used only while the joint moves faster than this
        [rad/s] (sticking and reversals are left out).

    Returns
    -------
    Identified
    """
    dyn = dynamics or ArmDynamics()
    model = copy.deepcopy(dyn.model)
    data = model.createData()
    pis = [model.inertias[k + 1].toDynamicParameters() for k in range(N_JOINTS)]
    dpis = [_com_columns(model.inertias[k + 1]) for k in range(N_JOINTS)]
    damping = np.asarray(dyn.damping, dtype=float)
    # the nominal model's own dry friction (MJCF frictionloss, which Pinocchio parses into
    # model.friction): the fit is of the *added* Coulomb level, as a profile states it
    coulomb = np.asarray(model.friction, dtype=float)
    half = window // 2
    use = np.zeros(N_JOINTS, dtype=bool)
    use[list(joints)] = True
    blocks_A, blocks_r, blocks_j = [], [], []
    for log in logs:
        q_s, dq, ddq = savitzky_golay(np.asarray(log.q, dtype=float), log.period, window)
        # the command through the same filter: the motion it causes is seen only through it
        tau, _, _ = savitzky_golay(np.asarray(log.tau, dtype=float), log.period, window)
        for i in range(2 * half + delay_ticks, len(q_s) - half, stride):
            # a joint's equation only while it moves: near zero speed its friction is the
            # (unknown) static force, and the smoothed speed's sign is unreliable
            rows = use & (np.abs(dq[i]) > min_speed)
            if not rows.any():
                continue
            Y = pin.computeJointTorqueRegressor(model, data, q_s[i], dq[i], ddq[i])
            nominal = pin.rnea(model, data, q_s[i], dq[i], ddq[i]) + damping * dq[i] + coulomb * np.sign(dq[i])
            command = tau[i - delay_ticks]
            motor = transmission.j2mt @ command
            A_i = np.hstack([np.column_stack([Y[:, 10 * k:10 * k + 10] @ pis[k] for k in range(N_JOINTS)]),
                             np.hstack([Y[:, 10 * k:10 * k + 10] @ dpis[k] for k in range(N_JOINTS)]),
                             np.diag(np.sign(dq[i])), np.diag(dq[i]),
                             -transmission.m2jt * motor[None, :]])   # column i: -M2JT[:, i] (J2MT tau)_i
            blocks_A.append(A_i[rows])
            blocks_r.append((command - nominal)[rows])
            blocks_j.append(np.flatnonzero(rows))
    if not blocks_A:
        raise ValueError("no usable samples: the logs are shorter than the filter window or the "
                         "joints never move")
    A, r, joint = np.vstack(blocks_A), np.concatenate(blocks_r), np.concatenate(blocks_j)
    prior_mean, prior_std = _prior(profile, damping)
    theta, cov, _sigma = _map_fit(A, r, joint, prior_mean, prior_std, N_JOINTS)
    resid = r - A @ theta
    values: dict[str, Any] = {}
    std: dict[str, Any] = {}
    offset = 0
    sd = np.sqrt(np.diag(cov))
    for path, shape in BLOCKS:
        size = int(np.prod(shape))
        values[path] = theta[offset:offset + size].reshape(shape)
        std[path] = sd[offset:offset + size].reshape(shape)
        offset += size
    with np.errstate(divide="ignore", invalid="ignore"):
        values["friction.viscous_rel"] = np.where(damping > 0, values["friction.viscous_delta_Nms"] / damping, 0.0)
        std["friction.viscous_rel"] = np.where(damping > 0, std["friction.viscous_delta_Nms"] / damping, 0.0)
    per_joint = np.array([np.sqrt(np.mean(resid[joint == j] ** 2)) if np.any(joint == j) else np.nan
                          for j in range(N_JOINTS)])
    before = np.array([np.sqrt(np.mean(r[joint == j] ** 2)) if np.any(joint == j) else np.nan
                       for j in range(N_JOINTS)])
    return Identified(values, std, per_joint, before, len(resid))


def _map_fit(A: np.ndarray, r: np.ndarray, joint: np.ndarray, prior_mean: np.ndarray, prior_std: np.ndarray,
             n_joints: int, iterations: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MAP estimate with a Gaussian prior and white noise per joint (each equation's
    joint in ``joint``; the deviations re-estimated from the residuals)."""
    sigma = np.full(n_joints, max(float(np.std(r)), 1e-6))
    theta = np.zeros(A.shape[1])
    precision = np.diag(1.0 / prior_std ** 2)
    cov = np.diag(prior_std ** 2)
    for _ in range(iterations):
        w = 1.0 / sigma[joint] ** 2
        H = A.T @ (A * w[:, None]) + precision
        cov = np.linalg.inv(H)
        theta = cov @ (A.T @ (w * r) + precision @ prior_mean)
        resid = r - A @ theta
        sigma = np.array([max(float(np.sqrt(np.mean(resid[joint == j] ** 2))), 1e-6) if np.any(joint == j)
                          else 1.0 for j in range(n_joints)])
    return theta, cov, sigma


__all__ = ["BLOCKS", "EpisodeLog", "Identified", "identify_arm", "savitzky_golay"]
