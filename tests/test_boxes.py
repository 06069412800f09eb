"""The planner's sub-cell view of the map: boxes fitted to occupied cells, the widened stage-1 region, the robust
reach check, and cost-ranked candidates."""

import numpy as np
import pytest

from vbm.common.config import ConfigError, PolicySettings, load_config
from vbm.common.geometry import points_in_rect, rect_corners
from vbm.common.workspace import DEFAULT_WORKSPACE
from vbm.policy.boxes import fit_boxes
from vbm.policy.robot import clear_poses, clear_poses_fitted, footprint_collides, pose_grid

WS = DEFAULT_WORKSPACE


def _raster(rects) -> np.ndarray:
    xy = WS.cell_centres()
    occ = np.zeros(WS.shape, bool)
    for r in rects:
        occ |= points_in_rect(xy, np.asarray(r, float))
    return occ


def _table_and_cube() -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 rgb and (H, W) float32 height of a yawed table with the green cube on it."""
    rgb = np.full((*WS.shape, 3), 200, np.uint8)
    height = np.zeros(WS.shape, np.float32)
    table = _raster([[0.0, 0.0, 0.3, 0.8, 0.4]])
    height[table], rgb[table] = 0.6, (150, 100, 60)
    cube = _raster([[0.1, 0.05, 0.2, 0.0375, 0.0375]])
    height[cube], rgb[cube] = 0.675, (30, 200, 30)
    return rgb, height


def _yaw_err(a: float, b: float) -> float:
    d = (a - b) % (np.pi / 2)
    return min(d, np.pi / 2 - d)


def test_boxes_are_found_to_millimetres_at_any_yaw():
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(12):
        true = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0, np.pi), 0.8, 0.4])
        rects, explained = fit_boxes(_raster([true]), WS)
        assert len(rects) == 1 and explained.sum() == _raster([true]).sum()
        r = rects[0]
        ext = sorted(r[3:]) if _yaw_err(r[2], true[2]) < 0.1 else None
        assert ext is not None
        errs.append([np.hypot(*(r[:2] - true[:2])), _yaw_err(r[2], true[2]), *(np.array(ext) - [0.4, 0.8])])
    e = np.array(errs)
    # at an angle to the grid, to a millimetre; within a degree of it, the cells leave up to a cell open and
    # the edges go out towards the free centres (at most 3/4 of a cell)
    assert np.median(np.abs(e[:, 0])) < 0.001 and np.abs(e[:, 0]).max() < 0.02  # centre, m
    assert np.rad2deg(np.median(e[:, 1])) < 0.1 and np.rad2deg(e[:, 1]).max() < 1.0  # yaw, deg
    assert np.median(np.abs(e[:, 2:])) < 0.001  # half extents, m
    assert e[:, 2:].min() > -0.01 and e[:, 2:].max() < 0.025  # rather too big than too small
    # an axis-aligned box: every edge 3/4 of a cell beyond its last covered centre (the next free one is a cell out)
    r = fit_boxes(_raster([[0.005, 0.005, 0.0, 0.3, 0.2]]), WS)[0][0]
    assert 0.3 - 0.015 < r[3] < 0.3 + 0.023 and 0.2 - 0.015 < r[4] < 0.2 + 0.023


def test_what_no_rectangle_explains_stays_cells():
    # two boxes that touch make an L: no rectangle covers exactly its cells
    occ = _raster([[0.0, 0.0, 0.3, 0.5, 0.2], [0.45, 0.45, 0.3, 0.2, 0.2]])
    rects, explained = fit_boxes(occ, WS)
    assert len(rects) == 0 and not explained.any()
    # a few cells are too few to fit
    tiny = _raster([[1.0, 1.0, 0.0, 0.03, 0.03]])
    assert len(fit_boxes(tiny, WS)[0]) == 0
    with pytest.raises(ValueError, match="occupancy"):
        fit_boxes(occ[:10], WS)


def test_hidden_cells_may_be_covered():
    """The robot hides a corner of the table: without ``hidden`` the notch is no rectangle; with it, it is."""
    true = np.array([0.2, -0.1, 0.4, 0.8, 0.4])
    occ = _raster([true])
    notch = points_in_rect(WS.cell_centres(), np.array([0.9, -0.1, 0.0, 0.25, 0.25]))
    seen = occ & ~notch
    assert len(fit_boxes(seen, WS)[0]) == 0
    rects, _ = fit_boxes(seen, WS, hidden=notch)
    assert len(rects) == 1 and np.hypot(*(rects[0][:2] - true[:2])) < 0.01


def test_fitted_footprint_check_is_exact_where_the_cell_check_guesses():
    """Against the true rectangle, the fitted check decides base poses near a yawed table better than the
    half-cell pad: fewer clear poses lost, and no pose said clear that overlaps the table by more than 3 mm."""
    true = np.array([0.1, 0.2, 0.37, 0.8, 0.4])
    occ = _raster([true])
    poses = pose_grid(WS)
    truth = ~footprint_collides(poses, true[None])
    deep = footprint_collides(poses, true[None], clearance=-0.003)  # overlaps by more than 3 mm
    fitted = clear_poses_fitted(occ, WS)
    cells = clear_poses(occ, WS)
    inside = cells | fitted
    assert not (fitted & deep).any()
    lost_fit, lost_cells = (truth & inside & ~fitted).sum(), (truth & inside & ~cells).sum()
    assert lost_fit < 0.25 * lost_cells, (lost_fit, lost_cells)
    # ``where`` restricts the exact test to the poses asked about
    where = np.zeros_like(fitted)
    where[0, 10:20, 10:20] = True
    assert not (clear_poses_fitted(occ, WS, where=where) & ~where).any()


def test_a_pose_region_gets_the_same_answer_as_the_whole_map():
    """``where`` only skips work (boxes far off, the FFT when every near cell is a fitted box): the answer on
    its poses is the whole map's, with and without cells no rectangle explains near them."""
    rng = np.random.default_rng(7)
    for trial in range(4):
        rects = [[rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0, 3), 0.3, 0.2] for _ in range(3)]
        occ = _raster(rects)
        if trial % 2:  # an L-shaped blob: cells, not a rectangle
            occ[40:60, 100:104] = True
            occ[56:60, 100:120] = True
        full = clear_poses_fitted(occ, WS)
        where = np.zeros_like(full)
        v, u = rng.integers(30, 130, 2)
        where[:, v - 12 : v + 12, u - 12 : u + 12] = True
        assert np.array_equal(clear_poses_fitted(occ, WS, where=where), full & where)


