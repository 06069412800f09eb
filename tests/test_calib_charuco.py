"""ChArUco initialisation on rendered board images of the simulated rig."""

import numpy as np
import pytest

from vbm.calib.charuco import CharucoError, charuco_init, locate_camera, render_board_view
from vbm.calib.icp import pose_error
from vbm.common.config import BoardSpec
from vbm.sim.rig.render import RigConfig, rig_poses


def test_board_pose_from_rendered_views():
    cfg = RigConfig()
    poses = rig_poses(cfg)
    spec = BoardSpec()
    rng = np.random.default_rng(0)
    for cid in ("cam0", "cam5"):
        img = render_board_view(spec, cfg.intrinsics, poses[cid], rng=rng)
        assert img.shape == (480, 640) and img.dtype == np.uint8
        T, n, rms = locate_camera(spec, img, cfg.intrinsics)
        assert T is not None and n >= 12 and rms < 0.5
        dt, dr = pose_error(T, poses[cid])
        assert dt < 0.02 and dr < 0.3, (dt, dr)


def test_cameras_that_miss_the_board_are_named():
    cfg = RigConfig()
    poses = rig_poses(cfg)
    spec = BoardSpec()
    sky = poses["cam2"].copy()
    sky[:3, :3] = sky[:3, :3] @ np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # looking up: no board
    imgs = {c: render_board_view(spec, cfg.intrinsics, T) for c, T in (("cam0", poses["cam0"]), ("cam2", sky))}
    got, report, msgs = charuco_init(imgs, {c: cfg.intrinsics for c in imgs}, spec)
    assert set(got) == {"cam0"} and any("cam2" in m for m in msgs)
    with pytest.raises(CharucoError, match="cam2"):
        charuco_init({"cam2": imgs["cam2"]}, {"cam2": cfg.intrinsics}, spec)
