"""The footprint on the fine layer: is a base pose clear of every blocked fine cell (:mod:`vbm.mapping.fine`)?

A pose is clear when its footprint, each part grown by ``FINE_GROWTH`` fine cells and the map's clearance, covers
no blocked (occupied or unknown) fine cell centre, and lies inside the workspace. Along an edge the true surface
lies before the next free centre (one cell); behind a box's corner turned against the footprint the nearest
covered centre can lie 1.5 cells deep (a footprint along the grid, a corner at 45 deg; 1.41 for a footprint at
45 deg and a corner along the grid). With one cell of growth a corner went up to 0.74 mm into the shipped
robot's footprint (1.64 mm into the second robot's); with 1.5, none (5 mm cells: 1,500 corners each at random,
grid and diagonal yaws, both robots; 2.5 mm cells, the default: 600 each at random and diagonal yaws). The
planner asks it of the poses its 3 cm check turned down (hundreds a plan), so the count of blocked centres under
a part is read off summed-area tables, O(1) a part:

* yaw a multiple of 90 deg: the part is a rectangle along the grid, a range of rows and columns;
* yaw an odd multiple of 45 deg: a range of the cell diagonals ``u - v`` and ``u + v``, on two tables of the
  layer indexed by them (one per parity);
* any other yaw (a grid of other than 4 or 8 yaw bins): the blocked region's border centres near the part
  are tested one by one (a part with none inside lies all in one region: its centre decides).

Frames: world (x, y) in m, yaw in rad; fine cells (v, u) as on every :class:`~vbm.common.workspace.Workspace`.
"""

from __future__ import annotations

import math

import numpy as np

from vbm.common.geometry import points_in_rect
from vbm.common.robot_description import active_robot
from vbm.common.workspace import Workspace, mask_to_kvu
from vbm.mapping.fine import count, count_diagonal
from vbm.policy.robot import _part_rects, footprint_collides, footprint_inside

FINE_GROWTH = 1.5  # fine cells the footprint grows by (module doc)


def _window(fws: Workspace, poses: np.ndarray, reach: float) -> tuple[slice, slice]:
    """The fine rows and columns within ``reach`` m of any of the (N, 3) poses, clipped to the layer."""
    lo, hi = poses[:, :2].min(axis=0) - reach, poses[:, :2].max(axis=0) + reach
    (v0, u0), (v1, u1) = fws.world_to_pix(np.array([[lo[0], hi[1]], [hi[0], lo[1]]]))
    return slice(max(int(v0), 0), min(int(v1) + 1, fws.height)), slice(max(int(u0), 0), min(int(u1) + 1, fws.width))


