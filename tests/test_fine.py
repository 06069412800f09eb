"""The fine layer (``vbm.mapping.fine``) and the footprint check on it (``vbm.policy.fine_check``): states from boxes
and from points, the summed-area counts, the check against a brute-force test, a pose hugging a table edge square
to the grid, and the layer through saved maps."""

import math

import numpy as np
import pytest

from vbm.common.geometry import points_in_rect, rects_overlap
from vbm.common.robot_description import active_robot
from vbm.common.workspace import Workspace
from vbm.mapping.fine import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    FineLayer,
    FineLayerError,
    count,
    count_diagonal,
    diagonal_tables,
    fine_from_points,
    fine_from_rects,
    fine_workspace,
    occupied_cells,
    sat,
)
from vbm.mapping.orthomap import OrthoMap, OrthoMapError
from vbm.mapping.saved import SavedMapError, load_ortho, save_ortho
from vbm.policy.fine_check import FINE_GROWTH, fine_clear, recheck, veto
from vbm.policy.robot import _part_rects, clear_poses_fitted, footprint_collides, footprint_inside, map_occupancy

WS = Workspace(x_min=-1.2, x_max=1.2, y_min=-1.2, y_max=1.2)  # 80 x 80 cells of 3 cm
FWS = fine_workspace(WS)  # the default fine cell (2.5 mm): 960 x 960


def _flat(state: np.ndarray, ws: Workspace = WS) -> OrthoMap:
    """An empty room's map on ``ws`` with this fine layer."""
    return OrthoMap(
        np.zeros((*ws.shape, 3), np.uint8), np.zeros(ws.shape, np.float32), workspace=ws, fine=FineLayer(state, FWS)
    )


def test_states_from_boxes_and_from_points():
    layer = fine_from_rects(FWS, np.array([[0.0, 0.0, 0.0, 0.1, 0.05], [0.5, 0.5, 0.3, 0.1, 0.1]]), [0.7, 0.05])
    centres = FWS.cell_centres()
    assert (layer.state[points_in_rect(centres, np.array([0.0, 0.0, 0.0, 0.1, 0.05]))] == OCCUPIED).all()
    n = round(0.2 / FWS.pixel) * round(0.1 / FWS.pixel)  # 20 x 10 cm of cells; the 5 cm high box stays free
    assert (layer.state == OCCUPIED).sum() == n
    assert not (layer.state == UNKNOWN).any()
    pts = np.array([[0.0025, 0.0025, 0.5], [0.0025, 0.0025, 0.0], [0.5025, 0.5025, 0.02], [np.nan, 0, 1], [9, 9, 1]])
    got = fine_from_points(pts, FWS)
    (v, u), (v2, u2) = FWS.world_to_pix(pts[:2, :2])[0], FWS.world_to_pix(pts[2, :2])
    assert got.state[v, u] == OCCUPIED and got.state[v2, u2] == FREE
    assert (got.state == UNKNOWN).sum() == FWS.height * FWS.width - 2


def test_bad_layers_are_refused():
    with pytest.raises(FineLayerError, match="uint8"):
        FineLayer(np.zeros(FWS.shape, np.int32), FWS)
    with pytest.raises(FineLayerError, match="not 0, 255 or 128"):
        FineLayer(np.full(FWS.shape, 7, np.uint8), FWS)
    with pytest.raises(FineLayerError, match="divide"):
        fine_workspace(WS, 0.007)
    other = fine_workspace(Workspace(x_min=-1.5, x_max=1.5, y_min=-1.2, y_max=1.2))
    with pytest.raises(OrthoMapError, match="cover the map's workspace"):
        OrthoMap(
            np.zeros((*WS.shape, 3), np.uint8),
            np.zeros(WS.shape),
            workspace=WS,
            fine=FineLayer(np.zeros(other.shape, np.uint8), other),
        )


def test_summed_area_counts_match_brute_force():
    rng = np.random.default_rng(3)
    b = rng.random((37, 23)) < 0.3
    s, d = sat(b), diagonal_tables(b)
    v, u = np.nonzero(b)
    p, q = u - v + b.shape[0] - 1, u + v
    for _ in range(200):
        lo, hi = np.sort(rng.uniform(-3, 45, 2)), np.sort(rng.uniform(-3, 30, 2))
        want = ((v >= lo[0] - 1e-9) & (v <= lo[1] + 1e-9) & (u >= hi[0] - 1e-9) & (u <= hi[1] + 1e-9)).sum()
        assert int(count(s, *[np.array([x]) for x in (lo[0], lo[1], hi[0], hi[1])])[0]) == want
        a, c = np.sort(rng.uniform(-3, 62, 2)), np.sort(rng.uniform(-3, 62, 2))
        want = ((p >= a[0]) & (p <= a[1]) & (q >= c[0]) & (q <= c[1])).sum()
        got = count_diagonal(d, b.shape[0], *[np.array([x]) for x in (a[0], a[1], c[0], c[1])])
        assert int(got[0]) == want


