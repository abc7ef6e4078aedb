"""Data safety of ``wamctl learn``: kill -9, a full disk, a damaged record.

Every check runs ``wamctl learn TASK [--method M]`` in a subprocess; by
default ``ballcup`` with PoWER (its blind baseline included), and
:func:`run` takes any task and learner (``reach`` with ``enac`` is in the
tests), since every task learns through the same episode stack.

kill -9 (:func:`run`)
    One uninterrupted run of ``R`` rollouts is the reference. Then, per
    trial, the same command (same seed) runs in a subprocess and gets SIGKILL
    at a seeded random moment: after a random number of completed records
    (none: during start-up), plus a random fraction of one rollout's time; the
    records on disk are hashed, the run is continued with
    ``--resume``, and the trial checks that

    * every record that existed at the kill is still there, byte-identical;
    * the resumed run ends with exactly ``R`` records, no temporary files
      and a ``summary.json`` of ``R`` rollouts;
    * its returns (and its blind baseline's) equal the reference's, rollout
      for rollout (the strongest check: the resumed learner made the same
      decisions).

    A kill that lands before ``config.json`` exists leaves nothing to resume;
    the trial then checks that no run directory exists at all (not even an
    empty skeleton, which could neither be resumed nor created again) and
    starts the command afresh.

disk full (:func:`disk_full`, :func:`disk_full_tmpfs`)
    As root, the run directory lies on a 1.1 MB tmpfs that fills during the
    fourth record. Everywhere, the learner also runs in a subprocess whose
    ``os.fsync`` fails with ENOSPC
    from the ``n``-th call on (the store fsyncs every file before it is
    renamed into place, which is where a full disk surfaces on delayed
    allocation file systems). Expected: a non-zero exit, a message saying
    the disk is full, no torn or temporary file left, and ``--resume``
    (disk freed) completes with the records written before unchanged.

a fault mid-rollout (:func:`fault_during_learning`)
    In a subprocess, the controller of rollout 2's movement (counting rollout
    0's as the first; no evaluation runs a movement before it) is wrapped to
    command NaN at tick 100 (:class:`~wamctl.campaign.inject.NonFinite`). The
    loop stops the arm; the run must go on (a failed rollout is recorded,
    with zero reward, and never used as data) and its record must carry the
    fault, the fault record ending with the faulty tick, and the log of every
    tick up to it.

damaged record (:func:`damaged_record`)
    A byte of a finished run's record is flipped: ``--resume`` must exit 2
    naming the file and change nothing in the directory.

``rollouts_lost`` counts completed rollouts missing or changed afterwards,
over all trials.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:   # the fault hooks import the loop only when a campaign asks for them
    from _typeshed import FileDescriptorLike

    from ..backend import JointState
    from ..controllers import Controller
    from ..loop import EpisodeLog, LoopResult

#: Rollouts per kill -9 trial (each ~0.4 s in the simulation).
ROLLOUTS = 5
#: The fsync call from which the disk is "full": config.json takes 3 (file,
#: directory, parent), each rollout about 6 (record, summary, learner state
#: and their directories; rollout 0 also the first evaluation), so this lands
#: in rollout 1.
DISK_FULL_AT_FSYNC = 16
#: Per-command timeout [s].
COMMAND_TIMEOUT = 300.0


@dataclass
class Trial:
    """One kill -9 trial."""

    kill_after_s: float
    finished_before_kill: bool
    records_at_kill: int
    config_at_kill: bool
    resumed_exit: int | None
    records_after: int
    lost: int
    changed: int
    returns_equal_reference: bool
    problems: list[str] = field(default_factory=list)


@dataclass
class Kill9Report:
    """What ``bench faults`` reports under ``kill9``."""

    trials: int = 0
    rollouts_lost: int | None = None
    records_changed: int | None = None
    resumed_equal_uninterrupted: int | None = None
    ok: bool = False
    rollouts_per_trial: int = ROLLOUTS
    reference_seconds: float | None = None
    disk_full: dict[str, Any] | None = None
    disk_full_tmpfs: dict[str, Any] | None = None
    fault_during_learning: dict[str, Any] | None = None
    damaged_record: dict[str, Any] | None = None
    skipped: str | None = None
    details: list[dict[str, Any]] = field(default_factory=list)
    #: Socket uses of every ``wamctl`` subprocess (see :mod:`.network`).
    network_uses: list[list[Any]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _env(root: Path, **faults: str) -> dict[str, str]:
    env = dict(os.environ)
    env["WAMCTL_CAMPAIGN_SOCKETS"] = str(root / SOCKET_LOG)
    env.update(faults)
    checkout = str(Path(__file__).resolve().parents[2])   # this checkout, importable as-is
    env["PYTHONPATH"] = os.pathsep.join([checkout, *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("MUJOCO_GL", "egl")
    return env


#: Every ``wamctl`` subprocess of the campaign runs through this: the socket
#: audit (appending to ``$WAMCTL_CAMPAIGN_SOCKETS``) and the faults named in the
#: environment (:func:`install_faults`) around :func:`wamctl.cli.main`.
_RUNNER = """
import os, sys
from wamctl.campaign.kill9 import install_faults
from wamctl.campaign.network import SocketAudit
install_faults()
from wamctl.cli import main
with SocketAudit(sink=os.environ.get("WAMCTL_CAMPAIGN_SOCKETS")):
    code = main(sys.argv[1:])
