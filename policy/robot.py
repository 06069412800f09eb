"""The robot as the planner knows it, seen from above: everything derived on the workspace grid from the active
robot description (:func:`vbm.common.robot_description.active_robot`; the preset is a Clearpath Husky base with a
Franka Panda arm, ``robots/husky_panda.yaml``).

The footprint (collision with boxes, inside the workspace, its cells on the grid), the robot's own cells in an
ortho map and its top view as the training maps draw it (:func:`stamp_self`), the grid of candidate poses.
The simulator (``vbm.sim.world.robot``) builds its pybullet model from the same description; the planner, the
goal validation and the baselines use it without a simulator. No number of the robot is kept here: every one is
a field of the description (``base.footprint``, ``base.self_box``, ``arm.mount``, ...).

Base frame: origin on the floor under the base centre, x forward, y left, z up; the base pose in the
world is (x, y, yaw), metres and radians (yaw CCW from +x).
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from vbm.common.config import PolicySettings
from vbm.common.geometry import points_in_rect, rects_overlap, world_to_body
from vbm.common.robot_description import RobotDescription, active_robot
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace, mask_to_kvu, true_box
from vbm.mapping.orthomap import OBSTACLE_HEIGHT
from vbm.policy.boxes import FittedBoxes, fit_components

# the description's numbers under their former names (read-only views of the active description)
_LEGACY = {
    "FOOTPRINT_PARTS": lambda r: r.base.footprint,
    "ARM_REST_PART": lambda r: r.arm.rest_part,
    "INSCRIBED_RADIUS": lambda r: r.base.inscribed_radius,
    "CIRCUMSCRIBED_RADIUS": lambda r: r.circumscribed_radius,
    "ARM_MOUNT": lambda r: r.arm.mount,
    "SELF_BOX": lambda r: r.base.self_box,
    "SELF_MARGIN": lambda r: r.base.self_margin,
    "CHECK_PAD": lambda r: r.base.check_pad,
    "ROBOT_TOP": lambda r: top_view_path(r),
}


def __getattr__(name: str):
    """``FOOTPRINT_PARTS``, ``CIRCUMSCRIBED_RADIUS``, ``ROBOT_TOP``, ...: the active description's values."""
    if name in _LEGACY:
        return _LEGACY[name](active_robot())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _pad(pad: float | None, robot: RobotDescription) -> float:
    return robot.base.check_pad if pad is None else float(pad)


def _part_rects(poses: np.ndarray, parts, pad: float = 0.0, scalar_trig: bool = False) -> list[np.ndarray]:
    """(..., 3) poses -> one (..., 5) world rectangle array per base-frame part (cx, cy, hx, hy), grown by pad.

    ``scalar_trig``: one pose, cos/sin from :mod:`math` (numpy's vectorised cos may differ in the last bit)."""
    if scalar_trig:
        c, s = math.cos(poses[2]), math.sin(poses[2])
    else:
        c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    out = []
    for cx, cy, hx, hy in parts:
        px = poses[..., 0] + c * cx - s * cy
        py = poses[..., 1] + s * cx + c * cy
        out.append(np.stack([px, py, poses[..., 2], np.full_like(px, hx + pad), np.full_like(px, hy + pad)], axis=-1))
    return out


def footprint_collides(poses: np.ndarray, rects: np.ndarray, clearance: float = 0.0) -> np.ndarray:
    """Does the robot footprint at each pose overlap any of the rectangles?

    Args:
        poses: (..., 3) base poses (x, y, yaw), world frame.
        rects: (N, 5) obstacle rectangles (cx, cy, yaw, hx, hy), metres / radians.
        clearance: extra margin in m around the footprint.
    Returns:
        (...) bool.
    """
    poses = np.asarray(poses, dtype=np.float64)
    out = np.zeros(poses.shape[:-1], dtype=bool)
    parts = active_robot().base.footprint
    for part, fr in zip(parts, _part_rects(poses, parts), strict=True):
        px, py = fr[..., 0], fr[..., 1]
        for rect in rects:
            # cheap bounding-circle prefilter
            reach = math.hypot(part[2], part[3]) + math.hypot(rect[3], rect[4]) + clearance
            near = np.hypot(px - rect[0], py - rect[1]) < reach
            if not near.any():
                continue
            out[near] |= rects_overlap(fr[near], rect, clearance=clearance)
    return out


