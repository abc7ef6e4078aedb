"""The virtual WAM as the bus itself: it serves the hub's protocol in its own process.

Through ``wamctl hub`` a control cycle across processes wakes four Python
processes in turn (host -> hub -> pucks -> hub -> host), and on a shared VM
every wake-up of a Python process costs about 100-150 us of cold caches and
system calls (measured: the hub alone spends a median 126 us per relayed
read). A real WAM has no relay: the pucks sit on the bus, one hop from the
host, as they do on the kernel's ``vcan0``. :class:`HubBus` does the same
without the kernel: the emulator's process runs a
:class:`~wamctl.drivers.can.hub.CanHub` and is the node inside it, so a GET P
is read, answered and written back in one wake-up of one process::

    host --TCP--> [ emulator process: hub + pucks + physics ] --TCP--> host

Every other client (``wamctl status``, the loop's fail-safe handle, a second
host) still connects to it as to ``wamctl hub``: the same protocol, the same
``CAN_CONFIG`` line, the same loopback-only port.

The hub calls the pucks in its own thread; the pucks' replies are queued for
every client and go out in one write when the frame's handling returns, or at
once with :meth:`HubBus.push` (a GET P is answered *before* the emulator
simulates up to it: the host is waiting).
"""
from __future__ import annotations

from typing import Any

import can

from ..hub import CanHub


class HubBus(can.BusABC):
    """The emulator's end of the :class:`CanHub` it serves (``bus`` of
    :class:`~.virtual_wam.VirtualWam`): frames it sends reach every client of
    ``channel``; frames reach it as calls from the hub, never through :meth:`recv`.

    Parameters
    ----------
    hub : CanHub
        Not yet serving: :meth:`VirtualWam.start` attaches the pucks and serves it
        from the emulator's thread; :meth:`VirtualWam.stop` closes it.
    channel : str
        The channel the pucks are on (python-can's ``channel``, default ``can0``).
    """

    def __init__(self, hub: CanHub, channel: str = "can0", **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.hub = hub
        self.channel_info = channel

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.hub.emit(msg)

    def push(self) -> None:
        """Write what the pucks sent so far now, not when the frame's handling returns."""
        self.hub.flush_node()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("the pucks on a HubBus are called by the hub; nothing to receive")

    def python_can_config(self) -> dict[str, object]:
        """What a host passes to python-can to reach this bus (as :meth:`CanHub.python_can_config`)."""
        return self.hub.python_can_config(self.channel_info)
