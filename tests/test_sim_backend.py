"""The MuJoCo backend: lifecycle, clocks, determinism, physics cross-checks, blow-ups."""
from __future__ import annotations

import time

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from wamctl import backend as backend_module
from wamctl.backend import Lifecycle, Status, create_backend
from wamctl.drivers.sim import MujocoBackend, choose_physics_dt
from wamctl.drivers.sim.scene import MAX_AUTO_PHYSICS_DT
from wamctl.dynamics import ArmDynamics
from wamctl.errors import BackendError, BackendNotAvailableError, LifecycleError, SimulationUnstableError
from wamctl.model import WAM7_XML
from wamctl.robot import JOINT_LOWER, JOINT_UPPER, N_JOINTS, START, TORQUE_LIMIT


@pytest.fixture(scope="module")
def dynamics() -> ArmDynamics:
    return ArmDynamics()


def random_q(rng: np.random.Generator) -> np.ndarray:
    """A pose well inside the joint ranges (joint limits are constraints too)."""
    return JOINT_LOWER + (JOINT_UPPER - JOINT_LOWER) * rng.uniform(0.1, 0.9, N_JOINTS)


def arm_spec(disable_contacts: bool = False, disable_friction: bool = False) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(WAM7_XML))
    if disable_contacts:
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    if disable_friction:   # the joints' dry friction is a constraint, which Pinocchio's terms omit
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS
    return spec


# -- lifecycle and registry ---------------------------------------------------------
def test_lifecycle_transitions_and_idempotent_close():
    sim = MujocoBackend()
    assert sim.lifecycle is Lifecycle.CLOSED
    with pytest.raises(LifecycleError, match="activate"):
        sim.activate()
    assert sim.open() is sim and sim.lifecycle is Lifecycle.OPEN
    sim.activate()
    assert sim.is_active
    sim.deactivate()
    assert sim.lifecycle is Lifecycle.OPEN
    sim.close()
    sim.close()
    assert sim.lifecycle is Lifecycle.CLOSED


def test_context_manager_closes_an_active_backend():
    with MujocoBackend() as sim:
        sim.activate()
        assert sim.write(np.zeros(N_JOINTS)) is Status.OK
    assert sim.lifecycle is Lifecycle.CLOSED
    # closed: nothing raises, the call reports an error
    assert sim.write(np.zeros(N_JOINTS)) is Status.ERROR
    assert sim.fault.kind == "closed"


def test_reset_before_open_raises():
    with pytest.raises(LifecycleError, match="reset"):
        MujocoBackend().reset()


def test_registry_creates_the_sim_backend():
    sim = create_backend("sim", period=0.004)
    assert isinstance(sim, MujocoBackend)
    assert sim.period == 0.004 and sim.lockstep


def test_registry_reports_a_missing_driver_clearly(monkeypatch):
    monkeypatch.setitem(backend_module.BACKENDS, "ghost", ("wamctl.drivers.no_such_driver", "Ghost"))
    with pytest.raises(BackendNotAvailableError, match="'ghost' is not available"):
        create_backend("ghost")
    with pytest.raises(BackendError, match="unknown backend 'nope'.*'sim'"):
        create_backend("nope")


def test_registry_resolves_every_backend_to_a_backend_class():
    for name in backend_module.BACKENDS:
        assert issubclass(backend_module.backend_class(name), backend_module.Backend)


# -- lockstep clock and determinism -------------------------------------------------
@pytest.mark.parametrize("period, physics_dt", [(0.002, None), (0.002, 0.002), (0.001, None),
                                                (0.003, 0.0005), (0.004, None)])
def test_lockstep_write_advances_exactly_one_period(period, physics_dt):
    with MujocoBackend(period=period, physics_dt=physics_dt) as sim:
        sim.activate()
        assert sim.read().t == 0.0
        for k in range(1, 26):
            assert sim.write(np.zeros(N_JOINTS)) is Status.OK
            assert sim.read().t == k * period
            assert sim.time == k * period
        assert sim.n_substeps * sim.physics_dt == pytest.approx(period, rel=1e-12)


