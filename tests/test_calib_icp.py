"""ICP refinement of the rig, the calib file's error messages, and vbm-calibrate."""

import json

import numpy as np
import pytest

from vbm.calib.calibfile import CalibError, CameraCalib, load_calib, save_calib
from vbm.calib.icp import pose_error, refine_extrinsics
from vbm.common.camera import Intrinsics
from vbm.common.config import ICPParams
from vbm.sim.rig.mapper import simulate_views
from vbm.sim.rig.render import RigConfig


@pytest.fixture(scope="module")
def small_sim(world):
    return simulate_views(5, n_frames=8, rig_cfg=RigConfig(width=320, height=240), world=world)


def _errors(ext, truth):
    e = [pose_error(ext[c], truth[c]) for c in truth]
    return max(x[0] for x in e), max(x[1] for x in e)


def test_icp_recovers_one_camera_against_the_others(small_sim):
    # well posed even on quarter-size images: one camera 5 cm / 3 deg off, the others right
    sim = small_sim
    init = dict(sim.rig.true_poses)
    init["cam0"] = sim.rig.mocap_poses(0.05, 3.0, seed=3)["cam0"]
    res = refine_extrinsics(sim.views, init, params=ICPParams(method="open3d", rounds=4, fix_gauge=False))
    dt, dr = pose_error(res.extrinsics["cam0"], sim.rig.true_poses["cam0"])
    # rotation is pinned; translation along the floor is weakly constrained by a floor-and-boxes room
    # (2.0-2.2 cm left here, depending on the noise draw): at least half of the 5 cm start error goes
    assert dt < 0.025 and dr < 0.5, (dt, dr)
    assert all(c.converged for c in res.cameras.values())
    assert all(np.isfinite(c.residual_m) and c.residual_m < 0.03 for c in res.cameras.values())


def test_icp_from_a_mocap_start_fixes_the_rotations(small_sim):
    sim = small_sim
    init = sim.rig.mocap_poses(0.05, 3.0, seed=1)
    assert _errors(init, sim.rig.true_poses) == pytest.approx((0.05, 3.0), abs=1e-6)
    res = refine_extrinsics(sim.views, init, params=ICPParams(method="open3d", rounds=6))
    # on these quarter-size 8-frame views one-at-a-time ICP leaves single cameras at 3+ deg and moves
    # translations along the floor (the weakness the joint registration issue is about); the mean rotation
    # error still drops well below the 3 deg start
    rot = [pose_error(res.extrinsics[c], sim.rig.true_poses[c])[1] for c in sim.rig.ids]
    assert np.mean(rot) < 2.0, rot
    # the gauge: the floor is z = 0 and level for every camera
    for c in res.cameras.values():
        assert abs(c.T[2, 3] - sim.rig.true_poses[c.camera_id][2, 3]) < 0.03


def test_kiss_backend_runs(small_sim):
    sim = small_sim
    init = sim.rig.mocap_poses(0.02, 1.0, seed=2)
    res = refine_extrinsics(
        sim.views[:4], {c: init[c] for c in sim.rig.ids[:4]}, params=ICPParams(method="kiss", rounds=1)
    )
    assert res.method == "kiss" and len(res.cameras) == 4
    assert all(np.isfinite(c.T).all() for c in res.cameras.values())


def test_icp_that_does_not_converge_keeps_the_initial_pose(small_sim):
    sim = small_sim
    init = dict(sim.rig.true_poses)
    bad = init["cam0"].copy()
    bad[:3, 3] += [1.5, -1.0, 0.0]  # 1.8 m off: no overlap within the correspondence distance
    init["cam0"] = bad
    res = refine_extrinsics(sim.views, init, params=ICPParams(rounds=1, level_each=False, fix_gauge=False))
    c0 = res.cameras["cam0"]
    assert not c0.converged and "initial pose kept" in c0.note
    assert np.allclose(c0.T, bad)
    assert any("cam0" in w and "did not converge" in w for w in res.warnings)


