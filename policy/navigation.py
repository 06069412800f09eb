"""Navigation cost on the workspace grid: occupancy -> inflated costmap -> 8-connected shortest paths.

* Costmap: free cells whose centre is closer than ``base.inscribed_radius - pixel`` (the robot description)
  to an occupied cell centre are lethal (the robot's centre cannot be there: its inscribed circle would
  overlap an obstacle; one pixel of slack absorbs the rasterisation). Cells outside the grid are not traversable.
* Paths: 8-connected, edge lengths ``pixel`` and ``pixel * sqrt(2)``, a diagonal step only where both
  side cells are free (no corner cutting). Path length in metres, orientation ignored.
* One Dijkstra pass (scipy.sparse.csgraph) gives the cost from the robot to every cell at once;
  A* (networkx, octile heuristic) gives the same number for one goal at a time (the paper's way).
* Ranking candidates by path cost, ties broken by the smaller turn from the robot's yaw: :func:`rank_by_cost`
  (every planner that ranks by cost uses it: ``nbs``, ``nbs-map``, the baselines, ``hybrid``).

The occupancy comes from an ortho map on the robot (:mod:`vbm.policy.hybrid`, :mod:`vbm.policy.nbs_map`)
or from the simulator's true boxes (``vbm.sim.world.navigation``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from vbm.common.geometry import wrap_angle
from vbm.common.robot_description import active_robot
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace


def costmap_from_occupancy(
    occ: np.ndarray, ws: Workspace = DEFAULT_WORKSPACE, radius: float | None = None
) -> np.ndarray:
    """(H, W) bool occupancy -> (H, W) bool traversable (free and at least ``radius - pixel`` from obstacles;
    ``radius`` None: the robot's ``base.inscribed_radius``)."""
    radius = active_robot().base.inscribed_radius if radius is None else radius
    return _traversable(occ, ws.pixel, radius)


def _traversable(occ: np.ndarray, pixel: float, radius: float) -> np.ndarray:
    from scipy.ndimage import distance_transform_edt

    if not occ.any():
        return np.ones_like(occ, dtype=bool)
    return distance_transform_edt(~occ, sampling=pixel) >= radius - pixel


def path_costs(occ: np.ndarray, pixel: float, radius: float, start_vu: tuple[int, int]) -> np.ndarray:
    """(H, W) float64 path length in m from the cell ``start_vu`` (row, column) to every cell of the (H, W) bool
    occupancy ``occ`` (cell edge ``pixel`` m): its costmap for an inscribed ``radius`` m (as
    :func:`costmap_from_occupancy`), the start cell traversable whatever the costmap says (the robot stands where
    it stands), one Dijkstra pass (inf: unreachable, or a start off the grid). The one function the map-made
    costmap runs, in the planner's thread or in :mod:`vbm.policy.path_worker`'s process."""
    free = _traversable(occ, pixel, radius)
    v, u = (int(i) for i in start_vu)
    if 0 <= v < free.shape[0] and 0 <= u < free.shape[1]:
        free[v, u] = True
    return NavGraph.build(free, pixel).dijkstra((v, u))


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@lru_cache(maxsize=8)
def _grid_slots(H: int, W: int, pixel: float) -> tuple[np.ndarray, np.ndarray]:
    """((H*W, 8) int64 column, (H*W, 8) float64 length in m) of every cell's 8 neighbour slots on an (H, W)
    grid, in row-major order of :data:`_NEIGHBOURS` (= increasing column); read-only, made once per grid."""
    idx = np.arange(H * W).reshape(H, W)
    cols = np.stack([(idx + dv * W + du).ravel() for dv, du in _NEIGHBOURS], axis=1)
    step = np.array([pixel * (math.sqrt(2.0) if dv and du else 1.0) for dv, du in _NEIGHBOURS])
    lengths = np.ascontiguousarray(np.broadcast_to(step, cols.shape))
    for a in (cols, lengths):
        a.flags.writeable = False
    return cols, lengths


@dataclass
class NavGraph:
    """8-connected grid graph of the traversable cells."""

    free: np.ndarray  # (H, W) bool
    pixel: float
    matrix: object  # scipy.sparse.csr_matrix (H*W, H*W)

    @staticmethod
    def build(free: np.ndarray, pixel: float) -> NavGraph:
        """The graph of an (H, W) bool traversable grid (edges as in the module doc), as a CSR matrix built
        directly: every cell's 8 neighbour slots in increasing column order, the missing edges dropped (the
        slots' columns and lengths are the grid's alone: :func:`_grid_slots`)."""
        from scipy.sparse import csr_matrix

        H, W = free.shape
        pad = np.zeros((H + 2, W + 2), dtype=bool)
        pad[1:-1, 1:-1] = free
        ok = np.empty((len(_NEIGHBOURS), H, W), dtype=bool)  # one contiguous plane per offset
        for plane, (dv, du) in zip(ok, _NEIGHBOURS, strict=True):
            np.logical_and(free, pad[1 + dv : 1 + dv + H, 1 + du : 1 + du + W], out=plane)
            if dv and du:  # diagonal: both side cells must be free
                plane &= pad[1 + dv : 1 + dv + H, 1 : 1 + W]
                plane &= pad[1 : 1 + H, 1 + du : 1 + du + W]
        planes = ok.reshape(len(_NEIGHBOURS), H * W)
        indptr = np.zeros(H * W + 1, dtype=np.int64)
        np.cumsum(planes.sum(axis=0, dtype=np.int64), out=indptr[1:])
        ok = np.ascontiguousarray(planes.T)  # (H*W, 8): a cell's slots in row-major order of the offsets
        cols, lengths = _grid_slots(H, W, float(pixel))
        m = csr_matrix((lengths[ok], cols[ok], indptr), shape=(H * W, H * W))
        return NavGraph(free=free, pixel=pixel, matrix=m)

    def dijkstra(self, start_vu: tuple[int, int]) -> np.ndarray:
        """(H, W) float64 path length in m from ``start_vu`` to every cell (inf where unreachable)."""
        from scipy.sparse.csgraph import dijkstra

        H, W = self.free.shape
        v, u = start_vu
        if not (0 <= v < H and 0 <= u < W) or not self.free[v, u]:
            return np.full((H, W), np.inf)
        # the matrix holds every edge both ways: as a directed graph it is the same graph (the same distances,
        # each the least over a cell's neighbours), without scipy making the undirected one (1.4 ms of 4.8)
        d = dijkstra(self.matrix, directed=True, indices=v * W + u)
        return d.reshape(H, W)

    def nx_graph(self):
        """The same graph as a networkx.Graph (built lazily, for A*)."""
        if getattr(self, "_nx", None) is None:
            import networkx as nx

            coo = self.matrix.tocoo()
            keep = coo.row < coo.col
            g = nx.Graph()
            g.add_weighted_edges_from(
                zip(coo.row[keep].tolist(), coo.col[keep].tolist(), coo.data[keep].tolist(), strict=True)
            )
            self._nx = g
        return self._nx

    def astar(self, start_vu: tuple[int, int], goal_vu: tuple[int, int]) -> float:
        """A* path length in m (inf if no path), octile-distance heuristic (admissible, consistent)."""
        import networkx as nx

        H, W = self.free.shape
        s = start_vu[0] * W + start_vu[1]
        g = goal_vu[0] * W + goal_vu[1]
        if not self.free[start_vu] or not self.free[goal_vu]:
            return math.inf
        px = self.pixel
        r2 = math.sqrt(2.0) - 1.0

        def h(a: int, b: int) -> float:
            dv, du = abs(a // W - b // W), abs(a % W - b % W)
            return px * (max(dv, du) + r2 * min(dv, du))

        try:
            return float(nx.astar_path_length(self.nx_graph(), s, g, heuristic=h, weight="weight"))
        except (nx.NetworkXNoPath, nx.NodeNotFound):
            return math.inf


COST_TIE_M = 1e-9  # m: path costs this close are a tie, broken by the smaller turn
RANK_TIES = ("rounded", "window", "exact")


def rank_by_cost(
    cost: np.ndarray,
    k: np.ndarray | None,
    robot_yaw: float,
    ws: Workspace | None,
    n: int | None = None,
    ties: str = "rounded",
) -> np.ndarray:
    """Candidates best first: (M,) int64 indices into the (N,) path costs ``cost`` (m; entries that are not
    finite are left out), at most ``n`` (None: all). The lowest cost comes first; a tie goes to the smaller turn
    ``|wrap_angle(ws.bin_to_yaw(k) - robot_yaw)|`` (rad; ``k``: (N,) the candidates' yaw bins), then to the
    lower index. ``ties`` says which costs tie:

    * ``"rounded"``: costs equal once rounded to ``COST_TIE_M`` (``np.round(cost * 1e9)``), at every place
      (``nbs``, ``nbs-map``: their whole ranking).
    * ``"window"``: for the first place only, every cost within ``COST_TIE_M`` of the lowest; the others follow
      by exact cost, then index (the one choice of the baselines PBS / NBS and of ``hybrid``).
    * ``"exact"``: exact cost, then index; no turn (``k``, ``robot_yaw``, ``ws`` unused: may be None).
    """
    if ties not in RANK_TIES:
        raise ValueError(f"ties must be one of {RANK_TIES}, got {ties!r}")
    cost = np.asarray(cost)
    idx = np.flatnonzero(np.isfinite(cost))
    c = cost[idx]
    if ties == "exact" or len(idx) == 0:
        return idx[np.argsort(c, kind="stable")][:n]
    k = np.asarray(k)
    if ties == "rounded":
        turn = np.abs(wrap_angle(ws.bin_to_yaw(k[idx]) - robot_yaw))
        return idx[np.lexsort((np.arange(len(idx)), turn, np.round(c * 1e9)))][:n]
    tie = np.flatnonzero(c <= c.min() + COST_TIE_M)
    turn = np.abs(wrap_angle(ws.bin_to_yaw(k[idx[tie]]) - robot_yaw))
    first = tie[int(np.argmin(turn))]
    if n is not None and n <= 1:
        return idx[[first]][:n]
    rest = np.delete(np.arange(len(idx)), first)
    rest = rest[np.argsort(c[rest], kind="stable")]
    return idx[np.concatenate([[first], rest])][:n]
