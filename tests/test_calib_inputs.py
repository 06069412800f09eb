"""Inputs that cannot give a good calibration are refused, not used (``vbm-calibrate --source mcap``)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.calib.calibfile import CameraCalib, save_calib
from vbm.calib.cli import app
from vbm.calib.posegraph import CalibrationError
from vbm.calib.refine import check_moves
from vbm.logs.recorder import McapRecorder
from vbm.logs.views import frames_disagree, views_from_recording
from vbm.sim.rig.render import RigConfig, SimRig
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene

RIG = RigConfig(width=320, height=240)


@pytest.fixture(scope="module")
def two_scenes(world):
    """{seed: {camera: [6 RGB-D frames]}} of two scenes seen by one rig, and the rig's true poses."""
    out = {}
    for seed in (11, 12):
        world.load(sample_scene(SceneConfig(), seed))
        rig = SimRig(world, RIG, seed=seed)
        out[seed] = {c.id: (c, list(c.frames(6))) for c in rig.cameras}
    return out, rig.true_poses


def _record(path, frames_of, poses, n_frames=None):
    """One episode; ``frames_of``: {camera: (camera, [frames])}."""
    rec = McapRecorder(path, {"test": True})
    rec.episode_start(0, 0, None)
    t = 0
    for cid, (cam, frames) in frames_of.items():
        for f in frames:
            t += 1
            d = {"camera": cid, "rgb": f.rgb, "depth": f.depth, "K": cam.intrinsics.K, "T_world_camera": poses[cid]}
            if n_frames:
                d["n_frames"] = n_frames
            rec.camera_frame({**d, "stamp_ns": t}, t)
    rec.close()


def test_frames_of_one_static_scene_agree_and_of_two_scenes_do_not(two_scenes):
    frames, _ = two_scenes
    for cid, (_, fs) in frames[11].items():
        assert frames_disagree([f.depth for f in fs]) == (0, pytest.approx(0, abs=0.005)), cid
    n_bad, share = frames_disagree([f.depth for f in frames[11]["cam0"][1][:4] + frames[12]["cam0"][1][:2]])
    assert n_bad >= 2 and share > 0.05


def test_a_view_mixing_two_scenes_is_left_out_and_named(tmp_path, two_scenes):
    frames, truth = two_scenes
    mixed = dict(frames[11])
    cam, fs = frames[11]["cam3"]
    mixed["cam3"] = (cam, fs[:3] + frames[12]["cam3"][1][:3])
    path = tmp_path / "mixed.mcap"
    _record(path, mixed, truth)
    views, _, msgs = views_from_recording(path, 50)
    assert sorted(v.camera_id for v in views) == sorted(set(frames[11]) - {"cam3"})
    assert any("camera cam3: its frames disagree" in m for m in msgs)


def test_too_few_frames_and_missing_cameras_are_named(tmp_path, two_scenes):
    frames, truth = two_scenes
    few = {c: (cam, fs[:2]) if c == "cam1" else (cam, fs) for c, (cam, fs) in frames[11].items() if c != "cam5"}
    path = tmp_path / "few.mcap"
    _record(path, few, truth)
    missing = []
    views, _, msgs = views_from_recording(path, 50, expected=["cam5", "cam9"], missing=missing)
    assert "cam1" not in [v.camera_id for v in views]
    assert any("camera cam1: only 2 frame(s)" in m for m in msgs)
    assert missing == ["cam5", "cam9"] and any("cam9: missing" in m and "not in the recording" in m for m in msgs)
    # an averaged view recorded by the live loop counts as the frames it averaged
    path2 = tmp_path / "averaged.mcap"
    _record(path2, {c: (cam, fs[:1]) for c, (cam, fs) in frames[11].items()}, truth, n_frames=50)
    views2, _, msgs2 = views_from_recording(path2, 50)
    assert len(views2) == len(frames[11]) and not any("only" in m for m in msgs2)


def test_cli_refuses_a_recording_with_one_trustworthy_camera(tmp_path, two_scenes):
    frames, truth = two_scenes
    mixed = {c: (cam, fs[:3] + frames[12][c][1][:3]) for c, (cam, fs) in frames[11].items()}
    mixed["cam0"] = frames[11]["cam0"]
    path, out, js = tmp_path / "bad.mcap", tmp_path / "calib.yaml", tmp_path / "c.json"
    _record(path, mixed, truth)
    r = CliRunner().invoke(app, ["--source", "mcap", str(path), "--out", str(out), "--json", str(js)])
    assert r.exit_code == 2, r.output
    assert "1 camera(s) with a trustworthy view" in r.output and "cam4: its frames disagree" in r.output
    assert not out.exists() and not js.exists()


def test_cli_calibrates_what_is_there_and_reports_the_missing(tmp_path, two_scenes):
    frames, truth = two_scenes
    rng = np.random.default_rng(3)
    start = {}
    for c, T in truth.items():  # a 1 cm start error
        S = T.copy()
        S[:3, 3] += rng.normal(0, 0.006, 3)
        start[c] = S
    path, js = tmp_path / "seven.mcap", tmp_path / "c.json"
    _record(path, {c: v for c, v in frames[11].items() if c != "cam6"}, start)
    r = CliRunner().invoke(app, ["--source", "mcap", str(path), "--json", str(js), "--prior-sigma", "0.01,1"])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["missing_cameras"] == [] and d["method"] == "posegraph" and "quality" in d
    init = tmp_path / "init.yaml"
    save_calib(init, {c: CameraCalib(None, T) for c, T in start.items()}, source="mocap")
    r = CliRunner().invoke(
        app, ["--source", "mcap", str(path), "--calib-init", str(init), "--json", str(js), "--prior-sigma", "0.01,1"]
    )
    assert r.exit_code == 0, r.output
    assert json.loads(js.read_text())["missing_cameras"] == ["cam6"] and "camera cam6: missing" in r.output


def test_a_camera_moved_implausibly_far_is_refused():
    start = {"cam0": np.eye(4), "cam1": np.eye(4)}
    moved = {c: T.copy() for c, T in start.items()}
    moved["cam1"][:3, 3] = [0.265, 0, 0]
    with pytest.raises(CalibrationError, match=r"cam1 moved 26.5 cm"):
        check_moves(moved, start, (0.05, 3.0))
    moved["cam1"][:3, 3] = [0.10, 0, 0]
    check_moves(moved, start, (0.05, 3.0))
