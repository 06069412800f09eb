"""The detail crop around the object (mapping.detail) and the planner finding the object on it."""

import numpy as np
import pytest

from vbm.common.geometry import points_in_rect
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.detail import DETAIL_PIXEL, detail_from_points, detail_window, object_cells
from vbm.mapping.orthomap import OrthoMap, OrthoMapError
from vbm.policy.nbs_map import REACH_ROBUST_DETAIL_M, REACH_ROBUST_M, find_cube, reach_check

GREEN = (40, 200, 40)
TABLE = (150, 110, 70)


def _room(ws: Workspace, cube=(0.413, -0.271, 0.37)):
    """A table (0.6 m) and a 7.5 cm green cube at ``cube`` (x, y, yaw), sampled at ``ws``'s cell centres."""
    xy = ws.cell_centres().reshape(-1, 2)
    rgb = np.full((len(xy), 3), 90, np.uint8)
    h = np.zeros(len(xy), np.float32)
    table = points_in_rect(xy, np.array([0.3, -0.2, 0.3, 0.6, 0.4]))  # (x, y, yaw, half sizes)
    rgb[table], h[table] = TABLE, 0.6
    c = points_in_rect(xy, np.array([*cube, 0.0375, 0.0375]))
    rgb[c], h[c] = GREEN, 0.675
    return OrthoMap(rgb.reshape(*ws.shape, 3), h.reshape(ws.shape), workspace=ws)


def _with_detail(cube=(0.413, -0.271, 0.37)):
    om = _room(DEFAULT_WORKSPACE, cube)
    win = detail_window(om)
    return OrthoMap(om.rgb, om.height, om.known, om.workspace, detail=_room(win, cube))


def test_window_is_a_5mm_square_around_the_object_inside_the_workspace():
    om = _room(DEFAULT_WORKSPACE)
    win = detail_window(om)
    assert win.pixel == DETAIL_PIXEL and win.shape == (48, 48) and win.n_rot == om.workspace.n_rot
    centre = np.array([(win.x_min + win.x_max) / 2, (win.y_min + win.y_max) / 2])
    assert np.hypot(*(centre - [0.413, -0.271])) < 0.02
    # an object at the workspace's corner: the window is moved inside
    edge = _room(DEFAULT_WORKSPACE, cube=(2.37, 2.37, 0.0))
    w2 = detail_window(edge)
    assert w2.x_max <= 2.4 + 1e-9 and w2.y_max <= 2.4 + 1e-9 and w2.shape == (48, 48)
    # no object: no window; bad sizes refused
    blank = OrthoMap(np.zeros((160, 160, 3), np.uint8), np.zeros((160, 160), np.float32))
    assert detail_window(blank) is None
    with pytest.raises(ValueError, match="pixel"):
        detail_window(om, pixel=0.0)


def test_points_are_rasterised_to_the_highest_per_cell():
    ws = Workspace(x_min=0, x_max=0.02, y_min=0, y_max=0.01, pixel=0.005)
    pts = np.array([[0.001, 0.009, 0.5], [0.002, 0.008, 0.9], [0.012, 0.001, 0.2], [0.5, 0.5, 1.0], [0.001, 0.001, -1]])
    col = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4], [5, 5, 5]], np.uint8)
    d = detail_from_points(pts, col, ws)
    assert d.height[0, 0] == pytest.approx(0.9) and tuple(d.rgb[0, 0]) == (2, 2, 2)
    assert d.height[1, 2] == pytest.approx(0.2) and d.height[1, 0] == 0.0 and d.known[1, 0]  # below floor -> 0
    assert d.known.sum() == 3 and (d.rgb[~d.known] == 0).all()  # the point outside the crop is dropped
    with pytest.raises(ValueError, match="colours"):
        detail_from_points(pts, col[:2], ws)


def test_the_map_refuses_a_detail_outside_coarser_or_nested():
    om = _room(DEFAULT_WORKSPACE)
    win = detail_window(om)
    d = _room(win)
    with pytest.raises(OrthoMapError, match="inside"):
        OrthoMap(om.rgb, om.height, detail=_room(win.model_copy(update={"x_min": 2.3, "x_max": 2.54})))
    with pytest.raises(OrthoMapError, match="finer"):
        coarse = Workspace(x_min=0, x_max=0.6, y_min=0, y_max=0.6, pixel=0.06)
        OrthoMap(om.rgb, om.height, detail=_room(coarse))
    with pytest.raises(OrthoMapError, match="detail of its own"):
        OrthoMap(om.rgb, om.height, detail=OrthoMap(d.rgb, d.height, workspace=win, detail=d))
    # layers swapped near the robot keep the crop
    assert om.with_layers(om.rgb, om.height, om.known).detail is None
    full = OrthoMap(om.rgb, om.height, detail=d)
    assert full.with_layers(om.rgb, om.height, om.known).detail is d


