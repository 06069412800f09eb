"""Boxes seen on an ortho map: oriented rectangles fitted to the occupied cells, for sub-cell footprint checks.

A map cell says only whether its *centre* is covered, so a box's edge lies somewhere between its last covered
cell centre and the next free one: up to a whole cell (3 cm) for an edge along the grid. Along an edge at an
angle to the grid the centres fall at every fraction of a cell from it, and the staircase of covered and free
centres pins the edge down to a few millimetres. :func:`fit_boxes` finds, for every connected component of
occupied cells, the oriented rectangle that covers exactly its cell centres (tables and boxes are
rectangles); each edge is put at the nearest free centres beyond its outermost covered ones, at most 3/4 of a
cell out: where the edge lies in that gap the map cannot say, and the cheapest pose hugs it (half-way, a table
at 45 deg to the grid let 6 of 60 chosen poses touch it by 3-6 mm). Components that no rectangle explains
(merged boxes, clutter) stay cells and are checked cell by cell (:func:`vbm.policy.robot.clear_poses`). On a
map from sensors the edges come out ragged by a cell; ``ragged`` lets a rectangle cover free centres within one
cell of its border there (never deeper), so the table is still one rectangle.

Rectangles are (cx, cy, yaw, hx, hy): world frame, metres and radians (:mod:`vbm.common.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vbm.common.geometry import points_in_rect
from vbm.common.workspace import Workspace

MIN_CELLS = 6  # smaller components stay cells
COARSE_DEG = 0.5  # first pass over the yaw in [0, 90) deg
SLACK_M = 0.004  # the first pass lets free centres this close inside the edges pass
FINE_SPAN_DEG = 1.0  # second pass: this far either side of the first pass's best
FINE_DEG = 0.02
EDGE_MAX = 0.75  # cells: an edge is put at most this far beyond its outermost covered centres
TOL_M = 0.001  # a rectangle may miss its cell centres, or cover free ones, by this much (the yaw's step)
RING = 1  # free cells this many cells around a component bound its edges


def _fit_yaw(pts: np.ndarray, free: np.ndarray, pixel: float, ragged: bool = False) -> tuple[float, np.ndarray] | None:
    """(M, 2) covered and (F, 2) free cell centres (m) -> the yaw (rad) of the least rectangle that covers all of
    ``pts`` and none of ``free`` (``ragged``: free centres may lie inside it within one cell of its border), with
    the covered centres that bound it (their convex hull); None where no yaw does. :func:`_fit_edges` then puts its
    edges."""

    def extents(yaw: np.ndarray, slack: float):
        # per yaw: how many free centres lie inside the covered centres' box (shrunk by slack), and its area
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        a, b = pts[None, :, 0] * c + pts[None, :, 1] * s, -pts[None, :, 0] * s + pts[None, :, 1] * c
        fa, fb = free[None, :, 0] * c + free[None, :, 1] * s, -free[None, :, 0] * s + free[None, :, 1] * c
        lo_a, hi_a, lo_b, hi_b = a.min(1), a.max(1), b.min(1), b.max(1)
        inside = (
            (fa >= lo_a[:, None] + slack)
            & (fa <= hi_a[:, None] - slack)
            & (fb >= lo_b[:, None] + slack)
            & (fb <= hi_b[:, None] - slack)
        )
        area = (hi_a - lo_a + pixel) * (hi_b - lo_b + pixel)
        return inside.sum(axis=1), area

    if len(pts) >= 3:  # the extremes of every projection are corners of the convex hull
        import cv2

        pts = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    # coarse: a long edge 0.25 deg off moves 3.5 mm at its ends, so free centres that close are let pass
    coarse = np.deg2rad(np.arange(0.0, 90.0, COARSE_DEG))
    bad, area = extents(coarse, SLACK_M)
    start = coarse[np.lexsort((area, bad))[0]]
    fine = start + np.deg2rad(np.arange(-FINE_SPAN_DEG, FINE_SPAN_DEG + 1e-9, FINE_DEG))
    # ragged (a sensor map's edge): free centres just inside are let pass, none deeper than a cell
    bad, area = extents(fine, pixel - TOL_M if ragged else TOL_M)
    ok = np.flatnonzero(bad == 0)
    if not len(ok):
        return None
    amin = area[ok].min()
    # the middle of the yaws that reach (about) the least area
    return float(np.median(fine[ok[area[ok] <= amin * (1 + 1e-6)]])), pts


def _fit_edges(yaw: float, pts: np.ndarray, free: np.ndarray, pixel: float, beside: bool = True) -> np.ndarray:
    """The (5,) rectangle at ``yaw`` around the covered centres ``pts``, each edge put out towards the (F, 2) free
    centres ``free`` beyond it. ``beside``: a free centre beside the outermost covered ones (within ``TOL_M`` of
    their row) bounds the edge there; off, only free centres beyond that row do (the edge then lies up to 3/4 of a
    cell out)."""
    c, s = np.cos(yaw), np.sin(yaw)
    a, b = pts @ np.array([c, s]), pts @ np.array([-s, c])
    fa, fb = free @ np.array([c, s]), free @ np.array([-s, c])
    lo_a, hi_a, lo_b, hi_b = a.min(), a.max(), b.min(), b.max()

    def edge(inner: float, beyond: np.ndarray, sign: float) -> float:
        # out to the nearest free centre beyond the edge (the edge lies anywhere in that gap, and the cheapest
        # pose hugs it), at most 3/4 of a cell out; a free centre may lie up to TOL_M inside
        gap = pixel if len(beyond) == 0 else float(np.min(sign * (beyond - inner)))
        return inner + sign * min(gap, EDGE_MAX * pixel)

    span_b = (fb >= lo_b - TOL_M) & (fb <= hi_b + TOL_M)
    span_a = (fa >= lo_a - TOL_M) & (fa <= hi_a + TOL_M)
    row = TOL_M if beside else -TOL_M
    e_a1 = edge(hi_a, fa[span_b & (fa > hi_a - row)], 1.0)
    e_a0 = edge(lo_a, fa[span_b & (fa < lo_a + row)], -1.0)
    e_b1 = edge(hi_b, fb[span_a & (fb > hi_b - row)], 1.0)
    e_b0 = edge(lo_b, fb[span_a & (fb < lo_b + row)], -1.0)
    ma, mb = (e_a0 + e_a1) / 2, (e_b0 + e_b1) / 2
    return np.array([c * ma - s * mb, s * ma + c * mb, yaw, (e_a1 - e_a0) / 2, (e_b1 - e_b0) / 2])


@dataclass(frozen=True)
class FittedBoxes:
    """The rectangles :func:`fit_components` fitted and the components they stand for.

    ``rects``: (N, 5) float64 (cx, cy, yaw, hx, hy); ``labels``: (N,) int, each rectangle's component in
    ``lab``, the (H, W) int32 component labels of the occupancy (0: free)."""

    rects: np.ndarray
    labels: np.ndarray
    lab: np.ndarray

    def within(self, near: tuple[slice, slice] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(rects, (H, W) bool cells they stand for) of the components with a cell in window ``near`` (None:
        all): what :func:`fit_boxes` gives with that window."""
        keep = np.ones(len(self.labels), bool)
        if near is not None:
            keep = np.isin(self.labels, np.unique(self.lab[near]))
        return self.rects[keep].reshape(-1, 5), np.isin(self.lab, self.labels[keep])