def _blocked_under(rects: np.ndarray, quarter: np.ndarray, fws: Workspace, tables) -> np.ndarray:
    """(N,) int: blocked centres under each (N, 5) grown part (cx, cy, yaw, hx, hy) whose yaw is a multiple of 45
    deg, counted on a fine layer's ``tables`` (:class:`vbm.mapping.fine.FineTables`, on its workspace ``fws``);
    ``quarter`` (N,) int, the yaw in 45 deg steps."""
    px = fws.pixel
    uc = (rects[:, 0] - fws.x_min) / px - 0.5  # the part's centre in cell units
    vc = (fws.y_max - rects[:, 1]) / px - 0.5
    out = np.zeros(len(rects), np.int64)
    square = quarter % 2 == 0
    if square.any():  # along the grid: hx along x at 0 and 180 deg, along y at 90 and 270
        swap = (quarter[square] // 2) % 2 == 1
        ex = np.where(swap, rects[square, 4], rects[square, 3]) / px
        ey = np.where(swap, rects[square, 3], rects[square, 4]) / px
        out[square] = count(tables.square, vc[square] - ey, vc[square] + ey, uc[square] - ex, uc[square] + ex)
    diag = ~square
    if diag.any():  # |dx + dy| / sqrt 2 = px |P - Pc| / sqrt 2 with P = u - v; |dy - dx| likewise with Q = u + v
        swap = (quarter[diag] // 2) % 2 == 1  # 45 (and 225) deg: hx along (1, 1); 135 and 315: along (-1, 1)
        e1 = np.where(swap, rects[diag, 4], rects[diag, 3]) * math.sqrt(2.0) / px
        e2 = np.where(swap, rects[diag, 3], rects[diag, 4]) * math.sqrt(2.0) / px
        h = fws.height
        p, q = uc[diag] - vc[diag] + h - 1, uc[diag] + vc[diag]
        out[diag] = count_diagonal(tables.diagonal, h, p - e1, p + e1, q - e2, q + e2)
    return out


def _border_hits(rects: np.ndarray, blocked: np.ndarray, fws: Workspace, win: tuple[slice, slice]) -> np.ndarray:
    """(N,) bool: a blocked centre under each (N, 5) grown part (cx, cy, yaw, hx, hy; world frame, m / rad) of any
    yaw (the border test of the module doc). ``blocked``: the layer's (h, w) bool blocked cells in ``win`` (its
    fine rows and columns, holding every part)."""
    from scipy.ndimage import binary_erosion
    from scipy.spatial import cKDTree

    border = blocked & ~binary_erosion(blocked, border_value=1)
    pts = fws.pix_to_world(np.argwhere(border) + np.array([win[0].start, win[1].start]))
    vu = fws.world_to_pix(rects[:, :2]) - np.array([win[0].start, win[1].start])
    inside = (vu >= 0).all(axis=1) & (vu < np.array(blocked.shape)).all(axis=1)
    hit = ~inside
    hit[inside] = blocked[vu[inside, 0], vu[inside, 1]]  # the part's centre on a blocked cell
    if not len(pts):
        return hit
    tree = cKDTree(pts)
    for i in np.flatnonzero(~hit):
        near = pts[tree.query_ball_point(rects[i, :2], math.hypot(rects[i, 3], rects[i, 4]))]  # its half diagonal
        hit[i] = bool(len(near)) and bool(points_in_rect(near, rects[i]).any())
    return hit


def fine_clear(
    poses: np.ndarray,
    ws: Workspace,
    fine,
    clearance: float = 0.0,
    growth: float = FINE_GROWTH,
    unknown_blocks: bool = True,
) -> np.ndarray:
    """Is the footprint at each pose clear on the fine layer (see the module doc)?

    Args:
        poses: (N, 3) float64 world poses (x, y, yaw), m / rad.
        ws: the map's workspace.
        fine: the map's :class:`vbm.mapping.fine.FineLayer` (``ws``'s bounds on finer cells).
        clearance: m the footprint grows by besides ``growth``.
        growth: fine cells each footprint part grows by (``FINE_GROWTH``).
        unknown_blocks: unknown cells count as blocked (the default: nothing seen is no proof of free space);
            False: only occupied ones (the veto's, :func:`veto`).
    Returns:
        (N,) bool. The robot's own cells are not cleared: a fine layer from sensors shows the robot, and a pose
        it covers stays as the map's own cells decided.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    ok = footprint_inside(poses, ws)
    if not ok.any():
        return ok
    fws, robot = fine.workspace, active_robot()
    tables = fine.tables if unknown_blocks else fine.occupied_tables
    g = growth * fws.pixel + clearance
    steps = poses[:, 2] / (math.pi / 4)
    quarter = np.round(steps).astype(np.int64) % 8
    on_grid = np.abs(steps - np.round(steps)) < 1e-9
    win, blocked = None, None
    for rect in _part_rects(poses, robot.base.footprint, g):
        fast = ok & on_grid
        if fast.any():
            ok[fast] &= _blocked_under(rect[fast], quarter[fast], fws, tables) == 0
        slow = ok & ~on_grid
        if slow.any():
            if win is None:  # every grown part within the circumscribed radius grown by g along both axes
                win = _window(fws, poses[slow], robot.circumscribed_radius + math.sqrt(2.0) * g + fws.pixel)
                blocked = (fine.blocked if unknown_blocks else fine.occupied)[win]
            ok[slow] &= ~_border_hits(rect[slow], blocked, fws, win)
    return ok


VETO_SHRINK_M = 1e-6  # the veto's footprint is this much smaller: a centre on its border touches, not overlaps


def veto(ok: np.ndarray, ws: Workspace, fine, robot_pose, sensors: bool = True) -> np.ndarray:
    """(K, H, W) bool ``ok`` of the footprint check on the map's own cells, with the poses it keeps turned down
    where the footprint itself (not grown; :data:`VETO_SHRINK_M` smaller) covers an occupied fine cell centre (a
    new array). The 3 cm cells put a box's edge up to 3/4 of a cell past its last covered centre
    (:mod:`vbm.policy.boxes`), so a true edge up to 7.5 mm beyond that passes them; on the fine layer a footprint
    that deep in a box covers its centres. On a layer of true boxes (the simulator's) an occupied centre under
    the footprint is a box under it: no clear pose is turned down. Unknown fine cells do not veto: the map's own
    cells have decided about what was not seen (a layer from the cameras' points leaves most of its cells
    unseen, 74 % at 2.5 mm and 3 % at 1 cm; counted as blocked, they turned down every pose of some rooms). A
    layer from sensors (``sensors``: the map's own cells are not all known) shows the robot: there, poses whose
    footprint overlaps the robot's own box at ``robot_pose`` (``base.self_box``) are left as the map's cells
    decided."""
    idx = mask_to_kvu(ok)
    if not len(idx):
        return ok.copy()
    poses = ws.index_to_pose(idx)
    test = np.ones(len(idx), bool)
    if sensors:
        robot = active_robot()
        own = _part_rects(np.asarray(robot_pose, dtype=np.float64), (robot.base.self_box,), scalar_trig=True)[0]
        test = ~footprint_collides(poses, own[None])
    out = ok.copy()
    if test.any():
        bad = ~fine_clear(poses[test], ws, fine, clearance=-VETO_SHRINK_M, growth=0.0, unknown_blocks=False)
        out[tuple(idx[test][bad].T)] = False
    return out


def recheck(ok: np.ndarray, where: np.ndarray, ws: Workspace, fine, clearance: float = 0.0) -> np.ndarray:
    """(K, H, W) bool ``ok`` of the footprint check on the map's own cells, with the poses of ``where`` it turned
    down tested again on the fine layer (:func:`fine_clear`) and kept where clear there (a new array)."""
    idx = mask_to_kvu(where & ~ok)
    out = ok.copy()
    if len(idx):
        out[tuple(idx[fine_clear(ws.index_to_pose(idx), ws, fine, clearance)].T)] = True
    return out
