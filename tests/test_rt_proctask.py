"""What the watcher reads of another process (wamctl.proctask): state, time on the CPU, dying."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from wamctl.proctask import Task


def test_a_sleeping_process_is_asleep_and_does_not_run():
    child = subprocess.Popen([sys.executable, "-c", "import time; print('up', flush=True); time.sleep(60)"],
                             stdout=subprocess.PIPE, text=True)
    try:
        child.stdout.readline()
        with Task(child.pid) as task:
            time.sleep(0.05)
            before = task.cpu_ns()
            time.sleep(0.1)
            assert task.state() == "S" and not task.exiting()
            assert before is not None and task.cpu_ns() - before < 5_000_000   # < 5 % of 100 ms
            child.kill()
            child.wait()
            assert task.exiting() and task.state() in ("X", "Z")
    finally:
        if child.poll() is None:
            child.kill()


def test_a_spinning_process_runs_and_uses_the_cpu():
    child = subprocess.Popen([sys.executable, "-c", "print('up', flush=True)\nwhile True: pass"],
                             stdout=subprocess.PIPE, text=True)
    try:
        child.stdout.readline()
        with Task(child.pid) as task:
            before, t0 = task.cpu_ns(), time.monotonic_ns()
            time.sleep(0.2)
            ran, watched = task.cpu_ns() - before, time.monotonic_ns() - t0
            assert task.state() == "R"
            assert ran > 0.2 * watched        # it got a CPU at least a fifth of the time
    finally:
        child.kill()
        child.wait()


def test_a_stopped_process_is_not_running_and_a_missing_one_is_gone():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        with Task(child.pid) as task:
            os.kill(child.pid, signal.SIGSTOP)
            deadline = time.monotonic() + 5
            while task.state() != "T" and time.monotonic() < deadline:
                time.sleep(0.01)
            assert task.state() == "T"
    finally:
        child.kill()
        child.wait()
    gone = Task(child.pid)
    assert gone.exiting() and gone.state() == "X" and gone.cpu_ns() is None
    gone.close()
