"""Notices go through ``logging`` and follow ``wamctl -q``/``-v``; results stay where they were.

Each command below used to write its notices to stderr on its own (a console, a
print, a logger with a handler of its own bound to the stream of the moment), so
``-q`` could not silence them and a handler could outlive the stream it wrote to.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

from wamctl.cli import configure_logging, main

PROJECT = Path(__file__).resolve().parents[1]
CHILD_ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(PROJECT), *filter(None, [os.environ.get("PYTHONPATH")])])}
LOOP_BENCH = ["bench", "loop", "--no-realtime", "--seconds", "0.05", "--period", "0.001"]


def test_bench_loop_says_its_stages_through_logging(capsys):
    assert main(LOOP_BENCH) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["bench"] == "loop"
    assert "wamctl: lockstep: the same controller" in err
    assert main(["-q", *LOOP_BENCH]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["bench"] == "loop"
    assert "lockstep: the same controller" not in err
    assert "bench loop" in err                  # the table (a result) is still shown


def _hub(*wamctl_options: str, hub_options: tuple[str, ...] = ()) -> tuple[str, str]:
    """``wamctl [OPTIONS] hub --port 0 --no-rt [HUB_OPTIONS]`` with one client coming and
    going: the first stdout line and, after SIGTERM, stderr."""
    import can

    process = subprocess.Popen([sys.executable, "-m", "wamctl", *wamctl_options, "hub", "--port", "0", "--no-rt",
                                *hub_options], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=CHILD_ENV)
    try:
        line = process.stdout.readline()
        config = json.loads(line.split("=", 1)[1].strip().strip("'"))
        bus = can.Bus(interface="socketcand", channel="can0", host=config["host"], port=config["port"])
        bus.send(can.Message(arbitration_id=1, is_extended_id=False))
        bus.shutdown()
    finally:
        process.terminate()
        _, err = process.communicate(timeout=30)
    assert process.returncode == 0, err
    return line, err


def _statistics(err: str) -> dict:
    return json.loads(err.strip().splitlines()[-1])      # the hub's result, last on stderr


def test_the_hub_logs_like_every_command_and_keeps_its_statistics():
    line, err = _hub()
    assert line.startswith("export CAN_CONFIG='")
    assert "wamctl: a CAN bus on 127.0.0.1:" in err and " opened can0" in err
    assert _statistics(err)["clients_connected"] == 1
    _, err = _hub(hub_options=("--quiet-clients",))        # only the clients' lines out
    assert "wamctl: a CAN bus on 127.0.0.1:" in err and " opened can0" not in err
    assert _statistics(err)["clients_connected"] == 1
    for err in (_hub("-q")[1], _hub(hub_options=("--quiet",))[1]):   # wamctl -q hub, wamctl hub --quiet
        assert "a CAN bus on" not in err and "opened" not in err       # no notices at all
        assert _statistics(err)["clients_connected"] == 1
    _, err = _hub("-v")
    assert "wamctl.cli.hub.clients: " in err and "opened can0" in err


def test_the_hub_adds_no_handler_of_its_own():
    """A handler bound to ``sys.stderr`` at set-up writes to a closed stream once that
    stream is gone (pytest's capture after a test, a redirect that ended)."""
    import wamctl.cli.hub as hub_cli

    before = {name: list(logging.getLogger(name).handlers) for name in ("wamctl.cli.hub", "wamctl.cli.hub.clients")}
    assert all(not h for h in before.values())
    assert hub_cli.log.propagate and hub_cli.clients.propagate


def test_a_notice_logged_from_a_thread_after_its_stream_closed_is_not_an_error(capsys):
    """The command line's handler looks ``sys.stderr`` up at each record, so a thread
    still running after the stream it started under was replaced writes to the new one."""
    import io

    saved = sys.stderr
    first = io.StringIO()
    sys.stderr = first
    try:
        configure_logging()
        first.close()                        # the stream of the test that started the thread
        second = io.StringIO()               # logging's "--- Logging error ---" would go here too
        sys.stderr = second
        thread = threading.Thread(target=lambda: logging.getLogger("wamctl.test").info("late notice"))
        thread.start()
        thread.join()
        assert second.getvalue() == "wamctl: late notice\n"
    finally:
        sys.stderr = saved
        configure_logging()


def test_a_learning_run_s_operator_message_is_a_warning_above_the_bars(capsys, caplog):
    from wamctl.report import RichProgress

    configure_logging()
    with caplog.at_level(logging.INFO, logger="wamctl"), RichProgress(total=2) as progress:
        progress.notify("the ball tracker lost the ball")
    err = capsys.readouterr().err
    assert err.count("wamctl: warning: the ball tracker lost the ball") == 1
    assert [r.levelno for r in caplog.records if r.name == "wamctl.report"] == [logging.WARNING]


def test_emulate_s_log_lines_follow_stderr_when_the_command_runs_in_a_thread():
    """``wamctl emulate`` in a thread (as tests run it) outlives the stream it began under."""
    import io

    from wamctl.cli import emulate as emulate_cli

    saved = sys.stderr
    first, second = io.StringIO(), io.StringIO()
    sys.stderr = first
    try:
        with emulate_cli._StderrLog():
            first.close()
            sys.stderr = second          # logging's "--- Logging error ---" would go here too
            logging.getLogger(emulate_cli.__name__).info("virtual WAM on can0")
    finally:
        sys.stderr = saved
    assert second.getvalue() == "wamctl emulate: virtual WAM on can0\n"


def test_no_handler_is_bound_to_the_stream_of_its_making():
    """Every handler installed by the package is :class:`wamctl.cli.StderrHandler`."""
    import ast

    offenders = []
    for top in ("wamctl", "drivers", "tasks"):
        for path in sorted((PROJECT / top).rglob("*.py")):
            rel = path.relative_to(PROJECT)
            if rel.parts[:2] in (("wamctl", "drivers"), ("wamctl", "tasks")):
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call):
                    func = node.func
                    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                    if name in ("StreamHandler", "basicConfig"):
                        offenders.append(f"{rel}:{node.lineno}: {name}")
    assert not offenders, "use wamctl.cli.StderrHandler:\n" + "\n".join(offenders)


