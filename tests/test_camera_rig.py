"""Camera contract, simulated rig (render + noise model) and the mocap calib file."""

import math

import numpy as np
import pytest

from vbm.common.camera import CameraError, CameraSource, Intrinsics, RGBDFrame, check_frame
from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.mapping.fusion import backproject
from vbm.sim.rig.render import RigConfig, SimRig, look_at
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene

SMALL = RigConfig(width=160, height=120)


@pytest.fixture(scope="module")
def rig(world):
    world.load(sample_scene(SceneConfig(), 3))
    return SimRig(world, SMALL, seed=1)


def test_look_at_is_opencv_axes():
    T = look_at(np.array([0.0, 0.0, 3.0]), np.array([0.0, 0.0, 0.0]))
    assert np.allclose(T[:3, 2], [0, 0, -1])  # z forward (down)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    T = look_at(np.array([3.0, 0.0, 2.0]), np.array([0.0, 0.0, 0.0]))
    assert T[2, 1] < 0  # image y (down) points to world -z: the image is upright


def test_sim_camera_fits_the_contract(rig):
    cam = rig.cameras[0]
    assert isinstance(cam, CameraSource)
    assert cam.intrinsics.shape == (120, 160)
    frames = list(cam.frames(3))
    assert len(frames) == 3 and all(isinstance(f, RGBDFrame) for f in frames)
    assert [f.stamp for f in frames] == sorted(f.stamp for f in frames) and frames[0].stamp < frames[1].stamp
    for f in frames:
        assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (120, 160) and f.depth.dtype == np.float32
        assert check_frame(f, cam.intrinsics) == 0
    # fresh noise per frame, quantised to millimetres
    a, b = frames[0].depth, frames[1].depth
    both = (a > 0) & (b > 0)
    assert (a[both] != b[both]).mean() > 0.5
    assert np.allclose(a[both] * 1000, np.round(a[both] * 1000), atol=1e-2)
    # seeded: the same seed gives the same frames
    other = SimRig.__new__(SimRig)
    other.cameras = None
    cam2 = type(cam)(cam.id, cam.intrinsics, cam._view, cam.noise, 1, 0, 30.0)
    assert np.array_equal(next(cam2.frames(1)).depth, a)


def test_rendered_depth_matches_the_analytic_scene(world, rig):
    from vbm.sim.world.ortho import render_ortho

    truth = render_ortho(world)
    sc = world.scene
    full = SimRig(world, RigConfig(), seed=0)  # full size: the CPU renderer's silhouette pixels shrink with it
    for cam in full.cameras[:4]:
        pts, _ = backproject(cam.clean_depth, cam.intrinsics, full.true_poses[cam.id])
        vu = WS.world_to_pix(pts[:, :2])
        ok = WS.inside(vu) & (np.hypot(pts[:, 0] - sc.robot[0], pts[:, 1] - sc.robot[1]) > 1.3)
        assert ok.sum() > 1000
        h = truth.height[vu[ok, 0], vu[ok, 1]]
        z = pts[ok, 2]
        assert np.median(np.abs(z - h)) < 0.005
        # no point above the highest surface around its cell (cells straddle box edges)
        pad = np.pad(truth.height, 1)
        hmax = np.max([pad[1 + dv : 161 + dv, 1 + du : 161 + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=0)
        assert (z <= hmax[vu[ok, 0], vu[ok, 1]] + 0.01).mean() > 0.995


def test_noise_model_grows_with_depth_and_drops_dark_pixels(rig):
    cam = rig.cameras[2]
    clean = cam.clean_depth
    stack = np.stack([f.depth for f in cam.frames(20)])
    ok = (stack > 0).all(0) & (clean > 0)
    err = (stack - clean)[:, ok].std(0)
    d = clean[ok]
    near, far = err[d < np.percentile(d, 20)].mean(), err[d > np.percentile(d, 80)].mean()
    assert far > 1.5 * near
    sig = cam.noise.sigma(d).mean()
    assert 0.5 * sig < err.mean() < 2.0 * sig
    lum = cam.clean_rgb.astype(float) @ [0.299, 0.587, 0.114]
    dark = (lum < 20) & (clean > 0) & (clean < 6)
    plain = cam._view.p_drop <= cam.noise.random_dropout  # not an edge, not dark
    bright = (lum > 150) & (clean > 0) & (clean < 6) & plain
    if dark.sum() > 5:
        assert (stack[:, dark] == 0).mean() > 3 * (stack[:, bright] == 0).mean()


def test_mocap_file_round_trip(tmp_path, rig):
    from vbm.calib.calibfile import load_calib

    path = tmp_path / "mocap.yaml"
    poses = rig.write_mocap(path, 0.05, 3.0)
    cams = load_calib(path, known_ids=rig.ids)
    assert set(cams) == set(rig.ids)
    for cid, c in cams.items():
        T, T0 = c.T_world_camera, rig.true_poses[cid]
        assert np.allclose(T, poses[cid], atol=1e-9)
        assert np.linalg.norm(T[:3, 3] - T0[:3, 3]) == pytest.approx(0.05, abs=1e-6)
        cos = (np.trace(T[:3, :3].T @ T0[:3, :3]) - 1) / 2
        assert math.degrees(math.acos(min(1.0, cos))) == pytest.approx(3.0, abs=1e-4)
        assert c.intrinsics == rig.intrinsics


def test_check_frame_messages():
    intr = Intrinsics.from_fov(8, 6, 60)
    good = RGBDFrame("camX", 0.0, np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32))
    assert check_frame(good, intr) == 0
    with pytest.raises(CameraError, match="camX.*10 x 6.*8 x 6"):
        check_frame(RGBDFrame("camX", 0, good.rgb, np.ones((6, 10), np.float32)), intr)
    with pytest.raises(CameraError, match="camX.*rgb"):
        check_frame(RGBDFrame("camX", 0, np.zeros((6, 8, 3), np.float32), good.depth), intr)
    with pytest.raises(CameraError, match="uint16"):
        check_frame(RGBDFrame("camX", 0, good.rgb, np.ones((6, 8), np.uint16)), intr)
    d = np.ones((6, 8), np.float32)
    d[0, 0], d[0, 1], d[0, 2] = np.inf, np.nan, -1.0
    f = RGBDFrame("camX", 0, good.rgb, d)
    assert check_frame(f, intr) == 2  # inf and negative counted; NaN is the contract's invalid
    assert f.depth[0, :3].tolist() == [0.0, 0.0, 0.0]


def test_intrinsics_validation():
    with pytest.raises(CameraError, match="focal"):
        Intrinsics(640, 480, 0.0, 1.0, 0, 0)
    k = Intrinsics.from_fov(640, 480, 80).scaled(0.5)
    assert (k.width, k.height) == (320, 240) and k.cx == pytest.approx(159.5)
