"""``nbs-map``: the NBS baseline computed from the ortho map alone (no simulator state).

It needs nothing but an :class:`~mapping.orthomap.OrthoMap` and the robot's pose, so it works unchanged
on the camera path's maps:

1. **object**: the cells of the green cube (colour close to green, at least ``min_cube_height`` high);
   its position is their centroid, the grasp height its top minus half the cube edge (snapped to the
   nearest shipped IRM, within 3 cm), the IRM shrunk by ``reach_margin_m`` (2 cm) for the centroid's error;
2. **occupancy**: cells taller than ``OBSTACLE_HEIGHT`` or unknown, minus the robot itself at its current
   pose (:func:`execution.validate.self_mask`), dilated by ``margin_cells`` (3 x 3) for safety;
3. **candidates**: IRM placed at the object (reach) AND the footprint's cells free on the occupancy AND the
   footprint inside the workspace, at every cell centre and yaw bin;
4. **ranking**: navigation cost on the occupancy's costmap (inflated by the inscribed radius), one
   Dijkstra pass from the robot, ties as in ``nbs``.
"""

from __future__ import annotations

import math
import threading
import time
from functools import lru_cache

import numpy as np
from vbm.execution.pipeline import Plan, PlanInputs
from vbm.execution.validate import self_mask
from vbm.mapping.orthomap import OBSTACLE_HEIGHT
from vbm.mapping.workspace import DEFAULT_WORKSPACE, Workspace


class MapPlanError(ValueError):
    """The map does not show what the planner needs (no object found, no IRM for its height)."""


@lru_cache(maxsize=16)
def _footprint_kernel(ws: Workspace, k: int) -> np.ndarray:
    """(2R+1, 2R+1) float: 1 at cell offsets (dv, du) (centre = 0) whose centres fall under the footprint
    of a base at a cell centre with yaw bin ``k``."""
    from vbm.sim import robot as R
    from vbm.sim.geometry import points_in_rect

    yaw = float(ws.bin_to_yaw(k))
    reach = math.ceil(R.CIRCUMSCRIBED_RADIUS / ws.pixel) + 1
    dv, du = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1), indexing="ij")
    xy = np.stack([du * ws.pixel, -dv * ws.pixel], axis=-1)  # cell offsets in metres (row down = -y)
    inside = np.zeros(dv.shape, dtype=bool)
    c, s = math.cos(yaw), math.sin(yaw)
    for cx, cy, hx, hy in R.FOOTPRINT_PARTS:
        inside |= points_in_rect(xy, np.array([c * cx - s * cy, s * cx + c * cy, yaw, hx, hy]))
    return inside.astype(np.float64)


def footprint_hits(occ: np.ndarray, ws: Workspace) -> np.ndarray:
    """(K, H, W) bool: the footprint at (k, v, u) covers an occupied cell centre (cells off the grid are free;
    the workspace bound is checked separately). One FFT correlation per yaw bin."""
    from scipy.signal import fftconvolve

    occ_f = occ.astype(np.float64)
    out = np.empty((ws.n_rot, *occ.shape), dtype=bool)
    for k in range(ws.n_rot):
        kern = _footprint_kernel(ws, k)
        out[k] = fftconvolve(occ_f, kern[::-1, ::-1], mode="same") > 0.5  # integer counts: robust threshold
    return out


def find_cube(om, min_height: float = 0.2) -> tuple[np.ndarray, float, int]:
    """(x, y) centroid of the green cube's cells, its top height (median, m), and the cell count."""
    rgb = om.rgb.astype(np.int16)
    green = (rgb[..., 1] > 120) & (rgb[..., 1] > rgb[..., 0] + 60) & (rgb[..., 1] > rgb[..., 2] + 60)
    cells = green & om.known & (om.height > min_height)
    if not cells.any():
        raise MapPlanError("no green object on the map (nothing green above the floor)")
    vu = np.argwhere(cells)
    xy = om.workspace.pix_to_world(vu).mean(axis=0)
    return xy, float(np.median(om.height[cells])), int(len(vu))


_SHRUNK: dict = {}


def _shrunk(irm, cells: int):
    from vbm.sim.irm import IRM, erode

    key = (irm.grasp_height, cells)
    if key not in _SHRUNK:
        _SHRUNK[key] = IRM(erode(irm.reach, cells), irm.x0, irm.y0, irm.res, irm.grasp_height)
    return _SHRUNK[key]


def snap_irm(grasp_height: float, tol: float = 0.03, margin_m: float = 0.0):
    """The shipped IRM nearest to ``grasp_height`` (no IK is run here), shrunk by ``margin_m`` (the object's
    position on a 3 cm map is uncertain by about a centimetre)."""
    from vbm.sim.irm import DATA_DIR, load_irm

    heights = sorted(int(p.stem[5:]) / 1000.0 for p in DATA_DIR.glob("irm_h*.npz"))
    if not heights:
        raise MapPlanError("no IRM shipped in sim/data (run vbm-irm)")
    best = min(heights, key=lambda h: abs(h - grasp_height))
    if abs(best - grasp_height) > tol:
        raise MapPlanError(f"no IRM within {tol} m of grasp height {grasp_height:.3f} m (have {heights})")
    irm = load_irm(best, compute_if_missing=False)
    cells = int(round(margin_m / irm.res))
    return _shrunk(irm, cells) if cells > 0 else irm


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
        from scipy.ndimage import binary_dilation

        occ = (om.height > OBSTACLE_HEIGHT) | ~om.known
        occ &= ~self_mask(robot_pose, om.workspace)
        if self.margin_cells > 0:
            occ = binary_dilation(occ, structure=np.ones((3, 3), bool), iterations=self.margin_cells)
        return occ

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        from vbm.sim.geometry import world_to_body, wrap_angle
        from vbm.sim.navigation import NavGraph, costmap_from_occupancy
        from vbm.sim.oracle import footprint_inside, pose_grid

        with self._lock:
            t0 = time.perf_counter()
            om, ws = inputs.ortho, inputs.ortho.workspace
            robot = tuple(float(v) for v in inputs.robot_pose)
            cube_xy, top, _ = find_cube(om)
            irm = snap_irm(top - self.cube_size / 2, margin_m=self.reach_margin_m)
            occ = self.occupancy(om, robot)
            poses = pose_grid(ws)
            reach = irm.lookup(world_to_body(poses, cube_xy))
            ok = reach & ~footprint_hits(occ, ws)
            ok &= footprint_inside(poses, ws)
            cands = np.argwhere(ok)
            graph = NavGraph.build(costmap_from_occupancy(occ, ws), ws.pixel)
            rv, ru = (int(i) for i in ws.world_to_pix(np.array(robot[:2])))
            dist = graph.dijkstra((rv, ru))
            cost = dist[cands[:, 1], cands[:, 2]] if len(cands) else np.zeros(0)
            keep = np.isfinite(cost)
            cands, cost = cands[keep], cost[keep]
            turn = np.abs(wrap_angle(ws.bin_to_yaw(cands[:, 0]) - robot[2]))
            order = np.lexsort((np.arange(len(cands)), turn, np.round(cost * 1e9)))[:n]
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
