"""The one MJCF agrees with the DH table (kinematics) and with Pinocchio (dynamics).

(a) Standard DH forward kinematics from :mod:`wamctl.robot`, written out here
    in numpy::

        T_0 = Tz(SHOULDER_HEIGHT),   T_i = T_{i-1} Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)

    joint i turns about z of frame i-1 through its origin; the ``tool`` site is
    frame 7. MuJoCo's ``xaxis``/``xanchor`` and the site pose must match.
(b) Pinocchio (through :class:`wamctl.dynamics.ArmDynamics`) and MuJoCo, both
    reading ``wam7.xml``: gravity g(q) = ``qfrc_bias`` at zero velocity,
    C(q, v) v + g = ``qfrc_bias``, M qdd + C v + g + D v = ``mj_inverse``, and
    M = ``mj_fullM``; contacts and the joints' dry friction off (MuJoCo's
    ``frictionloss`` is a constraint, which Pinocchio does not solve, and would
    leak into ``mj_inverse`` as joint limits would), states inside the joint ranges.
(c) The friction and armature tables reach both: MuJoCo's ``dof_damping``,
    ``dof_frictionloss`` and ``dof_armature``, Pinocchio's ``damping``,
    ``friction`` and ``armature``.
"""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from wamctl.dynamics import ArmDynamics
from wamctl.model import WAM7_XML
from wamctl.robot import DH_A, DH_ALPHA, DH_D, JOINT_LOWER, JOINT_NAMES, JOINT_UPPER, N_JOINTS, SHOULDER_HEIGHT

KINEMATICS_TOL = 1e-9     # m and unitless (rotation entries)
DYNAMICS_TOL = 1e-8       # N m, kg m^2


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """World poses of DH frames 0..7, each a 4x4 homogeneous transform."""
    def rz(theta: float) -> np.ndarray:
        c, s = np.cos(theta), np.sin(theta)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def rx(alpha: float) -> np.ndarray:
        c, s = np.cos(alpha), np.sin(alpha)
        return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])

    def translate(x: float, z: float) -> np.ndarray:
        T = np.eye(4)
        T[0, 3], T[2, 3] = x, z
        return T

    frames = [translate(0.0, SHOULDER_HEIGHT)]
    for i in range(N_JOINTS):
        frames.append(frames[-1] @ rz(q[i]) @ translate(0.0, DH_D[i]) @ translate(DH_A[i], 0.0)
                      @ rx(DH_ALPHA[i]))
    return frames


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_path(str(WAM7_XML))
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS
    return model, mujoco.MjData(model)


def test_the_friction_and_armature_tables_are_in_the_one_model_for_both_engines():
    from wamctl.robot import ARMATURE, DAMPING, FRICTION

    model = mujoco.MjModel.from_xml_path(str(WAM7_XML))
    np.testing.assert_allclose(model.dof_damping, DAMPING, rtol=1e-6)
    np.testing.assert_allclose(model.dof_frictionloss, FRICTION, rtol=1e-6)
    np.testing.assert_allclose(model.dof_armature, ARMATURE, rtol=1e-6)
    pin_model = ArmDynamics().model
    np.testing.assert_allclose(pin_model.damping, DAMPING, rtol=1e-6)
    np.testing.assert_allclose(pin_model.friction, FRICTION, rtol=1e-6)
    np.testing.assert_allclose(pin_model.armature, ARMATURE, rtol=1e-6)
    assert (FRICTION > 0).all() and (DAMPING > 0).all()


def test_dry_friction_holds_a_joint_below_its_threshold_and_not_above():
    """The Coulomb friction acts as MuJoCo's friction constraint: a gravity-compensated
    J7 pushed by 80 % of its friction torque hardly turns; at 200 % it accelerates."""
    from wamctl.robot import FRICTION

    model = mujoco.MjModel.from_xml_path(str(WAM7_XML))
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    dynamics = ArmDynamics()
    turned = {}
    for share in (0.8, 2.0):
        data = mujoco.MjData(model)
        for _ in range(500):
            data.ctrl[:] = dynamics.gravity(data.qpos)
            data.ctrl[6] += share * FRICTION[6]
            mujoco.mj_step(model, data)
        turned[share] = abs(float(data.qpos[6]))
    assert turned[0.8] < 0.005 < 0.05 < turned[2.0], turned


@pytest.fixture(scope="module")
def dynamics() -> ArmDynamics:
    return ArmDynamics()


def inside_ranges(rng: np.random.Generator, n: int) -> np.ndarray:
    """n poses within 5-95 % of each joint range, shape (n, 7)."""
    return JOINT_LOWER + (JOINT_UPPER - JOINT_LOWER) * rng.uniform(0.05, 0.95, (n, N_JOINTS))


