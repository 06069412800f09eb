"""A calibration's stated 1-sigma as one number per camera (:mod:`vbm.calib.uncertainty`), the map's tolerances that
follow it (free-space votes, ``OrthoMap.sigma_m``) and the planner's footprint clearance."""

import math

import numpy as np
import pytest

from vbm.calib.calibfile import CameraCalib, load_alignment, load_calib, save_calib
from vbm.calib.uncertainty import (
    alignment_sigma_m,
    calib_sigmas,
    camera_sigma_m,
    point_sigma_m,
    pose_sigma,
    rig_sigmas,
)
from vbm.common.camera import Intrinsics
from vbm.mapping.average import AveragedView
from vbm.mapping.orthomap import OrthoMap, OrthoMapError
from vbm.mapping.project import free_space_votes

QUALITY = {
    "sigma_translation_max_cm": 1.5,
    "sigma_rotation_deg": {"roll": 0.05, "pitch": 0.05, "yaw": 0.2},
    "relative_sigma_translation_cm": {"x": 0.3, "y": 0.4, "z": 0.2},
    "relative_sigma_rotation_deg": {"roll": 0.02, "pitch": 0.02, "yaw": 0.1},
}
ALIGN = {"sigma": {"x_cm": 0.3, "y_cm": 0.1, "z_cm": 0.05, "yaw_deg": 0.05}, "pivot": [1.2, -1.6]}


def _cam(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, 0.0, 4.0]
    return T


def test_pose_sigma_from_quality_alignment_and_start():
    t, r = pose_sigma(QUALITY)
    assert t == pytest.approx(0.015) and r == pytest.approx(math.radians(0.2))
    t, r = pose_sigma(QUALITY, relative=True)  # relative to the rest of the rig
    assert t == pytest.approx(0.004) and r == pytest.approx(math.radians(0.1))
    assert pose_sigma(None, {"translation_cm": 2.0, "rotation_deg": 1.0}) == pytest.approx((0.02, math.radians(1.0)))
    assert pose_sigma(None, None) is None and pose_sigma({"note": "x"}) is None
    # at 5 m (3, 0, 4 to the origin): hypot(t, 5 * r)
    assert point_sigma_m(_cam(3.0), (0.01, 0.002)) == pytest.approx(math.hypot(0.01, 0.01))


def test_an_alignment_moves_the_whole_rig_about_its_pivot():
    # its translation's worst axis, and its yaw at the target's distance from the pivot (2 m here), not the
    # camera's range (5 m)
    a = alignment_sigma_m(ALIGN)
    assert a == pytest.approx(math.hypot(0.003, 2.0 * math.radians(0.05)))
    assert alignment_sigma_m(ALIGN, target=(1.2, -1.6, 0.0)) == pytest.approx(0.003)  # at the pivot: no yaw term
    assert alignment_sigma_m(None) is None and alignment_sigma_m({"reference": "robot"}) is None
    # aligned: the camera's error relative to the rig, with the alignment's
    rel = point_sigma_m(_cam(3.0), (0.004, math.radians(0.1)))
    assert camera_sigma_m(_cam(3.0), QUALITY, alignment=ALIGN) == pytest.approx(math.hypot(rel, a))
    assert camera_sigma_m(_cam(3.0), QUALITY) == pytest.approx(point_sigma_m(_cam(3.0), pose_sigma(QUALITY)))
    # a quality block without the relative error, or a start: the absolute error, alignment or not
    absolute = {k: QUALITY[k] for k in ("sigma_translation_max_cm", "sigma_rotation_deg")}
    assert camera_sigma_m(_cam(3.0), absolute, alignment=ALIGN) == camera_sigma_m(_cam(3.0), absolute)
    start = {"translation_cm": 2.0, "rotation_deg": 1.0}
    assert camera_sigma_m(_cam(0.0), None, start, ALIGN) == pytest.approx(math.hypot(0.02, 4 * math.radians(1.0)))
    assert camera_sigma_m(_cam(0.0)) is None


def test_calib_file_sigmas(tmp_path):
    cams = {
        "cam0": CameraCalib(None, _cam(3.0), extra={"quality": QUALITY}),
        "cam1": CameraCalib(None, _cam(0.0), extra={"start_sigma": {"translation_cm": 0.5, "rotation_deg": 0.1}}),
        "cam2": CameraCalib(None, _cam(-3.0)),  # states nothing: left out
    }
    path = tmp_path / "c.yaml"
    save_calib(path, cams, "posegraph", alignment=ALIGN)
    loaded = load_calib(path, need_intrinsics=False)
    plain = calib_sigmas(loaded)
    assert set(plain) == {"cam0", "cam1"}
    assert plain["cam0"] == pytest.approx(math.hypot(0.015, 5.0 * math.radians(0.2)))
    assert plain["cam1"] == pytest.approx(math.hypot(0.005, 4.0 * math.radians(0.1)))
    aligned = calib_sigmas(loaded, load_alignment(path))
    assert aligned["cam0"] < plain["cam0"] and aligned["cam1"] == plain["cam1"]  # a start has no relative error
    # in memory, as the simulated rig states it: the pose graph's blocks, else the start's (m, deg)
    mem = rig_sigmas({"cam0": _cam(3.0), "cam1": _cam(0.0)}, {"cam0": QUALITY}, start=(0.05, 3.0))
    assert mem["cam0"] == pytest.approx(plain["cam0"])
    assert mem["cam1"] == pytest.approx(math.hypot(0.05, 4.0 * math.radians(3.0)))


