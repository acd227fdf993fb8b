"""The HIL verdict file: what a scenario writes in the VM and how tools/hil-vcan judges it outside.

The VM run itself is `tools/hil-vcan` (called from .ci/run); these tests need no VM.
"""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "hil"))

import runner  # noqa: E402
from verdict import StepFailed, Verdict, check  # noqa: E402


def test_all_steps_held_passes(tmp_path):
    v = Verdict(tmp_path, "run1", "demo")
    with v.step("first") as fig:
        fig["ticks"] = 10
    assert v.finish("10 ticks") == 0
    data, problems = check(tmp_path, "run1")
    assert problems == []
    assert data["steps"][0]["figures"] == {"ticks": 10}
    assert data["summary"] == "10 ticks"


def test_failed_step_is_named_and_later_steps_still_run(tmp_path):
    v = Verdict(tmp_path, "run1", "demo")
    with v.step("enable"):
        raise StepFailed("mode stayed DISABLED")
    with v.step("disable"):
        pass
    assert v.finish("") == 1
    data, problems = check(tmp_path, "run1")
    assert [s["ok"] for s in data["steps"]] == [False, True]
    assert problems == ["step 'enable' failed: mode stayed DISABLED"]


def test_unexpected_exception_fails_the_step_with_its_type(tmp_path):
    v = Verdict(tmp_path, "run1", "demo")
    with v.step("parse"):
        int("x")
    v.finish("")
    _, problems = check(tmp_path, "run1")
    assert len(problems) == 1 and "ValueError" in problems[0]


def test_unfinished_run_fails_even_if_its_steps_held(tmp_path):
    v = Verdict(tmp_path, "run1", "demo")  # e.g. the VM was killed after the first step
    with v.step("first"):
        pass
    _, problems = check(tmp_path, "run1")
    assert problems == ["the scenario did not finish (last step recorded: first)"]


def test_no_steps_fails(tmp_path):
    Verdict(tmp_path, "run1", "demo").finish("nothing")
    _, problems = check(tmp_path, "run1")
    assert problems == ["the verdict records no steps"]


def test_stale_verdict_from_another_run_fails(tmp_path):
    v = Verdict(tmp_path, "old", "demo")
    with v.step("first"):
        pass
    v.finish("")
    _, problems = check(tmp_path, "new")
    assert problems and "not this run 'new'" in problems[0]


def test_missing_and_corrupt_verdicts_fail(tmp_path):
    data, problems = check(tmp_path, "run1")
    assert data is None and "no verdict file" in problems[0]
    (tmp_path / "verdict.json").write_text("{half")
    data, problems = check(tmp_path, "run1")
    assert data is None and "unreadable verdict" in problems[0]


def test_file_is_rewritten_after_each_step(tmp_path):
    v = Verdict(tmp_path, "run1", "demo")
    with v.step("first"):
        on_disk = json.loads((tmp_path / "verdict.json").read_text())
        assert on_disk["steps"] == []
    assert json.loads((tmp_path / "verdict.json").read_text())["steps"][0]["name"] == "first"


def test_runner_forwards_arguments_after_double_dash():
    args = runner.parse_args(["--smoke", "--", "--round-trips", "50"])
    assert args.smoke and args.scenario_args == ["--round-trips", "50"]
    with pytest.raises(SystemExit):
        runner.parse_args(["--smoke", "--round-trips", "50"])  # scenario options need the '--'
