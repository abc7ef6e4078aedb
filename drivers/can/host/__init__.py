"""The host side of the WAM's CAN bus: what a program that drives the arm needs.

* :mod:`~.bus` - the only way onto a bus (:func:`open_bus`), through the guard;
* :mod:`~.sampling` - replies to joint samples (:class:`ReplyTracker`,
  :class:`JointSampler`, :class:`VelocityFilter`): pure, no bus, no clock;
* :mod:`~.limits` - the torques the pucks can deliver;
* :mod:`~.link` - frames to and from the pucks, property I/O;
* :mod:`~.startup` - from a bus to a configured arm;
* :mod:`~.options` - the backend's options, in frozen groups;
* :mod:`~.backend` - :class:`CanBackend`;
* :mod:`~.failsafe` - :func:`idle_wam`: idle the arm from a fresh handle, no backend.

Nothing here imports the emulator, the MuJoCo driver or the tasks.
"""
from __future__ import annotations

from .backend import CanBackend
from .bus import open_bus
from .failsafe import CanFailSafe, FailsafeReport, idle_wam, idle_wam_on, open_failsafe_bus
from .link import CanStatistics
from .options import BusOptions, CanOptions, CycleOptions, StartupOptions

__all__ = ["BusOptions", "CanBackend", "CanFailSafe", "CanOptions", "CanStatistics", "CycleOptions", "FailsafeReport",
           "StartupOptions", "idle_wam", "idle_wam_on", "open_bus", "open_failsafe_bus"]
