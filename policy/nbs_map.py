"""``nbs-map``: the NBS baseline computed from the ortho map alone (no simulator state).

It needs nothing but an :class:`~mapping.orthomap.OrthoMap` and the robot's pose, so it works unchanged
on the camera path's maps:

1. **object**: the given target (:attr:`vbm.policy.planner.PlanInputs.target`: its centre is the grasp
   point; checked by :func:`check_target`), else the cells of the green cube (colour close to green, at least
   ``min_cube_height`` high), on the map's detail crop if it has one (:mod:`vbm.mapping.detail`); its position
   is their centroid, the grasp height its top minus half the cube edge; the grasp height is snapped to the
   nearest shipped IRM (within 3 cm), the IRM shrunk by ``reach_margin_m`` (2 cm) for the position's error;
2. **occupancy**: cells taller than ``OBSTACLE_HEIGHT`` or unknown, minus the robot itself at its current
   pose (:func:`vbm.policy.robot.self_mask`), dilated by ``margin_cells`` (3 x 3) for safety;
3. **candidates**: IRM placed at the object (reach) AND the footprint's cells free on the occupancy AND the
   footprint inside the workspace, at every cell centre and yaw bin;
4. **ranking**: navigation cost on the occupancy's costmap (inflated by the inscribed radius), one
   Dijkstra pass from the robot, ties as in ``nbs`` (:func:`vbm.policy.navigation.rank_by_cost`).

A given target that is not on anything raises :class:`~vbm.policy.planner.NoTarget`; one that no pose
reaches (no IRM for its height, or no candidate) :class:`~vbm.policy.planner.Unreachable`.
"""

from __future__ import annotations

import threading
import time
from typing import NamedTuple

import numpy as np

from vbm.common.geometry import world_to_body
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace, mask_to_kvu
from vbm.mapping.detail import object_cells
from vbm.mapping.orthomap import OBSTACLE_HEIGHT
from vbm.policy.irm import IRMError, snap_irm
from vbm.policy.navigation import NavGraph, costmap_from_occupancy, rank_by_cost
from vbm.policy.planner import DEFAULT_TARGET_SIZE, NoTarget, Plan, PlanInputs, PlanningError, Target, Unreachable
from vbm.policy.robot import cell_centres, clear_poses, map_occupancy, pose_grid


def _snap(grasp_height: float, margin_m: float, given: bool = False):
    """The shipped IRM for a grasp height; none: :class:`PlanningError` (:class:`Unreachable` for a given
    target: no pose is known to reach an object at that height)."""
    try:
        return snap_irm(grasp_height, margin_m=margin_m)
    except IRMError as exc:
        if given:
            raise Unreachable(f"no pose reaches the target: {exc}") from None
        raise PlanningError(str(exc)) from None


TOP_BAND_M = 0.02  # m: on the detail crop, the object's top is its cells within this of its highest (sides out)
TOP_BAND_MIN_M = 0.003  # m: ... and with ``top_sigmas``, within that many of its heights' spread, but at least this


def _top_cells(d, cells: np.ndarray, top_sigmas: float) -> np.ndarray:
    """The object's top among its ``cells`` ((H, W) bool) of the detail crop ``d``: those within ``TOP_BAND_M`` of
    its highest (their 95th percentile); with ``top_sigmas`` > 0, then those no more than ``top_sigmas`` robust
    sigmas (1.4826 x the median absolute deviation of those cells' heights, m) below their median, the band
    between ``TOP_BAND_MIN_M`` and ``TOP_BAND_M``: on a camera map the side faces' cells within 2 cm under the
    top, seen where the cameras see the faces, pulled the centroid 1.7 mm along x and y (12 rooms, true
    extrinsics; 2 sigmas: 0.5 and 0.3 mm)."""
    top = cells & (d.height >= np.percentile(d.height[cells], 95) - TOP_BAND_M)
    if top_sigmas > 0:
        z = d.height[top]
        level = float(np.median(z))
        sigma = 1.4826 * float(np.median(np.abs(z - level)))
        top = cells & (d.height >= level - min(max(top_sigmas * sigma, TOP_BAND_MIN_M), TOP_BAND_M))
    return top


def _locate(om, min_height: float, use_detail: bool, top_sigmas: float = 0.0) -> tuple[np.ndarray, float, int, float]:
    """(x, y), top height, cell count and the cell size (m) of the map the object was found on (``top_sigmas``:
    :func:`_top_cells`)."""
    d = om.detail if use_detail else None
    if d is not None:
        cells = object_cells(d, min_height)
        cut = cells[0].any() or cells[-1].any() or cells[:, 0].any() or cells[:, -1].any()
        if cells.any() and not cut:  # an object the crop cuts (too big, or two of them) is found on the map
            cells = _top_cells(d, cells, top_sigmas)
            vu = np.argwhere(cells)
            xy = d.workspace.pix_to_world(vu).mean(axis=0)
            return xy, float(np.median(d.height[cells])), int(len(vu)), float(d.workspace.pixel)
    cells = object_cells(om, min_height)
    if not cells.any():
        raise PlanningError("no green object on the map (nothing green above the floor)")
    vu = np.argwhere(cells)
    xy = om.workspace.pix_to_world(vu).mean(axis=0)
    return xy, float(np.median(om.height[cells])), int(len(vu)), float(om.workspace.pixel)


