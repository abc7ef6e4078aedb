"""Test doubles for the control-loop tests: an in-process arm integrated with the
controller's own rigid-body model (or as a plain double integrator).

Not a backend for users: the MuJoCo backend (``wamctl.drivers.sim``) is that.
"""
from __future__ import annotations

import numpy as np

from wamctl import robot
from wamctl.backend import Backend, BackendFault, JointState, Status
from wamctl.dynamics import ArmDynamics


class FakeArm(Backend):
    """A lockstep 7-joint arm: ``write`` integrates one period (semi-implicit Euler).

    With ``dynamics`` the plant is ``M(q) ddq = tau - C(q,dq)dq - g(q) - D dq``
    (the same model the controllers use, so a perfect feed-forward tracks
    exactly); without, a unit double integrator ``ddq = tau``.

    ``fail_at`` = (tick, "read"|"write", kind) injects a backend fault.
    """

    name = "fake"

    def __init__(self, period: float = 0.002, q0=None, dq0=None,
                 dynamics: ArmDynamics | None = None, fail_at=None, lockstep: bool = True,
                 substeps: int = 4) -> None:
        super().__init__(period)
        self.lockstep = lockstep
        self.dynamics = dynamics
        self.substeps = substeps
        self._q0 = np.array(robot.START if q0 is None else q0, dtype=float)
        self._dq0 = np.zeros(robot.N_JOINTS) if dq0 is None else np.array(dq0, dtype=float)
        self.state = JointState(0.0, self._q0.copy(), self._dq0.copy())
        self._plant = self.state.copy()  # integrated in write, copied out by read
        self.fail_at = fail_at
        self.ticks = 0
        self.sent: list[np.ndarray] = []
        self.idled = 0

    def _open(self) -> None:
        self._plant = JointState(0.0, self._q0.copy(), self._dq0.copy())

    def read(self) -> JointState:
        if self.fail_at and self.fail_at[0] == self.ticks and self.fail_at[1] == "read":
            self.fault = BackendFault(self.fail_at[2], "injected read fault", 2)
        p = self._plant
        self.state.t = p.t
        np.copyto(self.state.q, p.q)
        np.copyto(self.state.dq, p.dq)
        return self.state

    def write(self, tau: np.ndarray) -> Status:
        if self.fail_at and self.fail_at[0] == self.ticks and self.fail_at[1] == "write":
            self.fault = BackendFault(self.fail_at[2], "injected write fault")
            return Status.ERROR
        tau = np.array(tau, dtype=float) if self.is_active else np.zeros(robot.N_JOINTS)
        self.sent.append(tau.copy())
        h = self.period / self.substeps
        s = self._plant
        for _ in range(self.substeps):
            if self.dynamics is None:
                ddq = tau
            else:
                d = self.dynamics
                rhs = tau - d.bias(s.q, s.dq) - d.damping * s.dq
                ddq = np.linalg.solve(d.mass_matrix(s.q), rhs)
            s.dq += h * ddq
            s.q += h * s.dq
        s.t += self.period
        self.ticks += 1
        return Status.OK

    def idle(self) -> None:
        self.idled += 1
        super().idle()


# -- for the real-time session (tests/test_rt_session.py): built in the child by name ------------
class MarkerFailSafe:
    """Writes what happened to ``marker`` (a file path), so a test can see the parent's
    fail-safe act after the child process is gone."""

    def __init__(self, marker: str) -> None:
        self.marker = marker
        with open(marker, "w") as f:
            f.write("opened\n")

    def engage(self) -> str:
        import os
        import time

        with open(self.marker, "a") as f:
            f.write(f"engaged {time.monotonic_ns()} pid {os.getpid()}\n")
        return "the test arm's marker was written"

    def close(self) -> None:
        with open(self.marker, "a") as f:
            f.write("closed\n")


class FailsafeArm(FakeArm):
    """A :class:`FakeArm` with a fail-safe the parent opens (``marker``: a file path)."""

    name = "failsafe-fake"

    def __init__(self, marker: str, period: float = 0.002, **kwargs) -> None:
        kwargs.setdefault("dynamics", ArmDynamics())   # gravity compensation holds it still
        super().__init__(period=period, **kwargs)
        self.marker = marker

    @classmethod
    def failsafe(cls, **options):
        return MarkerFailSafe(options["marker"])

    def _close(self) -> None:
        import os

        with open(self.marker, "a") as f:
            f.write(f"backend closed pid {os.getpid()}\n")


