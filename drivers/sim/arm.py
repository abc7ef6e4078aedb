"""The WAM arm simulated in MuJoCo for the CAN emulator: torques and brakes in, joint angles out.

:class:`MujocoArm` wraps :class:`~wamctl.drivers.sim.backend.MujocoBackend` (the same
model and scenes as ``--backend sim``) in lockstep and gives the emulated pucks
what they need (the interface of ``wamctl.drivers.can.emulator.ArmPhysics``):
simulate a period or any duration under joint torques plus the extra joint
damping of braking (idle) motors, predict the joint angles a fraction of a
period ahead, and report the ball. :class:`BallAssistant` is the lab
assistant who empties the cup and steadies the ball between rollouts. An
external wrench (a person's hand on the arm) can be applied to any body with
:meth:`MujocoArm.apply_wrench`; it is held until changed. :class:`Teacher` is the
person who teaches the arm by hand (``wamctl emulate --hand``): the same
scripted hand as the simulated teach-in (``wamctl.tasks.ballcup.teach.VirtualHand``),
acting inside the emulated arm at every period of simulated time, so that
``wamctl teach --backend can`` records a demonstration over the bus.

This module knows nothing of CAN: the pucks say how hard each joint is braked.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from wamctl.robot import HOME, N_JOINTS, START

from .backend import MujocoBackend

log = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class TeachingPerson:
    """When the person at the emulated arm teaches it, and how long they hold on.

    A person teaching a WAM waits until the arm stands at the start pose, takes
    hold of it (here: of the cup), and, once the program has switched to
    gravity compensation and said so, moves it. The emulator cannot hear the
    program, so the person goes by what they see and feel:

    * the arm counts as **standing at the pose** when every joint is within
      :attr:`tolerance` [rad] of :attr:`pose` and none has strayed more than
      :attr:`still_angle` [rad] for :attr:`wait` [s] while the pucks are active
      (``wamctl teach`` moves there and holds it there while it settles, 0.5 s,
      ``wamctl.moves.SETTLE_TIME``);
    * then the person **grips** at once: the hand holds the cup where it is
      (the script's start, at rest) for :attr:`grip` [s]. The grip must come
      before the program switches to gravity compensation: the controller's
      model is the arm's alone, so a gravity-compensated arm with a cup, a
      string and a ball on it sinks unless someone holds it, as a real one
      does; ``wait`` (0.2 s) < the settling time. ``grip`` (1 s) is longer than
      what is left of the settling plus the switch to the recording, so the
      recording is running when the demonstration starts;
    * then the **demonstration**: the hand's script from its beginning (rest,
      strokes, rest), and the hand keeps holding at its end;
    * the person **lets go** when the pucks brake the arm (the program ended and
      idled them, or a fault did), or :attr:`max_hold` [s] after the script
      ended; then waits for the arm to stand at the pose again (another teach-in).
    """

    pose: tuple[float, ...] = tuple(float(v) for v in START)
    tolerance: float = 0.05
    still_angle: float = 0.01
    wait: float = 0.2
    grip: float = 1.0
    max_hold: float = 60.0


class Teacher:
    """The person of :class:`TeachingPerson`, with a hand, at a simulated arm.

    Parameters
    ----------
    simulator : MujocoBackend
        The arm's simulation (the hand reads the cup from it and pushes it).
    hand : callable
        ``hand(view)`` -> the hand, given the simulator as a hand sees it (``model``,
        ``data``, ``period``, ``apply_wrench``, ``clear_wrenches``, as on
        :class:`MujocoBackend`): ``reset()`` takes its reference from the
        cup as it is, ``hand(tick, state)`` sets the wrench for the period that
        starts at ``tick + 1`` periods after the reset, and ``script.duration`` [s]
        is the demonstration's length (``wamctl.tasks.ballcup.teach.VirtualHand``).
    person : TeachingPerson, optional
    """

    def __init__(self, simulator: MujocoBackend, hand: Callable[[Any], Any],
                 person: TeachingPerson | None = None) -> None:
        self.simulator = simulator
        self.view = _KinematicView(simulator)
        self.hand = hand(self.view)
        self.person = person or TeachingPerson()
        self.period = float(simulator.period)
        self.duration = float(self.hand.script.duration)
        self.phase = "waiting"          # waiting -> gripping -> teaching -> (holding) -> waiting
        self.demonstrations = 0
        self._anchor: np.ndarray | None = None
        self._still = 0.0
        self._tick = 0

    def beat(self, q: np.ndarray, braked: bool) -> None:
        """One period of simulated time has passed: look at the arm, act for the next one."""
        person = self.person
        self.view.stale = True
        if self.phase == "waiting":
            near = np.max(np.abs(q - np.asarray(person.pose))) <= person.tolerance
            if braked or not near or self._anchor is None or np.max(np.abs(q - self._anchor)) > person.still_angle:
                self._anchor, self._still = q.copy(), 0.0
                return
            self._still += self.period
            if self._still >= person.wait:
                self.hand.reset()          # the reference: the cup where it stands, at rest
                self.phase, self._tick = "gripping", 0
                log.info("person: the arm stands at the start pose; I take hold of the cup")
            return
        if braked:
            self._let_go("the pucks brake the arm")
            return
        if self.phase == "gripping":
            self.hand(-1, None)            # the script at t = 0: hold the cup where it was gripped
            self._tick += 1
            if self._tick * self.period >= person.grip:
                self.hand.reset()
                self.phase, self._tick = "teaching", 0
                log.info("person: moving the arm (the demonstration, %.2f s)", self.duration)
            return
        self.hand(self._tick, None)
        self._tick += 1
        if self.phase == "teaching" and self._tick * self.period >= self.duration:
            self.phase = "holding"
            self.demonstrations += 1
            log.info("person: demonstration done; holding the cup until the arm is braked")
        elif self.phase == "holding" and self._tick * self.period >= self.duration + person.max_hold:
            self._let_go(f"held {person.max_hold:g} s after the demonstration")

    def _let_go(self, why: str) -> None:
        self.simulator.clear_wrenches()
        log.info("person: letting go of the cup (%s)", why)
        self.phase, self._anchor, self._still = "waiting", None, 0.0


class _KinematicView:
    """The simulator as a hand sees it: positions, orientations and velocities of every
    body brought up to date once per look (``mj_kinematics``, ``mj_comPos``,
    ``mj_comVel``: what ``mj_objectVelocity`` and the wrench's lever arm read), not
    the whole ``mj_forward`` of :attr:`MujocoBackend.data` (constraints, contacts),
    which in the emulator's thread would cost the pucks' reply time every period."""

    def __init__(self, simulator: MujocoBackend) -> None:
        self._sim = simulator
        self.model = simulator.model
        self._data = simulator._data
        self.period = simulator.period
        self.stale = True

    @property
    def data(self) -> Any:
        if self.stale:
            import mujoco

            mujoco.mj_kinematics(self.model, self._data)
            mujoco.mj_comPos(self.model, self._data)
            mujoco.mj_comVel(self.model, self._data)
            self.stale = False
        return self._data

    def apply_wrench(self, body: str, force: np.ndarray, torque: np.ndarray | None = None,
                     point: np.ndarray | None = None) -> None:
        self.data   # noqa: B018 - the lever arm reads the body's centre of mass now
        self._sim.apply_wrench(body, force, torque, point)

    def clear_wrenches(self) -> None:
        self._sim.clear_wrenches()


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
        self.teacher: Teacher | None = None
        self._beat_due = self.period     # simulated time of the teacher's next look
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

    def add_teacher(self, hand: Callable[[Any], Any], person: TeachingPerson | None = None) -> Teacher:
        """A person who teaches this arm by hand (:class:`Teacher`), acting once per period."""
        self.teacher = Teacher(self._sim, hand, person)
        self._beat_due = self._sim.read().t + self.period
        return self.teacher

    def step(self, tau: np.ndarray, damping: np.ndarray) -> None:
        """One period under joint torques ``tau`` [N m] and the braking motors' extra joint
        damping ``damping`` [N m s/rad] (implicit in MuJoCo's integrator: stable however stiff)."""
        self._prepare(damping, self.period)
        self._sim.write(tau)
        self._check()
        if self.teacher is not None:
            self.teacher.beat(self._sim.read().q, bool(np.any(damping > 0)))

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
        self._advance(tau, damping, seconds)
        if self.teacher is not None:
            # the teacher looks once per period of simulated time, at the first event past
            # each period's end (no physics step is split for it: in the emulator's thread
            # every extra step delays the pucks' replies)
            now = self._sim.read().t
            if not now - 0.2 <= self._beat_due <= now + self.period:   # the simulation was reset
                self._beat_due = now
            braked = bool(np.any(damping > 0))
            while self._beat_due <= now + 1e-12:
                self.teacher.beat(self._sim.read().q, braked)
                self._beat_due += self.period

    def _advance(self, tau: np.ndarray, damping: np.ndarray, seconds: float) -> None:
        if not seconds > 1e-12:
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
