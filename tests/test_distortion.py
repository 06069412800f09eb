"""Lens distortion end to end: the models in Intrinsics and CameraInfo, the devices' conversions, the simulated
rig's distorted render, undistortion where views enter the mapping path (mapping.undistort), recordings and replay."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from vbm.common.camera import CameraError, Intrinsics, plumb_bob_from_modified_brown_conrady
from vbm.common.rosmsg import WireError, decode_camera_info, encode_camera_info, typestore
from vbm.sim.rig.render import RigConfig

K = dict(width=64, height=48, fx=40.0, fy=41.0, cx=31.5, cy=23.5)
MODELS = {
    "plumb_bob": (-0.05, 0.06, 0.001, -0.0005, -0.01),
    "rational_polynomial": (0.1, -0.05, 0.001, 0.002, 0.01, 0.08, -0.02, 0.01),
    "equidistant": (0.1, -0.02, 0.003, -0.001),
}
DIST = dict(width=320, height=240, k1=-0.05, k2=0.06)  # the lens, on a quarter-size rig


def one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


# ----------------------------------------------------------------------------------------------- the model
def test_intrinsics_carry_each_model_and_refuse_bad_coefficients():
    plain = Intrinsics(**K)
    assert plain.distortion_model == "plumb_bob" and plain.d == (0.0,) * 5 and not plain.distorted
    assert plain == Intrinsics(64, 48, 40.0, 41.0, 31.5, 23.5)  # every existing caller is unchanged
    assert plain.to_dict() == K  # and so are calib files
    for model, d in MODELS.items():
        intr = Intrinsics(**K, distortion_model=model, d=d)
        assert intr.distorted and intr.D.shape == (len(d),) and intr.D.dtype == np.float64
        assert Intrinsics.from_dict(intr.to_dict()) == intr
        assert intr.scaled(2.0).d == intr.d and intr.pinhole() == plain
        assert Intrinsics(**K, distortion_model=model).d == (0.0,) * len(d)  # zeros by default
    with pytest.raises(CameraError, match="plumb_bob takes 5 distortion coefficients, got 4") as e:
        Intrinsics(**K, d=(0.1, 0.0, 0.0, 0.0))
    one_line(e)
    with pytest.raises(CameraError, match="equidistant takes 4 distortion coefficients, got 5") as e:
        Intrinsics(**K, distortion_model="equidistant", d=MODELS["plumb_bob"])
    one_line(e)
    with pytest.raises(CameraError, match="must be finite") as e:
        Intrinsics(**K, d=(0.1, float("nan"), 0.0, 0.0, 0.0))
    one_line(e)
    with pytest.raises(CameraError, match="unknown distortion model 'fisheye'") as e:
        Intrinsics(**K, distortion_model="fisheye", d=(0.1, 0, 0, 0))
    one_line(e)
    with pytest.raises(CameraError, match="not numbers"):
        Intrinsics(**K, d=("a", "b", "c", "d", "e"))


def test_camera_info_round_trip_with_each_model_and_the_drivers_variants():
    for model, d in MODELS.items():
        intr = Intrinsics(**K, distortion_model=model, d=d)
        back = decode_camera_info(encode_camera_info(intr, 7, "cam0_color_optical_frame"), "cam0")
        assert back == intr and back.d == d  # float64 on the wire: exact
    plain = Intrinsics(**K)
    assert decode_camera_info(encode_camera_info(plain, 7, "cam0"), "cam0") == plain

    def info(model, d):
        T = typestore().types
        msg = T["sensor_msgs/msg/CameraInfo"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam0"),
            height=48, width=64, distortion_model=model, d=np.asarray(d, np.float64),
            k=np.array([40.0, 0, 31.5, 0, 41.0, 23.5, 0, 0, 1]), r=np.eye(3).reshape(-1), p=np.zeros(12),
            binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )  # fmt: skip
        return bytes(typestore().serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))

    # what the official drivers publish: an uncalibrated camera (no model, no d), orbbec_camera's 8 coefficients
    # under plumb_bob (k4..k6 zero: plumb_bob; in use: rational_polynomial, as OpenCV reads 8), OpenCV's 4
    assert decode_camera_info(info("", [])) == plain
    assert decode_camera_info(info("none", [0.0] * 5)) == plain
    pb = decode_camera_info(info("plumb_bob", [-0.05, 0.06, 0.001, 0.0, -0.01, 0.0, 0.0, 0.0]))
    assert pb.distortion_model == "plumb_bob" and pb.d == (-0.05, 0.06, 0.001, 0.0, -0.01)
    rp = decode_camera_info(info("plumb_bob", [0.2, -0.1, 0.0, 0.0, 0.01, 0.25, 0.0, 0.0]))
    assert rp.distortion_model == "rational_polynomial" and rp.d[5] == 0.25
    assert decode_camera_info(info("plumb_bob", [0.1, 0.2, 0.0, 0.0])).d == (0.1, 0.2, 0.0, 0.0, 0.0)
    bad = {
        "plumb_bob takes 4, 5, 8, 12 or 14": ("plumb_bob", [0.1, 0.2, 0.0]),
        "equidistant needs 4": ("equidistant", [0.1, 0.2, 0.0, 0.0, 0.0]),
        "not finite": ("plumb_bob", [0.1, float("inf"), 0.0, 0.0, 0.0]),
        "'kannala' is not one of": ("kannala", [0.1, 0.0, 0.0, 0.0]),
        "thin-prism / tilt": ("rational_polynomial", [0.1] * 12),
    }
    for what, (model, d) in bad.items():
        with pytest.raises(WireError, match=what) as e:
            decode_camera_info(info(model, d), "cam0")
        assert one_line(e).startswith("cam0: ")


def test_undistort_and_distort_points_are_inverse_for_each_model():
    from vbm.mapping.undistort import distort_points, undistort_maps, undistort_points

    big = dict(width=640, height=480, fx=380.0, fy=381.0, cx=319.5, cy=239.5)
    grid = np.stack(np.meshgrid(np.linspace(0, 639, 9), np.linspace(0, 479, 7)), -1).reshape(-1, 2)
    for model, d in MODELS.items():
        intr = Intrinsics(**big, distortion_model=model, d=d)
        ideal = undistort_points(intr, grid)
        assert np.abs(ideal - grid).max() > 2.0  # the lens moves the corners
        assert np.abs(distort_points(intr, ideal) - grid).max() < 1e-3
        mx, my = undistort_maps(intr)  # the remap's map is the forward model too
        v, u = 240, 600
        assert np.allclose([mx[v, u], my[v, u]], distort_points(intr, [[u, v]])[0], atol=1e-3)
    plain = Intrinsics(**big)
    assert np.array_equal(undistort_points(plain, grid), grid)


# -------------------------------------------------------------------------------------------- the devices
def test_realsense_intrinsics_map_to_ros_models():
    from vbm.execution.cameras.realsense import intrinsics_from_rs

    def rs(model, coeffs):  # pyrealsense2's rs.intrinsics (model an rs.distortion enum: it has .name)
        return SimpleNamespace(
            width=640, height=480, fx=600.0, fy=601.0, ppx=320.5, ppy=240.25, model=SimpleNamespace(name=model),
            coeffs=list(coeffs),
        )  # fmt: skip

    c = [-0.055, 0.065, 0.0, 0.0, -0.02]
    for model in ("brown_conrady", "inverse_brown_conrady", "modified_brown_conrady"):
        intr = intrinsics_from_rs(rs(model, c), "cam0")
        assert intr.distortion_model == "plumb_bob" and intr.d == tuple(c) and (intr.fx, intr.cy) == (600.0, 240.25)
    assert not intrinsics_from_rs(rs("none", [0.0] * 5)).distorted
    assert intrinsics_from_rs(rs("none", c)).d == (0.0,) * 5  # the model says none: the coefficients mean nothing
    kb = intrinsics_from_rs(rs("kannala_brandt4", [0.1, -0.02, 0.003, -0.001, 0.0]))
    assert kb.distortion_model == "equidistant" and kb.d == (0.1, -0.02, 0.003, -0.001)
    # librealsense's inverse Brown-Conrady puts the tangential terms after the radial ones: fitted, still plumb_bob
    ct = [-0.055, 0.065, 0.002, -0.001, -0.02]
    inv = intrinsics_from_rs(rs("inverse_brown_conrady", ct))
    assert inv.distortion_model == "plumb_bob" and np.allclose(inv.d, ct, atol=2e-3) and inv.d != tuple(ct)
    _, resid = plumb_bob_from_modified_brown_conrady(ct, 640, 480, 600.0, 601.0, 320.5, 240.25)
    assert 0 < resid < 0.1  # pixels
    assert intrinsics_from_rs(rs("distortion.brown_conrady", c)).d == tuple(c)  # str(rs.distortion.brown_conrady)
    with pytest.raises(CameraError, match="cam3: RealSense distortion model 'ftheta' has no ROS counterpart") as e:
        intrinsics_from_rs(rs("ftheta", [0.5, 0, 0, 0, 0]), "cam3")
    one_line(e)
    with pytest.raises(CameraError, match="cam3: .*must be finite") as e:
        intrinsics_from_rs(rs("brown_conrady", [float("nan"), 0, 0, 0, 0]), "cam3")
    one_line(e)


def test_orbbec_distortion_maps_to_ros_models():
    from vbm.execution.cameras.orbbec import intrinsics_from_param

    intr = SimpleNamespace(fx=500.0, fy=501.0, cx=319.5, cy=239.25, width=640, height=480)

    def dist(model=None, **k):  # pyorbbecsdk's OBCameraDistortion (k1..k6, p1, p2; model in SDK 2)
        d = SimpleNamespace(**{n: k.get(n, 0.0) for n in ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2")})
        if model is not None:
            d.model = SimpleNamespace(name=model)
        return d

    bc = dict(k1=-0.05, k2=0.06, k3=-0.01, p1=0.001, p2=-0.0005)
    got = intrinsics_from_param(intr, 640, 480, "cam1", dist(**bc))
    assert got.distortion_model == "plumb_bob" and got.d == (-0.05, 0.06, 0.001, -0.0005, -0.01)
    k6 = dict(bc, k4=0.2, k5=-0.03, k6=0.01)
    got = intrinsics_from_param(intr, 640, 480, "cam1", dist(**k6))  # no model (pyorbbecsdk 1): k4..k6 in use
    assert got.distortion_model == "rational_polynomial" and got.d == (
        -0.05,
        0.06,
        0.001,
        -0.0005,
        -0.01,
        0.2,
        -0.03,
        0.01,
    )
    got = intrinsics_from_param(intr, 640, 480, "cam1", dist("BROWN_CONRADY_K6", **bc))
    assert got.distortion_model == "rational_polynomial" and got.d[5:] == (0.0, 0.0, 0.0)
    got = intrinsics_from_param(
        intr, 640, 480, "cam1", dist("OB_DISTORTION_KANNALA_BRANDT4", k1=0.1, k2=-0.02, k3=0.003, k4=-0.001)
    )
    assert got.distortion_model == "equidistant" and got.d == (0.1, -0.02, 0.003, -0.001)
    assert not intrinsics_from_param(intr, 640, 480, "cam1", dist("NONE", **bc)).distorted
    # the param's own rgb_distortion; scaled to another resolution: K scales, D does not
    param = SimpleNamespace(rgb_intrinsic=intr, rgb_distortion=dist(**bc))
    got = intrinsics_from_param(param, 1280, 960)
    assert got.fx == 1000.0 and got.d == (-0.05, 0.06, 0.001, -0.0005, -0.01)
    with pytest.raises(CameraError, match="cam1: Orbbec distortion model 'weird' has no ROS counterpart") as e:
        intrinsics_from_param(intr, 640, 480, "cam1", dist("weird", k1=0.1))
    one_line(e)


# --------------------------------------------------------------------------------- the rig and the mapping path
@pytest.fixture(scope="module")
def rigs(world):
    """One room seen by the quarter-size rig with the issue's lens (averaged views, 8 frames) and without one."""
    from vbm.sim.rig.mapper import simulate_views
    from vbm.sim.rig.render import SimRig

    dist = simulate_views(3, n_frames=8, rig_cfg=RigConfig(**DIST), world=world)
    ideal = SimRig(world, RigConfig(width=320, height=240), seed=3)  # the same room, an ideal pinhole lens
    return dist, ideal


