"""``vbm-hybrid``: choose among stage-1 candidates by navigation cost on a costmap made from the ortho map.

No learning and no object state: the costmap comes from the ortho height image alone.

* Occupied: known cells higher than ``OBSTACLE_HEIGHT`` (0.10 m), and unknown cells (conservative).
* The robot sees itself in the map: cells under its own footprint at the current pose and under its arm
  at rest (which overhangs the front bumper by 0.26 m), grown by ``SELF_MARGIN`` (0.15 m), are cleared
  (:func:`vbm.policy.robot.own_cells`).
* Then the planner's navigation cost (:mod:`vbm.policy.navigation`): inflate by the inscribed radius, one
  8-connected Dijkstra pass from the robot's cell, and the cheapest candidate wins (ties: smaller turn).
"""

from __future__ import annotations

import numpy as np

from vbm.common.geometry import wrap_angle
from vbm.mapping.orthomap import OBSTACLE_HEIGHT, OrthoMap
from vbm.policy.navigation import NavGraph, costmap_from_occupancy
from vbm.policy.robot import own_cells


def occupancy_from_ortho(om: OrthoMap, robot_pose, unknown_is_occupied: bool = True) -> np.ndarray:
    """(H, W) bool occupancy from the ortho map, with the robot's own cells
    (:func:`vbm.policy.robot.own_cells`) cleared."""
    occ = om.height > OBSTACLE_HEIGHT
    if unknown_is_occupied:
        occ |= ~om.known
    else:
        occ &= om.known
    return occ & ~own_cells(robot_pose, om.workspace)


def cost_map_from_ortho(om: OrthoMap, robot_pose) -> np.ndarray:
    """(H, W) float64 path length (m) from the robot to every cell on the map-made costmap (inf: unreachable)."""
    ws = om.workspace
    free = costmap_from_occupancy(occupancy_from_ortho(om, robot_pose), ws)
    v, u = (int(i) for i in ws.world_to_pix(np.asarray(robot_pose[:2], float)))
    free[v, u] = True  # the robot stands where it stands
    return NavGraph.build(free, ws.pixel).dijkstra((v, u))


def select_hybrid(
    mask: np.ndarray, om: OrthoMap, robot_pose, dist: np.ndarray | None = None
) -> tuple[np.ndarray | None, float, np.ndarray]:
    """Cheapest pose of a (K, H, W) candidate mask on the map-made costmap (``dist``: that costmap,
    :func:`cost_map_from_ortho`, if already made).

    Returns:
        (kvu of the choice or None, its cost in m, (H, W) cost map).
    """
    ws = om.workspace
    if dist is None:
        dist = cost_map_from_ortho(om, robot_pose)
    kvu = np.argwhere(mask)
    if len(kvu) == 0:
        return None, float("inf"), dist
    cost = dist[kvu[:, 1], kvu[:, 2]]
    if not np.isfinite(cost).any():
        return None, float("inf"), dist
    best = cost.min()
    tie = np.flatnonzero(cost <= best + 1e-9)
    turn = np.abs(wrap_angle(ws.bin_to_yaw(kvu[tie, 0]) - float(robot_pose[2])))
    return kvu[tie[int(np.argmin(turn))]], float(best), dist