def test_boxes_fitted_ahead_give_the_same_answer():
    """The planner fits the map's boxes on its second thread before stage 1's poses are known, for every pose of
    the reach window (``fit_ahead``): for any ``where`` inside the window the answer is the one fitted for
    ``where`` itself, ragged or not, with far boxes a window of ``where`` would not fit."""
    from vbm.policy.boxes import fit_components
    from vbm.policy.robot import fit_ahead

    rng = np.random.default_rng(11)
    for trial in range(4):
        rects = [[rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(0, 3), 0.3, 0.2] for _ in range(5)]
        occ = _raster(rects)
        if trial % 2:
            occ[40:60, 100:104] = True
            occ[56:60, 100:120] = True
        window = (20, 100, 30, 120)
        ahead = fit_ahead(occ, WS, window, ragged=bool(trial // 2))
        where = np.zeros((WS.n_rot, *WS.shape), bool)
        v, u = rng.integers(30, 90), rng.integers(40, 110)
        where[:, v - 8 : v + 8, u - 8 : u + 8] = rng.random((WS.n_rot, 16, 16)) < 0.5
        rag = bool(trial // 2)
        assert np.array_equal(
            clear_poses_fitted(occ, WS, where=where, ragged=rag, fitted=ahead),
            clear_poses_fitted(occ, WS, where=where, ragged=rag),
        )
        # fitted once on the whole grid, any window's boxes are the ones fitted for it
        whole = fit_components(occ, WS)
        near = (slice(10, 70), slice(50, 90))
        a, b = whole.within(near), fit_boxes(occ, WS, near=near)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_widen_is_a_maximum_filter_per_yaw():
    from scipy.ndimage import maximum_filter

    from vbm.policy.candidates import widen

    p = np.random.default_rng(1).random((WS.n_rot, 30, 40)).astype(np.float32)
    for c in (1, 2, 3):
        assert np.array_equal(widen(p, c), maximum_filter(p, size=(1, 2 * c + 1, 2 * c + 1), mode="constant"))
    assert widen(p, 0) is p
    # a map that is 0 outside a window (the planner's: stage 1 on the arm's reach), at the grid's edges too
    for box in ((slice(3, 9), slice(5, 12)), (slice(0, 4), slice(35, 40)), (slice(29, 30), slice(0, 1))):
        s = np.zeros_like(p)
        s[:, box[0], box[1]] = p[:, box[0], box[1]] - 0.5  # negative values as well
        for c in (1, 2):
            want = maximum_filter(s, size=(1, 2 * c + 1, 2 * c + 1), mode="constant")
            assert np.array_equal(widen(s, c), want) and widen(s, c).dtype == s.dtype
    assert not widen(np.zeros_like(p), 2).any()


def test_candidates_ranked_by_cost_are_each_blocks_cheapest_pose():
    from vbm.policy.candidates import select_candidates

    rng = np.random.default_rng(2)
    prob = (rng.random((WS.n_rot, *WS.shape)) > 0.97).astype(np.float32)
    cost = rng.random(WS.shape) * 5
    c = select_candidates(prob, WS, cost=cost, max_candidates=10)
    assert len(c) == 10
    mask_cost = np.where(prob >= 0.5, cost[None], np.inf).min(axis=0)
    assert mask_cost.min() in cost[c.kvu[:, 1], c.kvu[:, 2]]  # the cheapest pose of the map is a candidate
    for (_k, v, u), (bv, bu) in zip(c.kvu, c.block, strict=True):
        blk = mask_cost[bv * 4 : bv * 4 + 4, bu * 4 : bu * 4 + 4]
        assert np.isclose(cost[v, u], blk.min())
    kept = np.sort(cost[c.kvu[:, 1], c.kvu[:, 2]])
    blocks = [mask_cost[i : i + 4, j : j + 4].min() for i in range(0, WS.shape[0], 4) for j in range(0, WS.shape[1], 4)]
    assert np.allclose(kept, np.sort(blocks)[:10])


def test_reach_check_holds_with_the_object_a_few_millimetres_off():
    """The robust reach check keeps only poses that reach the cube found on the map and the cube moved 3 mm
    each way; they are a subset of the plain check's poses."""
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.nbs_map import reach_check

    ws = WS
    om = OrthoMap(*_table_and_cube())
    ones = np.ones((ws.n_rot, *ws.shape), np.float32)
    plain, note = reach_check(om, ones, 0.5, robust_m=0.0)
    robust, _ = reach_check(om, ones, 0.5)
    assert note is None and plain.sum() > robust.sum() > 0.8 * plain.sum()
    assert not (robust > plain).any()


def test_a_map_from_sensors_gets_a_wider_berth():
    """A map with unknown cells (a camera map, registered to about 1.5 cm) grows the footprint by
    ``SENSOR_CLEARANCE`` in both the fitted-box and the cell check; the simulator's exact map does not."""
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.plan import SENSOR_CLEARANCE, clearance_for, map_checks

    rgb = np.full((*WS.shape, 3), 200, np.uint8)
    height = np.zeros(WS.shape, np.float32)
    table = _raster([[0.0, 0.0, 0.3, 0.8, 0.4]])
    height[table] = 0.6
    exact = OrthoMap(rgb, height)
    known = np.ones(WS.shape, bool)
    known[0, 0] = False  # one cell no camera saw, in a corner
    seen = OrthoMap(rgb, height, known)
    assert clearance_for(exact) == 0.0 and clearance_for(seen) == SENSOR_CLEARANCE
    robot = (-1.8, -1.8, 0.0)
    ones = np.ones((WS.n_rot, *WS.shape), np.float32)
    a, _ = map_checks(exact, robot, ones, reach=False)
    b, _ = map_checks(seen, robot, ones, reach=False)
    c, _ = map_checks(seen, robot, ones, reach=False, clearance=0.0)
    assert (b <= a).all() and b.sum() < a.sum()  # fewer poses near the table
    assert ((c > 0) == (a > 0))[:, 20:-20, 20:-20].all()  # same as the exact map with the clearance off


def test_the_policy_takes_a_clearance_and_refuses_a_bad_one():
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.plan import Policy
    from vbm.policy.planner import PlanningError

    om, robot = OrthoMap(*_table_and_cube()), (-1.5, -1.2, 0.3)
    near = Policy(selector="hybrid").plan(om, robot, keep_map=True)
    far = Policy(selector="hybrid", settings=PolicySettings(clearance=0.05)).plan(om, robot, keep_map=True)
    assert near.chosen is not None and (far.stage1_map <= near.stage1_map).all()
    assert (far.stage1_map >= 0.5).sum() < (near.stage1_map >= 0.5).sum()
    for bad in (-0.01, float("nan"), 2.0):
        with pytest.raises(ConfigError, match="policy.clearance"):
            load_config(None, {"policy.clearance": bad})
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="policy.region_threshold"):
            load_config(None, {"policy.region_threshold": bad})
    with pytest.raises(PlanningError, match="PolicySettings"):
        Policy(selector="hybrid", settings={"clearance": 0.05})


def test_on_a_map_from_sensors_the_costmap_takes_the_fitted_boxes(monkeypatch):
    """``policy.costmap_boxes``: on a ragged map (from sensors) the map-made costmap gets the rectangles the footprint
    check fitted to every box of the map; off, or on the simulator's exact map, it gets none."""
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy import plan as plan_mod

    seen_boxes, real = [], plan_mod.cost_map_request

    def spy(om, robot, fine=True, worker=None, boxes=None):
        seen_boxes.append(boxes)
        return real(om, robot, fine, worker, boxes)

    monkeypatch.setattr(plan_mod, "cost_map_request", spy)
    rgb, height = _table_and_cube()
    known = np.ones(WS.shape, bool)
    known[0, 0] = False  # one cell no camera saw
    sensors = OrthoMap(rgb, height, known, sigma_m=0.004)
    robot = (-1.5, -1.2, 0.3)
    for om, on, given in ((sensors, True, True), (sensors, False, False), (OrthoMap(rgb, height), True, False)):
        seen_boxes.clear()
        pol = plan_mod.Policy(selector="hybrid", settings=PolicySettings(costmap_boxes=on))
        assert pol.plan(om, robot).chosen is not None
        assert len(seen_boxes) == 1 and (seen_boxes[0] is not None) == given
        if given:  # the table's rectangle, fitted to its ragged cells
            (table,) = [b for b in seen_boxes[0] if b[3] > 0.5]
            assert np.hypot(*(table[:2] - [0.0, 0.0])) < 0.03 and abs(table[3] - 0.8) < 0.04


def test_no_pose_outside_the_reach_window_passes_the_reach_check():
    """``reach_window``: the IRM's radius bounds every pose that reaches the object, so stage 1 need not be
    computed beyond it (the planner's head runs on it alone)."""
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.irm import snap_irm
    from vbm.policy.nbs_map import locate_target, reach_check, reach_window

    rgb, height = _table_and_cube()
    om = OrthoMap(rgb, height)
    obj = locate_target(om, None)
    irm = snap_irm(obj.target.z)
    assert 0.5 < irm.radius < 2.0
    ones = np.ones((WS.n_rot, *WS.shape), np.float32)
    kept, note = reach_check(om, ones, 0.5, robust_m=0.0, target=obj)
    assert note is None and kept.any()
    v0, v1, u0, u1 = reach_window(om, obj)
    inside = np.zeros(WS.shape, bool)
    inside[v0:v1, u0:u1] = True
    assert not kept[:, ~inside].any()
    assert inside.sum() < 0.5 * inside.size  # a real saving: the room is larger than the arm's reach
    g0, g1, h0, h1 = reach_window(om, obj, 3)
    assert (g0, g1, h0, h1) == (max(v0 - 3, 0), min(v1 + 3, 160), max(u0 - 3, 0), min(u1 + 3, 160))


def test_the_region_goes_down_to_its_threshold_only_where_the_reach_is_checked():
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.plan import map_checks

    rgb, height = _table_and_cube()
    om, robot = OrthoMap(rgb, height), (-1.5, -1.2, 0.3)
    d = np.hypot(*(WS.cell_centres() - (0.1, 0.05)).transpose(2, 0, 1))  # m from the cube
    prob = np.broadcast_to(np.clip(1 - d / 1.8, 0, 1), (WS.n_rot, *WS.shape)).astype(np.float32)
    low, note = map_checks(om, robot, prob, threshold=0.1)
    high, _ = map_checks(om, robot, prob, threshold=0.5)
    assert note is None and not ((high > 0) & ~(low > 0)).any() and (low > 0).sum() > (high > 0).sum() > 0
    assert low[low > 0].min() >= 0.1
    # no object on the map: no reach check, so stage 1's own region (>= 0.5, not widened) and the reason why
    plain, note = map_checks(OrthoMap(np.full_like(rgb, 200), height), robot, prob, footprint=False)
    assert "reach not checked" in note and np.array_equal(plain > 0, prob >= 0.5)
    off, note = map_checks(om, robot, prob, footprint=False, reach=False)
    assert note is None and np.array_equal(off > 0, prob >= 0.5)


def test_a_sensor_maps_ragged_edge_is_still_a_box_and_an_l_shape_is_not():
    """A camera map raises a cell where a surface passes within a voxel of its centre: the table's edge comes out
    ragged by a cell. ``ragged`` lets its rectangle cover those few free centres just inside (all its own cells
    covered, nothing deeper); the exact fit leaves the whole table to cell checks. An L is no box either way."""
    true = [0.2, -0.1, 0.3, 0.8, 0.4]
    occ = _raster([true])
    rng = np.random.default_rng(0)
    border = np.argwhere(_raster([[*true[:3], true[3] + 0.03, true[4] + 0.03]]) & ~occ)
    for v, u in border[rng.choice(len(border), 40, replace=False)]:  # 40 of the ring's cells raised
        occ[v, u] = True
    rects, explained = fit_boxes(occ, WS)
    assert len(rects) == 0 and not explained.any()
    rects, explained = fit_boxes(occ, WS, ragged=True)
    assert len(rects) == 1 and explained.sum() == occ.sum()
    xy = WS.cell_centres()
    assert points_in_rect(xy[occ], rects[0], 1e-3).all()  # every raised cell is inside: safe
    assert rects[0][3] >= true[3] and rects[0][4] >= true[4] and rects[0][3] < true[3] + 0.06
    ell = _raster([[0.0, 0.0, 0.0, 0.6, 0.15], [0.45, 0.3, 0.0, 0.15, 0.45]])
    assert len(fit_boxes(ell, WS, ragged=True)[0]) == 0


def test_a_sensor_maps_boxes_are_taken_smaller_by_its_bleed():
    """``bleed``: a fused map raises cells up to half a voxel beyond a box's edge, so a ragged fit is taken that
    much smaller on every side (never below half its size); an exact fit (the simulator's render) is not."""
    true = [0.2, -0.1, 0.3, 0.8, 0.4]
    occ = _raster([true])
    (a,), _ = fit_boxes(occ, WS, ragged=True)
    (b,), _ = fit_boxes(occ, WS, ragged=True, bleed=0.0075)
    assert np.allclose(b[:3], a[:3]) and np.allclose(b[3:], a[3:] - 0.0075)
    (c,), _ = fit_boxes(occ, WS, bleed=0.0075)
    assert np.allclose(c, fit_boxes(occ, WS)[0][0])
    (d,), _ = fit_boxes(occ, WS, ragged=True, bleed=0.5)
    assert np.allclose(d[3:], a[3:] / 2)
    # the footprint check sees the smaller box: a pose just clear of it, not of the fitted one, passes
    poses = pose_grid(WS)
    inside = clear_poses_fitted(occ, WS, ragged=True) & ~clear_poses_fitted(occ, WS, ragged=True, bleed=0.0075)
    assert not inside.any()
    gained = clear_poses_fitted(occ, WS, ragged=True, bleed=0.0075) & ~clear_poses_fitted(occ, WS, ragged=True)
    assert gained.any() and not footprint_collides(poses[gained], b[None]).any()


def test_a_ragged_corner_does_not_pull_the_edge_onto_its_row():
    """A box turned a few degrees and fitted square on a sensor map shows its outermost row of cells with a free
    centre at its end (room 1160009: the box's corner reached 2 cm past that row, and a footprint went 17 mm into
    it). On a ragged fit that free centre is the raggedness: the edge goes out to the free centres beyond, 3/4 of a
    cell past the row (it had sat on the row's centres, as the exact fit's still does)."""
    occ = np.zeros(WS.shape, bool)
    occ[60:70, 50:58] = True
    occ[69, 57] = False  # the outermost row's last centre free: the corner of a turned box
    row_y = WS.cell_centres()[69, 50, 1]  # the outermost row's centres (rows grow downwards, y falls)
    (exact,), _ = fit_boxes(occ, WS)
    assert rect_corners(exact)[:, 1].min() == pytest.approx(row_y, abs=1e-6)
    (rect,), explained = fit_boxes(occ, WS, ragged=True)
    assert explained.sum() == occ.sum()
    assert rect_corners(rect)[:, 1].min() == pytest.approx(row_y - 0.75 * WS.pixel, abs=1e-6)


def test_footprint_hits_on_a_window_are_the_whole_grids_there():
    """The footprint check's transforms on the map cropped to a window (grown by the kernel) give the whole grid's
    answer at every pose of the window, at the grid's edges too; every pose outside it comes out hit."""
    from vbm.policy.robot import footprint_hits

    rng = np.random.default_rng(4)
    for trial in range(6):
        occ = rng.random(WS.shape) < 0.02
        v0, u0 = (int(i) for i in rng.integers(0, 140, 2))
        win = (v0, min(v0 + int(rng.integers(1, 70)), WS.shape[0]), u0, min(u0 + int(rng.integers(1, 70)), WS.shape[1]))
        if trial == 0:
            win = (0, 25, 130, 160)  # a corner of the grid
        full, part = footprint_hits(occ, WS), footprint_hits(occ, WS, window=win)
        v0, v1, u0, u1 = win
        assert np.array_equal(part[:, v0:v1, u0:u1], full[:, v0:v1, u0:u1])
        outside = np.ones(part.shape, bool)
        outside[:, v0:v1, u0:u1] = False
        assert part[outside].all()
        assert np.array_equal(
            clear_poses(occ, WS, 0.02, win)[:, v0:v1, u0:u1], clear_poses(occ, WS, 0.02)[:, v0:v1, u0:u1]
        )


def test_own_cells_read_only_the_cells_within_reach():
    """The robot's own cells (the costmap clears them) are those a whole-grid test finds, at the grid's edges and
    off it too."""
    import math

    from vbm.common.geometry import rects_overlap
    from vbm.common.robot_description import active_robot
    from vbm.policy.robot import _part_rects, own_cells

    robot = active_robot()
    parts = (*robot.base.footprint, robot.arm.rest_part)
    m = robot.base.self_margin
    xy = WS.cell_centres().reshape(-1, 2)
    cells = np.concatenate([xy, np.zeros((len(xy), 1)), np.full((len(xy), 2), WS.pixel / 2)], axis=-1)
    rng = np.random.default_rng(9)
    poses = [
        (-2.4, 2.4, 0.3),
        (2.39, -2.39, 1.0),
        (3.0, 0.0, 0.0),
        *zip(rng.uniform(-2.6, 2.6, 8), rng.uniform(-2.6, 2.6, 8), rng.uniform(-math.pi, math.pi, 8), strict=True),
    ]
    for p in poses:
        want = np.zeros(len(cells), bool)
        for rect in _part_rects(np.array(p, float), parts, pad=m):
            want |= rects_overlap(cells, rect)
        assert np.array_equal(own_cells(p, WS), want.reshape(WS.shape)), p
