"""End-to-end runs of the commands not covered elsewhere: vbm-eval oracle / stage2-curve / mapping, vbm-irm; every
simulator command's --dump-config."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner


def test_vbm_eval_oracle(tmp_path):
    from vbm.sim.studies.cli import app

    out = tmp_path / "o.json"
    res = CliRunner().invoke(
        app, ["oracle", "--scenes", "1", "--seed", "7", "--poses", "6", "--json", str(out), "--quiet"]
    )
    assert res.exit_code == 0, res.output
    assert "oracle agreement" in res.output
    d = json.loads(out.read_text())
    assert d["poses"] == 6 and 0.0 <= d["agreement"] <= 1.0


def test_vbm_irm_coarse(tmp_path):
    from vbm.policy.irm import IRM, erode
    from vbm.sim.studies.tables import irm_app

    out = tmp_path / "irm.npz"
    args = ["--res", "0.1", "--out", str(out), "--quiet"]
    res = CliRunner().invoke(irm_app, args)
    assert res.exit_code == 0, res.output
    d = np.load(out)
    shape = tuple(int(v) for v in d["shape"])
    reach = np.unpackbits(d["reach"], count=shape[0] * shape[1]).reshape(shape).astype(bool)
    irm = IRM(erode(reach, 0), float(d["x0"]), float(d["y0"]), float(d["res"]), float(d["grasp_height"]))
    assert irm.lookup(np.array([0.75, 0.0])) and not irm.lookup(np.array([2.0, 0.0]))
    res = CliRunner().invoke(irm_app, args)
    assert res.exit_code == 0 and "exists" in res.output


def test_vbm_eval_stage2_curve(tmp_path):
    from vbm.sim.datagen.scenes import generate
    from vbm.sim.studies.cli import app
    from vbm.sim.world.config import SceneConfig

    data = tmp_path / "d"
    generate(data, scenes=3, seed=40, cfg=SceneConfig(), workers=1, shard_size=3, progress=False)
    png, out = tmp_path / "c.png", tmp_path / "c.json"
    res = CliRunner().invoke(
        app,
        [
            "stage2-curve",
            "--data",
            str(data),
            "--png",
            str(png),
            "--seeds",
            "2",
            "--interactions",
            "120",
            "--scenes",
            "3",
            "--variants",
            "signed,none",
            "--json",
            str(out),
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert set(d["variants"]) == {"signed", "none"} and d["seeds"] == 2
    # oracle candidates are all valid: the cheapest one is the optimum on every scene
    assert d["cheapest_candidate_success"] == 1.0 and "vbm-hybrid's rule" in res.output
    assert png.stat().st_size > 5_000 and d["map_cost"] is False
    # the shipped configuration: candidates with their map-made cost, the GNN with the cost skip
    args = ["stage2-curve", "--data", str(data), "--png", str(png), "--seeds", "1", "--interactions", "100"]
    res = CliRunner().invoke(app, [*args, "--scenes", "3", "--variants", "signed", "--map-cost", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["map_cost"] is True


def test_vbm_eval_mapping(tmp_path):
    from vbm.sim.studies.cli import app

    out = tmp_path / "m.json"
    res = CliRunner().invoke(
        app, ["mapping", "--seed", "3", "--frames", "2", "--extrinsics", "truth", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert "height_rmse_m" in json.dumps(d) and "occupancy_iou" in json.dumps(d)


def test_vbm_eval_mapping_scores_stage1_on_both_maps_as_the_planner_sees_them(tmp_path):
    """``--stage1 shipped``: stage 1 on the analytic and the camera-path map of the same room, both with the
    robot drawn in as the planner draws it (without it the camera map's IoU collapses: BENCHMARKS.md)."""
    from vbm.sim.studies.cli import app

    out = tmp_path / "m.json"
    args = ["mapping", "--seed", "500101", "--frames", "3", "--extrinsics", "truth", "--stage1", "shipped"]
    res = CliRunner().invoke(app, [*args, "--json", str(out)])
    assert res.exit_code == 0, res.output
    s1 = json.loads(out.read_text())["stage1"]
    assert s1["iou_analytic"] > 0.6 and s1["iou_camera"] > 0.6 and abs(s1["iou_drop"]) < 0.2, s1
    # the planner's region (stage 1 and its checks): on the exact map the checks draw the border better
    assert s1["checked_analytic"] > s1["iou_analytic"] and s1["checked_camera"] > 0.6, s1
    assert set(s1["mean"]) >= {"iou_drop", "checked_drop", "checked_recall_camera"}, s1
    assert 0 < s1["checked_recall_camera"] <= 1 and s1["checked_recall_analytic"] > 0.9, s1


DUMP_CASES = [
    ("vbm.sim.studies.cli", ["mapping"], {"cameras.n_frames": 50, "calib.method": "posegraph"}),
    (
        "vbm.sim.studies.cli",
        ["mapping", "--frames", "7", "--method", "kiss"],
        {"cameras.n_frames": 7, "calib.method": "kiss"},
    ),
    ("vbm.sim.studies.cli", ["stage1"], {}),
    ("vbm.sim.studies.cli", ["stage1-samples", "--data", "D", "--out", "O"], {}),
    ("vbm.sim.studies.cli", ["stage2-curve", "--data", "D", "--png", "P.png"], {}),
    ("vbm.sim.studies.cli", ["faults"], {}),
    ("vbm.sim.studies.cli", ["checks"], {}),
    ("vbm.sim.studies.cli", ["corruption", "--frames", "3"], {"cameras.n_frames": 3}),
    ("vbm.sim.studies.tables", [], {"scene.table_height": 0.6, "scene.cube_size": 0.075}),  # vbm-irm
    ("vbm.sim.studies.tables", ["--table-height", "0.7"], {"scene.table_height": 0.7}),
    ("vbm.sim.datagen.train_cli", ["stage1", "--data", "D", "--out", "O.pt"], {}),
    ("vbm.sim.datagen.train_cli", ["stage2", "--data", "D", "--out", "O.pt"], {}),
]


@pytest.mark.parametrize("module, args, expect", DUMP_CASES, ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_simulator_commands_dump_their_config_tree(module, args, expect, tmp_path):
    """``--dump-config`` with only the required arguments: the tree as YAML (flags applied), exit 0, before any
    model, data folder or pybullet is touched (the data and output paths need not exist)."""
    import importlib

    import yaml

    app = getattr(importlib.import_module(module), "irm_app" if module.endswith("tables") else "app")
    args = [str(tmp_path / a) if a in ("D", "O", "O.pt", "P.png") else a for a in args]
    res = CliRunner().invoke(app, [*args, "--dump-config"])
    assert res.exit_code == 0, res.output
    tree = yaml.safe_load(res.output)
    assert set(tree) >= {"zenoh", "mapping", "policy", "scene"}, res.output
    for key, value in expect.items():
        section, name = key.rsplit(".", 1)
        node = tree
        for k in section.split("."):
            node = node[k]
        assert node[name] == value, (key, node)
    assert not any(tmp_path.iterdir())  # nothing written, nothing read
    # the dump fed back through --config gives the same tree
    f = tmp_path / "tree.yaml"
    f.write_text(res.output)
    again = CliRunner().invoke(app, [*args, "--config", str(f), "--dump-config"])
    assert again.exit_code == 0 and yaml.safe_load(again.output) == tree, again.output


@pytest.mark.parametrize("cmd", ["checks", "corruption"])
def test_checks_and_corruption_are_vbm_eval_commands(cmd):
    from vbm.sim.studies.cli import app

    res = CliRunner().invoke(app, [cmd, "--help"])
    assert res.exit_code == 0 and "--dump-config" in res.output and "--config" in res.output, res.output


@pytest.mark.parametrize(
    "module, args, says",
    [
        ("vbm.execution.run_cli", ["--episodes", "-1"], "Invalid value for '--episodes'"),
        ("vbm.execution.run_cli", ["--bogus"], "No such option: --bogus"),
        ("vbm.logs.replay_cli", [], "Missing argument"),
        ("vbm.calib.cli", ["--frames", "zero"], "Invalid value for '--frames'"),
    ],
)
def test_usage_errors_are_one_line(module, args, says):
    """typer's own usage errors: one line on stderr naming the command and the option, exit 2, no box."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and says in lines[0] and "--help" in lines[0], res.stderr
    assert "╭" not in res.stderr and "Traceback" not in res.stderr


def test_bad_outputs_and_values_are_refused_before_any_work(tmp_path):
    from vbm.sim.studies.tables import datagen_app, irm_app

    afile = tmp_path / "a-file"
    afile.write_text("")
    res = CliRunner().invoke(datagen_app, ["--out", str(afile), "--scenes", "1"])
    assert res.exit_code == 2 and "must be a folder" in res.output
    res = CliRunner().invoke(irm_app, ["--table-height", "-1"])
    assert res.exit_code == 2 and "--table-height" in res.output
    res = CliRunner().invoke(irm_app, ["--out", str(afile / "x.npz"), "--table-height", "0.5"])
    assert res.exit_code == 2 and "cannot write --out" in res.output
    from vbm.sim.datagen.train_cli import app as train_app

    for cmd in ("stage1", "stage2"):  # refused before any data is read or any budget spent
        res = CliRunner().invoke(train_app, [cmd, "--data", str(tmp_path / "none"), "--out", str(afile / "m.pt")])
        assert res.exit_code == 2 and "cannot write --out" in res.output, res.output


@pytest.mark.parametrize(
    "args, says",
    [
        (["vbm.execution.certs_cli", "init", "DIR", "--endpoint", "tls/1.2.3.4:99999"], "the port must be in 1..65535"),
        (["vbm.execution.certs_cli", "init", "DIR", "--endpoint", "tls/1.2.3.4:0"], "the port must be in 1..65535"),
        (
            ["vbm.execution.certs_cli", "init", "DIR", "--endpoint", "tls/1.2.3.4:7447", "--namespace", "a b"],
            "--namespace 'a b' must be",
        ),
        (["vbm.calib.cli", "--source", "sim", "--truth", "DIR/t.yaml"], "--truth is for --source cameras or mcap"),
    ],
)
def test_certs_and_calibrate_refuse_bad_values_in_one_line(tmp_path, args, says):
    """As a user sees it (a process): one line on stderr naming the option, exit 2, no pydantic report."""
    import subprocess
    import sys

    argv = [a.replace("DIR", str(tmp_path / "d")) for a in args]
    res = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=60)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], res.stderr
    assert "validation error" not in res.stderr and not (tmp_path / "d").exists()