def footprint_inside(poses: np.ndarray, ws: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """(..., 3) poses -> (...) bool, True where every footprint corner lies inside the workspace bounds."""
    poses = np.asarray(poses, dtype=np.float64)
    c, s = np.abs(np.cos(poses[..., 2])), np.abs(np.sin(poses[..., 2]))
    ok = np.ones(poses.shape[:-1], dtype=bool)
    for _, _, hx, hy in active_robot().base.footprint:
        ex = c * hx + s * hy
        ey = s * hx + c * hy
        ok &= (poses[..., 0] - ex >= ws.x_min) & (poses[..., 0] + ex <= ws.x_max)
        ok &= (poses[..., 1] - ey >= ws.y_min) & (poses[..., 1] + ey <= ws.y_max)
    return ok


def footprint_cells(pose, ws: Workspace) -> np.ndarray:
    """(H, W) bool: the cells whose centres lie under the footprint at one (3,) world pose."""
    p = np.asarray(pose, dtype=np.float64)
    xy = cell_centres(ws)
    inside = np.zeros(ws.shape, dtype=bool)
    for rect in _part_rects(p, active_robot().base.footprint, scalar_trig=True):
        inside |= points_in_rect(xy, rect)
    return inside


def footprint_kernel(ws: Workspace, k: int, pad: float | None = None) -> np.ndarray:
    """(2R+1, 2R+1) float64: 1 at the cell offsets (dv, du) (centre = 0) whose centres lie under the footprint,
    grown by ``pad`` m (None: the description's ``base.check_pad``), of a base at a cell centre with yaw bin ``k``.

    An occupied cell says only that its centre is covered; the box's edge lies anywhere up to the next cell
    centre. With ``pad`` 0 (:func:`footprint_cells`, the robot's own goal check) a base that overlaps a box by
    less than a cell passes; half a cell (the default) takes the edge at the cell's border."""
    robot = active_robot()
    return _footprint_kernel(robot, ws, k, _pad(pad, robot))


@lru_cache(maxsize=64)
def _footprint_kernel(robot: RobotDescription, ws: Workspace, k: int, pad: float) -> np.ndarray:
    yaw = float(ws.bin_to_yaw(k))
    reach = math.ceil((robot.circumscribed_radius + pad) / ws.pixel) + 1
    dv, du = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1), indexing="ij")
    xy = np.stack([du * ws.pixel, -dv * ws.pixel], axis=-1)  # cell offsets in metres (row down = -y)
    inside = np.zeros(dv.shape, dtype=bool)
    for rect in _part_rects(np.array([0.0, 0.0, yaw]), robot.base.footprint, pad=pad, scalar_trig=True):
        inside |= points_in_rect(xy, rect)
    return inside.astype(np.float64)


@lru_cache(maxsize=64)
def _kernel_spectra(
    robot: RobotDescription, ws: Workspace, pad: float, hw: tuple[int, int] | None = None
) -> tuple[np.ndarray, tuple[int, int], int]:
    """rfft2 of every yaw bin's (flipped) footprint kernel, zero-padded for a full linear correlation with an
    (h, w) map (``hw``; None: the workspace's); the padded shape and the kernel radius R (read-only, per
    workspace and map size)."""
    from scipy import fft

    kern = [_footprint_kernel(robot, ws, k, pad)[::-1, ::-1] for k in range(ws.n_rot)]
    r = kern[0].shape[0] // 2
    shape = tuple(fft.next_fast_len(n + 2 * r, real=True) for n in (hw or ws.shape))
    spec = np.stack([fft.rfft2(k.astype(np.float32), shape) for k in kern])  # complex64: counts < 2^12 stay exact
    spec.flags.writeable = False
    return spec, shape, r


CROP_STEP = 16  # cells: a window's crop is rounded up to this, so a few spectra serve every window


