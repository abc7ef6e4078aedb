"""The Ball-in-a-Cup scene: geometry, kinematic cross-checks and string stability."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wamctl import robot
from wamctl.dynamics import ArmDynamics
from wamctl.tasks.ballcup.kinematics import CupKinematics
from wamctl.tasks.ballcup.scene import BALL_BODY, BOTTOM_SITE, RIM_SITE, BallCupConfig, build_model, build_spec

BADQACC = mujoco.mjtWarning.mjWARN_BADQACC


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the cwd


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return build_model()


@pytest.fixture(scope="module")
def dynamics() -> ArmDynamics:
    return ArmDynamics()


def _at_start(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[: robot.N_JOINTS] = robot.START
    mujoco.mj_forward(model, data)
    return data


def test_arm_is_the_packaged_model_plus_two_hinges_per_moving_segment(model):
    config = BallCupConfig()
    assert model.nu == robot.N_JOINTS
    assert model.nv == robot.N_JOINTS + 2 * (config.n_segments - 1)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(robot.N_JOINTS)]
    assert names == list(robot.JOINT_NAMES)
    assert model.opt.timestep == config.physics_dt


def test_string_hangs_straight_down_from_the_cup_at_the_start_pose(model):
    config = BallCupConfig()
    data = _at_start(model)
    rim, bottom = data.site(RIM_SITE).xpos, data.site(BOTTOM_SITE).xpos
    axis = (rim - bottom) / np.linalg.norm(rim - bottom)
    np.testing.assert_allclose(axis, [0, 0, 1], atol=1e-12)  # cup upright at START
    assert np.linalg.norm(rim - bottom) == pytest.approx(config.cup_depth)
    knot = data.body("B0").xpos
    ball = data.body(BALL_BODY).xpos
    np.testing.assert_allclose(ball[:2], knot[:2], atol=1e-12)
    assert knot[2] - ball[2] == pytest.approx(config.string_length + config.ball_radius)
    assert data.ncon == 0  # ball clear of the string end, the cup and the arm


def test_ball_hangs_still_at_the_start_pose(model, dynamics):
    """Gravity compensation plus PD at START: the ball barely moves in 0.5 s (the arm-only
    gravity model leaves the 132 g cup to the PD, which sags a few mm, but nothing swings)."""
    data = _at_start(model)
    start_ball = data.body(BALL_BODY).xpos.copy()
    for _ in range(500):
        q, dq = data.qpos[:7].copy(), data.qvel[:7].copy()
        data.ctrl[:] = robot.KP_SL * (robot.START - q) - robot.KD_SL * dq + dynamics.gravity(q)
        mujoco.mj_step(model, data)
    moved = data.body(BALL_BODY).xpos - start_ball
    assert np.linalg.norm(moved[:2]) < 2e-3 and np.linalg.norm(moved) < 1e-2


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7))
def test_cup_kinematics_from_pinocchio_matches_mujoco_sites(model, dynamics, unit):
    q = robot.START + 0.8 * np.asarray(unit) * (robot.JOINT_UPPER - robot.JOINT_LOWER) / 2
    q = np.clip(q, robot.JOINT_LOWER, robot.JOINT_UPPER)
    data = mujoco.MjData(model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    path = CupKinematics(dynamics=dynamics).path(q[None, :])
    np.testing.assert_allclose(path.rim[0], data.site(RIM_SITE).xpos, atol=1e-9)
    np.testing.assert_allclose(path.bottom[0], data.site(BOTTOM_SITE).xpos, atol=1e-9)
    np.testing.assert_allclose(path.axis[0], data.body("cup").xmat.reshape(3, 3)[:, 2], atol=1e-9)


def _swing(model: mujoco.MjModel, dynamics: ArmDynamics, amplitude: np.ndarray, freq: float,
           seconds: float, period: float = 0.002) -> tuple[float | None, float]:
    """Track q0 + A sin(2π f t) with libbarrett's stiff PD + gravity, torques clipped.

    Returns the time of the first MuJoCo instability warning (or None) and how
    high the ball flew above the rim [m] (proof that the swing was violent).
    """
    data = _at_start(model)
    nsub = round(period / model.opt.timestep)
    omega = 2 * np.pi * freq
    peak = -np.inf
    for k in range(int(seconds / period)):
        t = k * period
        q, dq = data.qpos[:7].copy(), data.qvel[:7].copy()
        q_ref = robot.START + amplitude * np.sin(omega * t)
        dq_ref = amplitude * omega * np.cos(omega * t)
        tau = robot.KP_LIBBARRETT * (q_ref - q) + robot.KD_LIBBARRETT * (dq_ref - dq) + dynamics.gravity(q)
        data.ctrl[:] = np.clip(tau, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
        mujoco.mj_step(model, data, nsub)
        if data.warning[BADQACC].number or not np.all(np.isfinite(data.qacc)):
            return t, peak
        peak = max(peak, data.body(BALL_BODY).xpos[2] - data.site(RIM_SITE).xpos[2])
    return None, peak


#: Violent swings: twice the shoulder/elbow/wrist-pitch amplitudes of the string's
#: stability swing test (joints 2/4/6 at q0 + [0.35, 0.5, 0.3] sin(2π 1.2 t)), and all seven joints at 90 % of
#: their velocity limits (capped at 0.6 rad) at 1 Hz.
SWINGS = {
    "j246_x2_1.2Hz": (2.0 * np.array([0, 0.35, 0, 0.5, 0, 0.3, 0]), 1.2),
    "all_joints_1Hz": (np.minimum(0.9 * robot.VELOCITY_LIMIT / (2 * np.pi), 0.6), 1.0),
}


@pytest.mark.parametrize("name", sorted(SWINGS))
def test_violent_swings_raise_no_mujoco_warning(model, dynamics, name):
    amplitude, freq = SWINGS[name]
    unstable_at, ball_above_rim = _swing(model, dynamics, amplitude, freq, seconds=4.0)
    assert unstable_at is None, f"string went unstable at t={unstable_at:.3f} s"
    assert ball_above_rim > 0.2  # the ball really was flung over the cup


def test_destabilised_string_is_detected_by_the_warning_counter(dynamics):
    """The same check fires on a variant without damping/armature and a 10 ms step,
    so the stability test above is not vacuous."""
    unstable = build_model(BallCupConfig(string_damping=0.0, string_armature=0.0, physics_dt=0.01))
    amplitude, freq = SWINGS["j246_x2_1.2Hz"]
    unstable_at, _ = _swing(unstable, dynamics, amplitude, freq, seconds=4.0, period=0.01)
    assert unstable_at is not None


def test_spec_is_fresh_each_call():
    a, b = build_spec(), build_spec(BallCupConfig(n_segments=10))
    assert a.compile().nv != b.compile().nv


@pytest.mark.parametrize("field,value", [("string_length", 0.0), ("n_segments", 1),
                                         ("ball_radius", 0.05), ("physics_dt", -1.0)])
def test_bad_config_is_rejected_with_the_field_name(field, value):
    with pytest.raises(ValueError, match=field.split("_")[0]):
        BallCupConfig(**{field: value})


def _held_arm_step(model, data, dynamics, n):
    for _ in range(n):
        q, dq = data.qpos[:7].copy(), data.qvel[:7].copy()
        data.ctrl[:] = robot.KP_LIBBARRETT * (robot.START - q) - robot.KD_LIBBARRETT * dq + dynamics.gravity(q)
        mujoco.mj_step(model, data)


def test_the_ball_bounces_off_the_cup_about_half_as_fast(dynamics):
    """A ball like the string's, dropped free onto the floor of the (held, upright) cup,
    comes back up at about half its impact speed: the contact is not the default
    inelastic one, so a ball can bounce off the rim (restitution from the ball's
    solref; a damping ratio of 1 would give none)."""
    config = BallCupConfig()
    outcome = {}
    for dampratio in (config.ball_dampratio, 1.0):
        spec = build_spec(config.with_(ball_dampratio=dampratio))
        floor = _at_start(spec.compile()).site(BOTTOM_SITE).xpos.copy()
        drop = spec.worldbody.add_body(name="probe", pos=floor + [0, 0, 0.06])
        drop.add_freejoint()
        drop.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[config.ball_radius, 0, 0], mass=config.ball_mass,
                      priority=1, solref=[config.contact_timeconst, dampratio], contype=1, conaffinity=1)
        model = spec.compile()
        data = mujoco.MjData(model)
        data.qpos[:7] = robot.START
        mujoco.mj_forward(model, data)
        vz_dof = model.jnt_dofadr[model.body("probe").jntadr[0]] + 2     # the free joint's vertical speed
        vz = []
        for _ in range(300):
            _held_arm_step(model, data, dynamics, 1)
            vz.append(data.qvel[vz_dof])
        vz = np.array(vz)
        hit = int(np.argmax(vz > 0))
        outcome[dampratio] = -vz[hit:hit + 30].max() / vz[:hit].min()
    assert 0.35 < outcome[config.ball_dampratio] < 0.65, outcome
    assert outcome[1.0] < 0.1, outcome


def test_the_string_drapes_over_the_cup_and_touches_nothing_else(model, dynamics):
    """In the violent swing the string meets the cup (wall, rim, base) but never the
    ball, the arm or itself, and the chain stays stable."""
    geom = {i: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(model.ngeom)}
    data = _at_start(model)
    amplitude, freq = SWINGS["j246_x2_1.2Hz"]
    omega = 2 * np.pi * freq
    pairs = set()
    for k in range(1500):
        t = k * 0.002
        q, dq = data.qpos[:7].copy(), data.qvel[:7].copy()
        tau = (robot.KP_LIBBARRETT * (robot.START + amplitude * np.sin(omega * t) - q)
               + robot.KD_LIBBARRETT * (amplitude * omega * np.cos(omega * t) - dq) + dynamics.gravity(q))
        data.ctrl[:] = np.clip(tau, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
        mujoco.mj_step(model, data, 2)
        assert not data.warning[BADQACC].number
        for c in data.contact[:data.ncon]:
            a, b = sorted((geom[c.geom1], geom[c.geom2]))
            if a.startswith("G") or b.startswith("G"):
                pairs.add((a, b))
    assert pairs, "the string never touched the cup"
    for a, b in pairs:
        string, other = (a, b) if a.startswith("G") and a[1:].isdigit() else (b, a)
        assert other.startswith("cup_"), (a, b)
