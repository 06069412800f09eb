"""Goal validation, done on both sides: the planner before sending, the robot before accepting.

Each check returns ``None`` for a good goal or a reason string ``"<code>: <details>"`` whose code is a key
of :data:`execution.messages.REASONS`.

* :func:`check_basic`: finite coordinates and the whole base footprint inside the workspace.
* :func:`check_on_map`: no map cell under the footprint is taller than ``obstacle_height`` (cells the
  robot itself can explain at its current pose, :func:`vbm.policy.robot.robot_cells`, are ignored: the ortho map
  shows the robot too). Cells are judged at their centres, the same convention as the ground-truth A_valid
  mask.

A robot adds its own check on what it knows (the simulated robot: its scene's boxes).
"""

from __future__ import annotations

import math

import numpy as np

from vbm.common.workspace import Workspace
from vbm.mapping.orthomap import OBSTACLE_HEIGHT, OrthoMap
from vbm.policy.robot import footprint_cells, footprint_inside, robot_cells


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


POSE_MARGIN_M = 1.0  # a robot pose this far outside the workspace is still believed (the robot may stand there)


def check_robot_pose(pose, ws: Workspace, margin: float = POSE_MARGIN_M) -> str | None:
    """Can the robot be where it says? (x, y, yaw) finite, (x, y) inside the workspace grown by ``margin`` m;
    ``None`` or why not (``bad_pose: ...``)."""
    try:
        vals = [float(v) for v in pose]
    except (TypeError, ValueError, OverflowError):
        return f"bad_pose: {str(pose)[:60]} is not three numbers"
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        return f"bad_pose: {str(pose)[:60]} is not three finite numbers"
    x, y = vals[0], vals[1]
    if not (ws.x_min - margin <= x <= ws.x_max + margin and ws.y_min - margin <= y <= ws.y_max + margin):
        return (
            f"bad_pose: the robot at ({x:.4g}, {y:.4g}) is more than {margin} m outside the workspace "
            f"x [{ws.x_min}, {ws.x_max}] y [{ws.y_min}, {ws.y_max}]"
        )
    return None


def check_on_map(
    pose, om: OrthoMap, robot_pose=None, obstacle_height: float = OBSTACLE_HEIGHT, unknown_is_obstacle: bool = True
) -> str | None:
    """Footprint cells of ``pose`` on the map are low floor (and known); see module doc."""
    ws = om.workspace
    basic = check_basic(pose, ws)
    if basic:
        return basic
    p = np.array([float(v) for v in pose])
    under = footprint_cells(p, ws)
    if robot_pose is not None:
        under &= ~robot_cells(om, robot_pose)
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
