"""The arm between episodes: held where it is, by the loop, until the next request.

When an episode ends cleanly the backend is still active and holds the last
torque it was sent: the WAM's pucks keep their current, and nothing corrects
it. Any time the parent then spends (the learner's update, writing the record,
plots, the operator reading the screen) the arm drifts under a command
computed for a moment long gone; the emulated pucks drop torques older than
50 ms and the arm falls. So the real-time child (:mod:`wamctl.rtsession`)
never waits with the arm on its last torque: it runs :func:`hold` until the
parent asks for something.

What it does
------------
:class:`StillHold`, a bumpless pose hold, through the same
:class:`~wamctl.loop.ControlLoop` (safety monitor, stall policy, damping stop
on any fault, the heartbeat the parent watches)::

    tau = g(q) + b + K_p (q_0 - q) - K_d dq,    b = tau_prev - g(q_0)

with ``q_0`` the pose measured at the hold's first tick and ``tau_prev`` the
command the backend holds (:attr:`wamctl.backend.Backend.held_command`). The
constant ``b`` keeps whatever the last controller applied beyond gravity to
hold the arm there (the unmodelled cup and ball, friction, the integral of a
pose hold), so the first command equals the one in force and the arm does not
move; the PD term (SL's gains) holds ``q_0`` from there, and damps an arm that
was still moving when the episode ended. Without a previous command (a fresh
activation) ``b = 0``: gravity compensation plus PD.

How it ends
-----------
The loop asks ``until()`` after every tick, which reads one integer of shared
memory the parent sets before it sends a request (:data:`wamctl.rtsession.HB_REQUEST`):
a few hundred nanoseconds per tick, no system call. The run then ends
cleanly after that tick with the backend still active and holding the hold's
last command, which the next episode's loop starts from (the torque-rate limit
holds across the hand-over). The hold runs in chunks of :data:`CHUNK` seconds
(the loop preallocates its timing per run); between two chunks the torque is
stale for at most a period more. A fault (a stall the arm does not survive, a
CAN fault, Ctrl-C) stops the arm as in any run (damping stop, idle) and ends
the hold; :func:`hold` returns it.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from . import robot
from .backend import Backend, JointState
from .dynamics import ArmDynamics
from .loop import ControlLoop, LoopResult
from .safety import Fault

#: Length of one hold run [s] (the loop preallocates 4 x 8 bytes per tick per run).
CHUNK = 10.0


class StillHold:
    """Hold the pose measured at :meth:`reset`, starting from the torque in force (see module doc).

    Parameters
    ----------
    dynamics : ArmDynamics
    backend : Backend
        Whose :attr:`~wamctl.backend.Backend.held_command` is the torque in force at reset.
    kp, kd : array_like, shape (7,), optional
        [N m/rad], [N m s/rad] (default SL's, ``robot.KP_SL``/``robot.KD_SL``).

    Attributes
    ----------
    q0 : ndarray, shape (7,)
        The pose held [rad].
    bias : ndarray, shape (7,)
        ``b`` [N m].
    """

    def __init__(self, dynamics: ArmDynamics, backend: Backend, kp: np.ndarray | float = robot.KP_SL,
                 kd: np.ndarray | float = robot.KD_SL) -> None:
        self.dynamics = dynamics
        self.backend = backend
        self.kp = np.broadcast_to(np.asarray(kp, dtype=float), (robot.N_JOINTS,)).copy()
        self.kd = np.broadcast_to(np.asarray(kd, dtype=float), (robot.N_JOINTS,)).copy()
        self.q0 = np.zeros(robot.N_JOINTS)
        self.bias = np.zeros(robot.N_JOINTS)
        self._work = np.zeros(robot.N_JOINTS)

    def reset(self, state: JointState) -> None:
        np.copyto(self.q0, state.q)
        held = self.backend.held_command
        if held is None:
            self.bias.fill(0.0)
        else:
            np.subtract(held, self.dynamics.gravity(self.q0), out=self.bias)

    def update(self, tick: int, state: JointState, tau_out: np.ndarray) -> None:
        work = self._work
        np.add(self.dynamics.gravity(state.q), self.bias, out=tau_out)
        np.subtract(self.q0, state.q, out=work)
        work *= self.kp
        tau_out += work
        np.multiply(self.kd, state.dq, out=work)
        tau_out -= work


def hold(loop: ControlLoop, until: Callable[[], bool], controller: StillHold | None = None) -> Fault | None:
    """Hold the arm with ``loop`` until ``until()`` is true or a fault stops it.

    Returns the fault (None: ended by ``until``). Does nothing (returns None) when
    the backend is not active or runs in lockstep (no time passes between episodes).
    """
    backend = loop.backend
    if not backend.is_active or backend.lockstep or until():
        return None
    controller = controller or StillHold(loop.dynamics, backend)
    chunk = max(1, math.ceil(CHUNK / loop.period))
    while True:
        result: LoopResult = loop.run(controller, chunk, until=until)
        if result.fault is not None:
            return result.fault
        if until() or not backend.is_active:
            return None
        controller.backend = backend   # the next chunk starts from this one's last command
