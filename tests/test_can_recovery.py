"""Recovery as on the real arm: after a fault the idled arm sinks (it does not fall) until
it rests on a stop, outside the soft limits; ``wamctl move`` brings it back inside slowly,
saying so; and the emulator says what happened, one line per event."""
from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest

from wamctl import backend as backend_registry
from wamctl import movesession, robot
from wamctl.backend import Lifecycle
from wamctl.cli import main
from wamctl.drivers.can import CanBackend
from wamctl.drivers.sim import MujocoBackend

#: Where a fault left the arm: J2 0.02 rad beyond its soft limit (1.95), still sinking outward.
SUNK = robot.START.copy()
SUNK[1] = 1.97
SINKING = np.zeros(robot.N_JOINTS)
SINKING[1] = 0.02


class SunkArm(MujocoBackend):
    """The simulated arm as a fault left it (lockstep: it stays where it is until moved)."""

    def open(self) -> MujocoBackend:
        first = self.lifecycle is Lifecycle.CLOSED
        super().open()
        if first:
            self.reset(SUNK, SINKING)
        return self


def test_move_from_outside_the_soft_limits_goes_back_inside_slowly_and_says_so(monkeypatch, capsys):
    """A plan from a state that is outside and moving outward would overshoot further out
    before it turns ("start slower or closer"); the move waits for rest, plans from rest,
    brings J2 inside at a fifth of the speed, then moves to the goal."""
    monkeypatch.setitem(backend_registry.BACKENDS, "sim", (__name__, "SunkArm"))
    monkeypatch.setattr(movesession, "REST_WAIT", 0.05)      # lockstep: the arm does not settle by itself
    assert main(["move", "start", "--backend", "sim"]) == 0, capsys.readouterr()
    captured = capsys.readouterr()
    assert "J2 at +1.970 rad, 0.020 rad outside [-1.950, +1.950]" in captured.err
    assert "First back inside" in captured.err and "20%" in captured.err
    assert "back inside the soft limits" in captured.out and "move plan" in captured.out
    assert "inside the soft limits: now the move to the goal" in captured.err


def test_the_emulator_logs_wake_ups_faults_demotions_and_activations(capsys):
    """Against ``wamctl emulate`` (in this process): one line each for the pucks woken, the
    position defined, the start's Shift+Activate, the injected fault, the host's demotion
    after it and the emulated operator's Shift+Activate."""
    channel = f"emulog-{uuid.uuid4().hex}"
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(main([
        "emulate", "-i", "virtual", "-c", channel, "--activate", "--seconds", "3", "--pacing",
        "torque", "--auto-activate", "0.2", "--fault", "silent:3@1.0", "--fault", "answer:3@1.3"])),
        daemon=True)
    thread.start()
    bus = can.Bus(interface="virtual", channel=channel)
    backend = CanBackend(bus=bus, zeroing="home", wake_time=0.02, reply_timeout=0.05,
                         query_timeout=0.2, probe_timeout=0.1, activate_timeout=2.0,
                         notify=lambda sentence: None)
    try:
        deadline = time.monotonic() + 3.0
        while True:
            try:
                backend.open()
                break
            except Exception:
                assert time.monotonic() < deadline
                time.sleep(0.05)
        backend.activate()
        while backend.fault is None and time.monotonic() < deadline + 2:
            backend.read()
            backend.write(np.zeros(robot.N_JOINTS))
            time.sleep(0.005)
        assert backend.fault is not None and backend.fault.kind == "puck_silent"
        backend.idle()
        time.sleep(0.5)                    # the operator's 0.2 s, and the puck answers again
        backend.activate()
    finally:
        backend.close()
        thread.join(timeout=10)
        bus.shutdown()
    assert result == [0]
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("wamctl emulate:")]
    wanted = ["puck(s) 1-7 woken from RESET", "the host defined the joint positions",
              "--activate: Shift+Activate - WAM active", "fault: puck 3 silent",
              "host: Shift+Idle", "s after the fall, the arm at rest): Shift+Activate"]
    for text in wanted:
        assert sum(text in line for line in lines) == 1, (text, lines)


def test_the_emulated_operator_reactivates_only_an_arm_at_rest():
    """After a fall to Shift-idle he waits ``auto_activate`` and then for the arm to stand
    still (an idled WAM sinks): while it moves he does not press, once it rests he does."""
    from wamctl.drivers.can import HeldArm, VirtualWam
    from wamctl.drivers.can.emulator.virtual_wam import OPERATOR_REST_TIME

    bus = can.Bus(interface="virtual", channel=f"rest-{uuid.uuid4().hex}")
    arm = HeldArm(robot.START)
    wam = VirtualWam(bus, arm, zeroed=True, awake=True, auto_activate=0.05).start()
    try:
        wam.press("activate")
        arm.place(robot.START, velocity=np.full(robot.N_JOINTS, 0.3))    # sinking
        wam.press("idle", by="host")
        time.sleep(0.05 + 3 * OPERATOR_REST_TIME)
        assert wam.safety.mode.name == "IDLE", "he pressed while the arm still moved"
        arm.place(arm.joint_positions())                                 # on its stop
        deadline = time.monotonic() + 2.0
        while wam.safety.mode.name != "ACTIVE" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert wam.safety.mode.name == "ACTIVE"
        assert wam.events("activated") or wam.stats.auto_activations == 1
    finally:
        wam.stop()
        bus.shutdown()


def test_the_idled_arm_comes_to_rest_on_a_stop_it_does_not_fall_through():
    """From the start pose, pucks idle: the shoulder sinks forward at a few tenths of a
    rad/s and rests on J2's stop (2.0 rad), outside the soft limit."""
    from wamctl.drivers.can.product import idle_brake_joint
    from wamctl.drivers.sim.arm import MujocoArm

    arm = MujocoArm(q0=robot.START)
    brake = idle_brake_joint()
    peak = 0.0
    for _ in range(int(10.0 / arm.period)):
        arm.step(np.zeros(robot.N_JOINTS), brake)
        peak = max(peak, abs(arm._sim.read().dq[1]))
    state = arm._sim.read()
    arm.close()
    assert 0.05 < peak < 1.0, peak                 # sinking, not falling (free: > 3 rad/s)
    assert state.q[1] == pytest.approx(2.0, abs=0.02) and abs(state.dq[1]) < 0.01


def test_a_move_as_learning_makes_it_starts_from_a_sinking_arm_outside_the_limits():
    """``moves.move_to`` (the start of every rollout and teach-in): from outside the soft
    limits it plans from rest and tracks back inside, instead of refusing the plan."""
    from wamctl.loop import ControlLoop
    from wamctl.moves import move_to

    with SunkArm() as arm:
        result = move_to(arm, robot.START, loop=ControlLoop(arm))
        result.loop.raise_for_fault()
        assert result.max_error < 1e-2 and abs(arm.read().q[1] - robot.START[1]) < 1e-2