sys.exit(code)
"""
#: Socket uses of all subprocesses, in the campaign's work directory.
SOCKET_LOG = "sockets.jsonl"


def install_faults() -> None:
    """Install the faults the environment asks for (campaign subprocesses only).

    ``WAMCTL_CAMPAIGN_ENOSPC_FROM=n``: ``os.fsync`` fails with ENOSPC from its
    ``n``-th call on. ``WAMCTL_CAMPAIGN_NAN=r:k``: the movement of rollout ``r``
    (the loop run that fills a log and records the ball) commands NaN on J5
    from tick ``k``.
    """
    enospc = os.environ.get("WAMCTL_CAMPAIGN_ENOSPC_FROM")
    if enospc:
        import errno

        calls, fail_from, real_fsync = [0], int(enospc), os.fsync

        def fsync(fd: FileDescriptorLike) -> None:
            calls[0] += 1
            if calls[0] >= fail_from:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            real_fsync(fd)

        os.fsync = fsync
    nan = os.environ.get("WAMCTL_CAMPAIGN_NAN")
    if nan:
        from ..loop import ControlLoop
        from .inject import NonFinite

        rollout, tick = (int(x) for x in nan.split(":"))
        real_run, movements = ControlLoop.run, [-1]   # rollout 0's movement is number 0

        def run(self: ControlLoop, controller: Controller, n_ticks: int, *,
                on_tick: Callable[[int, JointState], None] | None = None,
                log: EpisodeLog | None = None, until: Callable[[], bool] | None = None) -> LoopResult:
            if log is not None and on_tick is not None:
                movements[0] += 1
                if movements[0] == rollout:
                    controller = NonFinite(controller, tick, joint=4)
            return real_run(self, controller, n_ticks, on_tick=on_tick, log=log, until=until)

        ControlLoop.run = run  # type: ignore[method-assign]


def learn_command(run_dir: Path, rollouts: int, seed: int, resume: bool = False, task: str = "ballcup",
                  method: str | None = None) -> list[str]:
    base = [sys.executable, "-c", _RUNNER, "learn", task, "--rollouts", str(rollouts)]
    if resume:
        return base + ["--resume", str(run_dir)]
    return base + ["--seed", str(seed), "--run-dir", str(run_dir)] + ([] if method is None else ["--method", method])


def _run(cmd: list[str], cwd: Path, **faults: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=_env(cwd, **faults), capture_output=True, text=True,
                          timeout=COMMAND_TIMEOUT)


def record_hashes(run_dir: Path) -> dict[str, str]:
    """sha256 of every complete record (``rollouts/NNNNN.npz``)."""
    directory = run_dir / "rollouts"
    if not directory.is_dir():
        return {}
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.glob("[0-9]*.npz"))}


def temporary_files(run_dir: Path) -> list[str]:
    return sorted(str(p.relative_to(run_dir)) for p in run_dir.rglob(".tmp-*"))


def summary_returns(run_dir: Path) -> list[float] | None:
    """The returns of the run's rollouts, then of its blind baseline's draws."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        return list(summary["returns"]) + list((summary.get("blind") or {}).get("returns", []))
    except (OSError, ValueError, KeyError):
        return None