joint_angles = arrays(np.float64, N_JOINTS, elements=st.floats(-np.pi, np.pi, allow_nan=False))


def test_model_has_the_tables_joints_and_ranges(mj):
    model, _ = mj
    for i, name in enumerate(JOINT_NAMES):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert model.jnt_qposadr[jid] == i
        np.testing.assert_allclose(model.jnt_range[jid], [JOINT_LOWER[i], JOINT_UPPER[i]])


@settings(max_examples=200, deadline=None)
@given(q=joint_angles)
def test_joint_axes_and_tool_follow_the_dh_table(mj, q):
    model, data = mj
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    frames = dh_frames(q)
    for i, name in enumerate(JOINT_NAMES):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        np.testing.assert_allclose(data.xaxis[jid], frames[i][:3, 2], atol=KINEMATICS_TOL)
        np.testing.assert_allclose(data.xanchor[jid], frames[i][:3, 3], atol=KINEMATICS_TOL)
    tool = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
    np.testing.assert_allclose(data.site_xpos[tool], frames[7][:3, 3], atol=KINEMATICS_TOL)
    np.testing.assert_allclose(data.site_xmat[tool].reshape(3, 3), frames[7][:3, :3],
                               atol=KINEMATICS_TOL)


def test_dh_reference_is_not_trivially_satisfied():
    """The reference FK itself: at q = 0 the WAM stands straight up, 0.346 + 0.55 +
    0.30 + 0.0609 m tall (the elbow offsets cancel), and a J1 turn leaves it there."""
    top = dh_frames(np.zeros(N_JOINTS))[7][:3, 3]
    np.testing.assert_allclose(top, [0.0, 0.0, SHOULDER_HEIGHT + 0.55 + 0.30 + 0.0609], atol=1e-12)
    bent = dh_frames(np.array([0.0, np.pi / 2, 0, 0, 0, 0, 0]))[7][:3, 3]
    assert bent[2] == pytest.approx(SHOULDER_HEIGHT)      # J2 folds the arm horizontal


@pytest.mark.parametrize("seed", range(4))
def test_pinocchio_matches_mujoco_dynamics(mj, dynamics, seed):
    model, data = mj
    rng = np.random.default_rng(seed)
    mass = np.zeros((model.nv, model.nv))
    for q in inside_ranges(rng, 50):
        v = rng.uniform(-2.0, 2.0, N_JOINTS)
        a = rng.uniform(-5.0, 5.0, N_JOINTS)

        # gravity: qfrc_bias at zero velocity
        data.qpos[:], data.qvel[:] = q, 0.0
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(dynamics.gravity(q), data.qfrc_bias, rtol=0, atol=DYNAMICS_TOL)

        # C(q, v) v + g and the mass matrix (armature included in both)
        data.qvel[:] = v
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(dynamics.bias(q, v), data.qfrc_bias, rtol=0, atol=DYNAMICS_TOL)
        mujoco.mj_fullM(model, data, mass)
        np.testing.assert_allclose(dynamics.mass_matrix(q), mass, rtol=0, atol=DYNAMICS_TOL)

        # inverse dynamics; Pinocchio's RNEA plus the joint damping D v
        data.qacc[:] = a
        mujoco.mj_inverse(model, data)
        np.testing.assert_allclose(dynamics.inverse_dynamics(q, v, a), data.qfrc_inverse,
                                   rtol=0, atol=DYNAMICS_TOL)

        # tool forward kinematics
        position, rotation = dynamics.tool_pose(q)
        tool = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
        np.testing.assert_allclose(position, data.site_xpos[tool], atol=KINEMATICS_TOL)
        np.testing.assert_allclose(rotation, data.site_xmat[tool].reshape(3, 3), atol=KINEMATICS_TOL)


def test_damping_is_what_separates_rnea_from_mj_inverse(mj, dynamics):
    """The damping term is real: without it the two would differ by D v."""
    model, data = mj
    q, v, a = inside_ranges(np.random.default_rng(9), 1)[0], np.full(N_JOINTS, 1.5), np.zeros(N_JOINTS)
    data.qpos[:], data.qvel[:], data.qacc[:] = q, v, a
    mujoco.mj_inverse(model, data)
    np.testing.assert_allclose(data.qfrc_inverse - dynamics.bias(q, v), dynamics.damping * v,
                               atol=DYNAMICS_TOL)
    assert np.abs(dynamics.damping * v).min() > 1e-3
