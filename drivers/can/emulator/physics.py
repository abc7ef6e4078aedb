"""What the virtual WAM needs from a simulated arm, and the simplest arm that has it.

:class:`ArmPhysics` is the interface; :class:`HeldArm` goes exactly where it is
put (protocol tests, where the reported counts must be predictable to the
count); the MuJoCo arm is :class:`wamctl.drivers.sim.arm.MujocoArm`.

The pucks give the arm joint torques ``tau`` [N m] and, for pucks that are
idle, the damping their braking motors add to each joint [N m s/rad]
(:meth:`wamctl.drivers.can.emulator.pucks.PuckBoard.joint_torques`).
"""
from __future__ import annotations

import time
from typing import Protocol

import numpy as np

from wamctl.robot import HOME, N_JOINTS


class ArmPhysics(Protocol):
    """A simulated arm behind the pucks."""

    period: float

    def joint_positions(self) -> np.ndarray:
        """q [rad], shape (7,)."""

    def step(self, tau: np.ndarray, damping: np.ndarray) -> None:
        """Simulate one period under joint torques ``tau`` [N m] and the extra joint
        damping ``damping`` [N m s/rad] of braking (idle) pucks."""

    def advance(self, tau: np.ndarray, damping: np.ndarray, seconds: float) -> None:
        """As :meth:`step`, for any duration ``seconds`` >= 0 (event-timed pacing)."""

    def positions_ahead(self, seconds: float) -> np.ndarray:
        """q [rad], shape (7,), ``seconds`` (up to a few periods) from now under the present
        acceleration: ``q + h dq + h^2/2 ddq`` (event-timed pacing answers a GET P
        with it before simulating; the error, O(h^3), is far below a count)."""

    def torques_changed(self, tau: np.ndarray, damping: np.ndarray) -> None:
        """The pucks' torques changed now (the acceleration ahead changes with them)."""

    def ball_position(self) -> np.ndarray | None:
        """World position of the ball [m], if the scene has one."""

    def sim_time(self) -> float:
        """Simulated time [s]."""

    def close(self) -> None:
        """Release the simulation."""


class HeldArm:
    """An arm that goes exactly where it is put: it rests at the pose given to
    :meth:`place` or moves from it at a constant joint velocity, on the wall
    clock. Torques are recorded, not simulated."""

    def __init__(self, q0: np.ndarray = HOME, period: float = 0.002) -> None:
        self.period = float(period)
        self.last_tau = np.zeros(N_JOINTS)
        self.last_damping = np.zeros(N_JOINTS)
        self.steps = 0
        #: time simulated by step()/advance() [s]
        self.simulated = 0.0
        self.place(q0)

    @property
    def last_braked(self) -> np.ndarray:
        """Joints the last step braked (their pucks idle)."""
        return self.last_damping > 0.0

    def place(self, q: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Put the arm at ``q`` [rad], moving at ``velocity`` [rad/s] from now on."""
        self._q0 = np.array(q, dtype=float).reshape(N_JOINTS)
        self._velocity = np.zeros(N_JOINTS) if velocity is None else \
            np.array(velocity, dtype=float).reshape(N_JOINTS)
        self._t0 = time.monotonic()

    def joint_positions(self) -> np.ndarray:
        return self._q0 + self._velocity * (time.monotonic() - self._t0)

    def positions_ahead(self, seconds: float) -> np.ndarray:
        return self.joint_positions()    # already the wall clock's

    def torques_changed(self, tau: np.ndarray, damping: np.ndarray) -> None:
        pass

    def step(self, tau: np.ndarray, damping: np.ndarray) -> None:
        self.advance(tau, damping, self.period)

    def advance(self, tau: np.ndarray, damping: np.ndarray, seconds: float) -> None:
        self.last_tau = np.array(tau, dtype=float)
        self.last_damping = np.array(damping, dtype=float)
        self.steps += 1
        self.simulated += seconds

    def ball_position(self) -> np.ndarray | None:
        return None

    def sim_time(self) -> float:
        return self.simulated

    def close(self) -> None:
        pass
