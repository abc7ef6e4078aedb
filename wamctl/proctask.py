"""What the kernel says about another process: dying, blocked, running, given the CPU.

The real-time session's watcher (:mod:`wamctl.rtsession`) must tell four
things apart within a few milliseconds, from the parent, without the child's
help: a child that is dying (``kill -9``: ``PF_EXITING`` is set at once, while
the kernel may take 100-200 ms to free a locked heap before the process is
gone), a child *blocked* in a tick (asleep in the kernel: a lost wake-up, a
read without a timeout), a child *spinning* in a tick (running our code, not
ticking), and a child the host does not let run (runnable, but another task or
the hypervisor has its CPU: the stall policy stops the arm in the child's
first tick afterwards). All from ``/proc/PID/stat`` (``proc(5)``: state, field
3; flags, field 9) and ``/proc/PID/schedstat`` (time on the CPU [ns], which
with ``CONFIG_PARAVIRT_TIME_ACCOUNTING`` excludes time the hypervisor stole).
"""
from __future__ import annotations

import os

#: ``PF_EXITING`` in the kernel's task flags (``/proc/PID/stat`` field 9): the task is dying.
PF_EXITING = 0x4


class Task:
    """Open handles on ``/proc/PID/{stat,schedstat}`` of one process (its main thread).

    Reading an open file of a process that is gone fails with ESRCH, so a handle
    never reads another process that reused the PID.
    """

    def __init__(self, pid: int) -> None:
        self.pid = int(pid)
        self._stat = self._open(f"/proc/{pid}/stat")
        self._schedstat = self._open(f"/proc/{pid}/schedstat")
        #: no such process when opened (where procfs exists)
        self._gone = self._stat is None and os.path.isdir("/proc/self")

    @staticmethod
    def _open(path: str) -> int | None:
        try:
            return os.open(path, os.O_RDONLY)
        except OSError:
            return None

    def _fields(self) -> list[str] | None:
        """The fields of ``stat`` after the command name (index 0 = state); None: gone."""
        if self._stat is None:
            return None if self._gone else []
        try:
            text = os.pread(self._stat, 1024, 0).decode()
        except OSError:    # ESRCH: the process is gone
            return None
        return text[text.rindex(")") + 2:].split()

    def exiting(self) -> bool:
        """True once the process is dying (``PF_EXITING``, a zombie) or gone; False where
        it cannot be told (no procfs)."""
        fields = self._fields()
        if fields is None:
            return True
        if not fields:
            return False
        return fields[0] in ("Z", "X") or bool(int(fields[6]) & PF_EXITING)

    def state(self) -> str:
        """The state letter: ``R`` running or runnable, ``S``/``D`` asleep, ``T`` stopped,
        ``Z``/``X`` dead, ``?`` unknown."""
        fields = self._fields()
        return "X" if fields is None else (fields[0] if fields else "?")

    def cpu_ns(self) -> int | None:
        """Time the process's main thread has run on a CPU [ns] (None: unknown)."""
        if self._schedstat is None:
            return None
        try:
            return int(os.pread(self._schedstat, 128, 0).split()[0])
        except (OSError, ValueError, IndexError):
            return None

    def close(self) -> None:
        for fd in (self._stat, self._schedstat):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._stat = self._schedstat = None

    def __enter__(self) -> Task:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