def footprint_hits(
    occ: np.ndarray, ws: Workspace, pad: float | None = None, window: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """(H, W) bool occupancy -> (K, H, W) bool: the footprint at (k, v, u), grown by ``pad`` m (None:
    ``base.check_pad``), covers an
    occupied cell centre (:func:`footprint_kernel`; cells off the grid are free; the workspace bound is
    :func:`footprint_inside`). One FFT of the map, one product and inverse FFT per yaw bin (the kernels'
    spectra are cached per workspace). ``window``: (v0, v1, u0, u1), rows ``v0:v1`` and columns ``u0:u1``: only the
    poses there are computed (the same answer there: the transforms run on the map cropped to the window grown by
    the kernel, a fifth of the grid for the arm's reach), every pose outside it comes out hit."""
    from scipy import fft

    robot = active_robot()
    pad = _pad(pad, robot)
    H, W = occ.shape
    if window is None:
        spec, shape, r = _kernel_spectra(robot, ws, pad)
        full = fft.irfft2(fft.rfft2(occ.astype(np.float32), shape)[None] * spec, shape, axes=(-2, -1))
        return full[:, r : r + H, r : r + W] > 0.5  # integer counts: robust threshold
    v0, v1, u0, u1 = (int(i) for i in window)
    r = _footprint_kernel(robot, ws, 0, pad).shape[0] // 2  # the kernel's radius, every yaw bin's
    c0, c1, d0, d1 = max(v0 - r, 0), min(v1 + r, H), max(u0 - r, 0), min(u1 + r, W)  # what reaches the window
    hw = tuple(-(-n // CROP_STEP) * CROP_STEP for n in (c1 - c0, d1 - d0))
    spec, shape, r = _kernel_spectra(robot, ws, pad, hw)
    crop = np.zeros(hw, np.float32)
    crop[: c1 - c0, : d1 - d0] = occ[c0:c1, d0:d1]
    full = fft.irfft2(fft.rfft2(crop, shape)[None] * spec, shape, axes=(-2, -1))
    out = np.ones((ws.n_rot, H, W), dtype=bool)
    a, b = r + v0 - c0, r + u0 - d0
    out[:, v0:v1, u0:u1] = full[:, a : a + v1 - v0, b : b + u1 - u0] > 0.5
    return out


def _inside_grid(ws: Workspace) -> np.ndarray:
    """(K, H, W) bool :func:`footprint_inside` of every grid pose (read-only, per robot and workspace)."""
    return _inside_grid_of(active_robot(), ws)


@lru_cache(maxsize=8)
def _inside_grid_of(robot: RobotDescription, ws: Workspace) -> np.ndarray:
    out = footprint_inside(pose_grid(ws), ws)
    out.flags.writeable = False
    return out


_CENTRES: dict[Workspace, np.ndarray] = {}


def cell_centres(ws: Workspace) -> np.ndarray:
    """``ws.cell_centres()``: (H, W, 2) float64 world (x, y) of every cell centre, made once per grid (cached,
    read-only; the planner needs it several times a plan)."""
    out = _CENTRES.get(ws)
    if out is None:
        out = ws.cell_centres()
        out.flags.writeable = False
        _CENTRES[ws] = out
    return out


def _self_rect(robot_pose) -> np.ndarray:
    """(5,) the robot's box (``base.self_box``) at ``robot_pose`` as a world rectangle (cx, cy, yaw, hx, hy)."""
    p = np.array([float(v) for v in robot_pose])
    return _part_rects(p, (active_robot().base.self_box,), scalar_trig=True)[0]


def _window_of(rect: np.ndarray, ws: Workspace, grow: int = 0) -> tuple[slice, slice]:
    """(rows, columns) slices of the grid ``ws`` holding every cell centre inside the (5,) world rectangle
    ``rect``, grown by ``grow`` cells and a cell more (clipped to the grid; empty where it lies off the grid)."""
    c, s = abs(math.cos(rect[2])), abs(math.sin(rect[2]))
    ex, ey = c * rect[3] + s * rect[4], s * rect[3] + c * rect[4]
    (va, ua), (vb, ub) = ws.world_to_pix(np.array([[rect[0] - ex, rect[1] + ey], [rect[0] + ex, rect[1] - ey]]))
    g = int(grow) + 1
    H, W = ws.shape
    return (
        slice(min(max(int(va) - g, 0), H), min(max(int(vb) + 1 + g, 0), H)),
        slice(min(max(int(ua) - g, 0), W), min(max(int(ub) + 1 + g, 0), W)),
    )


def self_mask(robot_pose, ws: Workspace) -> np.ndarray:
    """(H, W) bool: cell centres inside the robot's box in the ortho map at ``robot_pose`` (``base.self_box``).

    Used where a map cell under a goal's footprint must not count as an obstacle just because the robot
    itself stands there now (goal validation, the map-only NBS). Only the box's window of the grid is tested."""
    rect = _self_rect(robot_pose)
    win = _window_of(rect, ws)
    out = np.zeros(ws.shape, dtype=bool)
    out[win] = points_in_rect(cell_centres(ws)[win], rect)
    return out


BODY_MARGIN_M = 0.06  # m: a tall cell this close to the robot's model may be its meshes (cameras see them)
SHADOW_CELLS = PolicySettings().shadow_cells  # unknown cells this far around the robot's box: the floor it hides


def _model_at(robot_pose, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The robot's top view (:func:`top_view_path`) at (..., 2) world points ``xy``: (...) int rows, columns of
    its grid (clipped to it: a point beyond it takes its nearest edge, the floor)."""
    t = _robot_top()
    body = world_to_body(np.asarray([float(v) for v in robot_pose]), xy)
    step = float(t["step"])
    ny, nx = t["height"].shape
    i = np.clip(np.rint((body[..., 0] - t["origin"][0]) / step).astype(int), 0, nx - 1)
    j = np.clip(np.rint((body[..., 1] - t["origin"][1]) / step).astype(int), 0, ny - 1)
    return j, i


def _own_window(om, robot_pose, shadow: int):
    """The robot's cells (:func:`robot_cells`) on the window of the grid that holds them: ((rows, columns) slices,
    (h, w) bool the box's cells, (h, w) bool the robot's cells, (h, w) int rows and columns of the top view at
    each cell centre); None where the box holds no cell centre."""
    from scipy.ndimage import binary_dilation

    ws = om.workspace
    rect = _self_rect(robot_pose)
    r = int(math.ceil(BODY_MARGIN_M / ws.pixel))
    win = _window_of(rect, ws, max(r, int(shadow)))
    xy = cell_centres(ws)[win]
    box = points_in_rect(xy, rect)
    if not box.any():
        return None
    j, i = _model_at(robot_pose, xy)
    model = box & (_robot_top()["height"][j, i] > OBSTACLE_HEIGHT)
    dv, du = np.mgrid[-r : r + 1, -r : r + 1]
    near = binary_dilation(model, structure=np.hypot(dv, du) * ws.pixel <= BODY_MARGIN_M)
    known = om.known[win]
    cells = box & ~(known & (om.height[win] > OBSTACLE_HEIGHT) & ~near)
    if shadow > 0 and not known.all():  # an exact map has no unknown cell to take
        cells |= binary_dilation(box, structure=np.ones((3, 3), bool), iterations=int(shadow)) & ~known
    return win, box, cells, (j, i)


def robot_cells(om, robot_pose, shadow: int = SHADOW_CELLS) -> np.ndarray:
    """(H, W) bool: the cells of the robot's box at ``robot_pose`` (:func:`self_mask`) that its own body can
    explain on the map ``om``: within ``BODY_MARGIN_M`` of its model's tall cells (its top view; cameras see its
    meshes, which stray from the model), or not tall and known. A tall, known cell of the box farther from the
    model is something else, the table beside the arm at rest, and stays an obstacle: the box reaches 0.26 m
    ahead of the bumper for the arm, and a goal whose base swept into a table there went unseen (camera maps,
    room 1030017, 8.7 cm into it).

    With them the unknown cells within ``shadow`` cells (8-neighbour) around the box: the floor beside the robot
    that its body hides from every camera. They are no obstacle the map has seen (a box standing there shows its
    top to the cameras above the robot's side), and counted as unknown they blocked every grasping pose of a
    room (camera maps, room 1010026: one such cell; 1060034: a strip 2-3 cells out from the box, under all 24
    grasping poses). Cells farther out stay unknown, and unknown cells block."""
    out = np.zeros(om.workspace.shape, dtype=bool)
    own = _own_window(om, robot_pose, shadow)
    if own is not None:
        out[own[0]] = own[2]
    return out


def cells_overlapped(rects: np.ndarray, ws: Workspace) -> np.ndarray:
    """(H, W) bool: the cells of ``ws`` whose square overlaps any of ``rects`` ((N, 5) cx, cy, yaw, hx, hy; world
    frame, m / rad): a box blocks every cell it reaches into, the raster of navigation costmaps (and of the
    simulator's true occupancy)."""
    occ = np.zeros(ws.shape, bool)
    for rect in np.asarray(rects, dtype=np.float64).reshape(-1, 5):
        r = math.hypot(rect[3], rect[4]) + ws.pixel  # the cells the box can reach (a bound)
        lo = ws.world_to_pix(rect[:2] + np.array([-r, r]))
        hi = ws.world_to_pix(rect[:2] + np.array([r, -r]))
        win = tuple(slice(max(int(a), 0), max(int(b) + 1, 0)) for a, b in zip(lo, hi, strict=True))
        xy = cell_centres(ws)[win]
        if not xy.size:
            continue
        cells = np.concatenate([xy, np.zeros((*xy.shape[:2], 1)), np.full((*xy.shape[:2], 2), ws.pixel / 2)], axis=-1)
        occ[win] |= rects_overlap(cells, rect)
    return occ


def own_cells(robot_pose, ws: Workspace, margin: float | None = None) -> np.ndarray:
    """(H, W) bool: cells whose square overlaps the footprint or the arm at rest (``arm.rest_part``), each grown
    by ``margin`` m (None: ``base.self_margin``).

    A more generous outline than :func:`self_mask`, for costmaps: the navigation graph must not see the
    robot as an obstacle around its own start cell."""
    robot = active_robot()
    margin = robot.base.self_margin if margin is None else float(margin)
    p = np.array([float(v) for v in robot_pose])
    parts = (*robot.base.footprint, robot.arm.rest_part)
    return cells_overlapped(np.stack(_part_rects(p, parts, pad=margin)), ws)


_GRIDS: dict[Workspace, np.ndarray] = {}


def pose_grid(ws: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """(K, H, W, 3) float64 world poses (x, y, yaw) of every cell centre and yaw bin (cached, read-only)."""
    if ws in _GRIDS:
        return _GRIDS[ws]
    xy = cell_centres(ws)
    out = np.empty((ws.n_rot, *ws.shape, 3))
    out[..., :2] = xy[None]
    out[..., 2] = ws.yaws[:, None, None]
    out.flags.writeable = False
    _GRIDS[ws] = out
    return out


def map_occupancy(
    om, robot_pose, margin_cells: int = 0, own: np.ndarray | None = None, shadow: int = SHADOW_CELLS
) -> np.ndarray:
    """(H, W) bool: cells of an :class:`~vbm.mapping.orthomap.OrthoMap` a base footprint must not cover:
    taller than ``OBSTACLE_HEIGHT`` (0.10 m) or unknown, minus the robot itself at ``robot_pose``
    (:func:`robot_cells` with its ``shadow``; ``own``: that mask if already made, or another outline of the
    robot, such as :func:`own_cells` for a costmap), dilated by ``margin_cells`` (3 x 3) for safety. The one
    occupancy made from a map: the footprint checks, ``nbs-map`` and the ``hybrid`` costmap
    (:mod:`vbm.policy.hybrid`)."""
    from scipy.ndimage import binary_dilation

    occ = (om.height > OBSTACLE_HEIGHT) | ~om.known
    occ &= ~(robot_cells(om, robot_pose, shadow) if own is None else own)
    if margin_cells > 0:
        occ = binary_dilation(occ, structure=np.ones((3, 3), bool), iterations=margin_cells)
    return occ


def clear_poses(
    occ: np.ndarray, ws: Workspace, pad: float | None = None, window: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """(H, W) bool occupancy -> (K, H, W) bool: base poses whose footprint (grown by ``pad`` m, None:
    ``base.check_pad``) covers no
    occupied cell centre and stays inside the workspace (the map-side check every proposed pose must pass).
    ``window``: only the poses in these rows and columns are tested (:func:`footprint_hits`; False elsewhere)."""
    return ~footprint_hits(occ, ws, pad, window) & _inside_grid(ws)


def clear_poses_fitted(
    occ: np.ndarray,
    ws: Workspace,
    where: np.ndarray | None = None,
    hidden: np.ndarray | None = None,
    pad: float | None = None,
    clearance: float = 0.0,
    ragged: bool = False,
    fitted: FittedBoxes | None = None,
    bleed: float = 0.0,
    corners: bool = True,
    points: np.ndarray | None = None,
    edge_yaw_faces: bool = True,
) -> np.ndarray:
    """(H, W) bool occupancy -> (K, H, W) bool, as :func:`clear_poses`, but the components of ``occ`` that
    :func:`vbm.policy.boxes.fit_boxes` explains as rectangles are tested exactly against those rectangles
    (footprint grown by ``clearance`` m; sub-cell edges, no ``pad``); the other cells as in :func:`clear_poses`
    with the footprint grown by ``pad`` + ``clearance``.

    ``where``: (K, H, W) bool, the poses to test against the rectangles (False elsewhere in the answer); None:
    all (slower: the exact test costs about 1 us a pose). ``hidden``: (H, W) bool cells the map cannot see
    into (the robot's own: :func:`self_mask`), which a fitted box may cover or not. ``ragged``: a map from
    sensors, whose box edges are ragged by a cell, and its boxes taken ``bleed`` m smaller on every side
    (:func:`vbm.policy.boxes.fit_components`, with its ``corners`` and its edges put where the views' ``points``
    say, each box turned onto them first with ``edge_yaw_faces``). ``fitted``: the boxes of ``occ`` already fitted
    (:func:`fit_ahead`, same ``hidden``, ``ragged``, ``bleed``, ``corners``, ``points`` and ``edge_yaw_faces``, on a
    window holding this one's): the same answer, without fitting them here."""
    robot = active_robot()
    pad = _pad(pad, robot)
    near = box = None
    if where is not None:  # only boxes a footprint at one of these poses can reach are worth fitting
        box = true_box(where.any(axis=0))
        if box is None:
            return np.zeros(where.shape, dtype=bool)
        near = reach_of(ws, box, pad)
    if fitted is None:  # the same fit as made ahead for this window (None: anywhere)
        fitted = fit_ahead(occ, ws, box, hidden, pad, ragged, bleed, corners, points, edge_yaw_faces)
    rects, explained = fitted.within(near)
    rest = occ & ~explained
    if near is not None:  # cells beyond the window cannot reach a footprint at a pose of ``where``
        inside = np.zeros_like(rest)
        inside[near] = True
        rest &= inside
    # every cell near the poses explained by rectangles (the usual case on an exact map): no FFT needed
    ok = clear_poses(rest, ws, pad + clearance, box) if rest.any() else _inside_grid(ws).copy()
    if where is not None:
        ok &= where
    if len(rects):
        idx = mask_to_kvu(ok)
        hit = footprint_collides(ws.index_to_pose(idx), rects, clearance)
        ok[tuple(idx[hit].T)] = False
    return ok


def reach_of(ws: Workspace, window: tuple[int, int, int, int], pad: float | None = None) -> tuple[slice, slice]:
    """The cells a footprint (grown by ``pad`` m; None: ``base.check_pad``) at a pose in ``window`` (rows v0:v1,
    columns u0:u1) can reach: the window grown by the robot's circumscribed radius and a cell, as (rows,
    columns) slices (the stops may lie past the grid)."""
    robot = active_robot()
    r = math.ceil((robot.circumscribed_radius + _pad(pad, robot)) / ws.pixel) + 1
    v0, v1, u0, u1 = (int(i) for i in window)
    return slice(max(v0 - r, 0), v1 + r), slice(max(u0 - r, 0), u1 + r)


def fit_ahead(
    occ: np.ndarray,
    ws: Workspace,
    window: tuple[int, int, int, int] | None,
    hidden: np.ndarray | None = None,
    pad: float | None = None,
    ragged: bool = False,
    bleed: float = 0.0,
    corners: bool = True,
    points: np.ndarray | None = None,
    edge_yaw_faces: bool = True,
) -> FittedBoxes:
    """The boxes :func:`clear_poses_fitted` fits for poses inside ``window`` (rows v0:v1, columns u0:u1; None:
    anywhere), fitted before the poses are known (:func:`vbm.policy.boxes.fit_components` on every component a
    footprint there can reach): pass them as its ``fitted``, with the same ``hidden``, ``ragged``, ``bleed``,
    ``corners``, ``points`` and ``edge_yaw_faces``."""
    near = None if window is None else reach_of(ws, window, pad)
    return fit_components(
        occ,
        ws,
        hidden,
        near=near,
        ragged=ragged,
        bleed=bleed,
        corners=corners,
        points=points,
        edge_yaw_faces=edge_yaw_faces,
    )


def top_view_path(robot: RobotDescription | None = None) -> Path:
    """The robot's top view (``look.top_view`` in its data folder; made by python -m vbm.sim.world.robot_template)."""
    robot = robot or active_robot()
    return robot.file(robot.look.top_view)


def _robot_top() -> dict[str, np.ndarray]:
    return _robot_top_of(active_robot())


@lru_cache(maxsize=4)
def _robot_top_of(robot: RobotDescription) -> dict[str, np.ndarray]:
    with np.load(top_view_path(robot)) as d:
        return {k: d[k] for k in ("height", "rgb", "origin", "step")}


def stamp_self(om, robot_pose, shadow: int = SHADOW_CELLS):
    """The map with the robot drawn at ``robot_pose`` as the analytic ortho map draws it (its collision model
    from above, :func:`top_view_path`), over the cells of its box its body can explain (:func:`robot_cells`:
    a tall cell of the box away from its model, such as a table beside the arm, is left as the map shows it).

    Cameras see the robot's visual meshes, which the training maps never showed; on such maps stage 1 fails
    around the robot (BENCHMARKS.md). The planner knows its own body and where it stands, so every map it
    plans on shows the robot the way training did. Cells of the robot's box that its model leaves free get the
    floor (height 0, floor colour) and count as known, as do the unknown cells within ``shadow`` cells around it
    (the floor its body hides: :func:`robot_cells`).

    Args:
        om: OrthoMap (rgb (H, W, 3) uint8, height (H, W) float32 m, known (H, W) bool), world frame.
        robot_pose: (x, y, yaw) of the base, m / rad.
        shadow: cells around the robot's box whose unknown cells are its shadow (0: none).
    Returns:
        a new OrthoMap (the input is not changed).
    """
    return stamp_self_cells(om, robot_pose, shadow)[0]


def stamp_self_cells(om, robot_pose, shadow: int = SHADOW_CELLS):
    """:func:`stamp_self` and the cells it drew the robot over: (OrthoMap, (H, W) bool :func:`robot_cells`) (the
    planner's footprint check needs both, and they are made once)."""
    t = _robot_top()
    ws = om.workspace
    cells = np.zeros(ws.shape, dtype=bool)
    own = _own_window(om, robot_pose, shadow)
    if own is None or not own[2].any():
        return om, cells
    win, box, m, (j, i) = own
    cells[win] = m
    rgb, height, known = om.rgb.copy(), om.height.copy(), om.known.copy()
    # the floor the robot hides beside its box is floor (the top view's colour at its nearest edge)
    height[win][m] = np.where(box[m], np.minimum(t["height"][j[m], i[m]], ws.z_max), 0.0)
    rgb[win][m] = t["rgb"][j[m], i[m]]
    known[win][m] = True
    return om.with_layers(rgb, height, known), cells
