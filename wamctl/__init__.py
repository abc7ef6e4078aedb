"""wamctl: a Barrett WAM learns motor skills (DMPs imitated from a demonstration,
improved by PoWER), in MuJoCo or on the real arm over CAN."""
from __future__ import annotations

__version__ = "0.1.0"
