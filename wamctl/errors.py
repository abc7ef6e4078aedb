"""One root exception for everything wamctl raises, with specific subclasses.

Inside the control loop errors are *status values* (see :mod:`wamctl.safety` and
:class:`wamctl.backend.Backend`); they become these exceptions at the loop's
boundary, carrying the record of what happened.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .safety import Fault, FaultRecord


class WamError(Exception):
    """Root of all wamctl errors."""


class ConfigError(WamError, ValueError):
    """Bad user input: a file, field or value. The message names all three.

    Parameters
    ----------
    message : str
        What is wrong and what would be right.
    source : str, optional
        The file (or command-line option) the value came from.
    field : str, optional
        The field inside ``source``.
    value : Any, optional
        The offending value.
    """

    def __init__(self, message: str, *, source: str | None = None,
                 field: str | None = None, value: Any = None) -> None:
        parts = []
        if source:
            parts.append(str(source))
        if field:
            parts.append(f"field {field!r}")
        if value is not None:
            parts.append(f"value {value!r}")
        prefix = ", ".join(parts) + ": " if parts else ""
        super().__init__(prefix + message)
        self.source, self.field, self.value = source, field, value


class BackendError(WamError):
    """A backend could not be created, opened, activated or talked to."""


class BackendNotAvailableError(BackendError, NotImplementedError):
    """The named backend exists in the registry but cannot be used here."""


class LifecycleError(BackendError):
    """A backend method was called in the wrong lifecycle state."""


class SimulationUnstableError(BackendError):
    """MuJoCo reported an instability (it would otherwise reset silently)."""


class CommunicationError(BackendError):
    """The bus or a puck stopped answering, or answered garbage."""


class SafetyFault(WamError):
    """The control loop stopped the arm: a limit was violated or a fault came in.

    Attributes
    ----------
    fault : wamctl.safety.Fault
        What tripped: joint, quantity, value, limit, tick.
    record : wamctl.safety.FaultRecord or None
        The last states and commands before the fault.
    """

    def __init__(self, fault: Fault, record: FaultRecord | None = None) -> None:
        super().__init__(str(fault))
        self.fault = fault
        self.record = record


class LearningError(WamError):
    """A learner was used wrongly (e.g. negative rewards given to PoWER)."""


class RunDirectoryError(WamError):
    """A run directory is missing, damaged, or belongs to another configuration."""


class MissingExtraError(ConfigError, ImportError):
    """An optional feature was asked for but its extra is not installed.

    Bad input (exit code 2) rather than a crash: the message names the feature,
    the missing module and the extra that brings it, as ``pip install`` wants it.

    Parameters
    ----------
    feature : str
        What was asked for, e.g. ``"writing .mp4"``.
    module : str
        The module that is missing, e.g. ``"imageio_ffmpeg"``.
    extra : str
        The extra of wamctl's pyproject that installs it, e.g. ``"video"``.
    field, value : optional
        The command-line option and value that asked for the feature.
    """

    def __init__(self, feature: str, module: str, extra: str, *, field: str | None = None,
                 value: Any = None) -> None:
        super().__init__(f"{feature} needs {module.split('.')[0]} (not installed), from the '{extra}' "
                         f"extra: pip install '.[{extra}]' in the wamctl repository", field=field, value=value)
        self.name = module       # ImportError's attribute: the module that could not be imported
        self.extra = extra
