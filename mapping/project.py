"""Orthographic projection of the fused TSDF onto the workspace grid, with clutter removal.

Surface extraction runs on the voxel column through each cell centre (the grid is aligned so that every
cell centre is a column, see :class:`mapping.fusion.FusionParams`): going down the column, a *surface* is a
sign change of the TSDF from free (+, above) to occupied (-, below) between two observed voxels, placed by
linear interpolation. **The highest surface wins.** Reading the height at the cell centre (not the maximum
over the whole cell) keeps box edges where the truth puts them: a cell is occupied when its centre is.

Clutter removal, in order:

1. workspace crop: done before fusion on the depth images (:func:`mapping.fusion.crop_depth`: points outside
   the workspace box by more than ``crop_margin``, below ``z_min`` or above ``z_max`` are dropped) and here
   by the grid itself;
2. floor handling: a surface below ``floor_tol`` is the floor (height 0); a column whose only observations
   are free space down to the floor level is floor as well;
3. outlier removal: a surface that fewer than ``min_views`` cameras saw (TSDF weight = number of views),
   that more views *see through* than *see* (free-space check against the averaged depth images: TSDF
   averaging leaves such ghosts beside box walls, where views from one side call a voxel free and views
   from the other side call it occluded), or that stands more than ``speck_height`` above all but
   ``speck_support - 1`` of its 8 neighbours (a floating speck) is dropped, and the next surface below it
   in the same column is used (up to ``max_passes`` times);
4. single-cell holes with at least ``fill_min_neighbours`` known neighbours get the median neighbour height
   (and that neighbour's colour); everything else that was never seen stays unknown (``known = False``).
"""

from __future__ import annotations

import numpy as np

from vbm.common.config import ProjectParams
from vbm.mapping.orthomap import OrthoMap


def _crossings(tsdf: np.ndarray, weight: np.ndarray, p: ProjectParams) -> np.ndarray:
    """(Nz-1, H, W) bool: a surface between level k (below, <= 0) and k+1 (above, > 0)."""
    lo, hi = tsdf[:-1], tsdf[1:]
    with np.errstate(invalid="ignore"):
        return (
            (weight[:-1] >= p.min_views)
            & (weight[1:] >= p.min_views)
            & (lo <= 0)
            & (hi > 0)
            & ((hi - lo) <= p.max_step)
        )