def test_distorted_render_undistorts_back_to_within_a_pixel_of_the_pinhole_render(rigs):
    from vbm.mapping.undistort import undistort_depth, undistort_rgb

    dist, ideal = rigs
    intr = dist.rig.intrinsics
    assert intr.distorted and intr.d == (-0.05, 0.06, 0.0, 0.0, 0.0) and intr.pinhole() == ideal.intrinsics

    def near(a, b, tol):
        """Share of the valid pixels of ``a`` that ``b`` matches within ``tol`` at the same pixel or a neighbour."""
        ok = a > 0
        pb = np.pad(b, 1)
        H, W = a.shape
        hit = np.zeros(a.shape, bool)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                hit |= np.abs(pb[1 + dv : 1 + dv + H, 1 + du : 1 + du + W] - a) < tol
        return float(hit[ok].mean())

    within, before = [], []
    for cam, ref in zip(dist.rig.cameras, ideal.cameras, strict=True):
        und = undistort_depth(cam.clean_depth, intr)
        within.append(near(und, ref.clean_depth, 0.01))
        before.append(float((np.abs(cam.clean_depth - ref.clean_depth) > 0.01)[ref.clean_depth > 0].mean()))
        ok = (und > 0) & (ref.clean_depth > 0)
        assert ok.mean() > 0.7  # K kept: only the few corner pixels past the distorted image are lost
        rgb = undistort_rgb(cam.clean_rgb, intr)
        assert np.median(np.abs(rgb[ok].astype(int) - ref.clean_rgb[ok]).sum(-1)) <= 6
    # every undistorted pixel is the pinhole render's within a pixel (nearest neighbour: half a pixel each way,
    # render and undo); the distorted render is not (its pixels look along other rays)
    assert min(within) > 0.995, within
    assert min(before) > 0.02, before