def _rollout(torques: np.ndarray, **options) -> list[tuple[float, np.ndarray, np.ndarray]]:
    with MujocoBackend(**options) as sim:
        sim.reset(START)
        sim.activate()
        states = []
        for tau in torques:
            assert sim.write(tau) is Status.OK
            s = sim.read()
            states.append((s.t, s.q.copy(), s.dq.copy()))
    return states


def test_same_torques_give_bit_identical_states():
    rng = np.random.default_rng(7)
    torques = rng.uniform(-0.3, 0.3, (200, N_JOINTS)) * TORQUE_LIMIT
    a, b = _rollout(torques), _rollout(torques)
    for (ta, qa, va), (tb, qb, vb) in zip(a, b):
        assert ta == tb and np.array_equal(qa, qb) and np.array_equal(va, vb)
    # ... and the torques do matter (the comparison could fail)
    c = _rollout(torques * 0.9)
    assert not np.array_equal(a[-1][1], c[-1][1])


def test_outside_active_the_torque_is_zero_and_time_still_advances():
    rng = np.random.default_rng(3)
    torques = rng.uniform(-0.5, 0.5, (50, N_JOINTS)) * TORQUE_LIMIT
    with MujocoBackend() as limp, MujocoBackend() as driven:
        limp.reset(START)
        driven.reset(START)
        driven.activate()
        for tau in torques:
            assert limp.write(tau) is Status.OK           # OPEN: ignored
            assert driven.write(np.zeros(N_JOINTS)) is Status.OK
        assert limp.read().t == pytest.approx(50 * limp.period)
        assert np.array_equal(limp.read().q, driven.read().q)
        assert not np.allclose(limp.read().q, START)        # it fell


def test_non_finite_torque_is_refused_without_stepping():
    with MujocoBackend() as sim:
        sim.activate()
        before = sim.read().copy()
        tau = np.zeros(N_JOINTS)
        tau[4] = np.nan
        assert sim.write(tau) is Status.ERROR
        assert sim.fault.kind == "bad_command" and sim.fault.joint == 4
        assert sim.read().t == before.t and sim.read_status() is Status.ERROR


def test_torque_is_clipped_to_the_motor_range():
    with MujocoBackend() as sim:
        sim.reset(START)
        sim.activate()
        sim.write(10.0 * TORQUE_LIMIT)
        assert np.array_equal(sim.data.ctrl[:N_JOINTS], TORQUE_LIMIT)


# -- physics cross-checks against Pinocchio -------------------------------------------
def test_forward_dynamics_match_pinocchio_aba(dynamics):
    """MuJoCo's qacc = aba(q, dq, tau - D dq) (Pinocchio has no joint damping)."""
    rng = np.random.default_rng(11)
    with MujocoBackend(scene=arm_spec(disable_contacts=True, disable_friction=True)) as sim:
        for _ in range(20):
            q, dq = random_q(rng), rng.uniform(-2.0, 2.0, N_JOINTS)
            sim.reset(q, dq)
            expected = pin.aba(dynamics.model, dynamics.data, q, dq, -dynamics.damping * dq)
            np.testing.assert_allclose(sim.data.qacc[:N_JOINTS], expected,
                                       rtol=1e-9, atol=1e-8 * np.abs(expected).max())


def test_one_period_of_free_fall_matches_semi_implicit_euler(dynamics):
    """One physics step (physics_dt = period) under a torque tau, from Pinocchio terms::

        (M + h D) ddq = tau - C(q, dq) dq - g(q) - D dq      (MuJoCo's Euler: damping implicit)
        dq+ = dq + h ddq,   q+ = q + h dq+
    """
    rng = np.random.default_rng(5)
    h = 0.002
    with MujocoBackend(period=h, physics_dt=h, scene=arm_spec(disable_contacts=True, disable_friction=True)) as sim:
        sim.activate()
        for _ in range(10):
            q, dq = random_q(rng), rng.uniform(-1.0, 1.0, N_JOINTS)
            tau = rng.uniform(-0.2, 0.2, N_JOINTS) * TORQUE_LIMIT
            sim.reset(q, dq)
            assert sim.write(tau) is Status.OK
            D = np.diag(dynamics.damping)
            M = dynamics.mass_matrix(q).copy()
            rhs = tau - dynamics.bias(q, dq) - D @ dq
            ddq = np.linalg.solve(M + h * D, rhs)
            state = sim.read()
            np.testing.assert_allclose(state.dq, dq + h * ddq, rtol=0, atol=1e-10)
            np.testing.assert_allclose(state.q, q + h * (dq + h * ddq), rtol=0, atol=1e-12)
            assert state.t == h