def test_the_check_matches_a_brute_force_test_at_every_yaw():
    rng = np.random.default_rng(0)
    rects = np.c_[rng.uniform(-1, 1, (4, 2)), rng.uniform(0, math.pi, 4), rng.uniform(0.05, 0.2, (4, 2))]
    state = fine_from_rects(FWS, rects, np.full(4, 0.5)).state.copy()
    state.flat[rng.choice(state.size, 10, replace=False)] = UNKNOWN
    layer = FineLayer(state, FWS)
    yaws = np.r_[rng.integers(0, 8, 240) * math.pi / 4, rng.uniform(0, 2 * math.pi, 40)]
    poses = np.c_[rng.uniform(-1.2, 1.2, (len(yaws), 2)), yaws]
    blocked = FWS.cell_centres()[layer.blocked]
    for clearance in (0.0, 0.012):
        got = fine_clear(poses, WS, layer, clearance)
        want = footprint_inside(poses, WS)
        for i in np.flatnonzero(want):
            parts = _part_rects(poses[i], active_robot().base.footprint, FINE_GROWTH * FWS.pixel + clearance)
            want[i] = not any(points_in_rect(blocked, r).any() for r in parts)
        assert got.any() and (~got).any() and np.array_equal(got, want)


def test_the_fine_layer_keeps_poses_hugging_an_edge_square_to_the_grid_and_never_one_touching_it():
    # a table square to the grid, its edge moved across a cell in 0.5 mm steps: the 3 cm check keeps 3/4 of a cell
    # beyond the last covered centre, the fine layer 1.5 of its cells beyond its own
    robot, kept_more = (1.0, -1.0, 0.0), 0
    where = np.zeros((WS.n_rot, *WS.shape), bool)
    where[0:3:2, 30:50, 38:42] = True  # yaw 0 and 90 deg
    poses = WS.index_to_pose(np.argwhere(where))
    for shift in np.arange(0.0, 0.03, 0.0005):
        table = np.array([0.0, 0.6 + shift, 0.0, 0.6, 0.2])
        height = np.where(points_in_rect(WS.cell_centres(), table), 0.7, 0.0).astype(np.float32)
        om = OrthoMap(
            np.zeros((*WS.shape, 3), np.uint8), height, workspace=WS, fine=fine_from_rects(FWS, table[None], [0.7])
        )
        occ = map_occupancy(om, robot)
        coarse = clear_poses_fitted(occ, WS, where)[where]
        fine = recheck(clear_poses_fitted(occ, WS, where), where, WS, om.fine)[where]
        touches = footprint_collides(poses, table[None])
        assert not (fine & touches).any() and (fine >= coarse).all()
        kept_more += int((fine & ~coarse).sum())
        assert (~fine & touches).any()
    assert kept_more > 0


def test_unknown_fine_cells_block():
    state = np.zeros(FWS.shape, np.uint8)
    pose = np.array([[0.0, 0.0, 0.0]])
    assert fine_clear(pose, WS, FineLayer(state, FWS))[0]
    v, u = FWS.world_to_pix(np.array([0.1, 0.0]))
    state[v, u] = UNKNOWN
    assert not fine_clear(pose, WS, FineLayer(state, FWS))[0]


def test_a_saved_map_keeps_its_fine_layer_and_a_half_one_is_refused(tmp_path):
    state = fine_from_rects(FWS, np.array([[0.3, 0.2, 0.4, 0.2, 0.1]]), [0.6]).state
    om = _flat(state)
    got = load_ortho(save_ortho(tmp_path / "m.npz", om))
    assert got.fine.workspace == FWS and np.array_equal(got.fine.state, state)
    arrays = dict(np.load(tmp_path / "m.npz"))
    del arrays["fine_workspace"]
    np.savez(tmp_path / "half.npz", **arrays)
    with pytest.raises(SavedMapError, match="missing fine_workspace"):
        load_ortho(tmp_path / "half.npz")