def test_averaging_then_undistorting_is_undistorting_every_frame(rigs):
    from vbm.mapping.average import ViewAverager, average_source
    from vbm.mapping.undistort import undistort_depth, undistort_rgb, undistort_view

    dist, _ = rigs
    cam = dist.rig.cameras[1]
    intr = cam.intrinsics
    start = cam._n_sent
    view = undistort_view(average_source(cam, 8))
    cam._n_sent = start  # the same 8 frames again, each undistorted first
    acc = ViewAverager(cam.id, intr.pinhole(), 8)
    for f in cam.frames(8):
        acc.add(type(f)(f.camera_id, f.stamp, undistort_rgb(f.rgb, intr), undistort_depth(f.depth, intr)))
    each = acc.result()
    assert view.intrinsics == intr.pinhole() and view.camera_intrinsics == intr
    # nearest-neighbour pixels (edges) are the same samples; interpolated ones (inside a surface) a weighted mean of
    # neighbouring averages, which differs from averaging interpolated frames only through the outlier clipping
    both = (view.depth > 0) & (each.depth > 0)
    assert ((view.depth > 0) == (each.depth > 0)).mean() > 0.99 and (view.count == each.count).mean() > 0.99
    diff = np.abs(view.depth[both] - each.depth[both])
    assert np.median(diff) < 1e-3 and (diff > 0.01).mean() < 0.01, (np.median(diff), (diff > 0.01).mean())
    assert np.abs(view.rgb.astype(int) - each.rgb).max() <= 1  # linear remap and mean commute (up to rounding)
    assert undistort_view(view) is view  # idempotent: undistorted views pass through


