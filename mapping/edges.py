"""Edge points: the averaged views' points by the borders of the map's raised cells, where a box's edge lies.

A map cell says only whether a surface covers its centre, and a fused surface raises cells up to half a voxel past
a box's edge, so rectangles fitted to the raised cells put their edges 7 mm out at the median and 15 mm at the
90th percentile (camera maps, 40 rooms; ``BENCHMARKS.md``, issue 27). The views' own points say more: a box's
top is a plane of points up to its edge, blurred by the depth noise (about 3 mm across on the averaged views)
and by the renderer's or sensor's edge pixels. The extreme point of that blur lies 7-9 mm out, but the blur's
middle is the edge: with the interior's point density known, the points beyond a line well inside the top put
the edge at its middle (:func:`vbm.policy.boxes.refine_edges`; on 4 camera-map rooms 2.1 mm out at the
median, the 1 mm margin included, -2.3 to +4.9 mm over the 42 of 52 sides moved). Every map source from sensors
may attach these points (``OrthoMap.edge_points``): the camera path keeps every second pixel's point (u and v) above
``OBSTACLE_HEIGHT`` in the cells within ``band`` cells of a border between raised and other cells
(:func:`edge_points`).

Frames: world, metres (z above the floor); cells as on every :class:`~vbm.common.workspace.Workspace`.
"""

from __future__ import annotations

import numpy as np

from vbm.common.workspace import Workspace
from vbm.mapping.fusion import views_points
from vbm.mapping.orthomap import OBSTACLE_HEIGHT, OrthoMap

EDGE_STRIDE = 2  # every 2nd pixel in u and v (a quarter of the points: 35-66k a room, 4 rooms measured)
EDGE_BAND = 3  # cells either side of a raised cell's border whose points are kept (a side's interior reference
# lies 2.5-5 cm inside its fitted edge, the blur reaches 2 cm out)


def border_band(om: OrthoMap, band: int = EDGE_BAND) -> np.ndarray:
    """(H, W) bool: the cells within ``band`` cells (8-neighbour steps) of a raised cell (known, higher than
    ``OBSTACLE_HEIGHT``) that borders a cell that is not raised."""
    from scipy.ndimage import binary_dilation, binary_erosion

    raised = om.known & (om.height > OBSTACLE_HEIGHT)
    ring = np.ones((3, 3), bool)
    border = raised & ~binary_erosion(raised, structure=ring, border_value=1)
    if not border.any() or band <= 0:
        return border
    return binary_dilation(border, structure=ring, iterations=band)


def edge_points_from(points: np.ndarray, om: OrthoMap, band: int = EDGE_BAND) -> np.ndarray:
    """(N, 3) world points (m; NaN rows dropped) -> the (M, 3) float32 of them above ``OBSTACLE_HEIGHT`` whose
    cell of ``om``'s grid lies in :func:`border_band`, sorted by y from the map's +y edge down (its rows' order:
    the planner takes a box's points by rows; ties in the order given)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1) & (p[:, 2] > OBSTACLE_HEIGHT)]
    ws: Workspace = om.workspace
    vu = ws.world_to_pix(p[:, :2])
    ok = ws.inside(vu)
    keep = np.zeros(len(p), bool)
    keep[ok] = border_band(om, band)[vu[ok, 0], vu[ok, 1]]
    p = p[keep].astype(np.float32)
    return np.ascontiguousarray(p[np.argsort(-p[:, 1], kind="stable")])


def edge_points(
    views, extrinsics: dict[str, np.ndarray], om: OrthoMap, band: int = EDGE_BAND, stride: int = EDGE_STRIDE
) -> np.ndarray:
    """The edge points of averaged views (:class:`vbm.mapping.average.AveragedView`, undistorted) on the map they
    made: every ``stride``-th valid depth pixel (in u and v) back-projected
    (:func:`vbm.mapping.fusion.views_points`), then :func:`edge_points_from`. (M, 3) float32, world, m."""
    return edge_points_from(views_points(views, extrinsics, stride), om, band)