def test_the_check_never_keeps_a_pose_into_a_box_at_any_box_or_footprint_yaw():
    # the true edge lies before the next free centre, up to a cell's diagonal from a covered one at a corner:
    # one cell plus half its diagonal of growth keeps every pose off every box, turned any way
    rng = np.random.default_rng(11)
    rects = np.c_[rng.uniform(-0.6, 0.6, (40, 2)), rng.uniform(0, math.pi, 40), rng.uniform(0.1, 0.4, (40, 2))]
    rects[:10, 2] = 0.0  # square to the grid
    rects[10:20, 2] = math.pi / 4
    k = rng.integers(0, 8, 4000)
    poses = np.c_[np.round(rng.uniform(-1.0, 1.0, (4000, 2)) / 0.03) * 0.03 + 0.015, 2 * math.pi * k / 8]
    kept_into = 0
    for i in range(0, 40, 4):
        layer = fine_from_rects(FWS, rects[i : i + 4], np.full(4, 0.5))
        kept_into += int((fine_clear(poses, WS, layer) & footprint_collides(poses, rects[i : i + 4])).sum())
    assert kept_into == 0


def test_a_pose_into_a_turned_box_corner_is_refused():
    # found on review: with one cell of growth this pose, 0.88 mm into a box turned 135 deg, was kept
    box = np.array([[-0.363824, 0.631076, 3 * math.pi / 4, 0.204875, 0.220739]])
    pose = np.array([[0.015, -0.015, math.pi]])
    assert footprint_collides(pose, box)[0]
    assert not fine_clear(pose, WS, fine_from_rects(FWS, box, [0.7]))[0]


def test_the_veto_turns_down_poses_into_boxes_and_no_clear_one():
    # a layer of true boxes: a pose the veto turns down has a box under it; one deeper than 7.5 mm in is turned down
    rng = np.random.default_rng(12)
    rects = np.c_[rng.uniform(-0.6, 0.6, (24, 2)), rng.uniform(0, math.pi, 24), rng.uniform(0.1, 0.3, (24, 2))]
    rects[:6, 2] = 0.0
    robot = np.array([5.0, 5.0, 0.0])  # far off the grid: no pose near its own box
    ok = np.zeros((WS.n_rot, *WS.shape), bool)
    ok[:, 10:70:3, 10:70:3] = True
    kvu = np.argwhere(ok)
    poses = WS.index_to_pose(kvu)
    inside = footprint_inside(poses, WS)  # what the footprint check keeps stays inside the workspace
    ok[tuple(kvu[~inside].T)] = False
    kvu, poses = kvu[inside], poses[inside]
    turned, deep = 0, 0
    for i in range(0, 24, 4):
        box = rects[i : i + 4]
        got = veto(ok, WS, fine_from_rects(FWS, box, np.full(4, 0.5)), robot, sensors=False)[tuple(kvu.T)]
        into = footprint_collides(poses, box)
        assert not (~got & ~into).any()  # nothing clear is turned down
        far_in = footprint_collides(poses, box, clearance=-0.0075)
        assert not (got & far_in).any()
        turned, deep = turned + int((~got).sum()), deep + int(far_in.sum())
    assert turned >= deep > 0


def test_the_veto_leaves_poses_over_the_robot_to_the_map_on_a_sensor_layer():
    robot = np.array([0.0, 0.0, 0.0])
    rb = active_robot().base.self_box
    state = fine_from_rects(FWS, np.array([[rb[0], rb[1], 0.0, rb[2], rb[3]]]), [0.5]).state  # the robot, seen
    ok = np.zeros((WS.n_rot, *WS.shape), bool)
    v, u = WS.world_to_pix(np.array([0.1, 0.0]))
    ok[0, v, u] = True  # a pose over the robot's own box
    layer = FineLayer(state, FWS)
    assert veto(ok, WS, layer, robot, sensors=True)[0, v, u]
    assert not veto(ok, WS, layer, robot, sensors=False)[0, v, u]
    assert not veto(np.zeros_like(ok), WS, layer, robot).any()


def test_the_veto_ignores_unknown_fine_cells_and_keeps_turning_down_occupied_ones():
    # a layer from points leaves most fine cells unseen: the veto must not turn a pose down for them (it did, every
    # pose of some camera-map rooms), but still for a seen surface; the rescue (fine_clear) keeps blocking them
    robot = np.array([5.0, 5.0, 0.0])
    ok = np.zeros((WS.n_rot, *WS.shape), bool)
    v, u = WS.world_to_pix(np.array([0.0, 0.0]))
    ok[0, v, u] = True
    state = np.where(np.random.default_rng(3).random(FWS.shape) < 0.7, UNKNOWN, FREE).astype(np.uint8)
    layer = FineLayer(state, FWS).with_tables()
    assert veto(ok, WS, layer, robot, sensors=True)[0, v, u]
    assert not fine_clear(WS.index_to_pose(np.array([[0, v, u]])), WS, layer)[0]
    fv, fu = FWS.world_to_pix(np.array([0.05, 0.0]))
    state[fv, fu] = OCCUPIED  # a surface seen under the footprint
    assert not veto(ok, WS, FineLayer(state, FWS), robot, sensors=True)[0, v, u]
    exact = fine_from_rects(FWS, np.zeros((0, 5)), np.zeros(0))
    assert exact.occupied_tables is exact.tables  # no unknown cell: one set of tables


