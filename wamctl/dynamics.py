"""Rigid-body dynamics of the arm through Pinocchio, cheap enough for every tick.

Model and data are kept apart as in Pinocchio: :class:`ArmDynamics` owns one
``pinocchio.Model`` (constant) and one ``pinocchio.Data`` (scratch) built from the
same MJCF that MuJoCo simulates, so the controller's model *is* the simulated arm.

Equations (n = 7 joints)
------------------------
Inverse dynamics::

    tau = M(q) qdd + C(q, qd) qd + g(q) + D qd

with M the joint-space mass matrix *including* the reflected rotor inertia
(MJCF ``armature``, which Pinocchio parses), g the gravity torques and D the
viscous joint damping (MJCF ``damping``; Pinocchio parses but does not apply it,
so it is added here to match MuJoCo's ``mj_inverse``).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pinocchio as pin

from .model import WAM7_XML

#: Name of the tool-plate frame (DH frame 7) in the MJCF.
TOOL_FRAME = "tool"


class ArmDynamics:
    """Gravity, inverse dynamics, mass matrix and tool kinematics of the arm.

    Parameters
    ----------
    model_path : str or Path, optional
        Robot-only MJCF (default: the packaged WAM). Its first top-level body must
        be the robot root at the world origin (Pinocchio drops that body's pose).
    gravity : array_like, shape (3,), optional
        World gravity [m/s^2]. Pinocchio ignores ``<option gravity>``, so it is set
        here explicitly (default ``(0, 0, -9.81)``, as in the MJCF).

    Notes
    -----
    All methods return *views into Pinocchio's data* or preallocated buffers;
    copy them if you keep them across calls. Costs (7 DOF, from Python):
    gravity ≈ 1 µs, RNEA ≈ 1.5 µs, CRBA ≈ 1.5 µs, tool FK ≈ 0.7 µs.
    """

    def __init__(self, model_path: str | Path = WAM7_XML,
                 gravity: np.ndarray | tuple[float, float, float] = (0.0, 0.0, -9.81)) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            self.model: pin.Model = pin.buildModelFromMJCF(str(model_path))
        self.model.gravity.linear = np.asarray(gravity, dtype=float)
        self.data: pin.Data = self.model.createData()
        self.nq: int = int(self.model.nq)
        self.damping: np.ndarray = np.array(self.model.damping, dtype=float)
        self.tool_frame_id: int = int(self.model.getFrameId(TOOL_FRAME))
        self._tau = np.zeros(self.nq)
        self._mass = np.zeros((self.nq, self.nq))

    # -- joint-space dynamics --------------------------------------------------
    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques g(q) [N m], shape (7,)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q)

    def inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                         out: np.ndarray | None = None) -> np.ndarray:
        """tau = M(q) ddq + C(q, dq) dq + g(q) + D dq [N m], shape (7,).

        Parameters
        ----------
        q, dq, ddq : ndarray, shape (7,)
            Joint positions [rad], velocities [rad/s], accelerations [rad/s^2].
        out : ndarray, shape (7,), optional
            Buffer to write into (allocation-free use in the loop).
        """
        tau = pin.rnea(self.model, self.data, q, dq, ddq)
        if out is None:
            out = self._tau
        np.multiply(self.damping, dq, out=out)
        out += tau
        return out

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space mass matrix M(q) [kg m^2], shape (7, 7), symmetric.

        Includes the armature (reflected rotor inertia) on the diagonal.
        """
        upper = pin.crba(self.model, self.data, q)
        # crba fills the upper triangle only
        np.copyto(self._mass, upper)
        lower = np.tril_indices(self.nq, -1)
        self._mass[lower] = self._mass.T[lower]
        return self._mass

    def bias(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq) dq + g(q) [N m], shape (7,) (without damping)."""
        return pin.nonLinearEffects(self.model, self.data, q, dq)

    # -- kinematics ------------------------------------------------------------
    def tool_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-plate pose in the world: position [m] shape (3,), rotation shape (3, 3)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        placement = self.data.oMf[self.tool_frame_id]
        return placement.translation.copy(), placement.rotation.copy()

    def tool_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Tool Jacobian in world-aligned axes, shape (6, 7): rows (v [m/s], w [rad/s])."""
        return pin.computeFrameJacobian(self.model, self.data, q, self.tool_frame_id,
                                        pin.LOCAL_WORLD_ALIGNED)

    def frame_position(self, q: np.ndarray, frame: str) -> np.ndarray:
        """World position [m] of a named MJCF body or site, shape (3,)."""
        fid = self.model.getFrameId(frame)
        if fid >= self.model.nframes:
            raise KeyError(f"no frame {frame!r} in the model")
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[fid].translation.copy()
