"""The CAN backend and ``wamctl emulate`` in separate processes over a real SocketCAN vcan0.

Needs a kernel with vcan: run inside the VM (``tools/run-in-vcan-vm.sh``) or
after ``tools/setup-can.sh vcan0``. Functional, not timed: under the VM's
software emulation Python runs 15-30x slower, so deadlines are generous and
fault latencies are counted in ticks, never in seconds.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wamctl.backend import Status
from wamctl.robot import HOME, KD_SL, KP_SL, N_JOINTS

pytestmark = pytest.mark.vcan

CHANNEL = os.environ.get("WAMCTL_VCAN", "vcan0")
PROJECT = Path(__file__).resolve().parents[1]
#: Slow guest: generous deadlines (the protocol, not the timing, is under test).
VM_OPTIONS = dict(reply_timeout=0.25, query_timeout=1.0, probe_timeout=1.0, wake_time=0.2,
                  safety_poll_ticks=1, zeroing="home", activate_timeout=30.0)
STARTUP_LIMIT = 180.0   # s for the emulator to import MuJoCo and answer, in the VM

if not Path(f"/sys/class/net/{CHANNEL}").exists():
    pytest.skip(f"no SocketCAN interface {CHANNEL} on this kernel: run these tests in the VM "
                f"(tools/run-in-vcan-vm.sh) or after tools/setup-can.sh {CHANNEL}",
                allow_module_level=True)

from wamctl.drivers.can import CanBackend  # noqa: E402  (python-can's socketcan needs AF_CAN)


class Emulator:
    """``wamctl emulate`` as a child process, commanded through its stdin."""

    def __init__(self, workdir: Path) -> None:
        self.log_path = workdir / "emulator.log"
        self._log = open(self.log_path, "w")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(PROJECT), *filter(None, [os.environ.get("PYTHONPATH")])])}
        self.process = subprocess.Popen(
            # torque pacing: in the slow guest the arm must not run on between ticks
            # (the protocol is under test); the emulated operator re-activates the
            # WAM after each fault, which demotes it to Shift-idle; --no-rt: in the 1 GB
            # guest the emulator's locked memory and FIFO priority are not what is tested
            [sys.executable, "-m", "wamctl", "emulate", "-i", "socketcan", "-c", CHANNEL, "--activate",
             "--pacing", "torque", "--auto-activate", "0.5", "--no-rt"],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log, cwd=workdir,
            env=env, text=True)

    def log(self) -> str:
        return self.log_path.read_text()

    def command(self, line: str, acknowledgement: str, timeout: float = 60.0) -> None:
        """Send a pendant/fault command and wait until the emulator reports it applied."""
        seen = self.log().count(acknowledgement)
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()
        deadline = time.monotonic() + timeout
        while self.log().count(acknowledgement) <= seen:
            assert self.process.poll() is None, f"the emulator exited:\n{self.log()}"
            assert time.monotonic() < deadline, f"no {acknowledgement!r} from the emulator:\n{self.log()}"
            time.sleep(0.01)

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.process.stdin.write("quit\n")
                self.process.stdin.flush()
                self.process.wait(timeout=60)
            except (BrokenPipeError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()
        self._log.close()


@pytest.fixture(scope="module")
def emulator(tmp_path_factory):
    emu = Emulator(tmp_path_factory.mktemp("emulate"))
    yield emu
    emu.close()


def open_backend(emulator: Emulator) -> CanBackend:
    """Open against the emulator, retrying while it is still starting up."""
    deadline = time.monotonic() + STARTUP_LIMIT
    while True:
        backend = CanBackend(interface="socketcan", channel=CHANNEL, **VM_OPTIONS)
        try:
            backend.open()
            return backend
        except Exception:
            backend.close()
            assert emulator.process.poll() is None, f"the emulator exited:\n{emulator.log()}"
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def hold(backend: CanBackend, q_ref: np.ndarray, ticks: int) -> Status:
    """PD hold (no model: the arm rests folded at home against its stops)."""
    for _ in range(ticks):
        state = backend.read()
        if backend.read_status() is Status.ERROR:
            return Status.ERROR
        if backend.write(KP_SL * (q_ref - state.q) - KD_SL * state.dq) is Status.ERROR:
            return Status.ERROR
    return Status.OK


def ticks_to_fault(backend: CanBackend, q_ref: np.ndarray, limit: int = 10) -> int:
    for n in range(1, limit + 1):
        if hold(backend, q_ref, 1) is Status.ERROR:
            return n
    pytest.fail(f"no fault within {limit} ticks: {backend.stats}")


def test_start_up_and_cycles_across_processes(emulator):
    backend = open_backend(emulator)
    try:
        assert sorted(backend.pucks) == [1, 2, 3, 4, 5, 6, 7, 10]
        assert backend.zeroed_at_start is False          # the emulator powers up unzeroed
        cts = np.array([backend.pucks[n].cts for n in range(1, 8)])
        state = backend.read()
        from wamctl.drivers.can.protocol import WAM7_TRANSMISSION
        error = np.abs(WAM7_TRANSMISSION.joint_to_motor_position(state.q - HOME)) * cts / (2 * np.pi)
        assert np.all(error <= 1.0 + 1e-6), f"defined at home, read {state.q}"
        backend.activate()
        q_ref = state.q.copy()
        cycles = backend.stats.cycles
        assert hold(backend, q_ref, 300) is Status.OK, backend.fault
        stats = backend.stats
        assert stats.cycles - cycles == 300
        assert stats.missed_replies == 0 and stats.malformed == 0 and stats.unexpected == 0
        assert stats.position_replies == N_JOINTS * stats.cycles
        assert np.all(np.abs(backend.read().q - q_ref) < 0.05)
    finally:
        backend.close()


def test_faults_across_processes(emulator):
    backend = open_backend(emulator)
    try:
        backend.activate()
        q_ref = backend.read().q.copy()
        assert hold(backend, q_ref, 20) is Status.OK, backend.fault

        emulator.command("silent:3", "puck 3 silent")
        assert ticks_to_fault(backend, q_ref) <= 2
        assert backend.fault.kind == "puck_silent" and backend.fault.joint == 2
        emulator.command("answer:3", "puck 3 answers again")
        backend.idle()                # as the loop does: the safety puck is now Shift-idle
        backend.activate()            # ... until the (emulated) operator's Shift+Activate
        assert hold(backend, q_ref, 20) is Status.OK, backend.fault

        # an error frame travels through the kernel's vcan and error-filter path
        emulator.command("error_frame", "sent an error frame")
        assert ticks_to_fault(backend, q_ref) == 1
        assert backend.fault.kind == "error_frame"
        backend.idle()
        backend.activate()
        assert hold(backend, q_ref, 20) is Status.OK, backend.fault

        emulator.command("estop", "safety mode ESTOP")
        assert ticks_to_fault(backend, q_ref) <= 2
        assert backend.fault.kind == "estop"
    finally:
        backend.close()
