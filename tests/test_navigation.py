import math

import numpy as np
import pytest

from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.policy.navigation import NavGraph, costmap_from_occupancy
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.navigation import nav_graph, occupancy
from vbm.sim.world.scene import sample_scene


def test_free_grid_lengths_are_octile():
    g = NavGraph.build(np.ones((20, 20), bool), 0.03)
    d = g.dijkstra((0, 0))
    assert d[0, 10] == pytest.approx(0.30)
    assert d[10, 10] == pytest.approx(0.30 * math.sqrt(2))
    assert d[5, 10] == pytest.approx(0.03 * (5 * math.sqrt(2) + 5))


def test_no_corner_cutting_and_walls():
    free = np.ones((10, 10), bool)
    free[:, 5] = False
    g = NavGraph.build(free, 1.0)
    assert np.isinf(g.dijkstra((0, 0))[0, 9])
    free[9, 5] = True  # a one-cell gap in the wall
    g = NavGraph.build(free, 1.0)
    assert np.isfinite(g.dijkstra((0, 0))[0, 9])
    f2 = np.ones((3, 3), bool)
    f2[0, 1] = f2[1, 0] = False  # diagonal squeeze
    assert np.isinf(NavGraph.build(f2, 1.0).dijkstra((0, 0))[1, 1])


def test_graph_holds_exactly_the_module_docs_edges():
    free = np.random.default_rng(3).random((9, 11)) < 0.7
    m = NavGraph.build(free, 0.03).matrix
    H, W = free.shape
    want = {}
    for v, u in np.argwhere(free):
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                a, b = v + dv, u + du
                if (dv or du) and 0 <= a < H and 0 <= b < W and free[a, b]:
                    if dv and du and not (free[a, u] and free[v, b]):
                        continue  # no corner cutting
                    want[(v * W + u, a * W + b)] = 0.03 * (math.sqrt(2.0) if dv and du else 1.0)
    coo = m.tocoo()
    got = dict(zip(zip(coo.row.tolist(), coo.col.tolist(), strict=True), coo.data.tolist(), strict=True))
    assert got == want
    assert m.has_sorted_indices and m.nnz == len(want)


def test_astar_equals_dijkstra():
    sc = sample_scene(SceneConfig(), 7)
    g = nav_graph(sc)
    start = tuple(int(i) for i in WS.world_to_pix(np.array(sc.robot[:2])))
    d = g.dijkstra(start)
    rng = np.random.default_rng(0)
    reach = np.argwhere(np.isfinite(d))
    for v, u in reach[rng.integers(0, len(reach), 15)]:
        assert g.astar(start, (int(v), int(u))) == pytest.approx(d[v, u], abs=1e-9)
    blocked = np.argwhere(~g.free)[0]
    assert math.isinf(g.astar(start, tuple(int(i) for i in blocked)))


def test_costmap_inflation():
    sc = sample_scene(SceneConfig(), 7)
    occ = occupancy(sc)
    v, u = WS.world_to_pix(np.array([sc.table.cx, sc.table.cy]))
    assert occ[v, u]
    free = costmap_from_occupancy(occ)
    assert not (free & occ).any() and free.sum() < (~occ).sum()
    rv, ru = WS.world_to_pix(np.array(sc.robot[:2]))
    assert free[rv, ru]  # the start is always traversable


def test_the_costmap_with_fitted_boxes_blocks_the_cells_they_reach_into():
    """A map's cells say whether their centre is covered: a gap between two walls 52 cm wide stays open on them for
    a robot of 46 cm, but the walls reach into the cells at its sides, which the truth's occupancy blocks; with the
    boxes (``policy.costmap_boxes``) it is closed. A gap 56 cm wide stays open either way. (The robot's inscribed
    radius: the preset's 0.23 m.)"""
    from vbm.common.geometry import points_in_rect
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.hybrid import cost_map_request
    from vbm.policy.robot import cells_overlapped

    ws = WS
    robot, goal = np.array([0.0, -1.5, 0.0]), ws.world_to_pix(np.array([0.0, 1.5]))
    for half, closed in ((0.26, True), (0.28, False)):
        walls = np.array([[-1.3 - half, 0.0, 0.0, 1.3, 0.1], [1.3 + half, 0.0, 0.0, 1.3, 0.1]])
        height = np.zeros(ws.shape, np.float32)
        for w in walls:
            height[points_in_rect(ws.cell_centres().reshape(-1, 2), w).reshape(ws.shape)] = 0.5
        om = OrthoMap(np.full((*ws.shape, 3), 100, np.uint8), height, np.ones(ws.shape, bool), ws)
        cells = cost_map_request(om, robot, fine=False).result()[tuple(goal)]
        boxes = cost_map_request(om, robot, fine=False, boxes=walls).result()[tuple(goal)]
        assert cells == pytest.approx(3.0) and (np.isinf(boxes) if closed else boxes == pytest.approx(3.0))
        assert (cells_overlapped(walls, ws) >= (height > 0)).all()  # every covered centre, and the cells reached