def _reference(root: Path, rollouts: int, seed: int, task: str = "ballcup",
               method: str | None = None) -> tuple[list[float], float]:
    run_dir = root / "reference"
    start = time.monotonic()
    done = _run(learn_command(run_dir, rollouts, seed, task=task, method=method), root)
    seconds = time.monotonic() - start
    if done.returncode != 0:
        raise RuntimeError(f"the reference run failed ({done.returncode}): {done.stderr[-2000:]}")
    returns = summary_returns(run_dir)
    if returns is None or len(returns) < rollouts + 1:
        raise RuntimeError(f"the reference run has no summary of {rollouts} rollouts")
    return returns, seconds


def _seconds_per_rollout(run_dir: Path, fallback: float) -> float:
    """Mean time between consecutive records of a finished run (start-up excluded)."""
    times = sorted(p.stat().st_mtime for p in (run_dir / "rollouts").glob("*.npz"))
    if len(times) < 2:
        return fallback
    return (times[-1] - times[0]) / (len(times) - 1)


def _record_count(run_dir: Path) -> int:
    rollouts = run_dir / "rollouts"
    return len(list(rollouts.glob("*.npz"))) if rollouts.is_dir() else 0


def _trial(root: Path, index: int, kill_in: int, delay: float, rollouts: int, seed: int,
           reference: list[float], task: str = "ballcup", method: str | None = None) -> Trial:
    """Kill -9 the run ``delay`` seconds after its ``kill_in``-th record appeared
    (``kill_in = 0``: after start), i.e. somewhere inside rollout ``kill_in + 1``."""
    run_dir = root / f"trial-{index:02d}"
    started = time.monotonic()
    proc = subprocess.Popen(learn_command(run_dir, rollouts, seed, task=task, method=method), cwd=root,
                            env=_env(root), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while (kill_in > 0 and _record_count(run_dir) < kill_in and proc.poll() is None
           and time.monotonic() - started < COMMAND_TIMEOUT):
        time.sleep(0.002)
    time.sleep(delay)
    delay = time.monotonic() - started
    proc.send_signal(signal.SIGKILL)   # the process we started, by its id
    proc.wait(timeout=COMMAND_TIMEOUT)
    finished_first = proc.returncode == 0   # the run ended before the signal
    before = record_hashes(run_dir)
    has_config = (run_dir / "config.json").is_file()
    problems: list[str] = []
    if has_config:
        done = _run(learn_command(run_dir, rollouts, seed, resume=True, task=task), root)
    else:   # killed before the run existed: nothing may be there, not even a skeleton
        if run_dir.exists():
            problems.append(f"a run directory without config.json: "
                            f"{sorted(str(p.relative_to(run_dir)) for p in run_dir.rglob('*'))}")
        done = _run(learn_command(run_dir, rollouts, seed, task=task, method=method), root)
    after = record_hashes(run_dir)
    lost = sum(1 for name in before if name not in after)
    changed = sum(1 for name, digest in before.items() if name in after and after[name] != digest)
    if done.returncode != 0:
        problems.append(f"resume exited {done.returncode}: {done.stderr.strip()[-500:]}")
    if len(after) != rollouts + 1:
        problems.append(f"{len(after)} records after resume, {rollouts + 1} expected (rollout 0 … {rollouts})")
    leftovers = temporary_files(run_dir)
    if leftovers:
        problems.append(f"temporary files left: {leftovers}")
    returns = summary_returns(run_dir)
    equal = returns == reference
    if not equal:
        problems.append(f"returns {returns} differ from the uninterrupted run's {reference}")
    return Trial(round(delay, 3), finished_first, len(before), has_config, done.returncode, len(after), lost,
                 changed, equal, problems)


def run(trials: int = 10, seed: int = 0, rollouts: int = ROLLOUTS,
        workdir: str | os.PathLike[str] | None = None, task: str = "ballcup",
        method: str | None = None) -> Kill9Report:
    """The kill -9 trials, the disk-full and the damaged-record checks.

    ``task``/``method``: what ``wamctl learn`` learns in the kill -9 trials and the
    damaged-record check (the disk-full and mid-rollout-fault checks always learn
    ballcup: they need its records and its control loop).
    """
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="wamctl-kill9-", dir=workdir) as tmp:
        root = Path(tmp)
        reference, seconds = _reference(root, rollouts, seed, task, method)
        report = Kill9Report(reference_seconds=round(seconds, 2), rollouts_per_trial=rollouts)
        # Kill moments spread over the whole run: wait for a random number of
        # completed records (0 = still starting up), then up to one rollout's
        # time more, so kills land in start-up, mid-rollout and mid-write alike.
        per_rollout = _seconds_per_rollout(root / "reference", seconds / rollouts)
        results = [_trial(root, i, int(rng.integers(0, rollouts)),
                          float(rng.uniform(0.0, per_rollout)), rollouts, seed, reference, task, method)
                   for i in range(trials)]
        if task == "ballcup":
            report.disk_full = disk_full(root, rollouts, seed)
            report.disk_full_tmpfs = disk_full_tmpfs(root, seed)
            report.fault_during_learning = fault_during_learning(root, seed)
        report.damaged_record = damaged_record(root / "reference", root, task)
        from .network import read_sink

        report.network_uses = [list(use) for use in read_sink(str(root / SOCKET_LOG))]
    report.trials = len(results)
    report.rollouts_lost = sum(t.lost for t in results)
    report.records_changed = sum(t.changed for t in results)
    report.resumed_equal_uninterrupted = sum(t.returns_equal_reference for t in results)
    report.details = [asdict(t) for t in results]
    data_checks = task != "ballcup" or (bool(report.disk_full and report.disk_full["ok"])
                                        and (report.disk_full_tmpfs or {}).get("ok") is not False
                                        and bool(report.fault_during_learning and report.fault_during_learning["ok"]))
    report.ok = (report.rollouts_lost == 0 and report.records_changed == 0
                 and all(not t.problems for t in results) and data_checks
                 and bool(report.damaged_record and report.damaged_record["ok"]))
    return report


