"""Navigation cost on the simulator's true state: box footprints -> occupancy -> the planner's costmap
and graph (:mod:`vbm.policy.navigation`).

* Occupancy: a cell is occupied if its square overlaps a box footprint (conservative rasterisation).
"""

from __future__ import annotations

import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.navigation import NavGraph, costmap_from_occupancy
from vbm.policy.robot import cells_overlapped
from vbm.sim.world.scene import SceneState


def occupancy(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """(H, W) bool: cells overlapped by the table or an obstacle (the cube is on the table)."""
    return cells_overlapped(scene.box_rects, ws)


def nav_graph(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE) -> NavGraph:
    """The navigation graph of a scene from its true occupancy."""
    return NavGraph.build(costmap_from_occupancy(occupancy(scene, ws), ws), ws.pixel)


def cost_to_all(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE, graph: NavGraph | None = None) -> np.ndarray:
    """(H, W) float64 path length in m from the robot's start cell to every cell (one Dijkstra pass)."""
    graph = graph or nav_graph(scene, ws)
    v, u = ws.world_to_pix(np.array(scene.robot[:2]))
    return graph.dijkstra((int(v), int(u)))
