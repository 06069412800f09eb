"""The camera path end to end on a small rig, and its bad-input handling."""

import logging

import numpy as np
import pytest

from vbm.common.camera import Intrinsics
from vbm.common.config import FusionParams
from vbm.mapping.average import AveragedView
from vbm.mapping.evaluate import compare_maps
from vbm.mapping.pipeline import MappingError, build_map, usable_views
from vbm.sim.rig.mapper import robot_mask, simulate_views
from vbm.sim.rig.render import RigConfig

SMALL = RigConfig(width=320, height=240)


@pytest.fixture(scope="module")
def small_sim(world):
    return simulate_views(3, n_frames=8, rig_cfg=SMALL, world=world)


def test_map_from_true_extrinsics_matches_truth(small_sim):
    sim = small_sim
    mr = build_map(sim.views, sim.rig.true_poses, fusion=FusionParams(depth_stride=1))
    om = mr.ortho
    assert om.rgb.shape == (160, 160, 3) and om.height.dtype == np.float32
    assert om.known.mean() > 0.9 and not np.isnan(om.height).any()
    assert (om.height[~om.known] == 0).all() and (om.rgb[~om.known] == 0).all()
    static = compare_maps(om, sim.truth, region=~robot_mask(om.workspace, sim.scene.robot, 0.9))
    # quarter-resolution images and 8 frames: looser than the 640 x 480 / 50-frame goals in BENCHMARKS.md
    assert static["height_rmse_m"] < 0.03, static
    assert static["occupancy_iou"] > 0.85, static
    assert static["colour_error"] < 15
    # the cube (7.5 cm on the table) is in the map at about the right height
    sc = sim.scene
    v, u = om.workspace.world_to_pix(np.array(sc.cube[:2]))
    assert abs(om.height[v, u] - (sc.table.h + sc.cube_size)) < 0.03
    assert set(mr.time_s) >= {"fuse", "project", "detail", "map_total"}
    # the detail crop from the views' own points: 5 mm cells around the cube, which is found there closer than on
    # the 3 cm cells (here 4.7 against 14.6 mm; quarter-resolution views: full ones give 1-4 mm, BENCHMARKS.md)
    from vbm.policy.nbs_map import find_cube

    assert om.detail is not None and om.detail.workspace.pixel == 0.005
    err = {d: float(np.hypot(*(find_cube(om, use_detail=d)[0] - sc.cube[:2]))) for d in (True, False)}
    assert err[True] < 0.006 and err[True] < err[False], err


def _empty_view(cid, intr, n_frames):
    z = np.zeros(intr.shape, np.float32)
    return AveragedView(cid, intr, z, np.zeros((*intr.shape, 3), np.uint8), z.astype(np.int32), z, n_frames)


def test_cameras_without_frames_or_depth_are_left_out(small_sim, caplog):
    sim = small_sim
    intr = sim.views[0].intrinsics
    views = [*sim.views[:3], _empty_view("camX", intr, 0), _empty_view("camY", intr, 8)]
    with caplog.at_level(logging.WARNING):
        keep, msgs = usable_views(views)
    assert [v.camera_id for v in keep] == [v.camera_id for v in sim.views[:3]]
    assert any("camX" in m and "no frames" in m for m in msgs)
    assert any("camY" in m and "no valid depth" in m for m in msgs)
    assert "camX" in caplog.text
    with pytest.raises(MappingError, match="no usable camera.*camX"):
        usable_views([_empty_view("camX", intr, 0)])


def test_missing_or_bad_extrinsics_are_clear_errors(small_sim):
    sim = small_sim
    ext = dict(sim.rig.true_poses)
    ext.pop("cam2")
    with pytest.raises(MappingError, match="cam2"):
        build_map(sim.views, ext)
    ext = dict(sim.rig.true_poses)
    ext["cam1"] = np.full((4, 4), np.nan)
    with pytest.raises(MappingError, match="cam1"):
        build_map(sim.views, ext)


