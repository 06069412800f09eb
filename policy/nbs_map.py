"""``nbs-map``: the NBS baseline computed from the ortho map alone (no simulator state).

It needs nothing but an :class:`~mapping.orthomap.OrthoMap` and the robot's pose, so it works unchanged
on the camera path's maps:

1. **object**: the cells of the green cube (colour close to green, at least ``min_cube_height`` high), on
   the map's detail crop if it has one (:mod:`vbm.mapping.detail`); its position is their centroid, the
   grasp height its top minus half the cube edge (snapped to the nearest shipped IRM, within 3 cm), the IRM
   shrunk by ``reach_margin_m`` (2 cm) for the centroid's error;
2. **occupancy**: cells taller than ``OBSTACLE_HEIGHT`` or unknown, minus the robot itself at its current
   pose (:func:`vbm.policy.robot.self_mask`), dilated by ``margin_cells`` (3 x 3) for safety;
3. **candidates**: IRM placed at the object (reach) AND the footprint's cells free on the occupancy AND the
   footprint inside the workspace, at every cell centre and yaw bin;
4. **ranking**: navigation cost on the occupancy's costmap (inflated by the inscribed radius), one
   Dijkstra pass from the robot, ties as in ``nbs`` (:func:`vbm.policy.navigation.rank_by_cost`).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from vbm.common.geometry import world_to_body
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.detail import object_cells
from vbm.policy.irm import IRMError, snap_irm
from vbm.policy.navigation import NavGraph, costmap_from_occupancy, rank_by_cost
from vbm.policy.planner import Plan, PlanInputs, PlanningError
from vbm.policy.robot import clear_poses, map_occupancy, pose_grid


def _snap(grasp_height: float, margin_m: float):
    try:
        return snap_irm(grasp_height, margin_m=margin_m)
    except IRMError as exc:
        raise PlanningError(str(exc)) from None


TOP_BAND_M = 0.02  # m: on the detail crop, the object's top is its cells within this of its highest (sides out)


def _locate(om, min_height: float, use_detail: bool) -> tuple[np.ndarray, float, int, float]:
    """(x, y), top height, cell count and the cell size (m) of the map the object was found on."""
    d = om.detail if use_detail else None
    if d is not None:
        cells = object_cells(d, min_height)
        cut = cells[0].any() or cells[-1].any() or cells[:, 0].any() or cells[:, -1].any()
        if cells.any() and not cut:  # an object the crop cuts (too big, or two of them) is found on the map
            h = d.height[cells]
            cells &= d.height >= np.percentile(h, 95) - TOP_BAND_M
            vu = np.argwhere(cells)
            xy = d.workspace.pix_to_world(vu).mean(axis=0)
            return xy, float(np.median(d.height[cells])), int(len(vu)), float(d.workspace.pixel)
    cells = object_cells(om, min_height)
    if not cells.any():
        raise PlanningError("no green object on the map (nothing green above the floor)")
    vu = np.argwhere(cells)
    xy = om.workspace.pix_to_world(vu).mean(axis=0)
    return xy, float(np.median(om.height[cells])), int(len(vu)), float(om.workspace.pixel)


def find_cube(om, min_height: float = 0.2, use_detail: bool = True) -> tuple[np.ndarray, float, int]:
    """(x, y) centroid of the green cube's cells (m, world frame), its top height (median, m), and the cell count.

    With ``use_detail`` and a detail crop on the map that shows the cube (``OrthoMap.detail``,
    :mod:`vbm.mapping.detail`), the cube is found there: its top cells (within ``TOP_BAND_M`` of its highest,
    so side faces seen by cameras do not pull the centroid), else (no crop, no object on it, or an object that
    reaches the crop's edge) on the map's own cells.

    Raises:
        PlanningError: no green object above ``min_height`` on either.
    """
    xy, top, n, _ = _locate(om, min_height, use_detail)
    return xy, top, n


REACH_ROBUST_M = 0.003  # the reach check holds with the object moved this far in x and y (its position's error)
REACH_ROBUST_DETAIL_M = 0.001  # the same when the object was found on a detail crop (5 mm cells: 0.3 mm median)


def reach_check(
    om,
    prob: np.ndarray,
    threshold: float,
    cube_size: float = 0.075,
    robust_m: float | None = None,
    use_detail: bool = True,
) -> tuple[np.ndarray, str | None]:
    """Zero the poses of a (K, H, W) stage-1 map ``prob`` (at or above ``threshold``) from which the arm cannot
    reach the object the map shows: the green cube found by :func:`find_cube` (on the detail crop if the map
    has one), with the shipped IRM of its grasp height (:func:`vbm.policy.irm.snap_irm`, the same map A_valid
    is labelled with). A pose is kept only if it reaches the object at its found position and moved by
    ``robust_m`` along +-x and +-y (None: by where it was found, ``REACH_ROBUST_DETAIL_M`` on the detail crop
    of a map with every cell known (the simulator's exact render), else ``REACH_ROBUST_M``: on the map's 3 cm
    cells, or on any map from sensors, whose object sits up to its calibration's error (about 1 cm) away).

    Returns the new map and None, or ``prob`` unchanged and why the check could not be made (no green object
    on the map, no IRM for its height): the planner then keeps stage 1's poses and says so."""
    try:
        cube_xy, top, _, pixel = _locate(om, 0.2, use_detail)
        irm = _snap(top - cube_size / 2, 0.0)
    except PlanningError as exc:
        return prob, f"reach not checked: {exc}"
    if robust_m is None:  # a map from sensors (unknown cells) is off by its calibration's error, detail or not
        fine = pixel < om.workspace.pixel and om.fully_known
        robust_m = REACH_ROBUST_DETAIL_M if fine else REACH_ROBUST_M
    kvu = np.argwhere(prob >= threshold)
    if not len(kvu):
        return prob, None
    poses = om.workspace.index_to_pose(kvu)
    ok = irm.lookup(world_to_body(poses, cube_xy))
    if robust_m > 0:  # the centroid of 3 cm cells is off by 4 mm (median), 8 mm (95 %): keep poses that reach anyway
        for d in ((robust_m, 0.0), (-robust_m, 0.0), (0.0, robust_m), (0.0, -robust_m)):
            ok &= irm.lookup(world_to_body(poses, cube_xy + np.array(d)))
    out = prob.copy()
    bad = kvu[~ok]
    out[bad[:, 0], bad[:, 1], bad[:, 2]] = 0
    return out, None


class NbsMapPlanner:
    """NBS from the ortho map alone (see module doc)."""

    name = "nbs-map"
    label = "nbs (on the ortho map)"
    needs_true_state = False

    def __init__(
        self,
        ws: Workspace = DEFAULT_WORKSPACE,
        cube_size: float = 0.075,
        margin_cells: int = 1,
        reach_margin_m: float = 0.02,
    ):
        self.ws = ws
        self.cube_size = cube_size
        self.margin_cells = margin_cells
        self.reach_margin_m = reach_margin_m
        self._lock = threading.Lock()

    def occupancy(self, om, robot_pose) -> np.ndarray:
        return map_occupancy(om, robot_pose, self.margin_cells)

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        with self._lock:
            t0 = time.perf_counter()
            om, ws = inputs.ortho, inputs.ortho.workspace
            robot = tuple(float(v) for v in inputs.robot_pose)
            cube_xy, top, _ = find_cube(om)
            irm = _snap(top - self.cube_size / 2, self.reach_margin_m)
            occ = self.occupancy(om, robot)
            poses = pose_grid(ws)
            ok = irm.lookup(world_to_body(poses, cube_xy)) & clear_poses(occ, ws)
            cands = np.argwhere(ok)
            graph = NavGraph.build(costmap_from_occupancy(occ, ws), ws.pixel)
            rv, ru = (int(i) for i in ws.world_to_pix(np.array(robot[:2])))
            dist = graph.dijkstra((rv, ru))
            cost = dist[cands[:, 1], cands[:, 2]] if len(cands) else np.zeros(0)
            keep = np.isfinite(cost)
            cands, cost = cands[keep], cost[keep]
            order = rank_by_cost(cost, cands[:, 0], robot[2], ws, n)
            kvu = cands[order].astype(np.int64).reshape(-1, 3)
            return Plan(
                method=self.label,
                poses=ws.index_to_pose(kvu) if len(kvu) else np.zeros((0, 3)),
                kvu=kvu,
                scores=cost[order].astype(np.float64),
                n_valid=int(len(cands)),
                mask=ok,
                time_s=time.perf_counter() - t0,
                extra={"cube_xy": cube_xy.tolist(), "cube_top_m": top, "grasp_height_m": irm.grasp_height},
            )


def nbs_map_planner(ws: Workspace = DEFAULT_WORKSPACE, config=None) -> NbsMapPlanner:
    """``nbs-map`` as the registry makes it (its margins are fixed: ``config`` is not read)."""
    return NbsMapPlanner(ws)
