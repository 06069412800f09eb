"""``python -m vbm.sim.bench.table`` (make bench): every row is the vbm-eval plan command it prints."""

import json

from typer.testing import CliRunner

from vbm.sim.bench.table import ROWS, app


def test_two_rows_run_as_their_commands_and_make_one_table(tmp_path):
    res = CliRunner().invoke(app, ["--rows", "analytic,yaw45", "--scenes", "2", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "table.json").read_text())
    assert [r["row"] for r in doc["rows"]] == ["analytic", "yaw45"]
    for r in doc["rows"]:
        assert r["command"].startswith("vbm-eval plan --scenes 2 ") and (tmp_path / f"{r['row']}.json").exists()
        plan = json.loads((tmp_path / f"{r['row']}.json").read_text())
        assert r["scenes"] == plan["scenes_used"] and 0 <= (r["vbm_success"] or 0) <= 100
        assert r["tight_share"] == round(100 * plan["success_margin"]["tight_share"], 1)
    assert "table_yaw45.yaml" in doc["rows"][1]["command"]
    assert json.loads((tmp_path / "yaw45.json").read_text())["config"]["table_yaw_deg"] == [45.0, 45.0]
    assert "| analytic | " in (tmp_path / "table.md").read_text()


def test_unknown_rows_are_refused_with_the_choices():
    res = CliRunner().invoke(app, ["--rows", "analytic,nope"])
    assert res.exit_code == 2 and "nope" in res.output and ROWS[-1].name in res.output


def test_the_rows_command_takes_another_stage1_and_fresh_seeds(tmp_path):
    from vbm.sim.bench.table import command

    row = ROWS[0]
    cmd = command(row, 3, tmp_path / "a.json", None, 2, stage1="out/s1.pt", seed_shift=40000)
    assert cmd[cmd.index("--seed") + 1] == str(row.seed + 40000)
    assert cmd[cmd.index("--stage1") + 1] == "out/s1.pt" and "--ray" not in cmd
    assert "--stage1" not in command(row, 3, tmp_path / "a.json", "local", 2)


def test_a_row_runs_with_another_stage1_on_fresh_seeds(tmp_path):
    from pathlib import Path

    fam = Path(__file__).parents[1] / "policy" / "models" / "stage1_families.pt"
    args = ["--rows", "analytic", "--scenes", "1", "--seed-shift", "7", "--stage1", str(fam), "--out", str(tmp_path)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "table.json").read_text())
    assert doc["stage1"] == str(fam) and doc["seed_shift"] == 7
    assert json.loads((tmp_path / "analytic.json").read_text())["seed"] == ROWS[0].seed + 7
