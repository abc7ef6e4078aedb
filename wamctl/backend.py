"""The backend interface: what the control loop needs from a robot, real or simulated.

Lifecycle (as ros2_control's hardware components)::

    CLOSED --open()--> OPEN (comms up, state readable)
           --activate()--> ACTIVE (torques accepted)
           --deactivate()--> OPEN --close()--> CLOSED

``close()`` is idempotent and also deactivates; backends are context managers.
Inside the loop nothing raises: :meth:`Backend.read` and :meth:`Backend.write`
return a :class:`Status` and keep the reason in :attr:`Backend.fault`, and the
loop turns it into an exception at its boundary.

Backends are created by name (like python-can's interfaces) and imported lazily,
so the core never imports a driver and a missing optional dependency only fails
when that backend is chosen::

    with create_backend("sim") as robot:
        robot.activate()
        state = robot.read()
"""
from __future__ import annotations

import enum
import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .errors import BackendError, BackendNotAvailableError, LifecycleError
from .robot import N_JOINTS


class Status(enum.IntEnum):
    """Result of a real-time backend call."""

    OK = 0
    #: The call failed; :attr:`Backend.fault` says why. The loop stops the arm.
    ERROR = 1


class Lifecycle(enum.Enum):
    CLOSED = "closed"
    OPEN = "open"
    ACTIVE = "active"


@dataclass
class JointState:
    """Measured joint state; backends reuse one instance (copy to keep it).

    Attributes
    ----------
    t : float
        Time of the measurement [s]: simulation time for lockstep backends,
        ``time.monotonic()`` for wall-clock ones.
    q : ndarray, shape (7,)
        Joint positions [rad].
    dq : ndarray, shape (7,)
        Joint velocities [rad/s].
    """

    t: float = 0.0
    q: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    dq: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))

    def copy(self) -> JointState:
        return JointState(self.t, self.q.copy(), self.dq.copy())


@dataclass(frozen=True)
class BackendFault:
    """Why a backend call returned :attr:`Status.ERROR`.

    Attributes
    ----------
    kind : str
        Short machine-readable name: ``"unstable"``, ``"puck_silent"``,
        ``"estop"``, ``"idle"``, ``"bus_off"``, ``"error_frame"``, ...
    message : str
        A sentence for the operator saying what happened and what to do.
    joint : int or None
        0-based joint index when one joint is to blame.
    """

    kind: str
    message: str
    joint: int | None = None

    def __str__(self) -> str:
        return self.message


