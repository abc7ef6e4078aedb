"""MuJoCo backend: the WAM simulated in a scene, in lockstep or paced by the wall clock.

The control loop sees the same :class:`~wamctl.backend.Backend` as on the real
arm: ``read()`` the joint state, ``write()`` seven joint torques. One control
period of length ``period`` is simulated as ``n_substeps`` MuJoCo steps of
``physics_dt = period / n_substeps`` under a zero-order hold of the torque, as
the pucks hold a current between two CAN frames.

Two clocks
----------
lockstep (``realtime=False``)
    ``write(tau)`` advances exactly one period; ``read()`` reports. Simulation
    time is ``k * period`` after ``k`` writes and runs as fast as the CPU allows.
    Deterministic: the same torques give bit-identical states.
real time (``realtime=True``)
    Simulation time follows ``time.monotonic``: ``read()`` first simulates the
    whole periods that have elapsed on the wall clock since ``open()`` (or the
    last :meth:`MujocoBackend.reset`) and not yet been simulated, holding the
    last torque; ``write(tau)`` only stores the torque. Reported times are
    simulation times.

Outside ``ACTIVE`` the applied torque is zero (the arm is limp, as idle pucks
are), and time still advances, so a falling or settling arm can be watched.

Simulation-only API (for tasks, rendering and tests, not part of ``Backend``):
:attr:`model`, :attr:`data`, :meth:`reset`, :meth:`body_position`,
:meth:`site_position`, :meth:`body_velocity`, :meth:`apply_wrench`,
:meth:`clear_wrenches`, :meth:`open_viewer`, :attr:`time`.
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time
from typing import Any

import mujoco
import numpy as np

from wamctl.backend import Backend, BackendFault, JointState, Lifecycle, Status
from wamctl.errors import BackendError, LifecycleError, SimulationUnstableError
from wamctl.robot import JOINT_NAMES, N_JOINTS

from .scene import SceneLike, choose_physics_dt, load_scene
from .stability import InstabilityMonitor

#: Actuator name of joint ``j<i>``.
MOTOR_SUFFIX = "_motor"
#: Name of the tracked ball (a body or a site) in task scenes.
BALL_NAME = "ball"
#: In real-time mode, the most simulation time one read() may catch up [s].
#: If the simulation cannot keep up with the wall clock (a heavy scene), the
#: excess wall time is dropped and counted in ``describe()["overruns"]``
#: instead of letting the backlog grow without bound.
MAX_CATCH_UP = 0.1
#: How long close() waits for the viewer's thread to finish [s].
VIEWER_CLOSE_TIMEOUT = 5.0


class MujocoBackend(Backend):
    """The WAM in MuJoCo.

    Parameters
    ----------
    period : float
        Control period [s] (default 2 ms, the WAM's 500 Hz loop).
    realtime : bool
        Pace simulation time by the wall clock instead of by ``write()``.
    scene : None, str, Path, mujoco.MjSpec or mujoco.MjModel
        ``None``: the arm on a stand (``drivers/sim/scenes/stand.xml``). A path
        to an MJCF, a spec (tasks add a cup to ``link7`` of
        ``wamctl.model.WAM7_XML``) or a compiled model. It must contain the
        joints ``j1..j7`` and the motors ``j1_motor..j7_motor``; other degrees
        of freedom (a string, a ball) are simulated but not reported.
    physics_dt : float, optional
        MuJoCo step [s]; must divide ``period``. Default: the scene's
        ``<option timestep>`` if it divides ``period``, else the largest
        ``period / n`` not above 1 ms.
    seed : int, optional
        Seeds the small random perturbation of the initial arm pose
        (``initial_noise``); ``None`` starts exactly at ``qpos0``. Kept so runs
        that want varied starts are reproducible.
    initial_noise : float
        Standard deviation [rad] of that perturbation (used only with ``seed``).
    reality : Reality, mapping, profile name or path, optional
        Simulate a "real" arm that differs from the scene: its physical errors
        are applied to the scene before it is compiled, and what ``read()``,
        ``write()`` and ``ball_position()`` see passes through its sensors and
        actuators (:mod:`wamctl.drivers.sim.reality`). A mapping is a resolved
        reality as a run records it (``describe()["reality"]``).
        A sequence of draws (:class:`~wamctl.drivers.sim.reality.randomize.RealityDraws`
        or its JSON form) is domain randomisation: draw 0 from the start, the next
        draw at every :meth:`reset`.
    reality_sensing : {"host", "pucks"}
        Where the reality's sensors hand over: ``"host"`` (default) reads as
        the CAN host would; ``"pucks"`` is the arm behind the virtual WAM's
        pucks, which count and quantise themselves
        (:class:`~wamctl.drivers.sim.reality.io.RealityIO`).

    Raises
    ------
    ValueError
        Bad ``period``/``physics_dt`` or a scene without the arm's joints/motors.
    """

    name = "sim"

    def __init__(self, period: float = 0.002, realtime: bool = False, scene: SceneLike = None,
                 physics_dt: float | None = None, seed: int | None = None,
                 initial_noise: float = 0.0, reality: Any = None, reality_sensing: str = "host") -> None:
        super().__init__(period)
        self.realtime = bool(realtime)
        self.lockstep = not self.realtime
        self._sensing = reality_sensing
        self._scene_given = scene
        self._draws, reality = _reality_draws(reality)
        self._draw_index = 0
        self._physics_dt_given = physics_dt
        self._rng = np.random.default_rng(seed)
        self._seeded = seed is not None
        self.initial_noise = float(initial_noise)
        self._state = JointState()
        self._tau = np.zeros(N_JOINTS)        # torque held by the zero-order hold
        self._finite = np.zeros(N_JOINTS, dtype=bool)
        self._ticks = 0                       # control periods simulated since reset
        self._wall_start = 0.0                # realtime: monotonic time at tick 0
        self._anchor_pending = False          # realtime: re-anchor at the next read
        self._overruns = 0
        self._stale = False                   # data's derived quantities lag qpos/qvel
        self._viewer: Any = None
        self._viewer_threads: list[threading.Thread] = []
        self._unstable: BackendFault | None = None   # survives activate(); only reset() clears it
        self._compile(reality)

    def _compile(self, reality: Any) -> None:
        """Build model, data and the reality's I/O for the scene with ``reality`` (or none)."""
        self.reality, scene, applied = _with_reality(self._scene_given, reality)
        self._model, self.scene_name = load_scene(scene)
        self.physics_dt, self.n_substeps = choose_physics_dt(
            self.period, float(self._model.opt.timestep), self._physics_dt_given)
        self._model.opt.timestep = self.physics_dt
        self._data = mujoco.MjData(self._model)
        self._qpos_adr, self._qvel_adr = self._arm_addresses(self._model)
        self._ctrl_ids, self._ctrl_low, self._ctrl_high = self._arm_motors(self._model)
        self._monitor = InstabilityMonitor(self._model, self._data)
        self._ball_ref = self._find_ball(self._model, self._data)
        # live views (MjData's buffers never move): no per-tick attribute lookups
        self._qpos, self._qvel = self._data.qpos, self._data.qvel
        self._io: Any = None
        self._reality_applied = applied
        if self.reality is not None:
            from .reality.io import RealityIO
            self._io = RealityIO(self.reality, self._model, self._data, self._qpos_adr, self._qvel_adr,
                                 self._ctrl_ids, self.period, self._ball_reader(), sensing=self._sensing)

    # -- scene checks ------------------------------------------------------------
    @staticmethod
    def _arm_addresses(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
        qpos, qvel = [], []
        for name in JOINT_NAMES:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"sim scene: no joint {name!r}; the scene must include the WAM "
                                 f"(wamctl/model/wam7.xml, joints {', '.join(JOINT_NAMES)})")
            if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"sim scene: joint {name!r} must be a hinge")
            qpos.append(model.jnt_qposadr[jid])
            qvel.append(model.jnt_dofadr[jid])
        return np.array(qpos), np.array(qvel)

    @staticmethod
    def _arm_motors(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ids = []
        for name in JOINT_NAMES:
            aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name + MOTOR_SUFFIX)
            if aid < 0:
                raise ValueError(f"sim scene: no actuator {name + MOTOR_SUFFIX!r} (a motor on "
                                 f"joint {name!r} is needed to apply torques)")
            ids.append(aid)
        ids_arr = np.array(ids)
        low = np.full(N_JOINTS, -np.inf)
        high = np.full(N_JOINTS, np.inf)
        limited = model.actuator_ctrllimited[ids_arr].astype(bool)
        low[limited] = model.actuator_ctrlrange[ids_arr[limited], 0]
        high[limited] = model.actuator_ctrlrange[ids_arr[limited], 1]
        return ids_arr, low, high

    @staticmethod
    def _find_ball(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, int] | None:
        """(live view of the world positions, index) of the body or site ``"ball"``."""
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BALL_NAME)
        if body >= 0:
            return data.xpos, body
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, BALL_NAME)
        if site >= 0:
            return data.site_xpos, site
        return None

    # -- lifecycle hooks ------------------------------------------------------------
    def _open(self) -> None:
        self.fault = self._unstable = None
        self._reset_state(None, None)

    def _activate(self) -> None:
        if self._unstable is not None:
            # the base class cleared the fault, but the data hold MuJoCo's reset state
            self.fault = self._unstable
            raise SimulationUnstableError(
                f"{self._unstable.message} (activate() refused until reset())")
        self._advance_to_wall_clock()     # simulate the limp arm up to now first
        self._tau[:] = 0.0
        # Phase-lock the simulated periods to the caller's reads: the first read()
        # after activation re-anchors the wall clock, and later reads round to the
        # nearest period, so a loop waking a few µs early or late on its deadlines
        # still gets exactly one simulated period per tick (never 0 then 2).
        self._anchor_pending = True

    def _deactivate(self) -> None:
        self._advance_to_wall_clock()
        self._tau[:] = 0.0

    def _close(self) -> None:
        self._tau[:] = 0.0
        if self._viewer is not None:
            try:
                self._viewer.close()
                # The passive viewer renders in a thread of its own: wait until it has
                # destroyed its window and GL context, or an exit right after close()
                # runs GLFW's terminate under it (a segfault in GLFW).
                for thread in self._viewer_threads:
                    thread.join(timeout=VIEWER_CLOSE_TIMEOUT)
            finally:
                self._viewer = None
                self._viewer_threads = []

    # -- Backend real-time API --------------------------------------------------------
    def read(self) -> JointState:
        """Joint state (t [s] = simulation time, q [rad], dq [rad/s]); never raises.

        In real-time mode this first simulates the periods elapsed on the wall
        clock. After a fault it returns the last good state (status ``ERROR``).
        """
        if self._lifecycle is Lifecycle.CLOSED:
            if self.fault is None:
                self.fault = BackendFault("closed", "sim: read() on a closed backend; call open() first")
            return self._state
        if self.realtime and self.fault is None:
            self._advance_to_wall_clock()
        return self._state

    def write(self, tau: np.ndarray) -> Status:
        """Hold joint torques ``tau`` [N m], shape (7,), clipped to the motors' ctrlrange.

        Lockstep: simulates one period. Real time: stores the torque for the
        next ``read()``. Outside ``ACTIVE`` a zero torque is held instead. A
        non-finite torque is refused (fault ``"bad_command"``, nothing applied).
        """
        if self.fault is not None:
            return Status.ERROR
        if self._lifecycle is Lifecycle.CLOSED:
            self.fault = BackendFault("closed", "sim: write() on a closed backend; call open() first")
            return Status.ERROR
        self._hold(tau)
        if self.fault is not None:
            return Status.ERROR
        if self.lockstep:
            self._step_periods(1)
        return self.read_status()

    def _hold(self, tau: np.ndarray) -> None:
        """Validate, clip and hold ``tau`` (zero outside ``ACTIVE``); a bad command is a fault."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            self._tau[:] = 0.0
            return
        try:
            command = np.asarray(tau, dtype=float).reshape(N_JOINTS)
        except (TypeError, ValueError):
            self.fault = BackendFault("bad_command", f"sim: torque command must have shape "
                                      f"({N_JOINTS},), got {np.shape(tau)}")
            return
        np.isfinite(command, out=self._finite)
        if not self._finite.all():
            joint = int(np.flatnonzero(~self._finite)[0])
            self.fault = BackendFault("bad_command", f"sim: non-finite torque command for "
                                      f"{JOINT_NAMES[joint]}: {command[joint]!r}", joint)
            return
        np.clip(command, self._ctrl_low, self._ctrl_high, out=self._tau)

    def forward(self, tau: np.ndarray) -> np.ndarray:
        """Hold ``tau`` [N m] and return the arm's joint accelerations under it now
        [rad/s^2], shape (7,), without advancing time (``mj_forward``)."""
        self._hold(tau)
        self._data.ctrl[self._ctrl_ids] = self._tau
        if self._io is not None:
            self._io.plant(self._tau)
        mujoco.mj_forward(self._model, self._data)
        return self._data.qacc[self._qvel_adr].copy()

    def advance(self, seconds: float, tau: np.ndarray) -> Status:
        """Simulate ``seconds`` (any duration >= 0) under the torque ``tau`` [N m], shape (7,).

        For event-timed emulation (the CAN emulator's clock pacing: the arm's
        state at the instant of each bus frame). The duration is split into
        ``n = ceil(seconds / physics_dt)`` equal MuJoCo steps, so no step is
        longer than the one the scene is stable at. Simulated time is then no
        longer a whole number of periods; do not mix with :meth:`write` in
        one simulation. Lockstep only.
        """
        if self.realtime:
            raise LifecycleError("sim: advance() is for a lockstep simulation")
        if self.fault is not None:
            return Status.ERROR
        self._hold(tau)
        if self.fault is not None or not seconds > 0.0:
            return self.read_status()
        m, d = self._model, self._data
        d.ctrl[self._ctrl_ids] = self._tau
        if self._io is not None:
            self._io.plant(self._tau)
        n = max(1, math.ceil(seconds / self.physics_dt - 1e-9))
        m.opt.timestep = seconds / n
        try:
            for _ in range(n):
                mujoco.mj_step(m, d)
                problem = self._monitor.check()
                if problem is not None:
                    self._declare_unstable(problem)
                    return Status.ERROR
        finally:
            m.opt.timestep = self.physics_dt
        self._capture()
        return Status.OK

    # -- simulation ---------------------------------------------------------------------
    def _step_periods(self, periods: int) -> bool:
        """Simulate ``periods`` control periods under the held torque; False on a fault."""
        m, d = self._model, self._data
        d.ctrl[self._ctrl_ids] = self._tau
        self._stale = True
        for _ in range(periods):
            if self._io is not None:
                self._io.actuate(self._tau)   # delay, torque constants, stiction
            mujoco.mj_step(m, d, nstep=self.n_substeps)
            problem = self._monitor.check()
            if problem is not None:
                self._declare_unstable(problem)
                return False
            self._ticks += 1
            # k * period exactly, instead of a sum of k * n_substeps rounded dt's
            d.time = self._ticks * self.period
            self._monitor.rearm_time()
            self._capture()
        if self._viewer is not None and self._viewer.is_running():
            self._viewer.sync()
        return True

    def _advance_to_wall_clock(self) -> None:
        if not self.realtime or self.fault is not None or self._lifecycle is Lifecycle.CLOSED:
            return
        now = time.monotonic()
        if self._anchor_pending:
            self._anchor_pending = False
            self._wall_start = now - self._ticks * self.period
        due = round((now - self._wall_start) / self.period) - self._ticks
        if due <= 0:
            return
        limit = max(1, int(MAX_CATCH_UP / self.period))
        if due > limit:
            # drop the wall time the simulation could not keep up with
            self._overruns += 1
            self._wall_start += (due - limit) * self.period
            due = limit
        self._step_periods(due)

    def _capture(self) -> None:
        s = self._state
        s.t = self._data.time
        np.take(self._qpos, self._qpos_adr, out=s.q)
        np.take(self._qvel, self._qvel_adr, out=s.dq)
        if self._io is not None:
            self._io.measure(s)               # what the host would read

    def _declare_unstable(self, problem: str) -> None:
        t = self._ticks * self.period
        self.fault = self._unstable = BackendFault(
            "unstable",
            f"sim: the simulation went unstable after t = {t:.4f} s ({problem}; physics_dt = "
            f"{self.physics_dt:g} s, {self.n_substeps} substeps per {self.period:g} s period). "
            f"The last good state is kept; call reset(). Hint: raise armature/damping of the "
            f"light bodies or lower physics_dt.")
        # the reported state stays the last good one; never the reset state

    def _reset_state(self, q: np.ndarray | None, dq: np.ndarray | None) -> None:
        m, d = self._model, self._data
        mujoco.mj_resetData(m, d)
        if q is None:
            q = np.asarray(m.qpos0[self._qpos_adr], dtype=float)
            if self._seeded and self.initial_noise > 0.0:
                q = q + self._rng.normal(0.0, self.initial_noise, N_JOINTS)
        d.qpos[self._qpos_adr] = np.asarray(q, dtype=float).reshape(N_JOINTS)
        if dq is not None:
            d.qvel[self._qvel_adr] = np.asarray(dq, dtype=float).reshape(N_JOINTS)
        mujoco.mj_forward(m, d)
        self._tau[:] = 0.0
        self._ticks = 0
        self._wall_start = time.monotonic()
        self._monitor.rearm()
        self._stale = False
        if self._io is not None:
            self._io.reset(d.time)
        self._capture()

    # -- simulation-only API (tasks, rendering, tests) -------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        """The compiled scene (sim only). Its ``opt.timestep`` is :attr:`physics_dt`."""
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The simulation state (sim only), with positions, velocities and frames
        of all bodies consistent with the current ``qpos``/``qvel``
        (``mj_forward`` is rerun lazily after stepping: ``mj_step`` leaves the
        derived quantities one physics step behind the state)."""
        if self._stale:
            mujoco.mj_forward(self._model, self._data)
            self._stale = False
        return self._data

    @property
    def time(self) -> float:
        """Simulation time [s] (sim only)."""
        return float(self._data.time)

    def reset(self, q: np.ndarray | None = None, dq: np.ndarray | None = None) -> JointState:
        """Restart the simulation at arm state (q, dq) (sim only).

        Everything else (string, ball, applied wrenches) returns to the scene's
        initial state (``mj_resetData``), time to zero, and a fault is cleared.
        Allowed in ``OPEN`` and ``ACTIVE``; a held torque is dropped.

        Parameters
        ----------
        q, dq : ndarray, shape (7,), optional
            Joint positions [rad] (default the scene's ``qpos0``) and velocities
            [rad/s] (default zero).

        Returns
        -------
        JointState
            The new state (the backend's reused instance).
        """
        if self._lifecycle is Lifecycle.CLOSED:
            raise LifecycleError("sim: reset() before open()")
        self.fault = self._unstable = None
        self.held_command = None   # the held torque is dropped: the next run starts from zero
        if self._draws is not None:   # domain randomisation: every rollout on a new arm
            if self._viewer is not None:
                raise LifecycleError("sim: the viewer cannot follow a randomised model")
            self._draw_index += 1
            self._compile(self._draws.reality(self._draw_index))
        self._reset_state(q, dq)
        return self._state

    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        oid = mujoco.mj_name2id(self._model, kind, name)
        if oid < 0:
            label = "body" if kind == mujoco.mjtObj.mjOBJ_BODY else "site"
            raise KeyError(f"sim scene {self.scene_name!r} has no {label} {name!r}")
        return oid

    def body_position(self, name: str) -> np.ndarray:
        """World position [m] of body ``name``'s frame, shape (3,) (sim only)."""
        return self.data.xpos[self._id(mujoco.mjtObj.mjOBJ_BODY, name)].copy()

    def site_position(self, name: str) -> np.ndarray:
        """World position [m] of site ``name``, shape (3,) (sim only)."""
        return self.data.site_xpos[self._id(mujoco.mjtObj.mjOBJ_SITE, name)].copy()

    def body_velocity(self, name: str) -> np.ndarray:
        """World linear velocity [m/s] of body ``name``'s frame origin, shape (3,) (sim only)."""
        velocity = np.zeros(6)   # (angular, linear), world-aligned
        mujoco.mj_objectVelocity(self._model, self.data, mujoco.mjtObj.mjOBJ_BODY,
                                 self._id(mujoco.mjtObj.mjOBJ_BODY, name), velocity, 0)
        return velocity[3:].copy()

    def apply_wrench(self, body: str, force: np.ndarray, torque: np.ndarray | None = None,
                     point: np.ndarray | None = None) -> None:
        """Push body ``body`` with a world force [N] and torque [N m] (sim only).

        The wrench acts at ``point`` (world [m], default the body's centre of
        mass) and is held until changed or :meth:`clear_wrenches`; MuJoCo
        applies it at the COM, so ``torque + (point - com) x force`` is stored
        in ``xfrc_applied``.
        """
        bid = self._id(mujoco.mjtObj.mjOBJ_BODY, body)
        f = np.asarray(force, dtype=float).reshape(3)
        t = np.zeros(3) if torque is None else np.asarray(torque, dtype=float).reshape(3)
        if point is not None:
            t = t + np.cross(np.asarray(point, dtype=float).reshape(3) - self.data.xipos[bid], f)
        self._data.xfrc_applied[bid, :3] = f
        self._data.xfrc_applied[bid, 3:] = t

    def clear_wrenches(self) -> None:
        """Remove all wrenches set by :meth:`apply_wrench` (sim only)."""
        self._data.xfrc_applied[:] = 0.0

    def ball_position(self) -> np.ndarray | None:
        """World position [m] of the body or site named ``"ball"``, else ``None``
        (with a reality: as its ball tracker reports it).

        Read every tick by Ball-in-a-Cup, so it only brings the kinematics up to
        date (``mj_kinematics``, a fraction of the ``mj_forward`` that :attr:`data`
        runs); the physics is untouched, ``mj_step`` recomputes all of it.
        """
        if self._io is not None and self._io.tracker:
            return self._io.ball_position()
        if self._ball_ref is None:
            return None
        positions, index = self._ball_ref
        if self._stale:
            mujoco.mj_kinematics(self._model, self._data)
        return positions[index].copy()

    def _ball_reader(self) -> Any:
        """A function returning the ball's world position from the data as they are
        (no ``mj_forward``), or None when the scene has no ball."""
        if self._ball_ref is None:
            return None
        positions, index = self._ball_ref
        return lambda: positions[index]

    def open_viewer(self) -> Any:
        """Open MuJoCo's passive viewer on this simulation (sim only; needs a display).

        The viewer is synced after every simulated period and closed by
        :meth:`close`. Returns the viewer handle.

        Raises
        ------
        BackendError
            No display (``DISPLAY``/``WAYLAND_DISPLAY`` unset) or the viewer failed.
        """
        if self._lifecycle is Lifecycle.CLOSED:
            raise LifecycleError("sim: open_viewer() before open()")
        if self._viewer is not None:
            return self._viewer
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                     or os.environ.get("WAYLAND_DISPLAY")):
            raise BackendError("sim: no display for the viewer (DISPLAY and WAYLAND_DISPLAY are "
                               "unset); render offscreen with MUJOCO_GL=egl instead")
        try:
            import mujoco.viewer

            before = set(threading.enumerate())
            self._viewer = mujoco.viewer.launch_passive(self._model, self._data)
            self._viewer_threads = [t for t in threading.enumerate() if t not in before]
        except Exception as err:  # GLFW/GL failures come as assorted exception types
            raise BackendError(f"sim: could not open the MuJoCo viewer: {err}") from err
        return self._viewer

    @staticmethod
    def resolve_reality(profile: Any, seed: int | None = None) -> dict[str, Any]:
        """A reality profile (name, file or mapping), drawn with ``seed`` if given, as
        the JSON object ``reality=`` takes and a run records (name, seed, every value).

        Raises
        ------
        ConfigError
            A bad profile; the message names the file, field and value.
        """
        from .reality.profile import resolve_reality

        reality = resolve_reality(profile, seed)
        if reality is None:
            raise ValueError("resolve_reality needs a profile")
        return reality.to_dict(record=True)

    @staticmethod
    def resolve_randomization(profile: Any, seed: int) -> dict[str, Any]:
        """Domain randomisation over a profile's ranges (name, file or mapping), seeded
        with ``seed``, as the JSON object ``reality=`` takes and a run records.

        Raises
        ------
        ConfigError
            A bad profile, or one without ranges.
        """
        from .reality.randomize import resolve_draws

        return resolve_draws(profile, seed)

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info.update(scene=self.scene_name, physics_dt_s=self.physics_dt,
                    n_substeps=self.n_substeps, realtime=self.realtime,
                    sim_time_s=self.time, nq=int(self._model.nq), nv=int(self._model.nv))
        if self.realtime:
            info["overruns"] = self._overruns
        if self.fault is not None:
            info["fault"] = self.fault.kind
        if self.reality is not None:
            info["reality"] = self.reality.to_dict(record=True)
            info["reality_applied"] = self._reality_applied
        if self._draws is not None:
            info["randomize"] = {"profile": self._draws.profile.name, "seed": self._draws.seed,
                                 "draw": self._draw_index}
        return info


def _reality_draws(reality: Any) -> tuple[Any, Any]:
    """``(RealityDraws or None, the reality to start with)`` for the ``reality=`` option."""
    if reality is None:
        return None, None
    from .reality.randomize import RealityDraws, is_draws

    if not is_draws(reality):
        return None, reality
    draws = reality if isinstance(reality, RealityDraws) else RealityDraws.from_dict(reality)
    return draws, draws.reality(0)


def _with_reality(scene: SceneLike, reality: Any) -> tuple[Any, SceneLike, dict[str, Any]]:
    """``(Reality or None, scene to compile, applied values)`` for the ``reality=`` option."""
    if reality is None:
        return None, scene, {}
    from .reality.model import apply_to_spec, scene_spec
    from .reality.profile import resolve_reality

    resolved = resolve_reality(reality)
    assert resolved is not None
    spec = scene_spec(scene)
    applied = apply_to_spec(spec, resolved)
    return resolved, spec, applied