def test_site_positions_are_current_after_stepping(dynamics):
    """``data`` is brought up to date lazily: mj_step leaves frames one step behind."""
    with MujocoBackend() as sim:
        sim.reset(START)
        for _ in range(30):
            sim.write(np.zeros(N_JOINTS))              # limp arm: it moves
        q = sim.read().q
        np.testing.assert_allclose(sim.site_position("tool"), dynamics.tool_pose(q)[0], atol=1e-12)
        np.testing.assert_allclose(sim.body_position("link7"),
                                   dynamics.frame_position(q, "link7"), atol=1e-12)


def test_a_wrench_on_the_tool_pushes_it_along_the_force(dynamics):
    """Gravity-compensated arm at rest + a force at the tool: the tool moves along the force."""
    rng = np.random.default_rng(2)
    with MujocoBackend(scene=arm_spec(disable_contacts=True)) as sim:
        sim.activate()
        for _ in range(6):
            direction = rng.normal(size=3)
            force = 15.0 * direction / np.linalg.norm(direction)
            sim.reset(START)
            tool0 = sim.site_position("tool")
            sim.apply_wrench("link7", force, point=tool0)
            for _ in range(10):
                sim.write(dynamics.gravity(sim.read().q))
            velocity = sim.body_velocity("link7")
            displacement = sim.site_position("tool") - tool0
            assert velocity @ force > 0.0
            assert displacement @ force > 0.0
            sim.clear_wrenches()
            assert not sim.data.xfrc_applied.any()


def test_gravity_compensation_holds_the_arm_still(dynamics):
    with MujocoBackend(scene=arm_spec(disable_contacts=True)) as sim:
        sim.reset(START)
        sim.activate()
        for _ in range(250):
            sim.write(dynamics.gravity(sim.read().q))
        assert np.abs(sim.read().q - START).max() < 1e-6


# -- physics step -----------------------------------------------------------------------
def test_physics_dt_that_does_not_divide_the_period_is_rejected():
    with pytest.raises(ValueError, match=r"physics_dt=0\.0015.*period=0\.002"):
        MujocoBackend(period=0.002, physics_dt=0.0015)
    with pytest.raises(ValueError, match=r"physics_dt=0\.004.*longer.*period=0\.002"):
        MujocoBackend(period=0.002, physics_dt=0.004)
    with pytest.raises(ValueError, match="positive"):
        MujocoBackend(physics_dt=-0.001)


def test_scene_timestep_is_used_when_it_divides_the_period_else_a_divisor_below_1ms():
    spec = arm_spec()
    spec.option.timestep = 0.0005
    sim = MujocoBackend(period=0.002, scene=spec)
    assert (sim.physics_dt, sim.n_substeps) == (0.0005, 4)
    spec.option.timestep = 0.0015                       # does not divide 2 ms
    sim = MujocoBackend(period=0.002, scene=spec)
    assert (sim.physics_dt, sim.n_substeps, sim.model.opt.timestep) == (0.001, 2, 0.001)


@pytest.mark.parametrize("period", [0.001, 0.002, 0.0025, 0.003, 0.004, 0.005, 0.01, 0.0333])
@pytest.mark.parametrize("timestep", [0.0007, 0.001, 0.002, 0.003])
def test_chosen_physics_dt_divides_the_period(period, timestep):
    dt, n = choose_physics_dt(period, timestep)
    assert n >= 1 and n * dt == pytest.approx(period, rel=1e-12)
    divides = abs(round(period / timestep) * timestep - period) < 1e-12 and timestep <= period
    if divides:
        assert dt == pytest.approx(timestep)
    else:
        assert dt <= MAX_AUTO_PHYSICS_DT + 1e-15
        assert period / (n - 1) > MAX_AUTO_PHYSICS_DT if n > 1 else True   # the largest such


