"""The reliability and security campaign behind ``wamctl bench faults``.

Test and benchmark infrastructure, never on the per-tick path of a real run:
the injectors wrap controllers and shadow backend methods of one instance
(:mod:`.inject`), so production code runs unchanged while it is being broken.

* :mod:`.loop_faults`: NaN, each safety limit, an overrun burst, a MuJoCo
  instability, on the sim backend;
* :mod:`.outcome`: how a faulted run is judged (:class:`FaultOutcome`).
"""
from .outcome import MAX_TICKS_TO_DETECT, FaultOutcome

__all__ = ["FaultOutcome", "MAX_TICKS_TO_DETECT"]
