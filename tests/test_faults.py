"""The fault suite's fast cases (``vbm-eval faults --fast``), each a test; the slow ones (processes killed,
100+ bad command lines as processes) run in ``vbm-eval faults`` (BENCHMARKS.md)."""

import pytest

from vbm.sim.studies.faults import FAST, bad_cli_inputs, run_case


@pytest.mark.parametrize("name", FAST)
def test_fault_case(name):
    case = run_case(name, fast=True)
    assert case.ok, f"{case.name}: expected {case.expected}; observed {case.observed}"


@pytest.mark.parametrize("name", ["planner_lost", "robot_restarted"])
def test_process_fault_case(name):
    """Two of the slow cases, with ``vbm-run`` as its own process: killed mid-goal (the robot stops within
    0.5 s, ``planner_lost``), and a robot restarted mid-run (the run makes all its decisions)."""
    case = run_case(name, fast=False)
    assert case.ok, f"{case.name}: expected {case.expected}; observed {case.observed}"


def test_the_bad_command_lines_are_over_a_hundred_and_cover_every_command():
    cases = bad_cli_inputs()
    assert len(cases) >= 100
    modules = {m for m, _ in cases}
    assert {"vbm.execution.run_cli", "vbm.logs.replay_cli", "vbm.calib.cli", "vbm.execution.cameras.cli"} <= modules
    assert {
        "vbm.sim.robot.cli",
        "vbm.execution.certs_cli",
        "vbm.sim.studies.cli",
        "vbm.sim.datagen.train_cli",
    } <= modules


def test_faults_command_runs_one_case_and_writes_json(tmp_path):
    import json

    from typer.testing import CliRunner

    from vbm.sim.studies.cli import app

    out = tmp_path / "f.json"
    res = CliRunner().invoke(app, ["faults", "--fast", "--only", "camera_dies", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "PASS  camera_dies" in res.output and json.loads(out.read_text())["passed"] == 1
    res = CliRunner().invoke(app, ["faults", "--only", "nope"])
    assert res.exit_code == 2 and "unknown case" in res.output
