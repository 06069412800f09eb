"""Ground truth A_valid(s): base poses from which the cube is grasped and the robot collides with nothing.

Fast mask (numpy, no pybullet): ``A_valid[k, v, u] = IRM(object in the frame of pose (k, v, u))
AND footprint at (k, v, u) free of the table and obstacles AND footprint inside the workspace``, evaluated
at cell centres and bin yaws. :meth:`sim.world.SimWorld.check_pose` is the full check of one pose; the
two are compared by ``tests/test_oracle.py`` and ``vbm-eval oracle``.
"""

from __future__ import annotations

import numpy as np

from vbm.common.geometry import world_to_body
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.irm import IRM
from vbm.policy.robot import footprint_collides, footprint_inside, pose_grid
from vbm.sim.world.irm import irm_for
from vbm.sim.world.scene import SceneState


def free_mask(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """(K, H, W) bool: the base footprint at the pose touches no box and stays inside the workspace."""
    poses = pose_grid(ws)
    return footprint_inside(poses, ws) & ~footprint_collides(poses, scene.box_rects)


def reach_mask(scene: SceneState, irm: IRM, ws: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """(K, H, W) bool: the IRM, placed at the cube, says the grasp is reachable from the pose."""
    poses = pose_grid(ws)
    rel = world_to_body(poses, np.array(scene.cube[:2]))
    return irm.lookup(rel)


def a_valid(scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE, irm: IRM | None = None) -> np.ndarray:
    """(K, H, W) bool A_valid(s) (see module doc)."""
    irm = irm if irm is not None else irm_for(scene.grasp_height)
    poses = pose_grid(ws)
    reach = irm.lookup(world_to_body(poses, np.array(scene.cube[:2])))
    sub = poses[reach]  # the footprint test only where the arm reaches (a few % of the poses)
    ok = footprint_inside(sub, ws) & ~footprint_collides(sub, scene.box_rects)
    out = np.zeros(reach.shape, dtype=bool)
    out[reach] = ok
    return out