def fit_boxes(occ: np.ndarray, ws: Workspace, *args, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_components` (same arguments) as ((N, 5) float64 rectangles, (H, W) bool cells they stand
    for)."""
    return fit_components(occ, ws, *args, **kwargs).within()


def fit_components(
    occ: np.ndarray,
    ws: Workspace,
    hidden: np.ndarray | None = None,
    min_cells: int = MIN_CELLS,
    near: tuple[slice, slice] | None = None,
    ragged: bool = False,
    bleed: float = 0.0,
    corners: bool = True,
) -> FittedBoxes:
    """Fit oriented rectangles to the connected components (8-neighbour) of an occupancy grid.

    Args:
        occ: (H, W) bool, occupied cells of the workspace grid ``ws``.
        ws: the grid.
        hidden: (H, W) bool, cells that may be either (e.g. under the robot itself, which the map cannot see
            past): a rectangle may cover them or not.
        min_cells: components with fewer cells are left as cells.
        near: (rows, columns) window: components without a cell in it are left as cells (not fitted).
        ragged: on a map from sensors, whose box edges come out ragged by a cell (a surface seen within a voxel of
            a cell centre raises that cell): a rectangle may also cover free centres within one cell of its border
            (it is then larger than the map says there: safe), none deeper. False: exact (the simulator's render).
        bleed: with ``ragged``, m each rectangle is taken smaller on every side once it passed the checks (down
            to half its size): a fused map raises cells whose centre lies up to half a voxel beyond a surface's
            edge, so its boxes come out that much too large.
        corners: with ``ragged``, a free centre beside a component's outermost covered ones is first taken for
            the raggedness, not for the edge (``policy.ragged_corners``; off: it bounds the edge, as on an exact
            map, and as before 2026-12-24's seventh stop).
    Returns:
        :class:`FittedBoxes`; its ``within()``: ((N, 5) float64 rectangles (cx, cy, yaw, hx, hy), world frame,
        m / rad; (H, W) bool, the cells the rectangles stand for). A rectangle is kept only if it covers every
        cell centre of its component and no free (not hidden) one: it explains the map at the map's own
        resolution. Each rectangle's component is kept: fitted once on a large window, it gives any smaller
        window's answer (:meth:`FittedBoxes.within`).
    """
    from scipy.ndimage import binary_dilation, binary_erosion, find_objects, label

    occ = np.asarray(occ, dtype=bool)
    if occ.shape != ws.shape:
        raise ValueError(f"occupancy must be {ws.shape}, got {occ.shape}")
    seen = np.ones_like(occ) if hidden is None else ~np.asarray(hidden, dtype=bool)
    lab, n = label(occ, structure=np.ones((3, 3), bool))
    rects, labels = [], []
    H, W = occ.shape
    for i, sl in enumerate(find_objects(lab), start=1):
        v0, v1 = max(sl[0].start - RING, 0), min(sl[0].stop + RING, H)
        u0, u1 = max(sl[1].start - RING, 0), min(sl[1].stop + RING, W)
        comp = lab[v0:v1, u0:u1] == i
        if comp.sum() < min_cells:
            continue
        if near is not None and not (lab[near] == i).any():
            continue
        free = ~occ[v0:v1, u0:u1] & seen[v0:v1, u0:u1]
        ring = binary_dilation(comp, structure=np.ones((3, 3), bool), iterations=RING) & free
        vv, uu = np.meshgrid(np.arange(v0, v1), np.arange(u0, u1), indexing="ij")
        xy = ws.pix_to_world(np.stack([vv, uu], axis=-1))
        edge = comp & ~binary_erosion(comp, structure=np.ones((3, 3), bool))  # the extremes lie on the edge
        depth = ws.pixel - TOL_M if ragged else TOL_M
        # ragged: a free centre beside the outermost covered ones is first taken for the raggedness (a box turned
        # a few degrees, fitted square, whose corner reaches past that row: room 1160009's, 17 mm into a chosen
        # footprint), the edge put out to the free centres beyond; where that rectangle covers free centres deeper
        # than a cell, they bound it as on an exact map
        fit = _fit_yaw(xy[edge], xy[ring], ws.pixel, ragged)  # the yaw is the same whichever bounds the edges
        for beside in (False, True) if ragged and corners and fit is not None else (True,):
            rect = None if fit is None else _fit_edges(fit[0], fit[1], xy[ring], ws.pixel, beside)
            # the rectangle must cover exactly the component's centres in the window (no covered free cell;
            # ragged: none deeper than a cell inside)
            if rect is not None and not (
                np.any(comp & ~points_in_rect(xy, rect, TOL_M)) or np.any(free & points_in_rect(xy, rect, -depth))
            ):
                break
            rect = None
        if rect is None:
            continue
        if ragged and bleed > 0:
            rect = np.concatenate([rect[:3], np.maximum(rect[3:] - bleed, rect[3:] / 2)])
        rects.append(rect)
        labels.append(i)
    return FittedBoxes(np.array(rects, dtype=np.float64).reshape(-1, 5), np.array(labels, dtype=np.int64), lab)