def _top(cross: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Highest crossing level per column: (H, W) int64 level (-1 none), (H, W) bool any."""
    n = cross.shape[0]
    any_ = cross.any(axis=0)
    k = n - 1 - np.argmax(cross[::-1], axis=0)
    return np.where(any_, k, -1), any_


def _neighbour_stack(a: np.ndarray, fill) -> np.ndarray:
    """(8, H, W): the 8 neighbours of every cell (``fill`` outside the grid)."""
    H, W = a.shape
    pad = np.full((H + 2, W + 2), fill, dtype=a.dtype)
    pad[1:-1, 1:-1] = a
    out = []
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                out.append(pad[1 + dv : 1 + dv + H, 1 + du : 1 + du + W])
    return np.stack(out)


def free_space_votes(
    points: np.ndarray,
    views,
    extrinsics: dict,
    tol_abs: float,
    tol_rel: float,
    sem_k: float = 0.0,
    sigma: dict[str, float] | None = None,
    sigma_k: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """For world points (N, 3): how many views see through each point and how many see it.

    A view *sees through* a point when its depth at the point's pixel is more than ``tol`` beyond the
    point (the point lies in observed free space); it *sees* the point when the depth agrees within ``tol``
    (``tol = max(tol_abs, sigma_k * sigma[camera]) + tol_rel * z + sem_k * std / sqrt(count)``, m: the view's
    averaged depth is as good as its standard error, so views averaged over few frames vote more loosely; a view
    whose calibration states a 1-sigma of ``sigma[camera]`` m (:mod:`vbm.calib.uncertainty`) puts its points
    that far off, so it votes that loosely). Views that see something in front of the point (occlusion) or have
    no depth there do not vote.
    """
    n = len(points)
    through = np.zeros(n, np.int32)
    seen = np.zeros(n, np.int32)
    for v in views:
        T = extrinsics[v.camera_id]
        pc = (points - T[:3, 3]) @ T[:3, :3]
        z = pc[:, 2]
        front = z > 0.05
        zs = np.where(front, z, 1.0)
        intr = v.intrinsics
        u = np.rint(intr.fx * pc[:, 0] / zs + intr.cx).astype(np.int64)
        r = np.rint(intr.fy * pc[:, 1] / zs + intr.cy).astype(np.int64)
        ins = front & (u >= 0) & (u < intr.width) & (r >= 0) & (r < intr.height)
        d = np.zeros(n, np.float32)
        d[ins] = v.depth[r[ins], u[ins]]
        ok = ins & (d > 0)
        tol = max(tol_abs, sigma_k * (sigma or {}).get(v.camera_id, 0.0)) + tol_rel * z
        if sem_k > 0:
            sem = np.zeros(n, np.float32)
            cnt = np.maximum(v.count[r[ins], u[ins]], 1)
            sem[ins] = v.std[r[ins], u[ins]] / np.sqrt(cnt)
            tol = tol + sem_k * sem
        through += ok & (d > z + tol)
        seen += ok & (np.abs(d - z) <= tol)
    return through, seen


def _seen_through(fused, any_: np.ndarray, h: np.ndarray, centres: np.ndarray, p: ProjectParams, sigma) -> np.ndarray:
    """(H, W) bool: the free-space check. A raised surface (height ``h`` where ``any_``, above ``floor_tol``) that
    more views see through than see is a fusion artefact (:func:`free_space_votes`; ``centres`` (H, W, 2) the
    cell centres, m)."""
    drop = np.zeros(h.shape, bool)
    vv, uu = np.nonzero(any_ & (h > p.floor_tol))
    pts = np.column_stack([centres[vv, uu], h[vv, uu]])
    through, seen = free_space_votes(
        pts, fused.views, fused.extrinsics, p.carve_tol_abs, p.carve_tol_rel, p.carve_sem_k, sigma, p.carve_sigma_k
    )
    bad = through > seen
    drop[vv[bad], uu[bad]] = True
    return drop


def project_fused(
    fused, params: ProjectParams | None = None, sigma: dict[str, float] | None = None
) -> tuple[OrthoMap, dict]:
    """Ortho map of a :class:`mapping.fusion.Fused` TSDF. ``sigma``: each camera's stated 1-sigma (m), which
    loosens its free-space votes (``ProjectParams.carve_sigma_k``, :func:`free_space_votes`).

    Returns:
        the OrthoMap (unknown cells: known False, height 0, black) and counts of what clutter removal did.
    """
    p = params or ProjectParams()
    ws = fused.ws
    H, W = ws.shape
    z, tsdf, weight, colour_of = fused.columns()
    vx = fused.voxel
    cross = _crossings(tsdf, weight, p)
    rows, cols = np.mgrid[0:H, 0:W]
    centres = ws.cell_centres()
    info = {"specks_removed": 0, "carved": 0, "holes_filled": 0}

    def surface(k: np.ndarray, any_: np.ndarray):
        kk = np.maximum(k, 0)
        lo = tsdf[kk, rows, cols]
        hi = tsdf[kk + 1, rows, cols]
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(any_, -lo / (hi - lo), 0.0)
        h = z[kk] + vx * frac
        return np.where(any_, h, 0.0), np.where(frac > 0.5, kk + 1, kk)

    k, any_ = _top(cross)
    h, near = surface(k, any_)
    for _ in range(p.max_passes):
        drop = _seen_through(fused, any_, h, centres, p, sigma) if fused.views and p.carve else np.zeros((H, W), bool)
        info["carved"] += int(drop.sum())
        # outlier removal: raised specks without neighbour support
        nb = _neighbour_stack(np.where(any_, h, np.nan), np.nan)
        with np.errstate(invalid="ignore"):
            support = (np.abs(nb - h[None]) <= p.speck_height).sum(0)
            lower = (nb < h[None] - p.speck_height).sum(0)
        speck = any_ & ~drop & (h > p.floor_tol) & (support < p.speck_support) & (lower > 0)
        info["specks_removed"] += int(speck.sum())
        drop |= speck
        if not drop.any():
            break
        vv, uu = np.nonzero(drop)
        cross[k[vv, uu], vv, uu] = False
        k, any_ = _top(cross)
        h, near = surface(k, any_)
    c = colour_of(near, rows, cols)
    known = any_.copy()
    # floor handling
    h = np.where(h < p.floor_tol, 0.0, h)
    h = np.clip(h, 0.0, ws.z_max)
    # single-cell holes
    nb_known = _neighbour_stack(known, False)
    hole = ~known & (nb_known.sum(0) >= p.fill_min_neighbours)
    if hole.any():
        nb_h = _neighbour_stack(np.where(known, h, np.nan), np.nan)[:, hole]
        med = np.sort(np.where(np.isnan(nb_h), np.inf, nb_h), axis=0)
        cnt = np.isfinite(nb_h).sum(0)
        med = med[(cnt - 1) // 2, np.arange(nb_h.shape[1])]
        pick = np.argmin(np.where(np.isnan(nb_h), np.inf, np.abs(nb_h - med[None])), axis=0)
        offs = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1) if dv or du]
        vv, uu = np.nonzero(hole)
        sv = vv + np.array([offs[i][0] for i in pick])
        su = uu + np.array([offs[i][1] for i in pick])
        h[vv, uu] = h[sv, su]
        c[vv, uu] = c[sv, su]
        known[vv, uu] = True
        info["holes_filled"] = int(hole.sum())
    rgb = np.where(known[..., None], np.clip(c + 0.5, 0, 255), 0).astype(np.uint8)
    h = np.where(known, h, 0.0).astype(np.float32)
    info["known_fraction"] = float(known.mean())
    return OrthoMap(rgb=rgb, height=h, known=known, workspace=ws), info