def test_undistortion_brings_views_and_map_closer_to_truth(rigs):
    """The same distorted views, mapped with mapping.undistort on and off (true extrinsics, so only the lens
    differs), against the simulator's exact renders."""
    from vbm.mapping.evaluate import compare_maps
    from vbm.mapping.pipeline import build_map, usable_views
    from vbm.sim.rig.lens_study import _height_mae, point_errors, view_errors
    from vbm.sim.rig.mapper import robot_mask

    dist, ideal = rigs
    clean = {c.id: c.clean_depth for c in ideal.cameras}
    truth, poses = dist.truth, dist.rig.true_poses
    static = ~robot_mask(truth.workspace, dist.scene.robot, 0.9)
    got = {}
    for on in (True, False):
        views, _ = usable_views(dist.views, on)
        mr = build_map(views, poses, truth.workspace, undistort=on)
        got[on] = {
            **view_errors(views, clean),
            **point_errors(views, poses, truth, static),
            "mae": _height_mae(mr.ortho, truth, static),
            "iou": compare_maps(mr.ortho, truth, region=static)["occupancy_iou"],
        }
        assert ("undistort" in mr.time_s) and all(v.intrinsics.distorted != on for v in views)
    on, off = got[True], got[False]
    # measured (seed 3, 320 x 240, 8 frames), on / off: view pixels off by > 2 cm 2.1 / 3.9 %; the points' median
    # distance to the true surface 3.4 / 8.4 mm; height MAE 2.56 / 3.04 mm; occupancy IoU 0.956 / 0.950
    assert on["view_share_over_2cm"] < 0.7 * off["view_share_over_2cm"], got
    assert on["point_median_m"] < 0.7 * off["point_median_m"], got
    assert on["mae"] < off["mae"] and on["iou"] >= off["iou"] - 0.005, got


