"""The detail crop: a finer ortho map of the few decimetres around the object.

The workspace grid's 3 cm cells put the object's position up to a cell off (the centroid of its cells: 4 mm
median, 8 mm at the 95th percentile), and the base poses that reach it best lie on the border of the arm's
reach. So every map source may attach a second, small :class:`~vbm.mapping.orthomap.OrthoMap`
(``OrthoMap.detail``) around the object, on 5 mm cells (``DETAIL_PIXEL``), made from the same data the map
was made from: the camera path rasterises the averaged views' points into it (:func:`detail_from_points`),
the simulator renders it. Planners that find the object find it there (:func:`vbm.policy.nbs_map.find_cube`).

The object is the green one (:func:`object_cells`, the colour rule used everywhere).
"""

from __future__ import annotations

import numpy as np

from vbm.common.workspace import Workspace
from vbm.mapping.fusion import backproject
from vbm.mapping.orthomap import OrthoMap

DETAIL_PIXEL = 0.005  # m: the crop's cell edge
DETAIL_HALF = 0.12  # m: half the crop's side (the object's half diagonal, 5.3 cm, plus its coarse error, twice)
OBJECT_MIN_HEIGHT = 0.2  # m: the object stands on a table, above the floor clutter


def is_object_colour(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours -> (...) bool, True for the object's green (G > 120 and 60 above R and B)."""
    c = np.asarray(rgb).astype(np.int16)
    return (c[..., 1] > 120) & (c[..., 1] > c[..., 0] + 60) & (c[..., 1] > c[..., 2] + 60)


def object_cells(om: OrthoMap, min_height: float = OBJECT_MIN_HEIGHT) -> np.ndarray:
    """(H, W) bool: the known cells of ``om`` that show the object (green, above ``min_height`` m)."""
    return is_object_colour(om.rgb) & om.known & (om.height > min_height)


def detail_window(
    om: OrthoMap, pixel: float = DETAIL_PIXEL, half: float = DETAIL_HALF, min_height: float = OBJECT_MIN_HEIGHT
) -> Workspace | None:
    """The crop's workspace: a square of side ``2 * half`` m on ``pixel`` m cells, centred (to a whole cell) on
    the object's cells of ``om`` and moved to lie inside ``om``'s workspace. None when ``om`` shows no object.

    Args:
        om: the coarse map (any workspace).
    Returns:
        a Workspace with the coarse one's ``z_max`` and ``n_rot``, or None.
    """
    if not (pixel > 0 and half >= pixel):
        raise ValueError(f"need pixel > 0 and half >= pixel, got pixel={pixel}, half={half}")
    cells = object_cells(om, min_height)
    if not cells.any():
        return None
    ws = om.workspace
    c = ws.pix_to_world(np.argwhere(cells)).mean(axis=0)
    n = int(round(half / pixel))
    side = 2 * n * pixel
    if side > min(ws.x_max - ws.x_min, ws.y_max - ws.y_min):
        return None
    lo = np.round((c - n * pixel) / pixel) * pixel
    lo[0] = min(max(lo[0], ws.x_min), ws.x_max - side)
    lo[1] = min(max(lo[1], ws.y_min), ws.y_max - side)
    x0, y0 = (float(v) for v in lo)
    return Workspace(x_min=x0, x_max=x0 + side, y_min=y0, y_max=y0 + side, pixel=pixel, z_max=ws.z_max, n_rot=ws.n_rot)


def detail_from_points(points: np.ndarray, colours: np.ndarray, ws: Workspace) -> OrthoMap:
    """Rasterise world points into an ortho map on ``ws``: each cell takes its highest point (height, colour).

    Args:
        points: (N, 3) float world points, m (z above the floor).
        colours: (N, 3) uint8 their colours.
        ws: the crop's workspace (:func:`detail_window`).
    Returns:
        OrthoMap on ``ws``: cells with no point are unknown (height 0, black); heights clipped to [0, z_max].
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colours = np.asarray(colours).reshape(-1, 3)
    if len(points) != len(colours):
        raise ValueError(f"{len(points)} points but {len(colours)} colours")
    H, W = ws.shape
    vu = ws.world_to_pix(points[:, :2])
    ok = ws.inside(vu) & np.isfinite(points).all(axis=1)
    vu, z, col = vu[ok], np.clip(points[ok, 2], 0.0, ws.z_max), colours[ok].astype(np.uint8)
    flat = vu[:, 0] * W + vu[:, 1]
    # highest point per cell: sort by (cell, height) and keep each cell's last
    order = np.lexsort((z, flat))
    flat, z, col = flat[order], z[order], col[order]
    last = np.flatnonzero(np.r_[flat[1:] != flat[:-1], True]) if len(flat) else np.zeros(0, np.int64)
    height = np.zeros(H * W, np.float32)
    rgb = np.zeros((H * W, 3), np.uint8)
    known = np.zeros(H * W, bool)
    height[flat[last]] = z[last]
    rgb[flat[last]] = col[last]
    known[flat[last]] = True
    return OrthoMap(rgb.reshape(H, W, 3), height.reshape(H, W), known.reshape(H, W), ws)


def detail_from_views(views, extrinsics: dict[str, np.ndarray], ws: Workspace) -> OrthoMap:
    """The crop from averaged camera views: every valid depth pixel back-projected to the world
    (:func:`vbm.mapping.fusion.backproject`) and rasterised by :func:`detail_from_points`.

    Args:
        views: :class:`vbm.mapping.average.AveragedView` s (depth (H, W) float32 m, rgb (H, W, 3) uint8).
        extrinsics: camera id -> (4, 4) T_world_camera; views without one are left out.
        ws: the crop's workspace.
    """
    pts, cols = [np.zeros((0, 3))], [np.zeros((0, 3), np.uint8)]
    for v in views:
        T = extrinsics.get(v.camera_id)
        if T is None:
            continue
        p, flat = backproject(v.depth, v.intrinsics, np.asarray(T, dtype=np.float64))
        inside = ws.contains_xy(p[:, :2])  # a coarse cut; detail_from_points keeps the cells' own points
        pts.append(p[inside])
        cols.append(v.rgb.reshape(-1, 3)[flat[inside]])
    return detail_from_points(np.concatenate(pts), np.concatenate(cols), ws)