# -- real time --------------------------------------------------------------------------
def test_realtime_simulation_time_follows_the_wall_clock(monkeypatch):
    """On injected time (the backend's monotonic clock is a FakeTime): read() simulates the
    whole periods the wall clock has let pass, never more (it is never ahead), the last
    torque held; write() only holds the torque; beyond MAX_CATCH_UP the excess wall time
    is dropped and counted."""
    import types

    from wamctl.clock import FakeTime
    from wamctl.drivers.sim import backend as sim_backend

    fake = FakeTime(start_ns=5 * 10**9)
    monkeypatch.setattr(sim_backend, "time", types.SimpleNamespace(monotonic=fake.monotonic))
    with MujocoBackend(realtime=True) as sim:
        assert not sim.lockstep
        sim.activate()
        t0 = sim.read().t
        assert sim.write(np.zeros(N_JOINTS)) is Status.OK
        assert sim.time == t0                          # write only holds the torque
        period_ns = round(sim.period * 1e9)
        rng = np.random.default_rng(3)
        elapsed_ns = 0
        for _ in range(40):
            step = int(rng.integers(0, 5 * period_ns))   # reads at any phase of the period
            fake.advance(step)
            elapsed_ns += step
            t = sim.read().t - t0
            assert t == pytest.approx(round(elapsed_ns / period_ns) * sim.period, abs=1e-12)
            assert t <= elapsed_ns / 1e9 + sim.period / 2      # never ahead of the wall clock
        overruns = sim.describe()["overruns"]
        fake.advance(round(1.0 * 1e9))                 # the simulation "stopped" for 1 s
        before = sim.read().t
        assert sim.read().t - before <= sim_backend.MAX_CATCH_UP + sim.period
        assert sim.describe()["overruns"] == overruns + 1


def test_realtime_holds_the_last_torque_between_writes():
    with MujocoBackend(realtime=True, scene=arm_spec(disable_contacts=True)) as sim:
        sim.reset(START)
        sim.activate()
        tau = np.zeros(N_JOINTS)
        tau[6] = TORQUE_LIMIT[6]                    # spin the wrist, written once
        sim.write(tau)
        q0 = sim.read().q[6]
        time.sleep(0.05)
        assert sim.read().q[6] > q0 + 0.01


# -- scenes and the task-facing API -----------------------------------------------------
def test_scene_from_path_model_and_spec():
    from wamctl.drivers.sim import STAND_SCENE
    by_path = MujocoBackend(scene=str(STAND_SCENE))
    assert by_path.scene_name == "stand"
    model = mujoco.MjModel.from_xml_path(str(WAM7_XML))
    model.opt.timestep = 0.0015
    by_model = MujocoBackend(scene=model)
    assert by_model.physics_dt == 0.001 and model.opt.timestep == 0.0015   # caller's copy untouched
    assert MujocoBackend(scene=arm_spec()).model.nq == N_JOINTS


def test_bad_scenes_are_rejected_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.xml"):
        MujocoBackend(scene=tmp_path / "nowhere.xml")
    with pytest.raises(TypeError, match="MjSpec"):
        MujocoBackend(scene=42)
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="b")
    body.add_joint(name="j1", type=mujoco.mjtJoint.mjJNT_HINGE)
    body.add_geom(size=[0.1, 0, 0])
    with pytest.raises(ValueError, match="no joint 'j2'"):
        MujocoBackend(scene=spec)


def test_ball_position_is_none_without_a_ball_and_tracks_a_ball():
    with MujocoBackend() as sim:
        assert sim.ball_position() is None
    spec = arm_spec()
    ball = spec.worldbody.add_body(name="ball", pos=[0.5, 0.0, 1.0])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0], mass=0.01)
    with MujocoBackend(scene=spec) as sim:
        np.testing.assert_allclose(sim.ball_position(), [0.5, 0.0, 1.0])
        for _ in range(50):
            sim.write(np.zeros(N_JOINTS))
        t = sim.time
        # free fall from rest: z = 1 - g t^2 / 2 to first order in the Euler step
        assert sim.ball_position()[2] == pytest.approx(1.0 - 9.81 * t * t / 2, abs=2e-3)
        assert sim.read().q.shape == (N_JOINTS,)