def disk_full(root: Path, rollouts: int, seed: int, fail_from: int = DISK_FULL_AT_FSYNC) -> dict[str, Any]:
    """The disk fills up during a run; see the module docstring."""
    run_dir = root / "disk-full"
    done = _run(learn_command(run_dir, rollouts, seed), root,
                WAMCTL_CAMPAIGN_ENOSPC_FROM=str(fail_from))
    message = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else ""
    before = record_hashes(run_dir)
    problems = []
    if done.returncode == 0:
        problems.append("exit code 0 on a full disk")
    if "No space left on device" not in message:
        problems.append(f"the message does not say the disk is full: {message!r}")
    if str(run_dir) not in message:
        problems.append(f"the message does not name the file being written: {message!r}")
    if "Traceback" in done.stderr:
        problems.append("a traceback instead of a message")
    if run_dir.exists() and temporary_files(run_dir):
        problems.append(f"temporary files left: {temporary_files(run_dir)}")
    for name in before:
        try:
            with np.load(run_dir / "rollouts" / name) as archive:
                archive.files  # noqa: B018 - reading the directory is the check
        except Exception as err:  # noqa: BLE001 - any failure to read is a torn record
            problems.append(f"{name} is not a complete record: {err}")
    resumed = None
    if (run_dir / "config.json").is_file():
        again = _run(learn_command(run_dir, rollouts, seed, resume=True), root)
        resumed = again.returncode
        after = record_hashes(run_dir)
        if again.returncode != 0 or len(after) != rollouts + 1:
            problems.append(f"resume after freeing the disk: exit {again.returncode}, "
                            f"{len(after)} records")
        if any(after.get(name) != digest for name, digest in before.items()):
            problems.append("a record written before the disk filled changed")
    return {"exit_code": done.returncode, "message": message, "records_before": len(before),
            "resume_exit": resumed, "ok": not problems, "problems": problems}


#: Where the fault of :func:`fault_during_learning` is injected.
FAULTY_ROLLOUT, FAULTY_TICK = 2, 100


#: Size of the tmpfs of :func:`disk_full_tmpfs`: config, summary, learner and about
#: three records of ~280 kB fit, the fourth does not.
TMPFS_SIZE = "1100k"


