"""Stage 2's inputs, runtime-free: the node features of the candidates and the robot, and the image features the
costmap embedding mu(d) sees (:mod:`vbm.policy.gnn` describes them; the torch network and its ONNX export,
:class:`vbm.policy.runtime.OnnxStage2`, both take these)."""

from __future__ import annotations

import math

import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.robot import cell_centres

NODE_DIM = 8
NODE_DIM_COST = 9  # with the map-made navigation cost
SCALE = 2.4
REL_COST_M = 0.1  # unit of the map-cost feature: metres longer than the shortest candidate's path
REL_COST_CAP = 10.0  # feature value of unreachable candidates (and the cap)


def node_features(
    poses: np.ndarray, scores: np.ndarray, robot_pose, map_cost: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) candidate poses, (N,) scores, robot (x, y, yaw) -> ((N, 8), (8,)) float32 node features; with
    ``map_cost`` ((N,) path lengths in m on the map-made costmap, inf: unreachable) ((N, 9), (9,)), the last
    feature the excess over the shortest finite one in ``REL_COST_M`` units (see module doc)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    rx, ry, ryaw = (float(v) for v in robot_pose)
    dx, dy = poses[:, 0] - rx, poses[:, 1] - ry
    cand = np.stack(
        [
            poses[:, 0] / SCALE,
            poses[:, 1] / SCALE,
            np.cos(poses[:, 2]),
            np.sin(poses[:, 2]),
            scores,
            dx / SCALE,
            dy / SCALE,
            np.hypot(dx, dy) / SCALE,
        ],
        axis=1,
    )
    rob = np.array([rx / SCALE, ry / SCALE, math.cos(ryaw), math.sin(ryaw), 0, 0, 0, 0])
    if map_cost is not None:
        c = np.asarray(map_cost, dtype=np.float64).reshape(-1)
        if c.shape != (len(poses),):
            raise ValueError(f"map_cost must hold one value per candidate ({len(poses)}), got {c.shape}")
        fin = np.isfinite(c)
        rel = np.full(c.shape, REL_COST_CAP)
        if fin.any():
            rel[fin] = np.minimum((c[fin] - c[fin].min()) / REL_COST_M, REL_COST_CAP)
        cand = np.concatenate([cand, rel[:, None]], axis=1)
        rob = np.append(rob, 0.0)
    return cand.astype(np.float32), rob.astype(np.float32)


def image_features(
    height: np.ndarray, robot_pose, ws: Workspace = DEFAULT_WORKSPACE, sigma: float = 0.15
) -> np.ndarray:
    """(H, W) height m + robot pose -> (2, H, W) float32: height / z_max and a Gaussian blob at the robot."""
    xy = cell_centres(ws)
    d2 = (xy[..., 0] - robot_pose[0]) ** 2 + (xy[..., 1] - robot_pose[1]) ** 2
    blob = np.exp(-d2 / (2 * sigma**2))
    return np.stack([np.asarray(height, np.float32) / ws.z_max, blob.astype(np.float32)])
