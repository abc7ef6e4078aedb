"""``wamctl bench faults``: one JSON object with the documented sections; bad input audit."""
from __future__ import annotations

import json

import pytest

from wamctl.bench import faults as bench
from wamctl.campaign import bad_input
from wamctl.cli import main


@pytest.mark.wallclock
def test_bench_faults_prints_one_json_object_with_every_section(capsys):
    # kill -9 and bad input have their own tests (test_faults_data, below): left out here
    code = main(["bench", "faults", "--quick", "--skip", "kill9", "--skip", "bad_input"])
    out, err = capsys.readouterr()
    report = json.loads(out)                 # exactly one JSON document on stdout
    assert set(report) >= {"faults", "fuzz", "network", "acceptance"} and "kill9" not in report
    names = [row["name"] for row in report["faults"]]
    assert len(names) == len(set(names)) >= 13
    for row in report["faults"]:
        assert {"name", "detected", "ticks_to_detect", "data_lost", "message"} <= set(row)
        if row["skipped"]:
            assert row["detected"] is None and row["ticks_to_detect"] is None
        else:
            assert row["passed"], row
    assert {"frames", "crashes"} <= set(report["fuzz"])
    assert report["network"]["non_loopback"] == []
    # --quick cannot meet the 10^5 frames / 10 trials criteria, so it never claims them
    assert report["acceptance"]["fuzz_frames_ge_1e5"] in (False, None)
    assert code == (0 if all(v is not False for v in report["acceptance"].values()) else 1)
    assert "injected faults" in err and "acceptance" in err


def test_acceptance_fails_on_a_late_row_and_on_non_loopback_traffic():
    row = {"name": "x", "passed": False, "data_lost": False, "skipped": None}
    report = {"faults": [row], "network": {"non_loopback": [["connect", "10.0.0.1", 80]]}}
    verdict = bench.acceptance(report, 0, 0)
    assert verdict["every_fault_detected_within_2_ticks"] is False
    assert verdict["network_loopback_only"] is False


@pytest.mark.parametrize("case", bad_input.CASES, ids=lambda c: c.name)
def test_bad_input_exits_2_names_the_value_and_writes_nothing(case):
    result = bad_input.run_case(case)
    assert result.passed, (result.problems, result.message)


def test_the_bad_input_judge_notices_a_written_file_and_a_wrong_code(tmp_path):
    """Cross-check: a 'bad input' that succeeds and writes is reported as such."""
    case = bad_input.BadInputCase("not bad at all", ("status", "--json"), ("nothing",),
                                  outputs=("status.json",))
    result = bad_input.run_case(case)
    assert not result.passed and result.exit_code == 0
    assert any("exit code 0" in p for p in result.problems)


def test_a_bus_that_cannot_be_opened_is_bad_input_naming_the_option():
    from wamctl.backend import create_backend
    from wamctl.errors import ConfigError

    with pytest.raises(ConfigError, match="--interface.*nosuchbus"):
        create_backend("can", interface="nosuchbus", channel="x").open()
    with pytest.raises(ConfigError, match="--channel.*nosuch0"):
        create_backend("can", interface="socketcan", channel="nosuch0").open()
