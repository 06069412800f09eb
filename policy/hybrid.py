"""``vbm-hybrid``: choose among stage-1 candidates by navigation cost on a costmap made from the ortho map.

No learning and no object state: the costmap comes from the ortho height image alone.

* Occupied: known cells higher than ``OBSTACLE_HEIGHT`` (0.10 m), and unknown cells (conservative).
* The robot sees itself in the map: cells under its own footprint at the current pose and under its arm
  at rest (which overhangs the front bumper by 0.26 m), grown by ``SELF_MARGIN``, are cleared.
* Then as for the simulator's planner (:mod:`sim.navigation`): inflate by the inscribed radius, one
  8-connected Dijkstra pass from the robot's cell, and the cheapest candidate wins (ties: smaller turn).
"""

from __future__ import annotations

import numpy as np
from vbm.mapping.orthomap import OBSTACLE_HEIGHT, OrthoMap
from vbm.sim import robot as R
from vbm.sim.geometry import wrap_angle
from vbm.sim.navigation import NavGraph, costmap_from_occupancy

SELF_MARGIN = 0.15  # m


def occupancy_from_ortho(om: OrthoMap, robot_pose, unknown_is_occupied: bool = True) -> np.ndarray:
    """(H, W) bool occupancy from the ortho map, with the robot's own cells cleared."""
    ws = om.workspace
    occ = om.height > OBSTACLE_HEIGHT
    if unknown_is_occupied:
        occ |= ~om.known
    else:
        occ &= om.known
    # cells covered by the robot's footprint grown by SELF_MARGIN belong to the robot, not to the room
    xy = ws.cell_centres()
    cells = np.concatenate([xy, np.zeros((*ws.shape, 1)), np.full((*ws.shape, 2), ws.pixel / 2)], axis=-1)
    reach = 0.8 + SELF_MARGIN + ws.pixel  # farthest robot part from the base centre
    near = np.hypot(xy[..., 0] - robot_pose[0], xy[..., 1] - robot_pose[1]) < reach
    own = np.zeros(ws.shape, bool)
    if near.any():
        own[near] = _own_cells(cells[near], robot_pose)
    return occ & ~own


def _own_cells(cells: np.ndarray, robot_pose) -> np.ndarray:
    """(N, 5) cell squares -> (N,) bool: the cell overlaps the robot footprint grown by SELF_MARGIN."""
    from vbm.sim.geometry import rects_overlap

    x, y, yaw = (float(v) for v in robot_pose)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(len(cells), bool)
    for cx, cy, hx, hy in (*R.FOOTPRINT_PARTS, R.ARM_REST_PART):
        rect = np.array([x + c * cx - s * cy, y + s * cx + c * cy, yaw, hx + SELF_MARGIN, hy + SELF_MARGIN])
        out |= rects_overlap(cells, rect)
    return out


def cost_map_from_ortho(om: OrthoMap, robot_pose) -> np.ndarray:
    """(H, W) float64 path length (m) from the robot to every cell on the map-made costmap (inf: unreachable)."""
    ws = om.workspace
    free = costmap_from_occupancy(occupancy_from_ortho(om, robot_pose), ws)
    v, u = (int(i) for i in ws.world_to_pix(np.asarray(robot_pose[:2], float)))
    free[v, u] = True  # the robot stands where it stands
    return NavGraph.build(free, ws.pixel).dijkstra((v, u))


def select_hybrid(mask: np.ndarray, om: OrthoMap, robot_pose) -> tuple[np.ndarray | None, float, np.ndarray]:
    """Cheapest pose of a (K, H, W) candidate mask on the map-made costmap.

    Returns:
        (kvu of the choice or None, its cost in m, (H, W) cost map).
    """
    ws = om.workspace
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
