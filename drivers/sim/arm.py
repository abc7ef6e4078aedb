"""The WAM arm simulated in MuJoCo for the CAN emulator: torques and brakes in, joint angles out.

:class:`MujocoArm` wraps :class:`~wamctl.drivers.sim.backend.MujocoBackend` (the same
model and scenes as ``--backend sim``) in lockstep and gives the emulated pucks
what they need (the interface of ``wamctl.drivers.can.emulator.ArmPhysics``):
simulate a period or any duration under joint torques plus the extra joint
damping of braking (idle) motors, predict the joint angles a fraction of a
period ahead, and report the ball. :class:`BallAssistant` is the lab
assistant who empties the cup and steadies the ball between rollouts. An
external wrench (a person's hand on the arm) can be applied to any body with
:meth:`MujocoArm.apply_wrench`; it is held until changed.

This module knows nothing of CAN: the pucks say how hard each joint is braked.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wamctl.robot import HOME, N_JOINTS

from .backend import MujocoBackend


@dataclass(frozen=True)
class BallAssistant:
    """The lab assistant who steadies the ball between rollouts.

    On the real robot a person stops the swinging ball by hand once the arm
    has come to rest at the start pose; the emulated string, lightly damped
    like a real one (pendulum time constant of seconds), would otherwise take
    tens of seconds to settle. The assistant acts only while the arm is still:

    * the arm counts as still when no joint has strayed more than
      :attr:`arm_still_angle` [rad] from where it was :attr:`arm_still_time`
      [s] ago (a mean speed below ~0.01 rad/s; the instantaneous speed is no
      test, as the swinging ball itself shakes the held arm by ~0.05 rad/s);
      then the assistant takes hold. The default 1.5 s is longer than the
      final hold of a rollout (``wamctl learn --hold``, default 1 s), so he
      never touches the ball while a rollout's outcome is still open;
    * holding means a viscous force on every body of the string and the
      ball, against its velocity in the world, ``f_i = -m_i γ v_i``, the rate
      γ raised linearly from 0 to :attr:`damping_rate` [1/s] over
      :attr:`grip_time` [s]: a hand around the ball that gently brakes it.
      For the ball's pendulum (``ω = √(g/L) ≈ 4.8 rad/s``) γ = 2ω is
      critical damping, so the default 10 /s stops a swing in ~1 s, and the
      ball comes to rest *where gravity hangs it*, below the cup. The force
      acts in the world frame, so the swing's momentum goes to the hand, not
      into the arm (hinge damping between the string's segments would throw it
      into the cup and jerk the soft wrist); zeroing the velocities instead
      would freeze a deflected string, which then swings again. Explicit in
      time, it is stable while ``γ · period ≪ 2``;
    * it lets go at the first period in which any joint moves faster than
      :attr:`arm_moving_speed` [rad/s] or strays more than
      :attr:`arm_still_angle` from where it took hold, so a
      rollout's swing is pure physics, the same as ``--backend sim``;
    * a ball that is not hanging below the cup when he takes hold (it was
      caught, or lies over the rim) he lifts out and lets hang: the string is
      put back to its initial shape, at rest, as the person at the real robot
      empties the cup before the next rollout.
    """

    arm_still_angle: float = 0.01
    arm_still_time: float = 1.5
    arm_moving_speed: float = 0.1
    damping_rate: float = 10.0
    grip_time: float = 0.3


class MujocoArm:
    """The arm simulated by :class:`wamctl.drivers.sim.MujocoBackend` in lockstep.

    Parameters
    ----------
    scene : scene accepted by MujocoBackend (None = the arm on a stand)
    period : float
        Simulated time per step [s].
    q0 : ndarray, shape (7,)
        Initial joint positions [rad] (default HOME, where a parked WAM rests).
    assistant : BallAssistant, optional
        Steadies the string and ball while the arm is still (None: nobody
        does; a scene without other degrees of freedom than the arm's ignores it).
    reality : reality profile, optional
        A "real" arm that differs from the scene (``wamctl emulate --reality``):
        its physical errors, motors and sensors up to the pucks
        (:mod:`wamctl.drivers.sim.reality`, sensing ``"pucks"``).
    """

    def __init__(self, scene: Any = None, period: float = 0.002, q0: np.ndarray = HOME,
                 assistant: BallAssistant | None = None, reality: Any = None) -> None:
        self.period = float(period)
        self._sim = MujocoBackend(period=self.period, realtime=False, scene=scene, reality=reality,
                                  reality_sensing="pucks")
        self._sim.open()
        self._sim.reset(np.asarray(q0, dtype=float))
        self._sim.activate()
        model = self._sim.model
        self._dof = np.array([model.jnt_dofadr[model.joint(f"j{i + 1}").id] for i in range(N_JOINTS)])
        self._damping = model.dof_damping[self._dof].copy()
        self._brake = np.zeros(N_JOINTS)    # the extra damping of braking motors in force
        self._other_dof = np.setdiff1d(np.arange(model.nv), self._dof)
        # bodies moved by a degree of freedom that is not the arm's: the string and the ball
        moved = np.zeros(model.nbody, dtype=bool)
        moved[model.dof_bodyid[self._other_dof]] = True
        for body in range(1, model.nbody):   # parents come before their children
            moved[body] |= moved[model.body_parentid[body]]
        self._string_bodies = np.flatnonzero(moved)
        self._string_roots = model.body_rootid[self._string_bodies]
        self._string_masses = model.body_mass[self._string_bodies].copy()
        self._data = self._sim.data   # the one MjData; read as the last step left it
        self.assistant = assistant if self._other_dof.size else None
        self.assisting = False
        self._still_time = 0.0
        self._ddq = np.zeros(N_JOINTS)   # joint accelerations under the torques held now
        self._grip = 0.0
        self._anchor: np.ndarray | None = None
        # the string's joints: at their initial values the ball hangs below the cup
        arm_joints = set(model.dof_jntid[self._dof].tolist())
        bounds = [*model.jnt_qposadr.tolist(), model.nq]
        self._string_qpos = np.array([i for j in range(model.njnt) if j not in arm_joints
                                      for i in range(bounds[j], bounds[j + 1])], dtype=int)
        self._ball_hang = 0.0   # string straight: anchor to ball [m] (whatever the pose)
        self.balls_taken_out = 0
        if self._string_bodies.size and self._sim.ball_position() is not None:
            anchor = self._data.xpos[self._string_bodies[0]]
            self._ball_hang = float(np.linalg.norm(anchor - self._sim.ball_position()))

    def ball_hangs(self) -> bool:
        """The ball is below the string's anchor by at least half the straight
        string's length (not in the cup, not flung over it); True without a ball."""
        ball = self._sim.ball_position()
        if self._ball_hang <= 0.0 or ball is None:
            return True
        anchor = self._data.xpos[self._string_bodies[0]]
        return bool(anchor[2] - ball[2] >= 0.5 * self._ball_hang)

    def _take_ball_out(self) -> None:
        """The assistant lifts the ball out of the cup and lets it hang: the string's
        joints back to their initial values, at rest (the arm is not touched)."""
        import mujoco

        data, model = self._data, self._sim.model
        data.qpos[self._string_qpos] = model.qpos0[self._string_qpos]
        data.qvel[self._other_dof] = 0.0
        mujoco.mj_forward(model, data)
        self.balls_taken_out += 1

    def joint_positions(self) -> np.ndarray:
        return self._sim.read().q

    def step(self, tau: np.ndarray, damping: np.ndarray) -> None:
        """One period under joint torques ``tau`` [N m] and the braking motors' extra joint
        damping ``damping`` [N m s/rad] (implicit in MuJoCo's integrator: stable however stiff)."""
        self._prepare(damping, self.period)
        self._sim.write(tau)
        self._check()

    def positions_ahead(self, seconds: float) -> np.ndarray:
        h = float(seconds)
        state = self._sim.read()
        return state.q + h * state.dq + (0.5 * h * h) * self._ddq

    def torques_changed(self, tau: np.ndarray, damping: np.ndarray) -> None:
        """New torques from now: the acceleration :meth:`positions_ahead` uses."""
        self._set_brake(damping)
        self._ddq = self._sim.forward(tau)

    def _set_brake(self, damping: np.ndarray) -> None:
        """The braking motors' extra joint damping, on top of the model's own."""
        if not np.array_equal(damping, self._brake):
            self._brake = np.array(damping, dtype=float)
            self._sim.model.dof_damping[self._dof] = self._damping + self._brake

    def advance(self, tau: np.ndarray, damping: np.ndarray, seconds: float) -> None:
        """As :meth:`step`, for any duration ``seconds`` >= 0 (in steps no longer than the
        scene's ``physics_dt``)."""
        if not seconds > 0.0:
            return
        self._prepare(damping, seconds)
        self._sim.advance(seconds, tau)
        self._check()
        self._ddq = self._sim.data.qacc[self._dof].copy()

    def apply_wrench(self, body: str, force: np.ndarray, torque: np.ndarray | None = None,
                     point: np.ndarray | None = None) -> None:
        """Push body ``body`` with a world force [N] and torque [N m] at ``point`` (world [m],
        default its centre of mass), held until changed or :meth:`clear_wrench`."""
        self._sim.apply_wrench(body, force, torque, point)

    def clear_wrench(self, body: str) -> None:
        """Remove the wrench :meth:`apply_wrench` put on ``body``."""
        self._sim.apply_wrench(body, np.zeros(3))

    def _prepare(self, damping: np.ndarray, seconds: float) -> None:
        self._set_brake(damping)
        if self.assistant is not None:
            self._assist(seconds)

    def _check(self) -> None:
        fault = self._sim.fault
        if fault is not None:   # unstable: restart at rest at the last good pose, and say so
            self._sim.reset(self._sim.read().q.copy())
            raise RuntimeError(fault.message)

    def _assist(self, seconds: float) -> None:
        """The assistant's extra string damping for the next ``seconds`` (see :class:`BallAssistant`)."""
        helper = self.assistant
        if helper is None:
            return
        state = self._sim.read()
        if self._anchor is None or np.max(np.abs(state.dq)) > helper.arm_moving_speed \
                or np.max(np.abs(state.q - self._anchor)) > helper.arm_still_angle:
            self._anchor = state.q.copy()     # moved: stillness is timed from here
            self._still_time = 0.0
        else:
            self._still_time += seconds
        gripping = self._still_time - helper.arm_still_time
        self.assisting = gripping >= 0.0
        if self.assisting and not self.ball_hangs():
            self._take_ball_out()
        grip = min(1.0, gripping / helper.grip_time) if self.assisting and helper.grip_time > 0 else \
            float(self.assisting)
        if grip > 0.0 or self._grip > 0.0:
            self._brake_string(grip * helper.damping_rate)
        self._grip = grip

    def _brake_string(self, rate: float) -> None:
        """Hold ``f_i = -m_i rate v_i`` [N] on the string's and the ball's bodies (0: none).

        ``v_i``, the velocity of body i's centre of mass, comes from the
        velocities MuJoCo computed in the last step (one physics step old:
        ``rate · dt ≪ 1``, so the lag does not matter), without a new
        ``mj_forward``: ``v_i = v_c + ω_i × (x_i - c)``, with ``cvel_i = [ω_i, v_c]``
        given at the subtree centre ``c`` of the tree's root body.
        """
        data, bodies = self._data, self._string_bodies
        if rate <= 0.0:
            data.xfrc_applied[bodies, :3] = 0.0
            return
        cvel = data.cvel[bodies]
        lever = data.xipos[bodies] - data.subtree_com[self._string_roots]
        velocity = cvel[:, 3:] + np.cross(cvel[:, :3], lever)
        data.xfrc_applied[bodies, :3] = -rate * self._string_masses[:, None] * velocity

    def string_speed(self) -> float:
        """Largest speed of a degree of freedom that is not the arm's [rad/s] (0 if none)."""
        if not self._other_dof.size:
            return 0.0
        return float(np.max(np.abs(self._sim.data.qvel[self._other_dof])))

    def ball_position(self) -> np.ndarray | None:
        return self._sim.ball_position()

    def sim_time(self) -> float:
        return self._sim.read().t

    def close(self) -> None:
        self._sim.close()