def disk_full_tmpfs(root: Path, seed: int, rollouts: int = 6) -> dict[str, Any]:
    """A real full disk: the run directory on a tiny tmpfs (root only; else skipped).

    The run must stop with a non-zero exit and a message naming the file it
    could not write, leave only complete records and no temporary file; the
    tmpfs is then enlarged and ``--resume`` must finish the run.
    """
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return {"ok": None, "skipped": "needs root to mount a tmpfs", "problems": []}
    mount_point = root / "tmpfs"
    mount_point.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs",
                              str(mount_point)], capture_output=True, text=True)
    if mounted.returncode != 0:
        return {"ok": None, "skipped": f"mount failed: {mounted.stderr.strip()}", "problems": []}
    problems: list[str] = []
    try:
        run_dir = mount_point / "run"
        done = _run(learn_command(run_dir, rollouts, seed), root)
        message = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else ""
        before = record_hashes(run_dir)
        if done.returncode == 0:
            problems.append("exit code 0 on a full disk")
        if "No space left on device" not in message or str(run_dir) not in message:
            problems.append(f"the message does not say which file did not fit: {message!r}")
        if temporary_files(run_dir):
            problems.append(f"temporary files left: {temporary_files(run_dir)}")
        subprocess.run(["mount", "-o", "remount,size=64m", str(mount_point)], check=True)
        again = _run(learn_command(run_dir, rollouts, seed, resume=True), root)
        after = record_hashes(run_dir)
        if again.returncode != 0 or len(after) != rollouts + 1:
            problems.append(f"resume on the enlarged disk: exit {again.returncode}, {len(after)} records")
        if any(after.get(name) != digest for name, digest in before.items()):
            problems.append("a record written before the disk filled changed")
    finally:
        subprocess.run(["umount", str(mount_point)], capture_output=True)
    return {"exit_code": done.returncode, "message": message, "records_before": len(before),
            "resume_exit": again.returncode, "ok": not problems, "problems": problems}


def fault_during_learning(root: Path, seed: int, rollouts: int = 3) -> dict[str, Any]:
    """NaN from the controller in the middle of a rollout; see the module docstring."""
    run_dir = root / "fault-mid-rollout"
    done = _run(learn_command(run_dir, rollouts, seed), root,
                WAMCTL_CAMPAIGN_NAN=f"{FAULTY_ROLLOUT}:{FAULTY_TICK}")
    problems = []
    if done.returncode != 0:
        problems.append(f"exit {done.returncode}: {done.stderr.strip()[-300:]}")
    records = record_hashes(run_dir)
    if len(records) != rollouts + 1:
        problems.append(f"{len(records)} records, {rollouts + 1} expected")
    fault: dict[str, Any] = {}
    try:
        with np.load(run_dir / "rollouts" / f"{FAULTY_ROLLOUT:05d}.npz", allow_pickle=False) as rec:
            meta = json.loads(str(rec["meta"]))
            rows = int(rec["q"].shape[0])
            rewards = np.asarray(rec["rewards"])
        fault = meta.get("fault") or {}
        ticks = (meta.get("fault_record") or {}).get("tick") or [None]
        if not meta.get("failed"):
            problems.append("the faulted rollout is not marked failed")
        if fault.get("quantity") != "non_finite" or fault.get("tick") != FAULTY_TICK:
            problems.append(f"stored fault {fault!r}, expected non_finite at tick {FAULTY_TICK}")
        if "J5" not in str(fault.get("message")):
            problems.append(f"the stored message does not name J5: {fault.get('message')!r}")
        if ticks[-1] != FAULTY_TICK:
            problems.append(f"the stored fault record ends at tick {ticks[-1]}")
        if rows != FAULTY_TICK + 1:
            problems.append(f"the record logs {rows} ticks, {FAULTY_TICK + 1} ran")
        if np.any(rewards):
            problems.append("a failed rollout with non-zero rewards")
    except (OSError, KeyError, ValueError) as err:
        problems.append(f"record {FAULTY_ROLLOUT} unreadable: {err}")
    failed = (json.loads((run_dir / "summary.json").read_text()).get("failed")
              if (run_dir / "summary.json").is_file() else None)
    if failed != [FAULTY_ROLLOUT]:
        problems.append(f"summary lists failed rollouts {failed}, expected [{FAULTY_ROLLOUT}]")
    return {"exit_code": done.returncode, "fault": fault.get("message"), "failed": failed,
            "ok": not problems, "problems": problems}


def damaged_record(run_dir: Path, root: Path, task: str = "ballcup") -> dict[str, Any]:
    """Flip a byte in the middle of record 2 of a finished run, then ``--resume`` it."""
    victim = run_dir / "rollouts" / "00002.npz"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    snapshot = {p: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}
    rollouts = len(record_hashes(run_dir))   # one more than it has (rollout 0 is a record too)
    done = _run(learn_command(run_dir, rollouts, 0, resume=True, task=task), root)
    after = {p: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}
    message = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else ""
    problems = []
    if done.returncode != 2:
        problems.append(f"exit code {done.returncode}, expected 2")
    if "00002.npz" not in message:
        problems.append(f"the message does not name the record: {message!r}")
    if after != snapshot:
        problems.append("the run directory changed")
    return {"exit_code": done.returncode, "message": message, "ok": not problems,
            "problems": problems}
