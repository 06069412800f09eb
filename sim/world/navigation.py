"""Navigation cost on the simulator's true state: box footprints -> occupancy -> the planner's costmap
and graph (:mod:`vbm.policy.navigation`).

* Occupancy: a cell is occupied if its square overlaps a box footprint (conservative rasterisation).
"""

from __future__ import annotations

import numpy as np

from vbm.common.geometry import rects_overlap
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.navigation import NavGraph, costmap_from_occupancy
from vbm.sim.world.scene import SceneState


def occupancy(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """(H, W) bool: cells overlapped by the table or an obstacle (the cube is on the table)."""
    xy = ws.cell_centres()
    cells = np.concatenate(
        [xy, np.zeros((*ws.shape, 1)), np.full((*ws.shape, 2), ws.pixel / 2)], axis=-1
    )  # (H, W, 5) axis-aligned cell squares
    occ = np.zeros(ws.shape, dtype=bool)
    for rect in scene.box_rects:
        occ |= rects_overlap(cells, rect)
    return occ


def nav_graph(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE) -> NavGraph:
    """The navigation graph of a scene from its true occupancy."""
    return NavGraph.build(costmap_from_occupancy(occupancy(scene, ws), ws), ws.pixel)


def cost_to_all(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE, graph: NavGraph | None = None) -> np.ndarray:
    """(H, W) float64 path length in m from the robot's start cell to every cell (one Dijkstra pass)."""
    graph = graph or nav_graph(scene, ws)
    v, u = ws.world_to_pix(np.array(scene.robot[:2]))
    return graph.dijkstra((int(v), int(u)))
