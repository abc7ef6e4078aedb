"""The CAN test rig: a virtual WAM and the CAN backend on a fresh in-process bus.

Tests that drive the real host driver against the emulated pucks in one process all need
the same five objects and the same teardown order (host first, so its last frames still
reach the pucks; then the pucks' thread, their physics, both bus ends)::

    with can_rig(MujocoArm(q0=START), wam={"pacing": "torque"}, host=OPTIONS) as (wam, backend):
        backend.open()
        ...
"""
from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from typing import Any

import can

from wamctl.drivers.can import CanBackend, VirtualWam


@contextlib.contextmanager
def can_rig(physics: Any, *, wam: dict[str, Any] | None = None,
            host: dict[str, Any] | None = None) -> Iterator[tuple[VirtualWam, CanBackend]]:
    """``VirtualWam(physics, zeroed=True, awake=True, **wam)`` started on one end of a fresh
    ``virtual`` channel, ``CanBackend(**host)`` on the other; everything closed on exit,
    ``physics`` included."""
    channel = f"rig-{uuid.uuid4().hex}"
    wam_bus = can.Bus(interface="virtual", channel=channel)
    host_bus = can.Bus(interface="virtual", channel=channel)
    emulator = VirtualWam(wam_bus, physics, **{"zeroed": True, "awake": True, **(wam or {})}).start()
    backend = CanBackend(bus=host_bus, **(host or {}))
    try:
        yield emulator, backend
    finally:
        backend.close()
        emulator.stop()
        physics.close()
        wam_bus.shutdown()
        host_bus.shutdown()


def run_cycles_at_home(backend: CanBackend, cycles: int = 50) -> None:
    """Open and activate ``backend`` against a zeroed, held virtual WAM at HOME and run
    ``cycles`` read/zero-torque cycles: every one OK, the arm read at HOME, the eight pucks
    found, no reply missed and no frame the host did not expect."""
    import numpy as np

    from wamctl.backend import Status
    from wamctl.robot import HOME

    backend.open()
    backend.activate()
    assert sorted(backend.pucks) == [1, 2, 3, 4, 5, 6, 7, 10]
    for _ in range(cycles):
        state = backend.read()
        assert backend.write(np.zeros(7)) is Status.OK, backend.fault
    np.testing.assert_allclose(state.q, HOME, atol=1e-3)
    assert backend.stats.missed_replies == 0 and backend.stats.unexpected == 0


def assert_bus_off_within(backend: CanBackend, ticks: int = 20) -> None:
    """Cycle ``backend`` (read, zero torques) until a tick fails; it must within ``ticks``,
    on a ``bus_off`` fault."""
    import numpy as np

    from wamctl.backend import Status

    for _ in range(ticks):
        backend.read()
        if backend.write(np.zeros(7)) is Status.ERROR:
            break
    assert backend.fault is not None and backend.fault.kind == "bus_off", backend.fault
