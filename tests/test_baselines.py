import json

import numpy as np
from typer.testing import CliRunner

from vbm.policy.robot import footprint_collides
from vbm.sim.studies.evaluate import evaluate_baselines
from vbm.sim.world.baselines import fbp_poses
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene


def test_fbp_poses_face_the_table():
    sc = sample_scene(SceneConfig(), 2)
    poses = fbp_poses(sc)
    assert poses.shape == (14, 3)
    assert not footprint_collides(poses, sc.table.rect[None]).any()
    # heading points towards the table centre line (dot product positive)
    d = np.array([sc.table.cx, sc.table.cy]) - poses[:, :2]
    assert (d[:, 0] * np.cos(poses[:, 2]) + d[:, 1] * np.sin(poses[:, 2]) > 0).all()


def test_baselines_order_and_success():
    summary, records = evaluate_baselines(scenes=4, seed=10, astar=True, progress=False)
    assert summary["scenes_used"] + summary["scenes_excluded"] == 4
    for r in records:
        assert r["nbs"]["path_length_m"] <= r["pbs"]["path_length_m"] + 1e-9
        assert r["nbs"]["path_length_m"] <= r["fbp"]["path_length_m"] + 1e-9
        assert abs(r["nbs"]["path_length_m"] - r["nbs_astar"]["path_length_m"]) < 1e-9
    for m in ("pbs", "nbs"):
        assert summary[m]["success_rate"] == 1.0


def test_cli_baselines_end_to_end(tmp_path):
    from vbm.sim.studies.tables import eval_app

    out, png = tmp_path / "b.json", tmp_path / "b.png"
    res = CliRunner().invoke(
        eval_app,
        ["baselines", "--scenes", "2", "--seed", "3", "--json", str(out), "--plot", str(png), "--quiet"],
    )
    assert res.exit_code == 0, res.output
    assert "FBP" in res.output and "NBS (A* per cand.)" in res.output
    data = json.loads(out.read_text())
    for m in ("fbp", "pbs", "nbs"):
        assert {"planning_time_s", "path_length_m", "success_rate"} <= set(data[m])
        assert {"mean", "std"} <= set(data[m]["planning_time_s"])
    assert data["scenes_used"] + data["scenes_excluded"] == 2
    assert png.stat().st_size > 10_000
