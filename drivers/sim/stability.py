"""Detecting a MuJoCo blow-up, which MuJoCo 4 otherwise hides.

When the integrator diverges MuJoCo prints "Nan, Inf or huge value in QACC",
calls ``mj_resetData`` and carries on from the initial state: without a check,
a reset arm would be reported as if it were measured data (MuJoCo's
``mj_checkPos``/``mj_checkVel``/``mj_checkAcc`` in its API reference; the reset is
what the ``autoreset`` disable flag, ``mjDSBL_AUTORESET``, turns off). The signs checked after every
control period are

* an increment of the warning counters ``mjWARN_BADQACC``, ``mjWARN_BADQPOS``,
  ``mjWARN_BADQVEL`` (MuJoCo keeps the counters through its own reset), and
* a non-finite entry in ``qpos``, ``qvel`` or ``qacc`` (with auto-reset off),
* simulation time running backwards (the reset sets it to zero),
* a speed in ``qvel`` beyond :data:`MAX_SPEED`: a diverging integrator passes
  through finite but absurd states before MuJoCo's own threshold (1e10) trips,
  and a destabilised string whipped the wrist to 494 rad within one 2 ms period,
  which the safety monitor would otherwise report as a position fault.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

_WATCHED = (
    (mujoco.mjtWarning.mjWARN_BADQACC, "acceleration (QACC)"),
    (mujoco.mjtWarning.mjWARN_BADQPOS, "position (QPOS)"),
    (mujoco.mjtWarning.mjWARN_BADQVEL, "velocity (QVEL)"),
)


#: No body of these scenes moves this fast (a 25 kg arm's joints reach a few rad/s,
#: a whipped string segment tens of rad/s) [rad/s or m/s]; beyond it the state is a
#: blow-up, not motion.
MAX_SPEED = 1.0e4


class InstabilityMonitor:
    """Watches one :class:`mujoco.MjData` for the signs of a blow-up.

    It runs after every control period, so it keeps live views of the warning
    counters and state arrays (MjData's buffers never move) and has a fast
    path: one dot product per array, finite unless an entry is NaN, Inf or
    beyond 1e154 (which is a blow-up too).

    Parameters
    ----------
    model : mujoco.MjModel
        Used to name the degree of freedom that went bad.
    data : mujoco.MjData
        The simulation state to watch.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._model = model
        self._stats = [data.warning[warning] for warning, _ in _WATCHED]
        self._arrays = (("qpos", data.qpos), ("qvel", data.qvel), ("qacc", data.qacc))
        self._data = data
        self._counts = [0] * len(_WATCHED)
        self._time = 0.0
        self.rearm()

    def rearm(self) -> None:
        """Accept the current counters and time as the new baseline (after a reset)."""
        self._counts = [stat.number for stat in self._stats]
        self._time = float(self._data.time)

    def rearm_time(self) -> None:
        """Accept ``data.time`` as the new baseline (after the backend rewrote it)."""
        self._time = float(self._data.time)

    def check(self) -> str | None:
        """What went wrong since the last check, or ``None`` if the step was good."""
        for k, stat in enumerate(self._stats):
            if stat.number != self._counts[k]:
                self._counts[k] = stat.number
                return (f"MuJoCo reported a NaN, Inf or huge {_WATCHED[k][1]} at "
                        f"{self._dof_name(int(stat.lastinfo))} and reset the simulation")
        for name, values in self._arrays:
            if not math.isfinite(values @ values):
                bad = np.flatnonzero(~np.isfinite(values))
                where = f"{name}[{int(bad[0])}]" if bad.size else f"a huge value in {name}"
                return f"non-finite {where}" if bad.size else where
        qvel = self._data.qvel
        if qvel @ qvel > MAX_SPEED * MAX_SPEED:
            dof = int(np.argmax(np.abs(qvel)))
            return f"a speed of {abs(qvel[dof]):.3g} at {self._dof_name(dof)} (beyond {MAX_SPEED:.0e})"
        time = self._data.time
        if time < self._time:
            return f"simulation time ran backwards ({self._time:.6f} s -> {time:.6f} s)"
        self._time = time
        return None

    def _dof_name(self, dof: int) -> str:
        if not 0 <= dof < self._model.nv:
            return f"DOF {dof}"
        joint = int(self._model.dof_jntid[dof])
        name = mujoco.mj_id2name(self._model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        return f"DOF {dof} (joint {name!r})" if name else f"DOF {dof}"
