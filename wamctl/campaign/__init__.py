"""The reliability and security campaign behind ``wamctl bench faults``.

Test and benchmark infrastructure, never on the per-tick path of a real run:
the injectors wrap controllers and shadow backend methods of one instance,
so production code runs unchanged while it is being broken.

* :mod:`.inject`: controller wrappers that misbehave on cue, a backend tap;
* :mod:`.outcome`: how a faulted run is judged (:class:`FaultOutcome`);
* :mod:`.loop_faults`: NaN, each safety limit, an overrun burst, a MuJoCo
  instability, on the sim backend;
* :mod:`.can_faults`: silent puck, late replies, E-stop, Shift-idle, bus-off,
  garbage, on the CAN backend against the virtual WAM;
* :mod:`.fuzz`: random and malformed frames into the CAN receive path;
* :mod:`.kill9`: kill -9 / resume, a full disk, a damaged record;
* :mod:`.bad_input`: bad options and files at the command line;
* :mod:`.network`: which addresses sockets use.
"""
from .outcome import MAX_TICKS_TO_DETECT, FaultOutcome

__all__ = ["FaultOutcome", "MAX_TICKS_TO_DETECT"]
