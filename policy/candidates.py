"""Stage-1 output -> stage-2 candidates.

Stage 1 gives a (K, H, W) map in [0, 1]. Candidates are the poses at or above a threshold (0.5). For the
graph network they are thinned: the grid is cut into ``block`` x ``block`` cells (default 4 = 12 cm) and in
every block the best-scoring pose (any orientation) is kept; if more than ``max_candidates`` remain, the
highest-scoring ones are kept. Each kept candidate remembers its block so that the chosen one can be refined
to the exact pose in its block closest to the robot (:func:`refine`), which needs no object or map state.
Given a costmap, blocks are represented by, and kept for, their cheapest pose instead (no refinement).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vbm.common.config import PolicySettings
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace, mask_to_kvu, true_box

THRESHOLD = 0.5
WIDEN = PolicySettings().widen_cells  # cells: stage 1's poses are widened by this before the map checks draw the border
BLOCK = 4
MAX_CANDIDATES = 64


@dataclass
class Candidates:
    """Thinned candidates of one scene.

    Attributes:
        kvu: (N, 3) int64 grid indices (k, v, u).
        poses: (N, 3) float64 world poses (x, y, yaw).
        scores: (N,) float32 stage-1 values.
        block: (N, 2) int64 block index (v // block, u // block) of each candidate.
        mask: (K, H, W) bool, every pose at or above the threshold (before thinning).
    """

    kvu: np.ndarray
    poses: np.ndarray
    scores: np.ndarray
    block: np.ndarray
    mask: np.ndarray

    def __len__(self) -> int:
        return len(self.kvu)


def widen(prob: np.ndarray, cells: int = WIDEN) -> np.ndarray:
    """(K, H, W) stage-1 map -> the same with every pose given the best value within ``cells`` cells of it (same
    yaw bin): a (2 cells + 1)^2 maximum filter (nothing outside the grid).

    Stage 1 finds the region of valid poses but is least sure at its border, where the cheapest pose lies; the
    planner's map checks (footprint, reach) draw that border to a few millimetres, so the region is widened
    first and the checks cut it back."""
    if cells <= 0:
        return prob
    prob = np.asarray(prob)
    box = true_box((prob != 0).any(axis=0))
    out = np.zeros_like(prob)  # a pose farther than ``cells`` from every non-zero one stays 0
    if box is None:
        return out
    H, W = prob.shape[1:]
    v0, v1, u0, u1 = max(box[0] - cells, 0), min(box[1] + cells, H), max(box[2] - cells, 0), min(box[3] + cells, W)
    out[:, v0:v1, u0:u1] = _max_filter(prob[:, v0:v1, u0:u1], cells)  # the same values: only zeros lie beyond
    return out


def _max_filter(prob: np.ndarray, cells: int) -> np.ndarray:
    """(K, h, w) -> the (2 cells + 1)^2 maximum of each yaw bin's plane (nothing outside it), a new array."""
    out = prob
    for ax in (1, 2):  # separable: rows, then columns (shifted maxima: 7x faster than scipy's filter here)
        src, out = out, out.copy()
        for d in range(1, cells + 1):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[ax], hi[ax] = slice(None, -d), slice(d, None)
            np.maximum(out[tuple(hi)], src[tuple(lo)], out=out[tuple(hi)])
            np.maximum(out[tuple(lo)], src[tuple(hi)], out=out[tuple(lo)])
    return out


def select_candidates(
    prob: np.ndarray,
    ws: Workspace = DEFAULT_WORKSPACE,
    threshold: float = THRESHOLD,
    block: int = BLOCK,
    max_candidates: int = MAX_CANDIDATES,
    cost: np.ndarray | None = None,
) -> Candidates:
    """Threshold and thin a (K, H, W) stage-1 map (float in [0, 1] or bool) into :class:`Candidates`.

    ``cost``: (H, W) path length (m, inf: unreachable) on a costmap; with it every block is represented by its
    cheapest pose (then the best score) and the cheapest blocks are kept, so a candidate is already the pose
    :class:`vbm.policy.plan.Policy` drives to and the cheapest pose of the whole map is always among them."""
    prob = np.asarray(prob)
    if prob.shape != (ws.n_rot, *ws.shape):
        raise ValueError(f"stage-1 map must be {(ws.n_rot, *ws.shape)}, got {prob.shape}")
    score = prob.astype(np.float32)
    mask = score >= threshold
    kvu = mask_to_kvu(mask)
    if len(kvu) == 0:
        e = np.zeros((0, 3), np.int64)
        return Candidates(e, np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros((0, 2), np.int64), mask)
    s = score[kvu[:, 0], kvu[:, 1], kvu[:, 2]]
    blk = kvu[:, 1:] // block
    # best per block: sort by (block, -score) and take the first of every block
    key = blk[:, 0] * (ws.width // block + 1) + blk[:, 1]
    c = None if cost is None else np.asarray(cost, np.float64)[kvu[:, 1], kvu[:, 2]]
    order = np.lexsort((-s, key)) if c is None else np.lexsort((-s, c, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    keep = order[first]
    if len(keep) > max_candidates:
        rank = -s[keep] if c is None else c[keep]
        keep = keep[np.argsort(rank, kind="stable")[:max_candidates]]
    keep = np.sort(keep)
    return Candidates(
        kvu=kvu[keep].astype(np.int64),
        poses=ws.index_to_pose(kvu[keep]),
        scores=s[keep],
        block=blk[keep].astype(np.int64),
        mask=mask,
    )


def refine(
    cands: Candidates, i: int, robot_xy: np.ndarray, ws: Workspace = DEFAULT_WORKSPACE, block: int = BLOCK
) -> np.ndarray:
    """The pose (k, v, u) in candidate ``i``'s block, at or above threshold, closest to the robot."""
    bv, bu = cands.block[i]
    sub = cands.mask[:, bv * block : (bv + 1) * block, bu * block : (bu + 1) * block]
    kvu = np.argwhere(sub)
    kvu[:, 1] += bv * block
    kvu[:, 2] += bu * block
    xy = ws.pix_to_world(kvu[:, 1:])
    d = np.hypot(xy[:, 0] - robot_xy[0], xy[:, 1] - robot_xy[1])
    return kvu[int(np.argmin(d))]