def test_quiet_hides_the_progress_bars_but_not_the_warnings(capsys):
    from wamctl.report import RichProgress

    for quiet, bar_shown in ((0, True), (1, False)):
        configure_logging(quiet=quiet)
        with RichProgress(total=2, description="learning ballcup") as progress:
            progress.notify("the ball tracker lost the ball")
        err = capsys.readouterr().err
        assert ("learning ballcup" in err) is bar_shown
        assert "wamctl: warning: the ball tracker lost the ball" in err
    configure_logging()


def test_bench_ballcup_is_silent_on_stderr_with_q(capsys):
    arguments = ["bench", "ballcup", "--perturbations", "1", "--workers", "1"]
    assert main(arguments) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) and "draws" in err
    assert main(["-q", *arguments]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) and err == ""


def test_a_failed_rollout_s_reason_is_logged_above_the_bars(capsys):
    """The bar shows FAILED only until its next update: the reason must stay on screen."""
    import numpy as np

    from wamctl.episodes import EpisodeResult
    from wamctl.report import RichProgress
    from wamctl.summary import RunSummary

    configure_logging()
    summary = RunSummary(seed=0)
    summary.add(0.0, False, True)
    failed = EpisodeResult(rewards=np.zeros(3), learner_rewards=np.zeros(3), info={"fault": {"quantity": "position",
                                                              "message": "J7 position 3.1 rad exceeds limit 2.95 rad"}},
                           failed=True)
    clean = EpisodeResult(rewards=np.ones(3), learner_rewards=np.ones(3))
    with RichProgress(total=2) as progress:
        progress.update(1, failed, summary)
        summary.add(1.0, False, False)
        progress.update(2, clean, summary)
    err = capsys.readouterr().err
    assert err.count("rollout 1 failed (reward 0, kept in the run): J7 position 3.1 rad exceeds limit") == 1
    assert "rollout 2 failed" not in err