def find_cube(
    om, min_height: float = 0.2, use_detail: bool = True, top_sigmas: float = 0.0
) -> tuple[np.ndarray, float, int]:
    """(x, y) centroid of the green cube's cells (m, world frame), its top height (median, m), and the cell count.

    With ``use_detail`` and a detail crop on the map that shows the cube (``OrthoMap.detail``,
    :mod:`vbm.mapping.detail`), the cube is found there: its top cells (within ``TOP_BAND_M`` of its highest,
    so side faces seen by cameras do not pull the centroid; ``top_sigmas``: then within that many of their heights'
    spread, :func:`_top_cells`), else (no crop, no object on it, or an object that reaches the crop's edge) on the
    map's own cells.

    Raises:
        PlanningError: no green object above ``min_height`` on either.
    """
    xy, top, n, _ = _locate(om, min_height, use_detail, top_sigmas)
    return xy, top, n


FLOOR_M = OBSTACLE_HEIGHT  # m: a target whose map height is at most this is on the floor (nothing under it)


def check_target(om, target: Target) -> float:
    """Check a given target against the map: its centre inside the workspace (x, y within the bounds, z in
    (0, z_max]) and something under it (the highest known cell within ``size / 2`` of its centre, the cell
    under the centre always included, above ``FLOOR_M``). Returns that height (m).

    Raises:
        NoTarget: the target is outside the workspace, or the map shows nothing under it (only floor, or
            unknown cells).
    """
    ws = om.workspace
    if not (ws.contains_xy(target.xy) and 0.0 < target.z <= ws.z_max):
        raise NoTarget(
            f"target ({target.x:.3f}, {target.y:.3f}, {target.z:.3f}) is outside the workspace "
            f"(x {ws.x_min}..{ws.x_max}, y {ws.y_min}..{ws.y_max}, z 0..{ws.z_max} m)"
        )
    centres = cell_centres(ws)
    r = target.size / 2 + ws.pixel / 2
    near = (np.abs(centres[..., 0] - target.x) <= r) & (np.abs(centres[..., 1] - target.y) <= r) & om.known
    top = float(om.height[near].max()) if near.any() else None
    if top is None or top <= FLOOR_M:
        what = "only unknown cells" if top is None else f"height {top:.3f} m: the floor"
        raise NoTarget(
            f"target ({target.x:.3f}, {target.y:.3f}, {target.z:.3f}) is off the table: the map shows nothing "
            f"under it ({what})"
        )
    return top


class Located(NamedTuple):
    """The object the planner plans for: the target, the cell size (m) of the map it was found on (for a given
    target: the map's own) and where it came from (``given`` | ``colour``)."""

    target: Target
    pixel: float
    source: str


def locate_target(
    om,
    target: Target | None = None,
    cube_size: float = DEFAULT_TARGET_SIZE,
    use_detail: bool = True,
    top_sigmas: float = 0.0,
) -> Located:
    """The object to plan for: a given ``target`` checked on the map (:func:`check_target`), else the green cube
    found by colour (:func:`find_cube` with ``top_sigmas``; its centre: its top minus half ``cube_size``).

    Raises:
        NoTarget: a given target is not on anything.
        PlanningError: no target given and no green object on the map.
    """
    if target is not None:
        check_target(om, target)
        return Located(target, float(om.workspace.pixel), "given")
    xy, top, _, pixel = _locate(om, 0.2, use_detail, top_sigmas)
    return Located(Target(float(xy[0]), float(xy[1]), top - cube_size / 2, cube_size), pixel, "colour")


def reach_irm(target: Target, margin_m: float = 0.0):
    """The shipped IRM for a given target's height (its centre, ``z``), shrunk by ``margin_m``.

    Raises:
        Unreachable: none within 3 cm of ``z``: no pose is known to reach the target.
    """
    return _snap(target.z, margin_m, given=True)


def any_pose_reaches(om, robot_pose, target: Target, margin_cells: int = 0) -> bool:
    """Does any base pose of the grid reach ``target`` (its IRM at its centre) with its footprint clear on the
    map (:func:`vbm.policy.robot.clear_poses` on :func:`vbm.policy.robot.map_occupancy`)? Raises
    :class:`Unreachable` when no IRM is shipped for its height."""
    irm = reach_irm(target)
    ws = om.workspace
    reach = irm.lookup(world_to_body(pose_grid(ws), target.xy))
    if not reach.any():
        return False
    return bool((reach & clear_poses(map_occupancy(om, robot_pose, margin_cells), ws)).any())


