"""Pure 2-D geometry on oriented rectangles (top-down footprints), angles and planar frames.

A rectangle is an array ``(..., 5)`` float64 ``(cx, cy, yaw, hx, hy)``: centre in metres (world frame),
yaw in radians CCW from +x, half extents along its own x and y in metres.
"""

from __future__ import annotations

import math

import numpy as np


def rect_corners(rect: np.ndarray) -> np.ndarray:
    """(..., 5) rectangles -> (..., 4, 2) corner positions (x, y) in metres, CCW order."""
    rect = np.asarray(rect, dtype=np.float64)
    c, s = np.cos(rect[..., 2]), np.sin(rect[..., 2])
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    lx = rect[..., 3, None] * sx
    ly = rect[..., 4, None] * sy
    x = rect[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = rect[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([x, y], axis=-1)


def rects_overlap(a: np.ndarray, b: np.ndarray, clearance: float = 0.0) -> np.ndarray:
    """Separating-axis test of two broadcastable sets of rectangles.

    Args:
        a, b: (..., 5) rectangles (see module doc); shapes broadcast.
        clearance: metres added to every half extent of ``a`` (a positive value also flags near misses).
    Returns:
        (...) bool, True where the rectangles overlap (touching counts as no overlap).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = b[..., :2] - a[..., :2]
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    cb, sb = np.cos(b[..., 2]), np.sin(b[..., 2])
    ahx, ahy = a[..., 3] + clearance, a[..., 4] + clearance
    bhx, bhy = b[..., 3], b[..., 4]
    sep = np.zeros(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]), dtype=bool)
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = ahx * np.abs(ux * ca + uy * sa) + ahy * np.abs(-ux * sa + uy * ca)
        rb = bhx * np.abs(ux * cb + uy * sb) + bhy * np.abs(-ux * sb + uy * cb)
        sep |= np.abs(d[..., 0] * ux + d[..., 1] * uy) >= ra + rb
    return ~sep


def points_in_rect(xy: np.ndarray, rect: np.ndarray, pad: float = 0.0) -> np.ndarray:
    """(..., 2) points and one (5,) rectangle -> (...) bool, True inside the rectangle grown by ``pad`` m."""
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(rect[2]), np.sin(rect[2])
    dx, dy = xy[..., 0] - rect[0], xy[..., 1] - rect[1]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    return (np.abs(lx) <= rect[3] + pad) & (np.abs(ly) <= rect[4] + pad)


def body_to_world(pose: np.ndarray, local_xy: np.ndarray) -> np.ndarray:
    """Points in a body frame to the world.

    Args:
        pose: (..., 3) body poses (x, y, yaw) in the world.
        local_xy: (..., 2) points in the body frame, metres.
    Returns:
        (..., 2) world points.
    """
    pose = np.asarray(pose, dtype=np.float64)
    local_xy = np.asarray(local_xy, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    x = pose[..., 0] + c * local_xy[..., 0] - s * local_xy[..., 1]
    y = pose[..., 1] + s * local_xy[..., 0] + c * local_xy[..., 1]
    return np.stack([x, y], axis=-1)


def world_to_body(pose: np.ndarray, world_xy: np.ndarray) -> np.ndarray:
    """Inverse of :func:`body_to_world`: (..., 2) world points into the frame of (..., 3) poses."""
    pose = np.asarray(pose, dtype=np.float64)
    world_xy = np.asarray(world_xy, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    dx = world_xy[..., 0] - pose[..., 0]
    dy = world_xy[..., 1] - pose[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def _remainder_angle(a: float) -> float:
    if not math.isfinite(a):
        return a
    r = math.remainder(a, 2.0 * math.pi)
    return math.pi if r <= -math.pi else r


def wrap_angle(a: np.ndarray | float, include_pi: bool = False) -> np.ndarray:
    """Angles in radians, element-wise, wrapped by whole turns into one of two half-open ranges:

    * ``[-pi, pi)`` (default): ``np.mod(a + pi, 2 pi) - pi`` (pi itself comes out as -pi; the sum rounds, so an
      angle already inside may move by a few ulps: for turns and comparisons). NaN and inf give NaN.
    * ``(-pi, pi]`` (``include_pi``; the range of yaws on the wire, :mod:`vbm.execution.messages`): the IEEE
      remainder by 2 pi (``math.remainder``), exact for any finite float (an angle already inside comes back
      unchanged; pi stays pi, -pi becomes pi). NaN and inf pass through.

    Returns float64 of ``a``'s shape (a numpy float64 for a scalar)."""
    if include_pi:
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 0:
            return np.float64(_remainder_angle(float(a)))
        return np.vectorize(_remainder_angle, otypes=[np.float64])(a)
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi


# ----------------------------------------------------------------------------------- planar frames
def se2_compose(a, b) -> tuple[float, float, float]:
    """Planar transforms: ``a`` (x, y, yaw of frame B in frame A; m, m, rad) then ``b`` (a pose in frame B)
    -> ``b`` in frame A, yaw wrapped to [-pi, pi)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], float(wrap_angle(a[2] + b[2])))


def se2_invert(a) -> tuple[float, float, float]:
    """The inverse of the planar transform ``a`` (x, y, yaw): ``se2_compose(se2_invert(a), a)`` is identity."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], float(wrap_angle(-a[2])))


def se2_matrix(a) -> np.ndarray:
    """Planar (x, y, yaw) -> the (4, 4) float64 homogeneous transform (z = 0, rotation about z)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([[c, -s, 0, a[0]], [s, c, 0, a[1]], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