class Backend(ABC):
    """A 7-joint torque-controlled arm.

    Subclasses implement the ``_open/_activate/_deactivate/_close`` hooks and
    ``read``/``write``; the base class enforces the lifecycle.

    Attributes
    ----------
    period : float
        Control period [s] the backend is driven at.
    lockstep : bool
        True when time advances only through :meth:`write` (simulation in
        lockstep); False when the robot runs on its own clock (hardware, or a
        simulation paced by the wall clock).
    fault : BackendFault or None
        The reason for the last :attr:`Status.ERROR`.
    held_command : ndarray, shape (7,), or None
        The torque [N m] the backend holds now, as the last control loop handed
        it over (None: none since :meth:`activate`). Loops start from it, so the
        torque-rate limit holds across runs and across loops on one backend (an
        episode, the hold between episodes, the next episode); :meth:`activate`
        and :meth:`deactivate` clear it (a backend that drops its held torque
        otherwise, such as a simulator's reset, clears it too).
    """

    #: Registry name, set by subclasses.
    name: str = "abstract"

    def __init__(self, period: float = 0.002) -> None:
        if not (0.0 < period <= 0.1):
            raise ValueError(f"control period must be in (0, 0.1] s, got {period!r}")
        self.period = float(period)
        self.lockstep = False
        self.fault: BackendFault | None = None
        self.held_command: np.ndarray | None = None
        self._lifecycle = Lifecycle.CLOSED

    # -- lifecycle -----------------------------------------------------------------
    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    @property
    def is_active(self) -> bool:
        return self._lifecycle is Lifecycle.ACTIVE

    def open(self) -> Backend:
        """Bring communication up; the state becomes readable. Returns ``self``."""
        if self._lifecycle is not Lifecycle.CLOSED:
            return self
        self._open()
        self._lifecycle = Lifecycle.OPEN
        return self

    def activate(self) -> None:
        """Accept torque commands (brakes off / pucks in torque mode)."""
        if self._lifecycle is Lifecycle.CLOSED:
            raise LifecycleError(f"{self.name}: activate() before open()")
        if self._lifecycle is Lifecycle.ACTIVE:
            return
        self.fault = None
        self.held_command = None
        self._activate()
        self._lifecycle = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """Stop accepting torques and idle the arm. Never raises on a dead link."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return
        self.held_command = None
        try:
            self._deactivate()
        finally:
            self._lifecycle = Lifecycle.OPEN

    def close(self) -> None:
        """Deactivate if needed and release everything. Idempotent."""
        if self._lifecycle is Lifecycle.CLOSED:
            return
        try:
            self.deactivate()
        finally:
            try:
                self._close()
            finally:
                self._lifecycle = Lifecycle.CLOSED

    def __enter__(self) -> Backend:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- hooks ---------------------------------------------------------------------
    @abstractmethod
    def _open(self) -> None: ...

    # optional hooks: a backend without anything to do there keeps these no-ops
    def _activate(self) -> None:  # noqa: B027
        pass

    def _deactivate(self) -> None:  # noqa: B027
        pass

    def _close(self) -> None:  # noqa: B027
        pass

    # -- real time -----------------------------------------------------------------
    @abstractmethod
    def read(self) -> JointState:
        """Measure the joint state. Never raises; on failure sets :attr:`fault`
        and returns the last good state (check :meth:`read_status`)."""

    def read_status(self) -> Status:
        """Status of the last :meth:`read` (``ERROR`` if :attr:`fault` is set)."""
        return Status.OK if self.fault is None else Status.ERROR

    @abstractmethod
    def write(self, tau: np.ndarray) -> Status:
        """Command joint torques [N m], shape (7,). Never raises.

        In lockstep backends this also advances time by one :attr:`period`.
        Outside ``ACTIVE`` the command is ignored (a zero torque is applied).
        """

    def idle(self) -> None:
        """Put the arm in its safe idle (zero torque / pucks idle) at once."""
        self.deactivate()

    # -- optional capabilities ---------------------------------------------------------
    def ball_position(self) -> np.ndarray | None:
        """World position [m] of the tracked ball, if this backend has one."""
        return None

    def describe(self) -> dict[str, Any]:
        """What ``wamctl status`` prints about this backend."""
        return {"backend": self.name, "period_s": self.period, "lifecycle": self._lifecycle.value,
                "lockstep": self.lockstep}

    # -- when the process that drives the arm dies ---------------------------------------
    @classmethod
    def failsafe(cls, **options: Any) -> FailSafe:
        """Open, in the calling process, a handle that can make this backend's hardware
        safe *without* the process that drives it.

        The wall-clock loop runs in a real-time child process
        (:mod:`wamctl.rtsession`); its parent calls this once, with the same
        JSON-able constructor ``options`` the child got, before the child
        starts, and :meth:`FailSafe.engage` if the child dies or stops ticking
        (a crash, ``kill -9``): whatever the hardware would do without fresh
        torques, the parent's own handle makes it safe (on the WAM: every puck
        idled). Opening happens here, not at :meth:`FailSafe.engage`, so
        engaging is quick.

        The default (for a simulation, whose arm dies with its process) does
        nothing. Hardware backends override it.
        """
        return NoFailSafe(cls.name)


class FailSafe(Protocol):
    """A handle that makes a backend's hardware safe from another process (:meth:`Backend.failsafe`)."""

    def engage(self) -> str:
        """Make the hardware safe now (on the WAM: idle every puck); return what was
        done, a sentence for the operator. Called at most once, from a thread of the
        parent process, right after the loop process died; must not wait for it."""

    def close(self) -> None:
        """Release the handle (engaged or not). Idempotent."""


class NoFailSafe:
    """Nothing to make safe: the arm lived in the process that died (a simulation)."""

    def __init__(self, backend: str = "sim") -> None:
        self.backend = backend

    def engage(self) -> str:
        return f"the {self.backend} backend needs nothing: its arm stopped with the process"

    def close(self) -> None:
        pass


# -- registry -------------------------------------------------------------------------
#: name -> (module, class); imported on first use only.
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("wamctl.drivers.sim", "MujocoBackend"),
    "can": ("wamctl.drivers.can", "CanBackend"),
}


def backend_class(name: str) -> type[Backend]:
    """Look up a backend class by registry name (imports its module lazily).

    ``name`` is a key of :data:`BACKENDS`, or ``"package.module:Class"`` for a
    backend outside the registry (a plugin, a test double); either way it is a
    string, so a child process can build the same backend from it.
    """
    if ":" in name:
        module_name, _, class_name = name.partition(":")
    else:
        try:
            module_name, class_name = BACKENDS[name]
        except KeyError:
            raise BackendError(f"unknown backend {name!r}; choose one of {sorted(BACKENDS)}") from None
    try:
        module = importlib.import_module(module_name)
        cls = getattr(module, class_name)
    except (ImportError, AttributeError) as err:
        raise BackendNotAvailableError(
            f"backend {name!r} is not available: {err}") from err
    return cls


def create_backend(name: str, **options: Any) -> Backend:
    """Create (but do not open) the backend registered under ``name``.

    Parameters
    ----------
    name : {"sim", "can"}
        Registry key.
    **options
        Passed to the backend's constructor (e.g. ``period``, ``realtime`` and
        ``scene`` for ``sim``; ``interface``, ``channel``, ``bitrate`` for ``can``).
    """
    return backend_class(name)(**options)


def open_failsafe(name: str, **options: Any) -> FailSafe:
    """:meth:`Backend.failsafe` of the backend registered under ``name``."""
    return backend_class(name).failsafe(**options)
