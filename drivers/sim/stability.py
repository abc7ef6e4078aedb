"""Detecting a MuJoCo blow-up, which MuJoCo 4 otherwise hides.

When the integrator diverges MuJoCo prints "Nan, Inf or huge value in QACC",
calls ``mj_resetData`` and carries on from the initial state: without a check,
a reset arm would be reported as if it were measured data
(shared/reference/ballcup-models.md §6.3). The signs checked after every
control period are

* an increment of the warning counters ``mjWARN_BADQACC``, ``mjWARN_BADQPOS``,
  ``mjWARN_BADQVEL`` (MuJoCo keeps the counters through its own reset), and
* a non-finite entry in ``qpos``, ``qvel`` or ``qacc`` (with auto-reset off),
* simulation time running backwards (the reset sets it to zero).
"""
from __future__ import annotations

import mujoco
import numpy as np

_WATCHED = (
    (mujoco.mjtWarning.mjWARN_BADQACC, "acceleration (QACC)"),
    (mujoco.mjtWarning.mjWARN_BADQPOS, "position (QPOS)"),
    (mujoco.mjtWarning.mjWARN_BADQVEL, "velocity (QVEL)"),
)


class InstabilityMonitor:
    """Remembers MuJoCo's warning counters and reports what changed.

    Parameters
    ----------
    model : mujoco.MjModel
        Used to name the degree of freedom that went bad.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self._model = model
        self._counts = np.zeros(len(_WATCHED), dtype=np.int64)
        self._time = 0.0

    def rearm(self, data: mujoco.MjData) -> None:
        """Accept the current counters and time as the new baseline (after a reset)."""
        for k, (warning, _) in enumerate(_WATCHED):
            self._counts[k] = data.warning[warning].number
        self._time = float(data.time)

    def rearm_time(self, data: mujoco.MjData) -> None:
        """Accept ``data.time`` as the new baseline (after the backend rewrote it)."""
        self._time = float(data.time)

    def check(self, data: mujoco.MjData) -> str | None:
        """What went wrong since the last check, or ``None`` if the step was good."""
        for k, (warning, what) in enumerate(_WATCHED):
            stat = data.warning[warning]
            if stat.number != self._counts[k]:
                self._counts[k] = stat.number
                return (f"MuJoCo reported a NaN, Inf or huge {what} at "
                        f"{self._dof_name(int(stat.lastinfo))} and reset the simulation")
        for name in ("qpos", "qvel", "qacc"):
            values = getattr(data, name)
            if not np.all(np.isfinite(values)):
                bad = int(np.flatnonzero(~np.isfinite(values))[0])
                return f"non-finite {name}[{bad}]"
        if data.time < self._time:
            return f"simulation time ran backwards ({self._time:.6f} s -> {data.time:.6f} s)"
        self._time = float(data.time)
        return None

    def _dof_name(self, dof: int) -> str:
        if not 0 <= dof < self._model.nv:
            return f"DOF {dof}"
        joint = int(self._model.dof_jntid[dof])
        name = mujoco.mj_id2name(self._model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        return f"DOF {dof} (joint {name!r})" if name else f"DOF {dof}"