def unreachable(target: Target) -> Unreachable:
    """The error of a given target no pose reaches."""
    return Unreachable(
        f"no base pose reaches the target ({target.x:.3f}, {target.y:.3f}, {target.z:.3f}): none from which the "
        "arm reaches it has its footprint clear on the map"
    )


REACH_ROBUST_M = 0.003  # the reach check holds with the object moved this far in x and y (its position's error)
REACH_ROBUST_DETAIL_M = 0.001  # the same when the object was found on a detail crop (5 mm cells: 0.3 mm median)


def reach_check(
    om,
    prob: np.ndarray,
    threshold: float,
    cube_size: float = 0.075,
    robust_m: float | None = None,
    use_detail: bool = True,
    target: Target | Located | None = None,
) -> tuple[np.ndarray, str | None]:
    """Zero the poses of a (K, H, W) stage-1 map ``prob`` (at or above ``threshold``) from which the arm cannot
    reach the object the map shows: the green cube found by :func:`find_cube` (on the detail crop if the map
    has one), with the shipped IRM of its grasp height (:func:`vbm.policy.irm.snap_irm`, the same map A_valid
    is labelled with). A pose is kept only if it reaches the object at its found position and moved by
    ``robust_m`` along +-x and +-y (None: by where it was found, ``REACH_ROBUST_DETAIL_M`` on the detail crop
    of a map with every cell known (the simulator's exact render), else ``REACH_ROBUST_M``: on the map's 3 cm
    cells, or on any map from sensors, whose object sits up to its calibration's error (about 1 cm) away).

    ``target``: the object to reach instead of the green cube: a :class:`~vbm.policy.planner.Target` (its centre
    is the grasp point; robust by ``REACH_ROBUST_M``, as an object found on the map's cells), or what
    :func:`locate_target` returned. A given target is not checked here (:func:`check_target` is), and no IRM for
    its height raises :class:`~vbm.policy.planner.Unreachable` rather than leaving the check undone.

    Returns the new map and None, or ``prob`` unchanged and why the check could not be made (no green object
    on the map, no IRM for its height): the planner then keeps stage 1's poses and says so."""
    if isinstance(target, Target):
        target = Located(target, float(om.workspace.pixel), "given")
    try:
        if target is None:
            target = locate_target(om, None, cube_size, use_detail)
        irm = _snap(target.target.z, 0.0, given=target.source == "given")
    except Unreachable:
        raise
    except PlanningError as exc:
        return prob, f"reach not checked: {exc}"
    cube_xy, pixel = target.target.xy, target.pixel
    if robust_m is None:  # a map from sensors (unknown cells) is off by its calibration's error, detail or not
        fine = pixel < om.workspace.pixel and om.fully_known
        robust_m = REACH_ROBUST_DETAIL_M if fine else REACH_ROBUST_M
    kvu = mask_to_kvu(prob >= threshold)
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


def reach_window(om, target: Located, margin_cells: int = 0) -> tuple[int, int, int, int] | None:
    """The part of the grid :func:`reach_check` can keep for ``target``: ``(v0, v1, u0, u1)``, rows ``v0:v1`` and
    columns ``u0:u1`` (ends exclusive) holding every cell whose centre lies within its IRM's
    :attr:`~vbm.policy.irm.IRM.radius` of the object, grown by ``margin_cells`` and clipped to the grid; None when
    no IRM is shipped for its height (the check is not made). Outside it every pose fails the check, so stage 1
    need not be computed there (:meth:`vbm.policy.runtime.OnnxStage1.predict_window`)."""
    try:
        irm = _snap(target.target.z, 0.0, given=target.source == "given")
    except PlanningError:
        return None
    ws, r = om.workspace, irm.radius
    x, y = (float(c) for c in target.target.xy)
    (v0, u0), (v1, u1) = ws.world_to_pix(np.array([[x - r, y + r], [x + r, y - r]]))
    h, w = ws.shape
    m = int(margin_cells)
    return max(int(v0) - m, 0), min(int(v1) + m + 1, h), max(int(u0) - m, 0), min(int(u1) + m + 1, w)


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
            obj = locate_target(om, inputs.target, self.cube_size)
            given = obj.source == "given"
            cube_xy = obj.target.xy
            irm = _snap(obj.target.z, self.reach_margin_m, given)
            occ = self.occupancy(om, robot)
            poses = pose_grid(ws)
            ok = irm.lookup(world_to_body(poses, cube_xy)) & clear_poses(occ, ws)
            cands = np.argwhere(ok)
            if given and not len(cands):
                raise unreachable(obj.target)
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
                extra={
                    "cube_xy": cube_xy.tolist(),
                    "cube_top_m": obj.target.top,
                    "grasp_height_m": irm.grasp_height,
                    "target_source": obj.source,
                },
                target=obj.target,
            )


def nbs_map_planner(ws: Workspace = DEFAULT_WORKSPACE, config=None) -> NbsMapPlanner:
    """``nbs-map`` as the registry makes it (its margins are fixed: ``config`` is not read)."""
    return NbsMapPlanner(ws)