def test_intrinsics_mismatch_in_backprojection():
    from vbm.mapping.fusion import backproject

    with pytest.raises(ValueError, match="intrinsics"):
        backproject(np.ones((4, 5), np.float32), Intrinsics.from_fov(8, 6, 60))


def test_sim_rig_mapper_for_the_live_loop():
    from vbm.sim.rig.mapper import SimRigMapper
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    m = SimRigMapper(n_frames=4, extrinsics="truth", rig_cfg=RigConfig(width=160, height=120))
    try:
        with pytest.raises(RuntimeError, match="load a scene"):
            m.capture()
        m.load(sample_scene(SceneConfig(), 1))
        om, timings, frames = m.capture()
        assert om.height.shape == (160, 160) and om.known.mean() > 0.5
        assert {"render", "capture_average", "calibrate", "fuse", "project"} <= set(timings)
        assert len(frames) == 8 and frames[0]["depth"].shape == (120, 160)
        _, timings2, _ = m.capture()
        assert "calibrate" not in timings2  # the rig is calibrated once
    finally:
        m.close()
    with pytest.raises(ValueError, match="extrinsics"):
        SimRigMapper(extrinsics="guess")


def test_robot_stamp_draws_the_model_at_its_pose(small_sim, world):
    from vbm.sim.rig.mapper import stamp_robot
    from vbm.sim.world.ortho import render_ortho

    sim = small_sim
    world.load(sim.scene)
    truth = render_ortho(world)
    om = build_map(sim.views, sim.rig.true_poses, fusion=FusionParams(depth_stride=1)).ortho
    st, n = stamp_robot(om, world)
    assert n > 100
    rob = robot_mask(om.workspace, sim.scene.robot, 1.25)
    robot_cells = rob & (truth.height > 0.05) & (st.height == truth.height)
    assert robot_cells.sum() >= n * 0.95  # stamped cells carry the model's height
    assert (st.height[~rob] == om.height[~rob]).all()  # nothing else changes


def test_free_space_votes_tolerance_follows_the_views_noise():
    """A view whose averaged depth lies 2 cm beyond a point sees through it when its depth is precise, and sees
    it when its standard error covers the gap (``sem_k``); a view with no depth there does not vote."""
    from vbm.mapping.project import free_space_votes

    intr = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    depth = np.full(intr.shape, 2.02, np.float32)
    std = np.full(intr.shape, 0.05, np.float32)
    count = np.full(intr.shape, 4, np.int32)
    view = AveragedView("c0", intr, depth, np.zeros((*intr.shape, 3), np.uint8), count, std, 4)
    T = np.eye(4)  # camera at the origin looking along +z: the point 2 m ahead
    pts = np.array([[0.0, 0.0, 2.0]])
    through, seen = free_space_votes(pts, [view], {"c0": T}, 0.006, 0.002, sem_k=0.0)
    assert through.tolist() == [1] and seen.tolist() == [0]
    through, seen = free_space_votes(pts, [view], {"c0": T}, 0.006, 0.002, sem_k=2.0)  # 2 x 0.05 / 2 = 5 cm
    assert through.tolist() == [0] and seen.tolist() == [1]
    view.depth[:] = 0.0
    assert [a.tolist() for a in free_space_votes(pts, [view], {"c0": T}, 0.006, 0.002, 2.0)] == [[0], [0]]


