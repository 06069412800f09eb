"""``vbm-hybrid``: choose among stage-1 candidates by navigation cost on a costmap made from the ortho map.

No learning and no object state: the costmap comes from the ortho height image alone.

* Occupied: known cells higher than ``OBSTACLE_HEIGHT`` (0.10 m), and unknown cells (conservative): the
  planner's one occupancy, :func:`vbm.policy.robot.map_occupancy`.
* On a map with a fine layer, also the cells an occupied fine cell lies in (``policy.costmap_fine``): the
  conservative raster (a box reaching into a cell blocks it), as the simulator's true occupancy has it.
* The robot sees itself in the map: cells under its own footprint at the current pose and under its arm
  at rest (which overhangs the front bumper by 0.26 m), grown by ``SELF_MARGIN`` (0.15 m), are cleared
  (:func:`vbm.policy.robot.own_cells`).
* Then the planner's navigation cost (:mod:`vbm.policy.navigation`): inflate by the inscribed radius, one
  8-connected Dijkstra pass from the robot's cell, and the cheapest candidate wins (ties: costs within 1e-9 m of
  the lowest, broken by the smaller turn: :func:`vbm.policy.navigation.rank_by_cost`, ``ties="window"``).
"""

from __future__ import annotations

import numpy as np

from vbm.common.robot_description import active_robot
from vbm.mapping.fine import occupied_cells
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.navigation import rank_by_cost
from vbm.policy.path_worker import PathAnswer, request
from vbm.policy.robot import cells_overlapped, map_occupancy, own_cells


def cost_map_from_ortho(om: OrthoMap, robot_pose, fine: bool = True, worker=None) -> np.ndarray:
    """(H, W) float64 path length (m) from the robot to every cell on the map-made costmap (inf: unreachable):
    the map's occupancy (:func:`vbm.policy.robot.map_occupancy`) with the robot's own cells
    (:func:`vbm.policy.robot.own_cells`, more generous than the footprint check's) cleared. ``fine``
    (``policy.costmap_fine``): on a map with a fine layer, also every cell an occupied fine cell lies in
    (:func:`vbm.mapping.fine.occupied_cells`: a box reaching into a cell blocks it, as the simulator's true
    occupancy has it; the map's cells say only whether their centre is covered). The costmap and its paths:
    :func:`vbm.policy.navigation.path_costs`, run by ``worker``'s process if given
    (:class:`vbm.policy.path_worker.PathWorker`)."""
    return cost_map_request(om, robot_pose, fine, worker).result()


def cost_map_request(om: OrthoMap, robot_pose, fine: bool = True, worker=None, boxes=None) -> PathAnswer:
    """:func:`cost_map_from_ortho` as an answer to wait for (``result()``): the occupancy made here, the search
    handed to ``worker``'s process (``policy.costmap_process``: it holds the GIL), or made here (None).
    ``boxes``: (N, 5) rectangles fitted to the map's boxes (``policy.costmap_boxes``): every cell they reach into
    is blocked too (:func:`vbm.policy.robot.cells_overlapped`: a camera map's cells are raised by what is seen
    within a voxel of their centre, and a box reaching a few millimetres into a cell left it free)."""
    ws = om.workspace
    own = own_cells(robot_pose, ws)
    occ = map_occupancy(om, robot_pose, own=own)
    if fine and om.fine is not None:  # every cell an obstacle reaches into, not only those whose centre it covers
        occ |= occupied_cells(om.fine, ws) & ~own
    if boxes is not None and len(boxes):
        occ |= cells_overlapped(boxes, ws) & ~own
    vu = tuple(int(i) for i in ws.world_to_pix(np.asarray(robot_pose[:2], float)))
    return request(occ, ws.pixel, active_robot().base.inscribed_radius, vu, worker)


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
    best = rank_by_cost(cost, kvu[:, 0], float(robot_pose[2]), ws, n=1, ties="window")
    if len(best) == 0:  # no finite cost
        return None, float("inf"), dist
    return kvu[best[0]], float(cost.min()), dist
