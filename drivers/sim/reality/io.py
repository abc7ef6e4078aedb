"""What lies between the simulated "real" arm and the host: encoders, motors, delay, ball tracker.

:class:`RealityIO` wraps what a simulator reads from and writes to MuJoCo, once
per control period, so that the host sees the arm as it would over the bus:

Actuation (:meth:`RealityIO.actuate`, before the period is simulated)
    * **delay**: the torque acting during period *k* is the command held at
      period *k - d* (``actuation.delay_ticks``; zeros before the first).
    * **torque constants**: the pucks drive motors; each motor's torque is off
      by its own factor ``1 + e_i`` (``motors.torque_constant_rel``), and the
      cable differentials of J2/J3 and J5/J6 mix them, so the joint torque is
      ``tau' = M2JT diag(1 + e) J2MT tau`` with libbarrett's transmission
      (:data:`wamctl.drivers.can.protocol.WAM7_TRANSMISSION`). The command
      stays in ``ctrl`` (clipped to the motors' range as before) and the
      difference ``tau' - tau`` goes into ``qfrc_applied``.
    * **stiction**: each joint's dry-friction level (MuJoCo ``frictionloss``)
      is set for the coming period from the joint speed ``v`` at its start,
      ``F(v) = F_c + F_s exp(-(v / v_s)^2)`` (a Stribeck curve). The friction
      force itself stays MuJoCo's implicit constraint, so however the level
      changes it only ever removes energy: stable at any step, unlike an
      explicit ``-F sign(v)`` torque.

Sensing (:meth:`RealityIO.measure`, after each period)
    * **encoders**: the motor angles ``theta = J2MP q`` are read in counts
      (``CTS`` per revolution), with white noise of ``noise_std_counts``, and
      floored to whole counts when ``quantize`` is on, as the pucks report
      them; joint angles ``q = M2JP theta``. The joint velocity is then what
      the CAN host estimates from such readings: the finite difference,
      low-passed at :data:`HOST_VELOCITY_CUTOFF` (exact discretisation,
      ``dq += (1 - exp(-omega dt)) (dq_raw - dq)``). With neither noise nor
      quantisation the exact joint state is passed through.
    * **ball tracker** (:meth:`RealityIO.ball_position`): samples the ball at
      ``rate_Hz`` (on the control-period grid: a sample is taken at the first
      period end at or after its due time), adds white noise of ``noise_std_m``
      per coordinate, and delivers each sample ``latency_s`` after it was taken;
      the host always sees the newest delivered sample. Before the first
      delivery it sees the ball at rest where it was at the reset (the tracker
      was running before the episode).

Noise is drawn from ``numpy.random.default_rng([reality.noise_seed, k])`` for
the *k*-th reset, so an episode's noise is reproducible and episodes differ.

Pure plant-side effects (torque constants, stiction) are also offered alone
(:meth:`RealityIO.plant`) for a simulator that does its own timing.

Behind the bus (``sensing="pucks"``, the virtual WAM's arm) the layer stops
where the pucks start: :meth:`RealityIO.measure` adds the encoder noise to the
joint angles, mapped through the transmission so that the pucks' own floor to
counts gives exactly ``floor(J2MP q CTS / 2 pi + noise)``, the in-process
reading; it neither quantises (the pucks do) nor estimates the velocity (the
CAN host does, from the counts it receives), and the true joint velocity stays
for the emulator's extrapolation. The actuation delay applies to
:meth:`RealityIO.actuate` (one simulated period per torque pair, the
emulator's ``torque`` pacing); on the wall clock (``clock`` pacing,
:meth:`RealityIO.plant` only) the delay is the bus's own, the time between the
host's position request and its torque frames.
"""
from __future__ import annotations

from collections import deque

import mujoco
import numpy as np

from wamctl.backend import JointState
from wamctl.drivers.can.protocol import WAM7_TRANSMISSION, Transmission

from .profile import Reality

#: Joint-velocity low-pass cut-off of the CAN host [rad/s] (its
#: ``VELOCITY_CUTOFF``): the in-process reality estimates velocities from
#: encoder counts the way the host does (a test keeps the two equal).
HOST_VELOCITY_CUTOFF = 1000.0
#: Where :class:`RealityIO` hands over: to the host in-process, or to the emulated pucks.
SENSING = ("host", "pucks")
#: Time comparisons on the control-period grid [s].
_EPS = 1e-9