def test_calib_file_errors(tmp_path):
    intr = Intrinsics.from_fov(64, 48, 80)
    good = tmp_path / "c.yaml"
    save_calib(good, {"cam0": CameraCalib(intr, np.eye(4), 0.004)}, source="test")
    cams = load_calib(good)
    assert cams["cam0"].residual_m == pytest.approx(0.004) and cams["cam0"].intrinsics == intr
    with pytest.raises(CalibError, match="does not exist"):
        load_calib(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("cameras: [1, 2\n")
    with pytest.raises(CalibError, match="not valid YAML"):
        load_calib(tmp_path / "bad.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibError, match="bin.yaml"):
        load_calib(tmp_path / "bin.yaml")
    with pytest.raises(CalibError, match="'cam0'.*not in the rig"):
        load_calib(good, known_ids=["cam1", "cam2"])
    (tmp_path / "m.yaml").write_text(
        "cameras:\n  cam0:\n    intrinsics: {width: 4, height: 3, fx: 1, fy: 1, cx: 0, cy: 0}\n"
        "    T_world_camera: [[1, 2], [3, 4]]\n"
    )
    with pytest.raises(CalibError, match="cam0.*4 x 4"):
        load_calib(tmp_path / "m.yaml")
    (tmp_path / "k.yaml").write_text(
        "cameras:\n  cam0:\n    T_world_camera: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
    )
    with pytest.raises(CalibError, match="cam0.*width"):
        load_calib(tmp_path / "k.yaml")


def test_vbm_calibrate_cli_errors(tmp_path):
    from typer.testing import CliRunner

    from vbm.calib.cli import app

    r = CliRunner().invoke(app, ["--perturb", "abc"])
    assert r.exit_code == 2 and "--perturb" in r.output
    r = CliRunner().invoke(app, ["--source", "mcap"])
    assert r.exit_code == 2 and "needs the recording" in r.output
    r = CliRunner().invoke(app, ["--source", "mcap", str(tmp_path / "none.mcap")])
    assert r.exit_code == 2 and "none.mcap" in r.output
    (tmp_path / "mocap.yaml").write_text(
        "cameras:\n  camZ:\n    intrinsics: {width: 4, height: 3, fx: 1, fy: 1, cx: 0, cy: 0}\n"
        "    T_world_camera: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"
    )
    r = CliRunner().invoke(app, ["--mocap", str(tmp_path / "mocap.yaml"), "--frames", "1"])
    assert r.exit_code == 2 and "camZ" in r.output and "not in the rig" in r.output


def test_vbm_calibrate_dumps_its_config_tree_with_the_flags_on_top(tmp_path):
    """``--dump-config`` alone prints the tree and exits 0 (before any capture); the flags are overrides of the
    tree; the dump fed back is the same tree; a bad value in the file is one line naming its key."""
    import yaml
    from typer.testing import CliRunner

    from vbm.calib.cli import app

    r = CliRunner().invoke(app, ["--dump-config"])
    assert r.exit_code == 0, r.output
    tree = yaml.safe_load(r.output)
    assert tree["calib"]["method"] == "posegraph" and tree["cameras"]["n_frames"] == 50
    assert tree["calib"]["init"]["min_frames"] == 5 and tree["calib"]["init"]["prior_sigma"]["mocap"] == [0.05, 3.0]
    first = CliRunner().invoke(app, ["--dump-config", "--method", "open3d", "--frames", "7"])
    assert first.exit_code == 0, first.output
    tree = yaml.safe_load(first.output)
    assert tree["calib"]["method"] == "open3d" and tree["cameras"]["n_frames"] == 7
    f = tmp_path / "dump.yaml"
    f.write_text(first.output)
    second = CliRunner().invoke(app, ["--config", str(f), "--dump-config"])
    assert second.exit_code == 0, second.output
    assert yaml.safe_load(second.output) == tree and second.output == first.output
    args = ["--dump-config", "--min-frames", "3", "--init", "charuco", "--prior-sigma", "0.01,0.2", "--endpoint",
            "tcp/127.0.0.1:7999", "--calib-objects", str(tmp_path / "boxes.yaml")]  # fmt: skip
    tree = yaml.safe_load(CliRunner().invoke(app, args).output)
    init = tree["calib"]["init"]
    assert init["min_frames"] == 3 and init["prior_sigma"] == {"mocap": [0.05, 3.0], "charuco": [0.01, 0.2]}
    assert tree["zenoh"]["endpoint"] == "tcp/127.0.0.1:7999"
    assert tree["calib"]["objects"]["file"] == str(tmp_path / "boxes.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text('calib: {icp: {voxel: "x"}}\n')
    r = CliRunner().invoke(app, ["--config", str(bad)])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1 and "calib.icp.voxel" in lines[0], r.output
    r = CliRunner().invoke(app, ["--config", str(bad), "--dump-config"])
    assert r.exit_code == 2 and "calib.icp.voxel" in r.output


def test_vbm_calibrate_takes_a_zenoh_only_file_and_the_tree_reaches_the_source(tmp_path):
    """A YAML with only a ``zenoh`` section (the old ``--config``) is a tree; ``--endpoint`` overrides it; the
    file's ``cameras.n_frames`` is what the rig is asked for when ``--frames`` is not given."""
    import yaml
    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.common import registry

    z = tmp_path / "zenoh.yaml"
    z.write_text("zenoh:\n  endpoint: tcp/127.0.0.1:7555\n")
    r = CliRunner().invoke(app, ["--config", str(z), "--dump-config"])
    assert r.exit_code == 0 and yaml.safe_load(r.output)["zenoh"]["endpoint"] == "tcp/127.0.0.1:7555", r.output
    r = CliRunner().invoke(app, ["--config", str(z), "--endpoint", "tcp/127.0.0.1:7556", "--dump-config"])
    assert yaml.safe_load(r.output)["zenoh"]["endpoint"] == "tcp/127.0.0.1:7556"
    r = CliRunner().invoke(app, ["--config", str(z), "--endpoint", "nowhere"])
    assert r.exit_code == 2 and "zenoh.endpoint" in r.output
    asked = []

    def rig(seed, frames, **options):
        asked.append(frames)
        raise ValueError("no rig here")

    (tmp_path / "c.yaml").write_text("cameras: {n_frames: 9}\ncalib: {method: open3d}\n")
    registry.register("calib_source", "asked", rig)
    try:
        r = CliRunner().invoke(app, ["--source", "asked", "--config", str(tmp_path / "c.yaml")])
        assert r.exit_code == 2 and "no rig here" in r.output and asked == [9], r.output
        r = CliRunner().invoke(app, ["--source", "asked", "--config", str(tmp_path / "c.yaml"), "--frames", "4"])
        assert r.exit_code == 2 and asked == [9, 4], r.output
    finally:
        registry.unregister("calib_source", "asked")


def test_vbm_calibrate_cameras_gets_the_config_file_and_the_trees_endpoint(tmp_path, monkeypatch):
    """``--source cameras``: the live views get the ``--config`` file, the tree's endpoint (``--endpoint``
    applied) and the tree's frames per view."""
    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.common import registry

    eye = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"
    init = tmp_path / "init.yaml"
    init.write_text(f"cameras:\n  cam0:\n    T_world_camera: {eye}\n  cam1:\n    T_world_camera: {eye}\n")
    cfg = tmp_path / "rig.yaml"
    cfg.write_text("zenoh:\n  endpoint: tcp/127.0.0.1:7561\ncameras:\n  n_frames: 12\n")
    asked = []

    def live_views(cameras, n_frames, config=None, endpoint=None, timeout_s=10.0):
        asked.append((cameras, n_frames, config, endpoint, timeout_s))
        raise ValueError("no camera gave a view")

    factory = registry.factory
    monkeypatch.setattr(
        registry, "factory", lambda kind, name: live_views if kind == "live_views" else factory(kind, name)
    )
    base = ["--source", "cameras", "--calib-init", str(init), "--config", str(cfg)]
    r = CliRunner().invoke(app, base)
    assert r.exit_code == 2 and "no camera gave a view" in r.output, r.output
    assert asked[-1] == (["cam0", "cam1"], 12, cfg, "tcp/127.0.0.1:7561", 20.0)
    r = CliRunner().invoke(app, [*base, "--endpoint", "tcp/127.0.0.1:7562", "--frames", "3", "--timeout", "5"])
    assert r.exit_code == 2 and asked[-1] == (["cam0", "cam1"], 3, cfg, "tcp/127.0.0.1:7562", 5.0), r.output


def test_refine_starts_from_the_trees_parameters(monkeypatch):
    """``refine`` sets method, rounds and prior sigma on top of the given ICP / pose-graph parameters; with the
    default sections the parameters are those of the plain constructions."""
    import vbm.calib.refine as rf
    from vbm.common.config import CalibConfig, PoseGraphParams, load_config

    got = {}

    class Stop(Exception):
        pass

    def capture(views, start, ws, params, **kw):
        got["p"] = params
        raise Stop

    monkeypatch.setattr(rf, "refine_extrinsics", capture)
    monkeypatch.setattr(rf, "refine_posegraph", capture)
    calib = CalibConfig()
    for method, rounds, want in (
        ("open3d", None, ICPParams(method="open3d")),
        ("kiss", 3, ICPParams(method="kiss", rounds=3)),
        ("posegraph", None, PoseGraphParams(prior_sigma=(0.01, 1.0))),
        ("posegraph", 2, PoseGraphParams(prior_sigma=(0.01, 1.0), init_rounds=2)),
    ):
        with pytest.raises(Stop):
            rf.refine([], {}, method, rounds, (0.01, 1.0), icp=calib.icp, posegraph=calib.posegraph)
        assert got["p"] == want, method
    tree = load_config(None, {"calib.icp.voxel": 0.05, "calib.posegraph.outer": 3})
    with pytest.raises(Stop):
        rf.refine([], {}, "open3d", 4, icp=tree.calib.icp, posegraph=tree.calib.posegraph)
    assert got["p"] == ICPParams(method="open3d", rounds=4, voxel=0.05)
    with pytest.raises(Stop):
        rf.refine([], {}, "posegraph", None, (0.02, 2.0), icp=tree.calib.icp, posegraph=tree.calib.posegraph)
    assert got["p"] == PoseGraphParams(prior_sigma=(0.02, 2.0), outer=3)


def test_calibrate_from_a_recording(tmp_path, small_sim):
    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.logs.recorder import McapRecorder

    sim = small_sim
    start = sim.rig.mocap_poses(0.01, 0.5, seed=4)
    path = tmp_path / "cams.mcap"
    rec = McapRecorder(path, {"test": True})
    rec.episode_start(0, 5, None)
    for k, cam in enumerate(sim.rig.cameras):
        for j, f in enumerate(cam.frames(5)):
            rec.camera_frame(
                {
                    "camera": cam.id,
                    "rgb": f.rgb,
                    "depth": f.depth,
                    "K": cam.intrinsics.K,
                    "T_world_camera": start[cam.id],
                    "stamp_ns": 1000 * j + k,
                },
                1000 * j + k,
            )
    rec.close()
    out, js = tmp_path / "calib.yaml", tmp_path / "calib.json"
    r = CliRunner().invoke(app, ["--source", "mcap", str(path), "--rounds", "2", "--out", str(out), "--json", str(js)])
    assert r.exit_code == 0, r.output
    cams = load_calib(out, known_ids=sim.rig.ids)
    assert set(cams) == set(sim.rig.ids) and cams["cam0"].intrinsics == sim.rig.intrinsics
    d = json.loads(js.read_text())
    assert d["source"] == "mcap" and d["residual_m"]["max"] < 0.05 and set(d["time_s"]) >= {"icp", "total"}


def test_recorded_views_come_from_one_episode(tmp_path, small_sim):
    """Frames of different episodes (other rooms, the robot elsewhere) are never averaged together."""
    from vbm.logs.recorder import McapRecorder
    from vbm.logs.views import views_from_recording

    cam = small_sim.rig.cameras[0]
    path = tmp_path / "two.mcap"
    rec = McapRecorder(path, {"test": True})
    for ep, scale in ((0, 1.0), (1, 2.0)):
        rec.episode_start(ep, ep, None)
        for j, f in enumerate(cam.frames(3)):
            frame = {"camera": cam.id, "rgb": f.rgb, "depth": f.depth * np.float32(scale), "K": cam.intrinsics.K}
            rec.camera_frame({**frame, "stamp_ns": 10 * ep + j}, 10 * ep + j)
    rec.close()
    views, _, msgs = views_from_recording(path, 50, min_frames=3)
    assert views[0].n_frames == 3 and any("using episode 0" in m for m in msgs)
    far, _, _ = views_from_recording(path, 50, episode=1, min_frames=3)
    ok = (views[0].depth > 0) & (far[0].depth > 0)
    assert far[0].n_frames == 3 and abs(float(np.median(far[0].depth[ok] / views[0].depth[ok])) - 2.0) < 0.01
    with pytest.raises(ValueError, match="no camera frames for episode 7"):
        views_from_recording(path, 50, episode=7)


def test_vbm_calibrate_cameras_refuses_a_camera_of_the_start_file_that_gave_no_view(tmp_path, small_sim, monkeypatch):
    """``--source cameras``: a camera of --calib-init that gave no view (or an unusable one) refuses the run, naming
    it; --allow-missing calibrates the others and the JSON names it."""
    from types import SimpleNamespace

    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.common import registry

    sim = small_sim
    init = tmp_path / "init.yaml"
    save_calib(init, {c: CameraCalib(None, T) for c, T in sim.rig.true_poses.items()}, source="mocap")
    views = [v for v in sim.views if v.camera_id != "cam5"]

    def live_views(cameras, n_frames, config=None, endpoint=None, timeout_s=10.0):
        return SimpleNamespace(views=views, warnings=["cam5: no answer within 1.0 s; left out"], time_s={})

    factory = registry.factory
    monkeypatch.setattr(
        registry, "factory", lambda kind, name: live_views if kind == "live_views" else factory(kind, name)
    )
    js = tmp_path / "c.json"
    base = ["--source", "cameras", "--calib-init", str(init), "--json", str(js)]
    r = CliRunner().invoke(app, base)
    assert r.exit_code == 2 and not js.exists(), r.output
    assert r.output.strip().splitlines()[-1] == (
        "error: --source cameras: 1 camera(s) would not be calibrated: cam5 (gave no view); --allow-missing "
        "calibrates the 7 there are"
    )
    r = CliRunner().invoke(app, [*base, "--allow-missing"])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["missing_cameras"] == ["cam5"] and sorted(d["frames_kept"]) == [c for c in sim.rig.ids if c != "cam5"]


def test_vbm_calibrate_sim_refuses_a_camera_of_the_rig_without_a_view(small_sim):
    """A rig camera left out (here: no valid depth) refuses the simulated rig's calibration too."""
    from dataclasses import replace

    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.common import registry

    blind = [replace(v, depth=np.zeros_like(v.depth)) if v.camera_id == "cam2" else v for v in small_sim.views]
    registry.register("calib_source", "blind", lambda seed, frames, **kw: replace(small_sim, views=blind))
    try:
        r = CliRunner().invoke(app, ["--source", "blind"])
    finally:
        registry.unregister("calib_source", "blind")
    assert r.exit_code == 2, r.output
    assert r.output.strip().splitlines()[-1] == (
        "error: the rig: 1 camera(s) would not be calibrated: cam2 (no valid depth); --allow-missing calibrates "
        "the 7 there are"
    )
