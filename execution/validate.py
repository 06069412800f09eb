"""Goal validation, done on both sides: the planner before sending, the robot before accepting.

Each check returns ``None`` for a good goal or a reason string ``"<code>: <details>"`` whose code is a key
of :data:`execution.messages.REASONS`.

* :func:`check_basic`: finite coordinates and the whole base footprint inside the workspace.
* :func:`check_on_map`: no map cell under the footprint is taller than ``obstacle_height`` (cells the
  robot itself covers at its current pose are ignored: the ortho map shows the robot too). Cells are
  judged at their centres, the same convention as the ground-truth A_valid mask.
* :func:`check_on_scene`: the footprint does not overlap a box of the simulated scene (the sim robot's
  own "costmap").
"""

from __future__ import annotations

import math

import numpy as np
from vbm.mapping.orthomap import OBSTACLE_HEIGHT, OrthoMap
from vbm.mapping.workspace import Workspace
from vbm.sim import robot as R
from vbm.sim.geometry import points_in_rect, wrap_angle
from vbm.sim.oracle import footprint_inside
from vbm.sim.scene import SceneState, footprint_collides

# the robot as the ortho map shows it (base, wheels, arm at rest), in its base frame, with 5 cm margin:
# x in [-0.55, 0.76], y in [-0.39, 0.39] m (measured on rendered maps: x -0.504..0.71, y +-0.344)
SELF_BOX = (0.105, 0.0, 0.655, 0.39)  # (cx, cy, hx, hy) in the base frame


def check_basic(pose, ws: Workspace) -> str | None:
    try:
        vals = [float(v) for v in pose]
    except (TypeError, ValueError):
        return f"malformed: pose {pose!r} is not three numbers"
    if len(vals) != 3:
        return f"malformed: pose has {len(vals)} values, expected (x, y, yaw)"
    if not all(math.isfinite(v) for v in vals):
        return f"not_finite: pose {tuple(vals)}"
    if not bool(footprint_inside(np.array(vals), ws)):
        return (
            f"outside_workspace: footprint at ({vals[0]:.3f}, {vals[1]:.3f}) leaves "
            f"x [{ws.x_min}, {ws.x_max}] y [{ws.y_min}, {ws.y_max}]"
        )
    return None


def _footprint_cells(pose: np.ndarray, ws: Workspace) -> np.ndarray:
    """(H, W) bool: cell centres under the footprint at ``pose``."""
    xy = ws.cell_centres()
    inside = np.zeros(ws.shape, dtype=bool)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    for cx, cy, hx, hy in R.FOOTPRINT_PARTS:
        rect = np.array([pose[0] + c * cx - s * cy, pose[1] + s * cx + c * cy, pose[2], hx, hy])
        inside |= points_in_rect(xy, rect)
    return inside


def self_mask(robot_pose, ws: Workspace) -> np.ndarray:
    """(H, W) bool: cells the robot covers in the ortho map at ``robot_pose`` (see :data:`SELF_BOX`)."""
    x, y, yaw = (float(v) for v in robot_pose)
    c, s = math.cos(yaw), math.sin(yaw)
    cx, cy, hx, hy = SELF_BOX
    rect = np.array([x + c * cx - s * cy, y + s * cx + c * cy, yaw, hx, hy])
    return points_in_rect(ws.cell_centres(), rect)


def check_on_map(
    pose, om: OrthoMap, robot_pose=None, obstacle_height: float = OBSTACLE_HEIGHT, unknown_is_obstacle: bool = True
) -> str | None:
    """Footprint cells of ``pose`` on the map are low floor (and known); see module doc."""
    ws = om.workspace
    basic = check_basic(pose, ws)
    if basic:
        return basic
    p = np.array([float(v) for v in pose])
    under = _footprint_cells(p, ws)
    if robot_pose is not None:
        under &= ~self_mask(robot_pose, ws)
    blocked = under & (om.height > obstacle_height)
    if unknown_is_obstacle:
        blocked |= under & ~om.known
    if blocked.any():
        v, u = np.argwhere(blocked)[0]
        return (
            f"in_collision: {int(blocked.sum())} map cells under the footprint are obstacles "
            f"(e.g. row {v} col {u}, height {om.height[v, u]:.2f} m)"
        )
    return None


def check_on_scene(pose, scene: SceneState, ws: Workspace) -> str | None:
    """Footprint of ``pose`` inside the workspace and clear of every box of ``scene``."""
    basic = check_basic(pose, ws)
    if basic:
        return basic
    p = np.array([float(v) for v in pose])
    if bool(footprint_collides(p, scene.box_rects)):
        return f"in_collision: footprint at ({p[0]:.3f}, {p[1]:.3f}, {wrap_angle(p[2]):.3f}) overlaps a box"
    return None