def test_the_cube_is_found_on_the_detail_to_a_millimetre():
    rng = np.random.default_rng(3)
    err_fine, err_coarse = [], []
    for _ in range(12):
        cube = (rng.uniform(-0.3, 0.8), rng.uniform(-0.4, 0.1), rng.uniform(0, np.pi / 2))
        om = _with_detail(cube)
        err_fine.append(np.hypot(*(find_cube(om)[0] - cube[:2])))
        err_coarse.append(np.hypot(*(find_cube(om, use_detail=False)[0] - cube[:2])))
        assert object_cells(om.detail).sum() > 150
    assert max(err_fine) < 0.0025 and np.median(err_fine) < 0.0005 and np.median(err_coarse) > 4 * np.median(err_fine)
    # a green object the crop cuts (here: a green table) is found on the map's own cells
    big = _with_detail()
    big.detail.rgb[big.detail.height > 0.5] = GREEN
    assert np.allclose(find_cube(big)[0], find_cube(big, use_detail=False)[0])
    # a detail that shows no object: the map's own cells
    om = _with_detail()
    om.detail = OrthoMap(np.zeros_like(om.detail.rgb), om.detail.height, workspace=om.detail.workspace)
    assert np.allclose(find_cube(om)[0], find_cube(om, use_detail=False)[0])


def test_the_cubes_top_follows_its_heights_spread_and_the_side_faces_seen_do_not_pull_it():
    """A camera map's crop: the top's heights spread by 2 mm, and the cells by two of its sides hold its green
    faces 0.5-1.5 cm under the top (where the cameras see them): within 2 cm of the highest they pull the
    centroid out by 3-4 mm; within two sigmas of the top's heights they do not. An exact top: the same cells."""
    rng = np.random.default_rng(8)
    cube = (0.413, -0.271, 0.0)
    om = _with_detail(cube)
    d = om.detail
    exact = [find_cube(om, top_sigmas=k) for k in (0.0, 2.0)]
    assert np.array_equal(exact[0][0], exact[1][0]) and exact[0][1:] == exact[1][1:]
    xy = d.workspace.cell_centres()
    dx, dy = xy[..., 0] - cube[0], xy[..., 1] - cube[1]
    top = d.height > 0.67
    d.height[top] += rng.normal(0, 0.002, top.sum()).astype(np.float32)
    faces = ~top & (((dx > 0.0375) & (dx < 0.0475)) | ((dy > 0.0375) & (dy < 0.0475))) & (np.abs(dx) < 0.0475)
    faces &= np.abs(dy) < 0.0475
    d.rgb[faces], d.height[faces] = GREEN, (0.675 - rng.uniform(0.005, 0.015, faces.sum())).astype(np.float32)
    pulled = find_cube(om)[0] - cube[:2]
    kept = find_cube(om, top_sigmas=2.0)[0] - cube[:2]
    assert (pulled > 0.0015).all() and np.hypot(*kept) < 0.001
    assert find_cube(om, top_sigmas=2.0)[1] == pytest.approx(0.675, abs=0.001)


def test_reach_is_made_robust_by_where_the_cube_was_found():
    om = _with_detail()
    ws = om.workspace
    prob = np.ones((ws.n_rot, *ws.shape), np.float32)
    fine = reach_check(om, prob, 0.5)[0]
    assert np.array_equal(fine, reach_check(om, prob, 0.5, robust_m=REACH_ROBUST_DETAIL_M)[0])
    assert fine.sum() > reach_check(om, prob, 0.5, robust_m=REACH_ROBUST_M)[0].sum() > 0
    # a map from sensors (an unknown cell) is off by its calibration: the wider margin, detail or not
    known = om.known.copy()
    known[0, 0] = False
    sensor = OrthoMap(om.rgb, om.height, known, ws, detail=om.detail)
    assert np.array_equal(reach_check(sensor, prob, 0.5)[0], reach_check(om, prob, 0.5, robust_m=REACH_ROBUST_M)[0])


def test_simulated_maps_carry_a_detail_that_locates_the_cube(world):
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    cfg = SceneConfig()
    errs = []
    for seed in (20000, 20001, 20002):
        sc = sample_scene(cfg, seed)
        world.load(sc)
        om = render_ortho(world, cfg.workspace)
        assert om.detail is not None and om.detail.workspace.pixel == DETAIL_PIXEL
        errs.append(np.hypot(*(find_cube(om)[0] - np.array(sc.cube[:2]))))
        assert render_ortho(world, cfg.workspace, detail=False).detail is None
    assert max(errs) < 0.0015
