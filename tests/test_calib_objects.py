"""Calibration objects: the file, the model, and the pose graph anchored on them."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.calib.cli import app
from vbm.calib.objects import CalibBox, CalibObjectError, load_objects, model_points, save_objects
from vbm.calib.refine import refine
from vbm.sim.rig.mapper import SIM_CALIB_OBJECTS, simulate_views
from vbm.sim.rig.render import RigConfig


def test_objects_file_round_trip_and_one_line_errors(tmp_path):
    path = tmp_path / "objects.yaml"
    save_objects(path, list(SIM_CALIB_OBJECTS))
    assert load_objects(path) == list(SIM_CALIB_OBJECTS)
    bad = {
        "missing.yaml": None,
        "yaml.yaml": "objects: [",
        "empty.yaml": "objects: []",
        "size.yaml": "objects:\n  - {size: [0.5, 0.4, -1], pose: [0, 0, 0]}",
        "extra.yaml": "objects:\n  - {size: [0.5, 0.4, 0.3], pose: [0, 0, 0], colour: red}",
        "pose.yaml": "objects:\n  - {size: [0.5, 0.4, 0.3], pose: [0, .nan, 0]}",
    }
    for name, text in bad.items():
        p = tmp_path / name
        if text is not None:
            p.write_text(text)
        with pytest.raises(CalibObjectError) as exc:
            load_objects(p)
        assert "\n" not in str(exc.value) and str(p) in str(exc.value), name


def test_model_points_lie_on_the_visible_faces():
    box = CalibBox(size=(0.6, 0.4, 0.5), pose=(1.0, -2.0, 30.0))
    P, N = model_points([box], spacing=0.02)
    assert P.shape == N.shape and np.allclose(np.linalg.norm(N, axis=1), 1)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    local = (P - [1.0, -2.0, 0.0]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # into the box frame
    on_side = np.isclose(np.abs(local[:, 0]), 0.3) | np.isclose(np.abs(local[:, 1]), 0.2)
    on_top = np.isclose(local[:, 2], 0.5)
    assert (on_side | on_top).all() and not np.isclose(local[:, 2], 0).any()
    # outward: the normal points away from the box centre
    assert (np.einsum("ij,ij->i", N, P - [1.0, -2.0, 0.25]) > 0).all()
    area = 2 * (0.6 + 0.4) * 0.5 + 0.6 * 0.4
    assert abs(len(P) * 0.02**2 - area) < 0.02


@pytest.fixture(scope="module")
def object_room(world):
    rig = RigConfig(width=320, height=240)
    return simulate_views(9000, 8, rig_cfg=rig, world=world, calib_objects=SIM_CALIB_OBJECTS)


def test_the_objects_fix_where_the_rig_sits(object_room):
    """From a 5 cm / 3 deg start, the room alone leaves the rig's common offset; the known boxes remove it,
    and the stated 1-sigma says so."""
    from vbm.calib.icp import pose_error

    sim = object_room
    start = sim.rig.mocap_poses(0.05, 3.0, seed=9000)
    truth = sim.rig.true_poses

    def worst(res):
        return max(pose_error(res.extrinsics[c], truth[c])[0] for c in truth)

    free = refine(sim.views, start, "posegraph")
    anchored = refine(sim.views, start, "posegraph", objects=list(SIM_CALIB_OBJECTS))
    assert anchored.quality["object_edges"] >= 6 and "object_edges" not in free.quality
    assert worst(anchored) < 0.015 and worst(anchored) < 0.6 * worst(free)
    s_free = max(float(np.max(r.sigma_t_m)) for r in free.cameras.values())
    s_anch = max(float(np.max(r.sigma_t_m)) for r in anchored.cameras.values())
    assert s_anch < 0.7 * s_free
    for c, r in anchored.cameras.items():  # honest: the true error within 3 x the stated 1-sigma per axis
        err = np.abs(r.T[:3, 3] - truth[c][:3, 3])
        assert (err <= 3 * r.sigma_t_m + 1e-3).all(), (c, err, r.sigma_t_m)
    assert all(q["object_points"] > 0 for q in anchored.quality["cameras"].values() if "object_points" in q)


def test_objects_far_from_every_view_give_a_warning(object_room):
    sim = object_room
    start = sim.rig.mocap_poses(0.01, 0.5, seed=1)
    far = [CalibBox(size=(0.5, 0.5, 0.5), pose=(30.0, 30.0, 0.0))]
    res = refine(sim.views, start, "posegraph", objects=far)
    assert res.quality["object_edges"] == 0
    assert any("no camera sees enough of the calibration objects" in w for w in res.warnings)


def test_cli_calib_objects_errors(tmp_path):
    path = tmp_path / "objects.yaml"
    save_objects(path, list(SIM_CALIB_OBJECTS))
    r = CliRunner().invoke(app, ["--calib-objects", str(path), "--method", "open3d"])
    assert r.exit_code == 2 and "--calib-objects needs --method posegraph" in r.output
    r = CliRunner().invoke(app, ["--calib-objects", str(tmp_path / "none.yaml")])
    assert r.exit_code == 2 and "cannot read" in r.output and "Traceback" not in r.output


def test_bench_calib_runs_end_to_end(tmp_path):
    """``python -m vbm.sim.bench.calib``: one seed, few frames, with the calibration boxes."""
    from vbm.sim.bench.calib import app as bench

    js = tmp_path / "bench.json"
    r = CliRunner().invoke(
        bench, ["--seeds", "9000", "--frames", "3", "--calib-objects", "--no-baseline", "--no-map", "--json", str(js)]
    )
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["calib_objects"] and len(d["seeds"]) == 1 and "goals" in d["summary"]
    assert d["seeds"][0]["posegraph"]["max_cm"] < 2.0 and "goals:" in r.output


def test_calibration_boxes_stand_only_where_they_fit(tmp_path):
    """The boxes may not stand on the room's table or obstacles, nor by the robot (its alignment sees it alone);
    the evaluation's rig calibrates on the next room from its seed where they fit, the robot CLI names them."""
    from vbm.sim.rig.mapper import CalibObjectsDoNotFit, check_calib_objects_fit, with_calib_objects
    from vbm.sim.studies.plan_eval import _calibrate_first
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    cfg = SceneConfig()
    scene = sample_scene(cfg, 1140000)  # its robot starts beside box_nw's place
    with pytest.raises(CalibObjectsDoNotFit, match="box_nw .*robot"):
        check_calib_objects_fit(scene, SIM_CALIB_OBJECTS)
    on_table = [CalibBox(name="on_table", size=(0.3, 0.3, 0.3), pose=(scene.table.cx, scene.table.cy, 0.0))]
    with pytest.raises(CalibObjectsDoNotFit, match="on_table overlaps the table"):
        check_calib_objects_fit(scene, on_table)
    from vbm.calib.objects import objects_near

    assert objects_near(list(SIM_CALIB_OBJECTS), [scene.robot], 0.6) == ["box_nw"]  # what vbm-calibrate warns of
    assert objects_near(list(SIM_CALIB_OBJECTS), [(0.0, 0.0, 0.0), (0.2, 0.1, 1.0)], 0.6) == []
    placed = with_calib_objects(scene, SIM_CALIB_OBJECTS)
    assert len(placed.obstacles) == len(scene.obstacles) + 4 and placed.robot == scene.robot

    class Mapper:  # calibrate_on as SimRigMapper's with boxes: refused where they do not fit
        def calibrate_on(self, sc):
            check_calib_objects_fit(sc, SIM_CALIB_OBJECTS)
            self.room = sc.seed

    m = Mapper()
    room = _calibrate_first(m, cfg, 1140000)
    assert room == m.room and 1140000 < room < 1140010
    check_calib_objects_fit(sample_scene(cfg, room), SIM_CALIB_OBJECTS)

    from vbm.sim.robot.cli import app

    res = CliRunner().invoke(app, ["--sim", "--seed", "1140000", "--calib-objects-out", "o.yaml"])
    assert res.exit_code == 2 and "needs --cameras" in res.output
    res = CliRunner().invoke(app, ["--sim", "--cameras", "1", "--seed", "1140000", "--calib-objects-out", "o.yaml"])
    assert res.exit_code == 2 and "box_nw" in res.output and f"they fit in rooms {room}" in res.output
    from vbm.execution.zconfig import free_port

    out = Path(tmp_path) / "objects.yaml"
    args = ["--sim", "--cameras", "1", "--seed", str(room), "--calib-objects-out", str(out), "--duration", "0.3"]
    res = CliRunner().invoke(app, [*args, "--endpoint", f"tcp/127.0.0.1:{free_port()}"])
    assert res.exit_code == 0, res.output
    assert load_objects(out) == list(SIM_CALIB_OBJECTS)  # the file vbm-calibrate --calib-objects reads


def test_plan_eval_calibrates_with_the_boxes_where_they_fit(tmp_path):
    """``vbm-eval plan --map sim-rig --calib-objects``: the rig calibrates on the first room from --seed where the
    boxes fit (1140000's robot stands by one, 1140001 has room), the rooms mapped come without them, and the
    summary and the printed line say so."""
    from vbm.sim.studies.cli import app as eval_app

    out = tmp_path / "boxes.json"
    args = ["plan", "--scenes", "1", "--seed", "1140000", "--methods", "nbs,vbm", "--no-astar", "--quiet"]
    res = CliRunner().invoke(
        eval_app, [*args, "--map", "sim-rig", "--extrinsics", "truth", "--calib-objects", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["calibration"]["room"] == 1140001 and d["calibration"]["calib_objects"] is True
    assert d["map"] == "sim-rig (8 RGB-D cameras, extrinsics truth, 4 calibration boxes)"
    assert "rig calibrated on room 1140001 with the 4 calibration boxes" in res.output
    assert d["scenes_used"] == 1 and d["per_scene"][0]["seed"] == 1140000