# ------------------------------------------------------------------------------------- recordings and replay
def _wire_views(dist):
    """The distorted views as a camera's view reply delivers them (no spread; count = samples)."""
    return [replace(v, std=np.zeros_like(v.std)) for v in dist.views]


def _record(path, views, poses, sigma=None):
    from vbm.logs.recorder import McapRecorder

    rec = McapRecorder(path, {"tree": {}})
    for v in views:
        frame = {
            "camera": v.camera_id, "rgb": v.rgb, "depth": v.depth, "K": v.intrinsics.K,
            "distortion_model": v.intrinsics.distortion_model, "D": v.intrinsics.D,
            "T_world_camera": poses[v.camera_id], "stamp_ns": 1_000_000_000, "n_frames": int(v.n_frames),
            **({} if sigma is None else {"sigma_m": sigma[v.camera_id]}),
        }  # fmt: skip
        rec.camera_frame(frame, 1_000_000_000)
    rec.close()


def test_recordings_keep_d_and_the_replayed_map_is_identical(rigs, tmp_path):
    from vbm.common.config import Config
    from vbm.execution.cameras.source import remap
    from vbm.logs.replay import read_recording, same_map
    from vbm.logs.views import views_from_recording
    from vbm.mapping.pipeline import build_map

    dist, _ = rigs
    views, poses, ws = _wire_views(dist), dist.rig.true_poses, dist.truth.workspace
    path = tmp_path / "lens.mcap"
    _record(path, views, poses)
    frames = read_recording(path).frames[-1]
    assert len(frames) == 8
    for f, v in zip(frames, views, strict=True):
        assert f["distortion_model"] == "plumb_bob" and np.array_equal(f["D"], v.intrinsics.D)
    # vbm-replay re-maps from the recorded views as the live map did: undistorted (the default), and not
    for on in (True, False):
        cfg = Config.model_validate({"mapping": {"undistort": on}})
        live = build_map(views, poses, ws, cfg.mapping.fusion, cfg.mapping.project, on).ortho
        assert same_map(remap(frames, ws, cfg), live)
    assert not same_map(remap(frames, ws, Config()), build_map(views, poses, ws, undistort=False).ortho)
    # vbm-calibrate --source mcap: the views carry the recorded lens
    got, _, _ = views_from_recording(path, n_frames=8)
    assert [v.intrinsics for v in got] == [v.intrinsics for v in views]
    # an undistorted camera's frame records plumb_bob zeros, and reads back without D (as before)
    plain = [replace(v, intrinsics=v.intrinsics.pinhole()) for v in views[:2]]
    _record(tmp_path / "plain.mcap", plain, poses)
    assert all("D" not in f for f in read_recording(tmp_path / "plain.mcap").frames[-1])
    # each camera's stated 1-sigma is recorded: the replayed map votes and states as the live one did
    sigma = {v.camera_id: 0.004 + 0.001 * i for i, v in enumerate(views)}
    _record(tmp_path / "sigma.mcap", views, poses, sigma)
    frames = read_recording(tmp_path / "sigma.mcap").frames[-1]
    assert [f["sigma_m"] for f in frames] == [sigma[v.camera_id] for v in views]
    live = build_map(views, poses, ws, sigma=sigma).ortho
    again = remap(frames, ws, Config())
    assert same_map(again, live) and again.sigma_m == live.sigma_m == max(sigma.values())