def test_box_edges_do_not_grow_past_the_truth(world):
    """Full-resolution views, true extrinsics: the map's raised cells beyond the true boxes (TSDF voxels just past
    an edge that the free-space check must drop) stay few, and none of them far out."""
    from vbm.policy.robot import self_mask
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    seed = 500106
    sim = simulate_views(seed, n_frames=10, world=world)
    om = build_map(sim.views, sim.rig.true_poses).ortho
    ws, sc = om.workspace, sample_scene(SceneConfig(), seed)
    own = self_mask(sc.robot, ws)
    extra = (om.height > 0.1) & ~own & ~((sim.truth.height > 0.1) & ~own)
    xy = ws.pix_to_world(np.argwhere(extra))
    out = np.full(len(xy), np.inf)
    for b in (sc.table, *sc.obstacles):
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        a, q = (xy[:, 0] - b.cx) * c + (xy[:, 1] - b.cy) * s, -(xy[:, 0] - b.cx) * s + (xy[:, 1] - b.cy) * c
        out = np.minimum(out, np.hypot(np.maximum(np.abs(a) - b.lx / 2, 0), np.maximum(np.abs(q) - b.ly / 2, 0)))
    # the 3 cm / 1 % tolerance used before left 87 such cells here (10 frames), this one 70
    assert len(out) < 78 and np.percentile(out, 90) < 0.02, (len(out), np.percentile(out, 90))


def test_a_fine_layer_from_the_views_matches_the_boxes(small_sim):
    # mapping.fine_pixel: the views' points on 1 cm cells. Inside the simulator's boxes almost every seen cell is
    # occupied: a few hold only a mixed pixel's point (averaged between a top and the floor, below 0.1 m)
    from vbm.mapping.fine import FREE, OCCUPIED, fine_from_rects, fine_workspace

    sim = small_sim
    mr = build_map(sim.views, sim.rig.true_poses, fine=0.01)
    fine, ws = mr.ortho.fine, fine_workspace(sim.truth.workspace, 0.01)
    assert fine.workspace == ws and "fine" in mr.time_s
    sc = sim.scene
    inside = fine_from_rects(ws, sc.box_rects, [b.h for b in sc.boxes]).state == OCCUPIED
    seen = inside & (fine.state != 128)
    assert ((fine.state == OCCUPIED) & inside).sum() > 0.99 * seen.sum() and seen.sum() > 0.7 * inside.sum()
    assert ((fine.state == FREE) & inside).sum() < 0.002 * inside.sum()
    assert build_map(sim.views, sim.rig.true_poses).ortho.fine is None  # off by default (mapping.fine_pixel)


def test_a_camera_stating_an_outlying_error_is_left_out_of_the_map(small_sim, caplog):
    """``mapping.outlier_sigma_ratio``: a camera stating more than that many times the rig's median 1-sigma is left
    out (room 1070000: 4.5 cm against 0.9-1.2 cm, the camera 2.5 cm and 2.1 deg off); the map states the rest's."""
    from vbm.common.config import MappingConfig
    from vbm.mapping.pipeline import outlying_cameras

    assert MappingConfig().outlier_sigma_ratio == 3.0
    rig = {"cam0": 0.0106, "cam1": 0.0446, "cam2": 0.0118, "cam3": 0.0108}
    assert list(outlying_cameras(rig, 3.0)) == ["cam1"] and "4.5 cm" in outlying_cameras(rig, 3.0)["cam1"]
    assert outlying_cameras(rig, 5.0) == {} and outlying_cameras(rig, None) == {}
    assert outlying_cameras({"a": 0.01, "b": 0.05}, 3.0) == {}  # fewer than 3 stated: no median to trust
    assert outlying_cameras({c: 0.02 for c in rig}, 3.0) == {}  # a rig stating alike everywhere keeps them all
    sim = small_sim
    ids = [v.camera_id for v in sim.views]
    sigma = {c: 0.01 for c in ids} | {ids[1]: 0.05}
    with caplog.at_level(logging.WARNING):
        mr = build_map(sim.views, sim.rig.true_poses, sigma=sigma, outlier_ratio=3.0)
    assert mr.info["cameras_used"] == [c for c in ids if c != ids[1]] and mr.ortho.sigma_m == 0.01
    assert any(ids[1] in m and "left out of the map" in m for m in mr.warnings) and ids[1] in caplog.text
    assert build_map(sim.views, sim.rig.true_poses, sigma=sigma).ortho.sigma_m == 0.05  # None: every camera
