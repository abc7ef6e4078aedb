"""Barrett WAM pucks over CAN (python-can): protocol, backend, virtual WAM."""