def test_calib_file_keeps_the_lens(tmp_path):
    from vbm.calib.calibfile import CameraCalib, load_calib, save_calib

    intr = Intrinsics(**K, distortion_model="rational_polynomial", d=MODELS["rational_polynomial"])
    save_calib(
        tmp_path / "c.yaml", {"cam0": CameraCalib(intr, np.eye(4)), "cam1": CameraCalib(Intrinsics(**K), np.eye(4))}
    )
    back = load_calib(tmp_path / "c.yaml")
    assert back["cam0"].intrinsics == intr and back["cam1"].intrinsics == Intrinsics(**K)
    assert "distortion_model" not in (tmp_path / "c.yaml").read_text().split("cam1")[1]


def test_charuco_on_a_distorted_camera_solves_pnp_with_the_lens():
    from vbm.calib.charuco import locate_camera, render_board_view
    from vbm.calib.icp import pose_error
    from vbm.common.config import BoardSpec
    from vbm.sim.rig.render import rig_poses

    cfg = RigConfig(k1=-0.05, k2=0.06)
    intr, spec = cfg.intrinsics, BoardSpec()
    T_true = rig_poses(cfg)["cam0"]
    img = render_board_view(spec, intr, T_true, rng=np.random.default_rng(0))  # the board as this lens sees it
    errs = {}
    for name, model in (("lens", intr), ("pinhole", intr.pinhole())):
        T, n, rms = locate_camera(spec, img, model)
        assert T is not None and n >= 12
        errs[name] = (*pose_error(T, T_true), rms)
    assert errs["lens"][0] < 0.02 and errs["lens"][1] < 0.3 and errs["lens"][2] < 0.5, errs
    # ignoring the lens (the board near the image centre, where it is mild): 8.7 mm off against 1.9 mm
    assert errs["pinhole"][0] > 2 * errs["lens"][0], errs


def test_the_sim_camera_driver_takes_a_lens():
    from vbm.sim.rig.cameras import RoomCamera

    cam = RoomCamera("cam0", width=160, height=120, options={"k1": "-0.05", "k2": "0.06"})
    try:
        assert cam.intrinsics.distortion_model == "plumb_bob" and cam.intrinsics.d == (-0.05, 0.06, 0.0, 0.0, 0.0)
        f = next(cam.frames(1))
        assert f.depth.shape == (120, 160) and (f.depth > 0).mean() > 0.3
    finally:
        cam.close()
    with pytest.raises(CameraError, match="cam0: --option k1=5: Input should be less than or equal to 1") as e:
        RoomCamera("cam0", options={"k1": "5"})
    one_line(e)


def test_the_lens_study_command_prints_and_writes_its_table(tmp_path):
    """``python -m vbm.sim.rig.lens_study``: one small room, true poses; the JSON holds the rows and the median."""
    import json
    import subprocess
    import sys

    js = tmp_path / "lens.json"
    cmd = [sys.executable, "-m", "vbm.sim.rig.lens_study", "--seeds", "0", "--frames", "2", "--width", "160"]
    cmd += ["--height", "120", "--extrinsics", "truth", "--json", str(js)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(js.read_text())
    assert len(d["rooms"]) >= 1 and d["median"]