class RealityIO:
    """The stateful sensor/actuator layer of one reality on one simulation.

    Parameters
    ----------
    reality : Reality
    model : mujoco.MjModel
        The compiled scene *with* the reality's physical errors applied (its
        ``dof_frictionloss`` of the arm joints is the Coulomb level).
    data : mujoco.MjData
    qpos_adr, dof_adr, ctrl_ids : ndarray of int, shape (7,)
        Addresses of the arm joints' positions and velocities and their motors.
    period : float
        Control period [s].
    ball_position : callable, optional
        Returns the ball's world position [m] from the data as they stand (the
        tracker runs ``mj_kinematics`` first); None: the scene has no ball.
    transmission : Transmission
        Joint/motor maps (default: the 7-DOF WAM's).
    sensing : {"host", "pucks"}
        ``"host"``: :meth:`measure` gives what the CAN host reads (counts floored,
        velocity estimated); ``"pucks"``: the noisy joint angles the emulated
        pucks count (see the module docstring).
    """

    def __init__(self, reality: Reality, model: mujoco.MjModel, data: mujoco.MjData,
                 qpos_adr: np.ndarray, dof_adr: np.ndarray, ctrl_ids: np.ndarray, period: float,
                 ball_position: object = None, transmission: Transmission = WAM7_TRANSMISSION,
                 sensing: str = "host") -> None:
        if sensing not in SENSING:
            raise ValueError(f"sensing must be one of {', '.join(SENSING)}, got {sensing!r}")
        self.sensing = sensing
        self.reality = reality
        self._m, self._d = model, data
        self._qpos_adr, self._dof_adr, self._ctrl_ids = qpos_adr, dof_adr, ctrl_ids
        self.period = float(period)
        self._true_ball = ball_position
        self._resets = 0
        self._rng = np.random.default_rng([reality.noise_seed, 0])
        # actuation
        self.delay_ticks = int(reality["actuation.delay_ticks"])
        self._queue: deque[np.ndarray] = deque()
        e = np.asarray(reality["motors.torque_constant_rel"], dtype=float)
        self._gain: np.ndarray | None = None
        if np.any(e != 0.0):
            self._gain = transmission.m2jt @ np.diag(1.0 + e) @ transmission.j2mt - np.eye(len(e))
        self._coulomb = np.array(model.dof_frictionloss[dof_adr], dtype=float)
        self._stiction = np.asarray(reality["friction.stiction_Nm"], dtype=float)
        self._v_s = np.asarray(reality["friction.stribeck_velocity_rad_s"], dtype=float)
        self._stribeck = bool(np.any(self._stiction > 0.0))
        # encoders
        self._noise_counts = float(reality["encoders.noise_std_counts"])
        self._quantize = bool(reality["encoders.quantize"])
        self.encoders = self._quantize or self._noise_counts > 0.0
        if sensing == "pucks":        # the pucks quantise, the host estimates velocities
            self.encoders = self._noise_counts > 0.0
        cts = float(reality["encoders.counts_per_rev"])
        self._counts_per_rad = transmission.j2mp * (cts / (2.0 * np.pi))            # q -> counts
        self._rad_per_count = transmission.m2jp * (2.0 * np.pi / cts)               # counts -> q
        self._q_prev = np.zeros(len(qpos_adr))
        self._dq_est = np.zeros(len(qpos_adr))
        self._t_prev = 0.0
        # ball tracker
        rate = reality["tracker.rate_Hz"]
        self._sample_dt = None if rate is None else 1.0 / float(rate)
        self._latency = float(reality["tracker.latency_s"])
        self._ball_noise = float(reality["tracker.noise_std_m"])
        self.tracker = not (reality.is_nominal("tracker.rate_Hz") and reality.is_nominal("tracker.latency_s")
                            and reality.is_nominal("tracker.noise_std_m"))
        self._samples: deque[tuple[float, np.ndarray]] = deque()
        self._next_sample = 0.0
        self._seen = np.full(3, np.nan)

    # -- episode boundaries -----------------------------------------------------------------
    def reset(self, t: float) -> None:
        """Start a new episode at time ``t`` [s] from the simulation's current (true) state.

        Call after the simulator's reset and ``mj_forward``, before the first
        :meth:`measure`: clears the delay line (zero torques), restarts the
        velocity estimate from the true velocity, and gives the tracker the ball
        at rest where it is now.
        """
        self._rng = np.random.default_rng([self.reality.noise_seed, self._resets])
        self._resets += 1
        self._queue.clear()
        self._queue.extend(np.zeros(len(self._ctrl_ids)) for _ in range(self.delay_ticks))
        self._m.dof_frictionloss[self._dof_adr] = self._coulomb
        self._d.qfrc_applied[self._dof_adr] = 0.0
        if self.encoders:
            self._q_prev = self._read_encoders(self._d.qpos[self._qpos_adr])
            self._dq_est = np.array(self._d.qvel[self._dof_adr], dtype=float)
            self._t_prev = t
        self._samples.clear()
        self._seen = np.full(3, np.nan)
        if self.tracker and self._true_ball is not None:
            rest = self._true_ball()  # type: ignore[operator]
            if rest is not None:
                self._seen = self._noisy(rest)
            self._next_sample = t

    # -- actuation ----------------------------------------------------------------------------
    def actuate(self, held: np.ndarray) -> np.ndarray:
        """Torque acting in the coming period for the command ``held`` [N m], shape (7,).

        Writes ``ctrl`` (the delayed command) and ``qfrc_applied`` (torque
        constants) and sets the stiction level; returns the command written.
        """
        if self.delay_ticks:
            self._queue.append(held.copy())
            command = self._queue.popleft()
        else:
            command = held
        self._d.ctrl[self._ctrl_ids] = command
        self.plant(command)
        return command

    def plant(self, command: np.ndarray) -> None:
        """Torque-constant errors and the stiction level for ``command`` (no delay)."""
        if self._gain is not None:
            self._d.qfrc_applied[self._dof_adr] = self._gain @ command
        if self._stribeck:
            v = self._d.qvel[self._dof_adr]
            self._m.dof_frictionloss[self._dof_adr] = self._coulomb + self._stiction * np.exp(
                -np.square(v / self._v_s))

    # -- sensing ------------------------------------------------------------------------------
    def measure(self, state: JointState) -> None:
        """Replace the true ``state.q``/``state.dq`` by what the host would read (in place),
        and let the ball tracker sample. Call once per simulated period, after it."""
        if self.tracker and self._true_ball is not None:
            self._track(state.t)
        if not self.encoders:
            return
        if self.sensing == "pucks":
            noise = self._rng.normal(0.0, self._noise_counts, len(self._qpos_adr))
            state.q[:] = state.q + self._rad_per_count @ noise
            return
        dt = state.t - self._t_prev
        if dt <= _EPS:
            state.q[:] = self._q_prev
            state.dq[:] = self._dq_est
            return
        q = self._read_encoders(state.q)
        gain = 1.0 - np.exp(-HOST_VELOCITY_CUTOFF * dt)
        self._dq_est += gain * ((q - self._q_prev) / dt - self._dq_est)
        self._q_prev, self._t_prev = q, state.t
        state.q[:] = q
        state.dq[:] = self._dq_est

    def _read_encoders(self, q_true: np.ndarray) -> np.ndarray:
        counts = self._counts_per_rad @ q_true
        if self._noise_counts > 0.0:
            counts = counts + self._rng.normal(0.0, self._noise_counts, counts.shape)
        if self._quantize:
            counts = np.floor(counts)
        return self._rad_per_count @ counts

    def _noisy(self, position: np.ndarray) -> np.ndarray:
        position = np.array(position, dtype=float)
        if self._ball_noise > 0.0:
            position += self._rng.normal(0.0, self._ball_noise, 3)
        return position

    def _track(self, t: float) -> None:
        if self._sample_dt is None or t + _EPS >= self._next_sample:
            mujoco.mj_kinematics(self._m, self._d)   # the ball where it is now, not one step ago
            true = self._true_ball()  # type: ignore[operator]
            if true is not None:
                self._samples.append((t, self._noisy(true)))
            if self._sample_dt is not None:
                while self._next_sample <= t + _EPS:
                    self._next_sample += self._sample_dt
        while self._samples and self._samples[0][0] + self._latency <= t + _EPS:
            self._seen = self._samples.popleft()[1]

    def ball_position(self) -> np.ndarray | None:
        """The ball as the tracker delivers it to the host [m], shape (3,) (a copy), or
        None without a ball. Only meaningful when :attr:`tracker` is on (otherwise the
        simulator reports the true ball itself)."""
        if self._true_ball is None or not np.all(np.isfinite(self._seen)):
            return None
        return self._seen.copy()

    def describe(self) -> dict[str, object]:
        return {**self.reality.summary(), "resets": self._resets}


__all__ = ["HOST_VELOCITY_CUTOFF", "SENSING", "RealityIO"]
