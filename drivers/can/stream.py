"""Several CAN frames in one write, where the bus is a socketcand stream.

On a CAN bus, frames sent back to back by one node follow each other within
microseconds. Over python-can's ``socketcand`` client (``wamctl hub``,
``wamctl emulate --serve``) every ``send()`` is a TCP write of its own, and each
write wakes the other end once: on a shared VM a wake-up of a Python process
costs about 100 us, so the seven pucks' replies to one GET P, or the host's two
torque frames, are better one write. :func:`burst_writer` gives that write
where the bus has it; elsewhere (``socketcan``, ``virtual``, hardware) frames
are sent one by one, as the kernel already queues them without waking anyone.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import can


def burst_writer(bus: can.BusABC) -> Callable[[Sequence[can.Message]], None] | None:
    """A function that writes ``messages`` in one piece on ``bus``, or None where the bus
    is not a socketcand stream. It raises what the bus's ``send`` raises
    (:class:`can.CanError`, :class:`OSError`)."""
    tcp_send = getattr(bus, "_tcp_send", None)     # python-can's SocketCanDaemonBus
    if not callable(tcp_send):
        return None
    from can.interfaces.socketcand.socketcand import convert_can_message_to_ascii_message

    def write(messages: Sequence[can.Message]) -> None:
        tcp_send("".join(convert_can_message_to_ascii_message(m) for m in messages))

    return write