def test_free_space_votes_loosen_by_a_cameras_stated_sigma():
    intr = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    depth = np.full(intr.shape, 2.03, np.float32)  # the view's depth 3 cm beyond the point
    view = AveragedView(
        "c0",
        intr,
        depth,
        np.zeros((*intr.shape, 3), np.uint8),
        np.ones(intr.shape, np.int32),
        np.zeros(intr.shape, np.float32),
        1,
    )
    pts, T = np.array([[0.0, 0.0, 2.0]]), {"c0": np.eye(4)}
    assert [a.tolist() for a in free_space_votes(pts, [view], T, 0.01, 0.002)] == [[1], [0]]
    # a camera stated good to 3.5 cm may put the point 3 cm off: it sees it, it does not carve it
    votes = free_space_votes(pts, [view], T, 0.01, 0.002, sigma={"c0": 0.035}, sigma_k=1.0)
    assert [a.tolist() for a in votes] == [[0], [1]]
    votes = free_space_votes(pts, [view], T, 0.01, 0.002, sigma={"other": 0.035}, sigma_k=1.0)
    assert [a.tolist() for a in votes] == [[1], [0]]


def test_the_footprint_clearance_follows_the_maps_stated_sigma():
    from vbm.common.workspace import DEFAULT_WORKSPACE as ws
    from vbm.policy.plan import clearance_for

    rgb, h = np.zeros((*ws.shape, 3), np.uint8), np.zeros(ws.shape, np.float32)
    known = np.ones(ws.shape, bool)
    assert clearance_for(OrthoMap(rgb, h, known, ws, sigma_m=0.02)) == 0.0  # every cell known: the exact render
    known[0, 0] = False
    assert clearance_for(OrthoMap(rgb, h, known, ws), 0.015) == 0.015  # a sensor map that states nothing
    assert clearance_for(OrthoMap(rgb, h, known, ws, sigma_m=0.004), 0.015, 2.0) == pytest.approx(0.008)
    om = OrthoMap(rgb, h, known, ws, sigma_m=0.004)
    assert om.with_layers(rgb, h, known).sigma_m == 0.004
    # ragged boxes only on a sensor map calibrated to within policy.ragged_max_sigma
    from vbm.policy.plan import ragged_boxes

    assert ragged_boxes(om, 0.01) and not ragged_boxes(om, 0.003) and not ragged_boxes(om, None)
    assert not ragged_boxes(OrthoMap(rgb, h, known, ws), 0.01)  # states no calibration
    assert not ragged_boxes(OrthoMap(rgb, h, np.ones(ws.shape, bool), ws, sigma_m=0.0), 0.01)  # the exact render
    for bad in (-0.01, float("nan"), 2.0):
        with pytest.raises(OrthoMapError, match="sigma_m"):
            OrthoMap(rgb, h, known, ws, sigma_m=bad)
    # on a map whose boxes are fitted ragged the growth is policy.ragged_clearance_sigmas of the sigma
    assert clearance_for(om, 0.015, 0.5, 0.25, 0.01) == pytest.approx(0.001)
    assert clearance_for(om, 0.015, 0.5, 0.25, 0.003) == pytest.approx(0.002)  # not ragged: clearance_sigmas
    assert clearance_for(om, 0.015, 0.5, None, 0.01) == pytest.approx(0.002)  # None: clearance_sigmas
    worse = OrthoMap(rgb, h, known, ws, sigma_m=0.021)
    assert clearance_for(worse, 0.015, 0.5, 0.25, 0.01) == pytest.approx(0.0105)  # the 2.1 cm rig: 0.5 sigma


def test_the_clearance_has_a_floor_on_every_sensor_map():
    """policy.clearance_floor: a map from sensors stating 0 (the true extrinsics) or very little still grows the
    footprint by the floor; the exact render (every cell known) does not; 0 turns it off (recordings from before)."""
    from vbm.common.config import PolicySettings
    from vbm.common.workspace import DEFAULT_WORKSPACE as ws
    from vbm.policy.plan import clearance_for

    rgb, h = np.zeros((*ws.shape, 3), np.uint8), np.zeros(ws.shape, np.float32)
    known = np.ones(ws.shape, bool)
    known[0, 0] = False
    floor = PolicySettings().clearance_floor
    assert floor == 0.0005
    assert clearance_for(OrthoMap(rgb, h, known, ws, sigma_m=0.0), 0.015, 0.5, 0.25, 0.01) == floor
    assert clearance_for(OrthoMap(rgb, h, known, ws, sigma_m=0.001), 0.015, 0.5, 0.25, 0.01) == floor  # 0.25 mm
    assert clearance_for(OrthoMap(rgb, h, known, ws, sigma_m=0.004), 0.015, 0.5, 0.25, 0.01) == pytest.approx(0.001)
    assert clearance_for(OrthoMap(rgb, h, known, ws, sigma_m=0.0), 0.015, 0.5, 0.25, 0.01, 0.0) == 0.0
    assert clearance_for(OrthoMap(rgb, h, np.ones(ws.shape, bool), ws, sigma_m=0.0)) == 0.0
