"""Inputs that cannot give a good calibration are refused, not used (``vbm-calibrate --source mcap``)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.calib.calibfile import CameraCalib, load_calib, save_calib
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


def _record(path, frames_of, poses, n_frames=None, chunk_size=256 * 1024):
    """One episode; ``frames_of``: {camera: (camera, [frames])}."""
    rec = McapRecorder(path, {"test": True}, chunk_size=chunk_size)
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
    assert missing == ["cam5", "cam9", "cam1"]
    assert any("cam9: missing" in m and "not in the recording" in m for m in msgs)
    why: dict[str, str] = {}  # a dict gets the reasons
    views_from_recording(path, 50, expected=["cam5", "cam9"], missing=why)
    assert why == {
        "cam1": "only 2 frame(s), a view needs 5",
        "cam5": "no frames in episode 0: not in the recording",
        "cam9": "no frames in episode 0: not in the recording",
    }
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
    assert r.output.strip().splitlines()[-1] == (
        f"error: {path}: 1 camera(s) with a trustworthy view, calibration needs two; 7 camera(s) would not be "
        "calibrated: cam1, cam2, cam3, cam4, cam5, cam6, cam7 (its frames disagree)"
    )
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
    args = ["--source", "mcap", str(path), "--calib-init", str(init), "--json", str(js), "--prior-sigma", "0.01,1"]
    js.unlink()
    r = CliRunner().invoke(app, args)  # the start file's cam6 has no frames: refused, naming it
    assert r.exit_code == 2 and not js.exists(), r.output
    assert r.output.splitlines()[-1] == (
        "error: seven.mcap: 1 camera(s) would not be calibrated: cam6 (no frames in episode 0: not in the "
        "recording); --allow-missing calibrates the 7 there are"
    )
    r = CliRunner().invoke(app, [*args, "--allow-missing"])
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


def _cut(src, dst, percent):
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) * percent // 100])
    return dst


@pytest.fixture(scope="module")
def averaged_recording(two_scenes, tmp_path_factory):
    """A recording like vbm-run's (one averaged view per camera, 8 cameras, one episode; small chunks, so that a cut
    loses little more than what follows it), its start file with every camera (the true poses), the cameras."""
    frames, truth = two_scenes
    d = tmp_path_factory.mktemp("cut")
    path = d / "full.mcap"
    _record(path, {c: (cam, fs[:1]) for c, (cam, fs) in frames[11].items()}, truth, n_frames=50, chunk_size=4096)
    init = d / "init.yaml"
    save_calib(init, {c: CameraCalib(None, T) for c, T in truth.items()}, source="mocap")
    return path, init, sorted(truth)


@pytest.mark.parametrize("percent", [30, 60, 90])
def test_a_truncated_recording_is_refused_naming_the_missing_cameras(tmp_path, averaged_recording, percent):
    """Cut to 30 / 60 / 90 %: the cameras after the cut are named (from the start file) and the run refuses;
    --allow-missing calibrates the rest (two at least) and the JSON still names them."""
    full, init, cams = averaged_recording
    path = _cut(full, tmp_path / f"cut{percent}.mcap", percent)
    views, _, _ = views_from_recording(path, 50, expected=cams)
    there = sorted(v.camera_id for v in views)
    lost = [c for c in cams if c not in there]
    assert 1 <= len(there) < 8 and there == cams[: len(there)], there  # the cut keeps the first ones
    out, js = tmp_path / "calib.yaml", tmp_path / "c.json"
    base = ["--source", "mcap", str(path), "--calib-init", str(init), "--out", str(out), "--json", str(js)]
    r = CliRunner().invoke(app, [*base, "--prior-sigma", "0.01,1"])
    assert r.exit_code == 2 and not out.exists() and not js.exists(), r.output
    err = r.output.strip().splitlines()[-1]
    assert err.startswith("error: ") and f"cut{percent}.mcap: " in err, err
    assert f"{len(lost)} camera(s) would not be calibrated: " in err and "the recording ends before it" in err, err
    named = {c for c in cams if c in err.replace(",", " ").replace("(", " ").split()}
    assert named == set(lost), err
    r = CliRunner().invoke(app, [*base, "--prior-sigma", "0.01,1", "--allow-missing"])
    if len(there) < 2:  # one camera cannot be calibrated against anything, missing cameras allowed or not
        assert r.exit_code == 2 and "calibration needs two" in r.output and not js.exists(), r.output
        return
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert sorted(d["frames_kept"]) == there and d["missing_cameras"] == lost
    assert "calibrating the" in r.output and "(--allow-missing)" in r.output
    assert sorted(load_calib(out)) == there


def test_a_truncated_recording_without_a_start_file_is_refused(tmp_path, averaged_recording):
    """Nothing names the cameras after the cut: the run refuses (saying so), unless --allow-missing."""
    full, _, cams = averaged_recording
    path = _cut(full, tmp_path / "cut60.mcap", 60)
    js = tmp_path / "c.json"
    cut: list[str] = []
    views, _, _ = views_from_recording(path, 50, missing={}, cut=cut)
    assert cut == ["the recording ends inside episode 0's camera frames"] and 2 <= len(views) <= 6
    r = CliRunner().invoke(app, ["--source", "mcap", str(path), "--json", str(js), "--prior-sigma", "0.01,1"])
    assert r.exit_code == 2 and not js.exists(), r.output
    err = r.output.strip().splitlines()[-1]
    assert "the recording ends inside episode 0's camera frames: any camera recorded after the cut is lost" in err
    assert "--calib-init" in err and "--allow-missing" in err, err
    r = CliRunner().invoke(
        app, ["--source", "mcap", str(path), "--json", str(js), "--prior-sigma", "0.01,1", "--allow-missing"]
    )
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["recording_cut"] == cut[0] and set(d["missing_cameras"]) <= set(cams) - set(d["frames_kept"])
    # the whole file: nothing missing, nothing cut
    r = CliRunner().invoke(app, ["--source", "mcap", str(full), "--json", str(js), "--prior-sigma", "0.01,1"])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["missing_cameras"] == [] and "recording_cut" not in d and sorted(d["frames_kept"]) == cams


def test_a_camera_with_only_calibration_records_is_missing(tmp_path, two_scenes):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    frames, truth = two_scenes
    path = tmp_path / "calonly.mcap"
    rec = McapRecorder(path, {"test": True})
    rec.episode_start(0, 0, None)
    for t, (cid, (cam, fs)) in enumerate(frames[11].items()):
        f = fs[0]
        d = {"camera": cid, "rgb": f.rgb, "depth": f.depth, "K": cam.intrinsics.K, "T_world_camera": truth[cid]}
        rec.camera_frame({**d, "n_frames": 50, "stamp_ns": t + 1}, t + 1)
    rec.proto("/cams/cam9/calibration", CameraCalibration(frame_id="cam_cam9", width=320, height=240), 99)
    rec.close()
    why: dict[str, str] = {}
    views, _, _ = views_from_recording(path, 50, missing=why)
    assert why == {"cam9": "no complete frame"} and len(views) == 8


def test_truth_with_a_recording_reports_the_error_against_it(tmp_path, two_scenes):
    """--truth with --source mcap: the error against the known poses (as --source cameras); a --truth that names
    none of the cameras, or --truth with the simulated rig, is one line."""
    frames, truth = two_scenes
    rng = np.random.default_rng(5)
    start = {}
    for c, T in truth.items():
        S = T.copy()
        S[:3, 3] += rng.normal(0, 0.006, 3)
        start[c] = S
    path, js, known = tmp_path / "rec.mcap", tmp_path / "c.json", tmp_path / "truth.yaml"
    _record(path, {c: (cam, fs[:1]) for c, (cam, fs) in frames[11].items()}, start, n_frames=50)
    save_calib(known, {c: CameraCalib(None, T) for c, T in truth.items()}, source="test")
    base = ["--source", "mcap", str(path), "--json", str(js), "--prior-sigma", "0.01,1"]
    r = CliRunner().invoke(app, [*base, "--truth", str(known)])
    assert r.exit_code == 0, r.output
    assert "error against the truth:" in r.output
    d = json.loads(js.read_text())
    assert d["truth"] == str(known) and set(d["per_camera"]) == set(truth)
    assert d["translation_error_m"]["max"] < 0.05 and d["initial"]["translation_error_m"]["max"] > 0.001
    other = tmp_path / "other.yaml"
    save_calib(other, {"camX": CameraCalib(None, np.eye(4))}, source="test")
    r = CliRunner().invoke(app, [*base, "--truth", str(other)])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1].startswith("error: --truth names none of"), r.output
    r = CliRunner().invoke(app, [*base, "--truth", str(tmp_path / "nope.yaml")])
    assert r.exit_code == 2 and "nope.yaml does not exist" in r.output, r.output
    r = CliRunner().invoke(app, ["--source", "sim", "--truth", str(known)])
    assert r.exit_code == 2 and r.output.strip() == (
        "error: --truth is for --source cameras or mcap; --source sim reports the error against the rig's own "
        "true poses"
    ), r.output