class ProbeRunner:
    """Runner factory target for session tests: each method exercises one path."""

    def __init__(self, backend, config, notify=None) -> None:
        self.backend, self.config, self._notify = backend, config, notify

    def echo(self, *args, **kwargs):
        import os
        import sys
        import threading

        return {"args": args, "kwargs": kwargs, "pid": os.getpid(),
                "threads": threading.active_count(), "switch_interval": sys.getswitchinterval(),
                "backend": self.backend.name, "active": self.backend.is_active}

    def tell(self, text):
        self._notify(text)
        return "told"

    def fail(self, kind):
        from wamctl.errors import ConfigError, SafetyFault
        from wamctl.safety import Fault, FaultRecord

        if kind == "safety":
            fault = Fault.limit_violation(7, 0.014, 3, "velocity", 7.5, 6.0)
            record = FaultRecord(4)
            record.push(7, self.backend.read(), np.ones(7), np.zeros(7))
            raise SafetyFault(fault, record)
        if kind == "config":
            raise ConfigError("must be > 0", source="test", field="x", value=-1)
        raise ZeroDivisionError("a bug in the runner")

    def unpicklable(self):
        return lambda: None

    def hang_in_a_tick(self, ticks_before: int):
        """Run a wall-clock loop whose controller blocks forever after some ticks."""
        import time

        from wamctl.clock import WallClock
        from wamctl.controllers import GravityCompensation
        from wamctl.loop import ControlLoop

        class Hang(GravityCompensation):
            def update(self, tick, state, tau_out):
                super().update(tick, state, tau_out)
                if tick == ticks_before:
                    while True:
                        time.sleep(3600)

        # no stall policy: what is tested is the watcher, not how this host schedules the ticks
        loop = ControlLoop(self.backend, ArmDynamics(), clock=WallClock(self.backend.period), stall=None)
        return loop.run(Hang(ArmDynamics()), 10 ** 6)

    def run_briefly(self, ticks: int = 50):
        """A short clean wall-clock run of gravity compensation: the backend stays active."""
        from wamctl.clock import WallClock
        from wamctl.controllers import GravityCompensation
        from wamctl.loop import ControlLoop

        # no stall policy: what is tested is what the child does between calls, not this host
        loop = ControlLoop(self.backend, ArmDynamics(), clock=WallClock(self.backend.period), stall=None)
        result = loop.run(GravityCompensation(ArmDynamics()), ticks)
        return {"fault": None if result.fault is None else result.fault.quantity,
                "active": self.backend.is_active}

    def commands(self):
        """What the arm got so far: how many commands, the last one, where it is."""
        return {"count": len(self.backend.sent), "last": self.backend.sent[-1].tolist() if self.backend.sent else None,
                "q": self.backend.read().q.tolist(), "active": self.backend.is_active}

    def fail_in(self, ticks: int, kind: str = "puck_silent"):
        """A backend read fault ``ticks`` commands from now (during the hold between calls)."""
        self.backend.fail_at = (self.backend.ticks + ticks, "read", kind)
        return True

    def spin_in_a_tick(self, ticks_before: int):
        """A wall-clock loop whose controller spins forever (running, never ticking)."""
        from wamctl.clock import WallClock
        from wamctl.controllers import GravityCompensation
        from wamctl.loop import ControlLoop

        class Spin(GravityCompensation):
            def update(self, tick, state, tau_out):
                super().update(tick, state, tau_out)
                while tick == ticks_before:
                    pass

        # no stall policy: what is tested is the watcher, not how this host schedules the ticks
        loop = ControlLoop(self.backend, ArmDynamics(), clock=WallClock(self.backend.period), stall=None)
        return loop.run(Spin(ArmDynamics()), 10 ** 6)

    def stop_in_a_loop(self):
        """A wall-clock loop stopped by an injected backend fault, raised as the episode
        runners raise a start that failed in every attempt."""
        from wamctl.clock import WallClock
        from wamctl.controllers import GravityCompensation
        from wamctl.loop import ControlLoop

        self.backend.fail_at = (self.backend.ticks + 5, "read", "puck_silent")
        # no stall policy: only the injected fault stops it, however this host schedules it
        loop = ControlLoop(self.backend, ArmDynamics(), clock=WallClock(self.backend.period), stall=None)
        loop.run(GravityCompensation(ArmDynamics()), 50).raise_for_fault()

    def hold_forever(self):
        """A long wall-clock loop (the test kills the process during it)."""
        from wamctl.clock import WallClock
        from wamctl.controllers import GravityCompensation
        from wamctl.loop import ControlLoop

        loop = ControlLoop(self.backend, ArmDynamics(), clock=WallClock(self.backend.period), stall=None)
        return loop.run(GravityCompensation(ArmDynamics()), 10 ** 6)


def make_probe_runner(backend, config, notify):
    return ProbeRunner(backend, config, notify)


class LossyEpisodes:
    """An episode runner on a wall-clock arm whose every episode loses its first attempt.

    The rewards are the closed-form ``reach`` task's (:class:`wamctl.tasks.TaskRunner`);
    each episode first runs gravity compensation on the wall clock until an injected
    backend fault (``puck_silent``) stops it (the lost attempt, told through ``notify``
    as a real runner tells it), then the same parameters again, cleanly: the shape of
    a Ball-in-a-Cup rollout that a host stall cost one attempt.
    """

    def __init__(self, backend, config, notify=None) -> None:
        from wamctl.tasks import TaskRunner, load_task

        self.backend, self._notify = backend, notify or (lambda text: None)
        self.task = TaskRunner(load_task("reach"))

    def _loop_run(self, ticks: int, fail_after: int | None):
        from wamctl.clock import WallClock
        from wamctl.controllers import GravityCompensation
        from wamctl.loop import ControlLoop

        self.backend.fail_at = None if fail_after is None else (self.backend.ticks + fail_after, "read", "puck_silent")
        # no stall policy: only the injected fault stops an attempt, however this host schedules it
        loop = ControlLoop(self.backend, ArmDynamics(), clock=WallClock(self.backend.period), stall=None)
        return loop.run(GravityCompensation(ArmDynamics()), ticks)

    def run_episode(self, params, **kwargs):
        lost_run = self._loop_run(40, 10)
        assert lost_run.fault is not None, "the injected fault did not stop the attempt"
        lost = [{"attempt": 1, "phase": "movement", **lost_run.fault.as_dict()}]
        self._notify(f"attempt 1/2 of this rollout lost in the movement ({lost_run.fault.message}); "
                     f"running the same parameters again")
        clean = self._loop_run(20, None)
        result = self.task.run_episode(params, **{k: v for k, v in kwargs.items() if k != "world_seed"})
        result.info.update(stats=clean.stats.as_dict(), fault=None, lost_attempts=lost)
        return result

    def positive_rewards(self, rewards):
        return self.task.positive_rewards(rewards)


def make_lossy_episodes(backend, config, notify=None):
    return LossyEpisodes(backend, config, notify)