def ball_on_the_floor_scene() -> mujoco.MjSpec:
    from wamctl.drivers.sim import STAND_SCENE
    spec = mujoco.MjSpec.from_file(str(STAND_SCENE))
    ball = spec.worldbody.add_body(name="ball", pos=[0.5, 0.1, -0.6])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.03, 0, 0], mass=0.05,
                  contype=1, conaffinity=1)
    return spec


def test_looking_at_the_scene_does_not_change_the_trajectory():
    """Task queries rerun mj_forward lazily; with contacts (a ball bouncing on the
    floor) that must not perturb the simulation."""
    def final_state(look: bool) -> tuple[np.ndarray, np.ndarray]:
        with MujocoBackend(scene=ball_on_the_floor_scene()) as sim:
            sim.reset(np.array([0.3, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0]))
            touching = 0
            for _ in range(400):
                sim.write(np.zeros(N_JOINTS))
                if look:
                    sim.body_velocity("link7")
                    touching += sim.data.ncon > 0
            if look:
                assert touching > 100               # the ball did land
            return sim.read().q.copy(), sim.ball_position()
    (q_blind, ball_blind), (q_look, ball_look) = final_state(False), final_state(True)
    assert np.array_equal(q_blind, q_look) and np.array_equal(ball_blind, ball_look)


def test_seeded_initial_pose_is_reproducible():
    def start(seed):
        with MujocoBackend(seed=seed, initial_noise=0.01) as sim:
            return sim.read().q.copy()
    assert np.array_equal(start(4), start(4))
    assert not np.array_equal(start(4), start(5))
    with MujocoBackend(initial_noise=0.01) as sim:     # no seed: exactly qpos0
        assert np.array_equal(sim.read().q, np.zeros(N_JOINTS))


def test_describe_names_the_scene_and_the_physics_step():
    info = MujocoBackend(realtime=True).describe()
    assert info["backend"] == "sim" and info["scene"] == "stand"
    assert info["physics_dt_s"] == 0.001 and info["n_substeps"] == 2 and info["realtime"] is True


def test_viewer_without_a_display_raises_a_backend_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with MujocoBackend() as sim:
        with pytest.raises(BackendError, match="no display"):
            sim.open_viewer()


# -- instability --------------------------------------------------------------------------
def whip_scene() -> mujoco.MjSpec:
    """The arm with a stiff, nearly massless whip on the tool: explicit Euler
    diverges (omega * dt >> 2), each step multiplying the error ~1e4-fold."""
    spec = arm_spec()
    whip = spec.body("link7").add_body(name="whip", pos=[0.0, 0.0, 0.1])
    whip.add_joint(name="whip_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1, 0, 0],
                   stiffness=1e4, springref=1e-6)
    whip.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0], mass=1e-2,
                  pos=[0.0, 0.0, 0.02], contype=0, conaffinity=0)
    return spec


def test_an_unstable_scene_is_detected_and_the_reset_state_never_reported(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                       # MuJoCo writes MUJOCO_LOG.TXT here
    with MujocoBackend(period=0.002, physics_dt=0.002, scene=whip_scene()) as sim:
        sim.reset(START)
        sim.activate()
        good, status = None, Status.OK
        for _ in range(100):
            status = sim.write(np.zeros(N_JOINTS))
            if status is Status.ERROR:
                break
            good = sim.read().copy()
        assert status is Status.ERROR, "the whip should have blown up"
        assert good is not None, "at least one period should have been good"
        assert sim.fault.kind == "unstable"
        assert "physics_dt = 0.002" in sim.fault.message and "armature" in sim.fault.message
        # the data MuJoCo reset to are not passed on as a measurement
        after = sim.read()
        assert sim.read_status() is Status.ERROR
        assert after.t == good.t and np.array_equal(after.q, good.q)
        assert np.array_equal(after.dq, good.dq)
        assert sim.write(np.zeros(N_JOINTS)) is Status.ERROR          # sticky until reset
        sim.deactivate()
        with pytest.raises(SimulationUnstableError, match="until reset"):
            sim.activate()
        assert sim.fault.kind == "unstable" and not sim.is_active
        sim.reset(START)
        assert sim.fault is None and sim.read_status() is Status.OK
        assert sim.read().t == 0.0 and np.array_equal(sim.read().q, START)