def test_occupied_cells_are_the_cells_a_box_reaches_into():
    """``occupied_cells``: a map cell holding an occupied fine cell, counted on the tables, is one a brute-force
    count finds; every such cell's square overlaps a box (the simulator's true occupancy), and every cell a box
    overlaps by more than a fine cell is among them. Unknown fine cells do not count."""
    rng = np.random.default_rng(11)
    rects = np.column_stack(
        [rng.uniform(-1, 1, (6, 2)), rng.uniform(-math.pi, math.pi, 6), rng.uniform(0.02, 0.2, (6, 2))]
    )
    layer = fine_from_rects(FWS, rects, np.full(6, 0.5))
    got = occupied_cells(layer, WS)
    r = round(WS.pixel / FWS.pixel)
    brute = (layer.state == OCCUPIED).reshape(WS.height, r, WS.width, r).any(axis=(1, 3))
    assert got.shape == WS.shape and np.array_equal(got, brute)
    cells = np.concatenate([WS.cell_centres(), np.zeros((*WS.shape, 1)), np.full((*WS.shape, 2), WS.pixel / 2)], -1)
    overlap = np.zeros(WS.shape, bool)
    deep = np.zeros(WS.shape, bool)
    for rect in rects:
        overlap |= rects_overlap(cells, rect)
        deep |= rects_overlap(cells, rect, clearance=-FWS.pixel)  # the box's overlap is over a fine cell deep
    assert not (got & ~overlap).any() and not (deep & ~got).any()
    assert got.sum() > (rects_overlap(cells, rects[0]) & ~got).sum()  # more than slivers
    unknown = layer.state.copy()
    unknown[layer.state == OCCUPIED] = UNKNOWN
    assert not occupied_cells(FineLayer(unknown, FWS), WS).any()


def test_the_costmap_counts_cells_a_box_reaches_into_on_a_map_with_a_fine_layer():
    """A gap between two boxes that the 3 cm cells show open at their centres, but narrower than the robot fits
    through once the cells the boxes reach into are counted: the costmap drives through it without the fine
    layer's cells (``policy.costmap_fine`` off, or a map without the layer) and around it with them."""
    from vbm.policy.hybrid import cost_map_from_ortho

    # the costmap keeps a centre free at >= radius - pixel from every occupied centre; the centres in the gap lie
    # at x = +-1.5 cm, +-4.5 cm, ..., the first occupied one beyond it at x_c, the first far enough from +-1.5 cm.
    # Each box's edge lies 3/4 of a cell before x_c: in the cell before it, whose centre is too close
    p, radius = WS.pixel, active_robot().base.inscribed_radius
    x_c = p / 2 + p * math.ceil((radius - p) / p)
    edge = x_c - 0.75 * p
    wall = [[-edge - 0.3, 0.3, 0.0, 0.3, 0.03], [edge + 0.3, 0.3, 0.0, 0.3, 0.03]]  # a wall across x, a gap at 0
    rects = np.array(wall)
    layer = fine_from_rects(FWS, rects, np.full(2, 0.5))
    height = np.zeros(WS.shape, np.float32)
    inside = np.zeros(WS.shape, bool)
    for rect in rects:
        inside |= points_in_rect(WS.cell_centres(), rect)
    height[inside] = 0.5
    om = OrthoMap(np.zeros((*WS.shape, 3), np.uint8), height, workspace=WS, fine=layer)
    robot = (0.0, -0.9, math.pi / 2)
    v, u = (int(i) for i in WS.world_to_pix(np.array([0.0, 0.9])))
    coarse = cost_map_from_ortho(om, robot, fine=False)
    fine = cost_map_from_ortho(om, robot)
    bare = OrthoMap(om.rgb, om.height, workspace=WS)
    assert np.array_equal(cost_map_from_ortho(bare, robot), coarse)
    assert coarse[v, u] == pytest.approx(1.8, abs=0.01)  # straight through the gap
    assert fine[v, u] > coarse[v, u] + 0.3  # around the wall
    assert (fine >= coarse - 1e-9).all()  # more obstacles: no path gets shorter
