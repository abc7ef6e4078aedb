"""The host probe where cyclictest is not installed: ``python -m wamctl.pyprobe``.

The same schedule as cyclictest's in a separate Python process: SCHED_FIFO,
memory locked, collector frozen and off, absolute deadlines on the loop's
grid, the release points it missed skipped; no numpy, nothing allocated
while it measures (:class:`wamctl.probe.HostProbe` starts and reads it).
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from typing import Any


def python_probe_main(argv: list[str] | None = None) -> int:
    """A minimal cyclictest in Python: SCHED_FIFO, absolute deadlines at ``k T +
    --offset-us`` of CLOCK_MONOTONIC (the loop's grid, a little ahead), missed ones skipped.

    Prints ``ready <monotonic_ns>`` once measuring, and on SIGINT/SIGTERM one JSON
    line: ``cycles``, ``histogram`` (µs -> count below one period), ``max_us``,
    ``spikes`` ([wake ns, lateness ns] beyond the trigger), ``spikes_total``,
    ``sched_fifo``. Uses no numpy and allocates nothing while it measures.

    With ``--stream`` (:class:`wamctl.probestream.SessionProbe`) it prints
    ``ready <monotonic_ns> fifo|other`` and then ``<wake_ns> <lateness_ns>`` for
    every wake-up, written every 10 ms or so (after the wake-up was measured).
    """
    import argparse
    import ctypes
    import ctypes.util
    import gc
    from array import array

    parser = argparse.ArgumentParser(prog="python -m wamctl.pyprobe", description=python_probe_main.__doc__)
    parser.add_argument("--period-us", type=int, default=2000)
    parser.add_argument("--priority", type=int, default=80)
    parser.add_argument("--trigger-us", type=int, default=200)
    parser.add_argument("--capacity", type=int, default=100_000)
    parser.add_argument("--offset-us", type=int, default=0,
                        help="release this long after each multiple of the period")
    parser.add_argument("--stream", action="store_true", help="print every wake-up as it happens")
    args = parser.parse_args(argv)
    period = args.period_us * 1000
    trigger = args.trigger_us * 1000
    offset = args.offset_us * 1000
    fifo = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
    except (AttributeError, OSError):
        fifo = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.mlockall(1 | 2)   # MCL_CURRENT | MCL_FUTURE; refused is fine
    except OSError:
        pass
    histogram = array("q", bytes(8 * args.period_us))
    spikes = array("q", bytes(16 * args.capacity))
    stop = [False]

    def on_signal(signum: int, frame: Any) -> None:
        stop[0] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    gc.collect()
    gc.freeze()
    gc.disable()
    now, sleep = time.monotonic_ns, time.sleep
    cycles = kept = total = worst = 0
    start = now()
    deadline = -(-(start - offset) // period) * period + offset   # k T + offset
    if deadline <= start:
        deadline += period
    if args.stream:
        return _stream(args, start, deadline, period, stop, fifo)
    print(f"ready {start}", flush=True)
    while not stop[0]:
        delay = deadline - now()
        if delay > 0:
            sleep(delay / 1e9)
        woke = now()
        late = woke - deadline
        if late < 0:
            late = 0
        cycles += 1
        us = late // 1000
        if us < args.period_us:
            histogram[us] += 1
        if late > worst:
            worst = late
        if late > trigger:
            total += 1
            if kept < args.capacity:
                spikes[2 * kept] = woke
                spikes[2 * kept + 1] = late
                kept += 1
        deadline += period
        while deadline <= woke:   # missed release points are skipped, as cyclictest does
            deadline += period
    gc.enable()
    result = {"cycles": cycles, "max_us": worst // 1000, "spikes_total": total, "sched_fifo": fifo,
              "histogram": {str(i): c for i, c in enumerate(histogram) if c},
              "spikes": [[spikes[2 * i], spikes[2 * i + 1]] for i in range(kept)]}
    print(json.dumps(result), flush=True)
    return 0


def _stream(args: Any, start: int, deadline: int, period: int, stop: list[bool], fifo: bool) -> int:
    """The ``--stream`` schedule: every wake-up printed, in batches every ~10 ms."""
    now, sleep = time.monotonic_ns, time.sleep
    out = sys.stdout
    batch = max(1, 10_000_000 // period)
    lines: list[str] = []
    print(f"ready {start} {'fifo' if fifo else 'other'}", flush=True)
    try:
        while not stop[0]:
            delay = deadline - now()
            if delay > 0:
                sleep(delay / 1e9)
            woke = now()
            late = woke - deadline
            lines.append(f"{woke} {late if late > 0 else 0}\n")
            if len(lines) >= batch:
                out.write("".join(lines))
                out.flush()
                lines.clear()
            deadline += period
            while deadline <= woke:
                deadline += period
        out.write("".join(lines))
        out.flush()
    except BrokenPipeError:   # the reader is gone: nothing to report to
        pass
    return 0


if __name__ == "__main__":
    sys.exit(python_probe_main())
