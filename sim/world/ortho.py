"""Orthographic RGB + height image of a simulated scene from pybullet's state.

Two renderers that give the same image (``tests/test_sim.py`` checks it):

* ``rays``: one vertical pybullet ray per cell centre, from above ``z_max`` to the floor (the reference);
* ``fast`` (default): the boxes (table, cube, obstacles: flat tops) are rasterised at the cell centres
  analytically, and rays are cast only in a disc around the robot (the only non-box geometry).
"""

from __future__ import annotations

import numpy as np

from vbm.common.geometry import points_in_rect
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.detail import detail_window
from vbm.mapping.fine import FINE_PIXEL, fine_from_rects, fine_workspace
from vbm.mapping.orthomap import OrthoMap
from vbm.sim.world.bullet import COLOUR_CUBE, COLOUR_FLOOR, COLOUR_OBSTACLE, COLOUR_TABLE, SimWorld

RAY_BATCH = 8192  # pybullet caps one batch below 16384 rays
ROBOT_RAY_RADIUS = 1.25  # m around the base centre that holds every robot part (arm at rest included)


def cast_rays(world: SimWorld, xy: np.ndarray, z_top: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertical rays at (N, 2) world positions (m) from ``z_top`` down to the floor.

    Returns:
        (N,) float32 hit height (0 if none), (N, 3) uint8 colour of the body hit (floor grey if none),
        (N,) int64 body id hit (-1 if none).
    """
    p, cid = world.p, world.cid
    n = len(xy)
    top = np.concatenate([xy, np.full((n, 1), z_top)], axis=1)
    bot = np.concatenate([xy, np.full((n, 1), -0.01)], axis=1)
    height = np.zeros(n, dtype=np.float32)
    rgb = np.empty((n, 3), dtype=np.uint8)
    rgb[:] = COLOUR_FLOOR
    body = np.full(n, -1, dtype=np.int64)
    for s in range(0, n, RAY_BATCH):
        res = p.rayTestBatch(top[s : s + RAY_BATCH].tolist(), bot[s : s + RAY_BATCH].tolist(), physicsClientId=cid)
        for i, r in enumerate(res):
            if r[0] >= 0:
                height[s + i] = r[3][2]
                rgb[s + i] = world.colours.get((r[0], r[1]), (255, 0, 255))
                body[s + i] = r[0]
    return height, rgb, body


def render_ortho(
    world: SimWorld,
    workspace: Workspace = DEFAULT_WORKSPACE,
    method: str = "fast",
    detail: bool = True,
    fine: float | None = FINE_PIXEL,
) -> OrthoMap:
    """Render the loaded scene (robot included) top-down.

    Args:
        detail: also render the detail crop around the object (:mod:`vbm.mapping.detail`: 5 mm cells, placed
            from this map's object cells as a camera-path source places it) as ``OrthoMap.detail``.
        fine: the cell (m) of the fine layer (:mod:`vbm.mapping.fine`): the boxes rasterised exactly, the robot
            left out (the planner clears its own cells); None: no fine layer.
    Returns:
        OrthoMap: rgb (H, W, 3) uint8, height (H, W) float32 metres above the floor (0 on bare floor),
        known all True (the simulator knows everything); ``detail`` the crop, or None (``detail=False``, or no
        object on the map).
    """
    H, W = workspace.shape
    xy = workspace.cell_centres().reshape(-1, 2)
    z_top = workspace.z_max + 0.5
    if method == "rays":
        height, rgb, _ = cast_rays(world, xy, z_top)
    elif method == "fast":
        sc = world.scene
        assert sc is not None, "load a scene first"
        height = np.zeros(len(xy), dtype=np.float32)
        rgb = np.empty((len(xy), 3), dtype=np.uint8)
        rgb[:] = COLOUR_FLOOR
        s = sc.cube_size / 2
        cube = np.array([sc.cube[0], sc.cube[1], sc.cube[2], s, s])
        layers = [(b.rect, b.h, COLOUR_OBSTACLE) for b in sc.obstacles]
        layers += [(sc.table.rect, sc.table.h, COLOUR_TABLE), (cube, sc.table.h + sc.cube_size, COLOUR_CUBE)]
        for rect, h, colour in layers:
            inside = points_in_rect(xy, rect) & (h > height)
            height[inside] = h
            rgb[inside] = colour
        near = np.flatnonzero(np.hypot(xy[:, 0] - sc.robot[0], xy[:, 1] - sc.robot[1]) <= ROBOT_RAY_RADIUS)
        h_r, c_r, _ = cast_rays(world, xy[near], z_top)
        height[near] = h_r
        rgb[near] = c_r
    else:
        raise ValueError(f"method must be 'fast' or 'rays', got {method!r}")
    height = np.clip(height, 0.0, workspace.z_max)
    om = OrthoMap(rgb=rgb.reshape(H, W, 3), height=height.reshape(H, W), workspace=workspace)
    win = detail_window(om) if detail else None
    if win is not None:
        om.detail = render_ortho(world, win, method, detail=False, fine=None)
    if fine is not None:
        sc = world.scene
        layer = fine_from_rects(fine_workspace(workspace, fine), sc.box_rects, [b.h for b in sc.boxes])
        om.fine = layer.with_tables()
    return om
