"""The fine layer: the room's occupancy on cells a few millimetres wide, for the footprint check's edges.

The planner's grid has 3 cm cells, and a cell says only whether its centre is covered. Along an edge square to
the grid the map cannot place a box's edge closer than the gap between its last covered centre and the next
free one (a whole cell), so the footprint check must keep 3/4 of a cell away from it (:mod:`vbm.policy.boxes`).
The cheapest pose hugs that edge within 1-5 mm (a table square to the room, 30 scenes: in each of the 6 lost,
the footprint check turned down every success pose the reach check kept). Every map source can attach this layer
(``OrthoMap.fine``) over the whole workspace, made from the same data as the map: the simulator rasterises its
boxes (:func:`fine_from_rects`), the camera path its averaged views' points (:func:`fine_from_points`). The
planner re-tests the poses the 3 cm check turned down against it (:func:`vbm.policy.fine_check.fine_clear`).

States: free (a surface at most ``OBSTACLE_HEIGHT`` high), occupied (higher), unknown (nothing seen: counted as
occupied by every check).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from vbm.common.geometry import points_in_rect
from vbm.common.workspace import Workspace
from vbm.mapping.fusion import views_points
from vbm.mapping.orthomap import OBSTACLE_HEIGHT

FINE_PIXEL = 0.0025  # m: the layer's cell edge (a whole number of them in the map's cell)
FREE, OCCUPIED, UNKNOWN = 0, 255, 128  # the layer's cell states (as a mono8 image: free black, occupied white)
EPS = 1e-9  # a centre on a query's edge is inside it (as vbm.common.geometry.points_in_rect has it)


def sat(a: np.ndarray) -> np.ndarray:
    """(h, w) bool -> (h + 1, w + 1) int32 summed-area table: ``S[i, j]`` = the count in ``a[:i, :j]``."""
    s = np.zeros((a.shape[0] + 1, a.shape[1] + 1), np.int32)
    s[1:, 1:] = a
    np.cumsum(s, axis=1, out=s)
    np.cumsum(s, axis=0, out=s)
    return s


def count(s: np.ndarray, i_lo: np.ndarray, i_hi: np.ndarray, j_lo: np.ndarray, j_hi: np.ndarray) -> np.ndarray:
    """Counts in the index boxes ``[i_lo, i_hi] x [j_lo, j_hi]`` (float bounds, ends included, clipped) of the
    table ``s`` (:func:`sat`): (N,) int."""
    h, w = s.shape[0] - 1, s.shape[1] - 1
    i0 = np.clip(np.ceil(i_lo - EPS), 0, h).astype(np.int64)
    i1 = np.clip(np.floor(i_hi + EPS) + 1, 0, h).astype(np.int64)
    j0 = np.clip(np.ceil(j_lo - EPS), 0, w).astype(np.int64)
    j1 = np.clip(np.floor(j_hi + EPS) + 1, 0, w).astype(np.int64)
    n = s[i1, j1] - s[i0, j1] - s[i1, j0] + s[i0, j0]
    return np.where((i1 > i0) & (j1 > j0), n, 0)


def diagonal_tables(blocked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) bool -> the layer on its diagonals ``p = u - v + h - 1`` and ``q = u + v``, one :func:`sat` per
    parity ``c`` of ``q`` (``p`` then has the parity of ``c + h - 1``), indexed ``[p // 2, q // 2]``: two
    (n + 1, n + 1) int32 tables, n = (h + w) // 2 + 1."""
    h, w = blocked.shape
    n = (h + w) // 2 + 1
    out = []
    v, u = np.nonzero(blocked)
    p, q = u - v + h - 1, u + v
    for c in (0, 1):
        d = np.zeros((n, n), bool)
        m = q % 2 == c
        d[p[m] // 2, q[m] // 2] = True
        out.append(sat(d))
    return out[0], out[1]


def count_diagonal(tables: tuple[np.ndarray, np.ndarray], h: int, p_lo, p_hi, q_lo, q_hi) -> np.ndarray:
    """Counts of blocked centres with ``p`` in [p_lo, p_hi] and ``q`` in [q_lo, q_hi] ((N,) float bounds, ends
    included) on :func:`diagonal_tables` of a layer ``h`` rows high: (N,) int."""
    out = 0
    for c, s in enumerate(tables):
        pc = (c + h - 1) % 2  # the parity of p on this table
        out = out + count(s, (p_lo - pc) / 2, (p_hi - pc) / 2, (q_lo - c) / 2, (q_hi - c) / 2)
    return out


@dataclass(frozen=True)
class FineTables:
    """Summed-area tables of a fine layer's blocked cells: ``square`` along the grid (:func:`sat`), ``diagonal``
    along its diagonals (:func:`diagonal_tables`); counts in boxes of either in O(1) (:func:`count`,
    :func:`count_diagonal`)."""

    square: np.ndarray
    diagonal: tuple[np.ndarray, np.ndarray]


class FineLayerError(ValueError):
    """A fine layer has the wrong shape, dtype, values or grid."""


@dataclass
class FineLayer:
    """Occupancy of the map's workspace on finer cells.

    Attributes:
        state: (h, w) uint8, ``FREE`` / ``OCCUPIED`` / ``UNKNOWN`` per cell (h, w = workspace.shape).
        workspace: the map's bounds on ``FINE_PIXEL`` (or other) cells.
    """

    state: np.ndarray
    workspace: Workspace

    def __post_init__(self) -> None:
        s = np.asarray(self.state)
        if s.shape != self.workspace.shape or s.dtype != np.uint8:
            raise FineLayerError(f"state must be {self.workspace.shape} uint8, got {s.shape} {s.dtype}")
        bad = (s != FREE) & (s != OCCUPIED) & (s != UNKNOWN)
        if bad.any():
            raise FineLayerError(f"state holds {int(bad.sum())} cells that are not {FREE}, {OCCUPIED} or {UNKNOWN}")
        self.state = s.copy()
        self.state.flags.writeable = False  # the tables are made from it once

    @property
    def blocked(self) -> np.ndarray:
        """(h, w) bool: occupied or unknown (what a footprint must not cover)."""
        return self.state != FREE

    @cached_property
    def tables(self) -> FineTables:
        """The :class:`FineTables` of :attr:`blocked`, made on first use and kept (about 0.15 s for a 4.8 m room on
        2.5 mm cells, 44 MB: map sources, saved maps and replays make them with the layer, so a plan does not
        wait)."""
        b = self.blocked
        return FineTables(sat(b), diagonal_tables(b))

    @property
    def occupied(self) -> np.ndarray:
        """(h, w) bool: occupied cells only (a surface seen above ``OBSTACLE_HEIGHT``)."""
        return self.state == OCCUPIED

    @cached_property
    def occupied_tables(self) -> FineTables:
        """The :class:`FineTables` of :attr:`occupied` (the veto's: a pose the map's own cells kept is turned down
        only for what was seen there); :attr:`tables` themselves on a layer with no unknown cell."""
        if not (self.state == UNKNOWN).any():
            return self.tables
        o = self.occupied
        return FineTables(sat(o), diagonal_tables(o))

    def with_tables(self) -> FineLayer:
        """This layer, its :attr:`tables` and :attr:`occupied_tables` made now (a map source's last step)."""
        _ = self.tables, self.occupied_tables
        return self

    def check_grid(self, ws: Workspace) -> None:
        """Raise :class:`FineLayerError` unless this layer covers ``ws``'s bounds on cells that divide its own."""
        f = self.workspace
        same = all(abs(getattr(f, k) - getattr(ws, k)) < 1e-9 for k in ("x_min", "x_max", "y_min", "y_max"))
        ratio = ws.pixel / f.pixel
        if not same:
            raise FineLayerError("the fine layer must cover the map's workspace exactly")
        if f.pixel >= ws.pixel or abs(ratio - round(ratio)) > 1e-6:
            raise FineLayerError(f"the fine layer's cells ({f.pixel} m) must divide the map's ({ws.pixel} m)")


def occupied_cells(layer: FineLayer, ws: Workspace) -> np.ndarray:
    """(H, W) bool: the cells of the map's grid ``ws`` whose square holds an occupied cell of ``layer`` (a layer
    of the same bounds on cells that divide ``ws``'s: :meth:`FineLayer.check_grid`), counted on its
    :attr:`FineLayer.occupied_tables`. The grid's cells that any seen surface above ``OBSTACLE_HEIGHT`` reaches
    into, not only those whose centre it covers: the conservative raster a navigation costmap takes (the
    simulator's true occupancy is the cells a box's footprint overlaps)."""
    layer.check_grid(ws)
    r = int(round(ws.pixel / layer.workspace.pixel))
    s = layer.occupied_tables.square[::r, ::r]  # (H + 1, W + 1): the table at every map cell's corner
    return (s[1:, 1:] - s[:-1, 1:] - s[1:, :-1] + s[:-1, :-1]) > 0


def fine_workspace(ws: Workspace, pixel: float = FINE_PIXEL) -> Workspace:
    """``ws``'s bounds on ``pixel`` m cells (``pixel`` must divide ``ws.pixel``)."""
    ratio = ws.pixel / pixel
    if not (pixel > 0 and abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 2):
        raise FineLayerError(f"a fine cell ({pixel} m) must divide the map's cell ({ws.pixel} m) at least twice")
    return ws.model_copy(update={"pixel": float(pixel)})


def fine_from_rects(ws: Workspace, rects: np.ndarray, heights: np.ndarray) -> FineLayer:
    """The layer of a room of boxes, every cell known (the simulator's exact render).

    Args:
        ws: the layer's workspace (:func:`fine_workspace`).
        rects: (N, 5) float boxes (cx, cy, yaw, hx, hy), world frame, m / rad.
        heights: (N,) float their tops, m; a box at most ``OBSTACLE_HEIGHT`` high leaves its cells free.
    """
    state = np.zeros(ws.shape, np.uint8)
    for rect, h in zip(np.asarray(rects, float).reshape(-1, 5), np.asarray(heights, float).reshape(-1), strict=True):
        if h <= OBSTACLE_HEIGHT:
            continue
        r = float(np.hypot(rect[3], rect[4]))  # the box's bounding square on the grid, then the exact test
        (v0, u0), (v1, u1) = ws.world_to_pix(np.array([[rect[0] - r, rect[1] + r], [rect[0] + r, rect[1] - r]]))
        v0, u0 = max(int(v0), 0), max(int(u0), 0)
        v1, u1 = min(int(v1) + 1, ws.height), min(int(u1) + 1, ws.width)
        if v0 >= v1 or u0 >= u1:
            continue
        vv, uu = np.meshgrid(np.arange(v0, v1), np.arange(u0, u1), indexing="ij")
        inside = points_in_rect(ws.pix_to_world(np.stack([vv, uu], axis=-1)), rect)
        state[v0:v1, u0:u1][inside] = OCCUPIED
    return FineLayer(state, ws)


def fine_from_points(points: np.ndarray, ws: Workspace) -> FineLayer:
    """The layer from world points (the camera path's averaged views, back-projected): a cell with no point is
    unknown, else occupied when its highest point is above ``OBSTACLE_HEIGHT``.

    Args:
        points: (N, 3) float world points, m (z above the floor); NaN rows and points off the grid are dropped.
        ws: the layer's workspace (:func:`fine_workspace`).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    vu = ws.world_to_pix(p[:, :2])
    ok = ws.inside(vu)
    flat, n = vu[ok, 0] * ws.width + vu[ok, 1], ws.height * ws.width
    seen = np.bincount(flat, minlength=n) > 0
    high = np.bincount(flat[p[ok, 2] > OBSTACLE_HEIGHT], minlength=n) > 0
    state = np.where(high, OCCUPIED, np.where(seen, FREE, UNKNOWN)).astype(np.uint8)
    return FineLayer(state.reshape(ws.shape), ws)


def fine_from_views(views, extrinsics: dict[str, np.ndarray], ws: Workspace) -> FineLayer:
    """The layer from averaged camera views (:class:`vbm.mapping.average.AveragedView`): every valid depth pixel
    back-projected with its camera's T_world_camera (views without one are left out), then
    :func:`fine_from_points`."""
    return fine_from_points(views_points(views, extrinsics), ws)
