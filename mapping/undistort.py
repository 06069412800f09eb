"""Lens distortion undone where views enter the mapping path (OpenCV): the averaged view is remapped onto its K.

A camera's :class:`~vbm.common.camera.Intrinsics` carry a distortion model and its coefficients (``plumb_bob``,
``rational_polynomial``: ``cv2.initUndistortRectifyMap``; ``equidistant``: ``cv2.fisheye``). Every consumer
downstream (back-projection, TSDF fusion, the free-space check, the detail crop, ICP, the pose graph, ChArUco PnP)
is a pinhole model on K, so a view is undistorted once, before them: :func:`vbm.mapping.pipeline.usable_views`
(called by :func:`~vbm.mapping.pipeline.build_map` and by each ``vbm-calibrate`` source) runs
:func:`undistort_views` on its views when ``mapping.undistort`` is on (the default).

**Where.** After the per-view averaging, not per frame: the N frames of a view are of a static camera, every
pixel's samples are of one ray, and the averaging is per pixel. Where the remap moves whole pixels (nearest
neighbour), undistorting the averaged depth, sample count and spread gives exactly what averaging N undistorted
frames gives; where it interpolates (inside one surface, below) it is a weighted mean of neighbouring averages,
which differs from averaging interpolated frames only through the per-pixel outlier clipping; colour is averaged
linearly, and a linear remap commutes with that mean. One remap per view instead of N.

**How.** The undistorted image keeps K (the camera matrix of the distorted image; ``R`` = I): for each of its
pixels, the map gives the pixel of the distorted image seen along the same ray. K is kept rather than
``cv2.getOptimalNewCameraMatrix``'s: every other record of the camera (the calib file's intrinsics, the fusion's
pixel stride, a ChArUco start) speaks K, and at the distortion of a real RGB-D colour camera (a few per cent at the
corners) the pixels lost at the border are few (where the K image looks past the distorted one, they are left
invalid). Depth: z-depth along the optical axis is a property of the 3-D point, unchanged by moving its pixel;
:func:`remap_depth` interpolates it bilinearly only inside one surface (the four source pixels valid and within
1 cm + 0.5 % of each other) and takes the nearest pixel elsewhere, so it is never blended across a depth edge (no
flying pixels) while slanted planes stay planes (a nearest-neighbour remap alone puts each depth on a ray up to
half a pixel off, a saw-tooth on slanted planes: on the simulated rig's noise-free renders 1.7 mm median, 18 mm at
the 99th percentile against the exact render, where this remap leaves 0.01 mm and 3-5 mm). A pixel whose source
falls outside the image is invalid (0). The sample count and standard deviation: nearest neighbour. Colour:
bilinear (``cv2.INTER_LINEAR``, the border replicated).

The result's intrinsics are :meth:`~vbm.common.camera.Intrinsics.pinhole` (K, zero distortion): undistorting is
idempotent, and a view without distortion is passed through untouched (the default for every camera whose
CameraInfo says ``d`` = 0).

The other way, :func:`distortion_canvas` makes a distorted image out of an ideal one (the simulated rig's renders,
:mod:`vbm.sim.rig.render`; the simulated ChArUco board, :func:`vbm.calib.charuco.render_board_view`).
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import numpy as np

from vbm.common.camera import Intrinsics
from vbm.mapping.average import AveragedView


def _cv():
    import cv2

    return cv2


def undistort_points(intr: Intrinsics, pixels: np.ndarray) -> np.ndarray:
    """Pixels of the distorted image -> the pixels of the same rays in the undistorted image on K.

    Args:
        intr: the distorted image's intrinsics.
        pixels: (N, 2) float (u, v) pixel coordinates (OpenCV: pixel centres at integers).
    Returns:
        (N, 2) float64 pixel coordinates on K (OpenCV's iterative inverse of the model).
    """
    cv2 = _cv()
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    if not intr.distorted or len(p) == 0:
        return p.reshape(-1, 2).copy()
    K, D = intr.K, intr.D
    if intr.distortion_model == "equidistant":
        out = cv2.fisheye.undistortPoints(p, K, D, R=np.eye(3), P=K)
    else:
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)  # to convergence, not 5 steps
        it = getattr(cv2, "undistortPointsIter", None)  # OpenCV 4; OpenCV 5 takes the criteria in undistortPoints
        if it is not None:
            out = it(p, K, D, np.eye(3), K, crit)
        else:
            out = cv2.undistortPoints(p, K, D, None, np.eye(3), K, crit)
    return out.reshape(-1, 2).astype(np.float64)


def distort_points(intr: Intrinsics, pixels: np.ndarray) -> np.ndarray:
    """Pixels of the undistorted image on K -> the pixels of the same rays in the distorted image.

    Args:
        intr: the distorted image's intrinsics.
        pixels: (N, 2) float (u, v) pixel coordinates on K.
    Returns:
        (N, 2) float64 pixel coordinates of the distorted image (the model applied forward: ``cv2.projectPoints``).
    """
    cv2 = _cv()
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if not intr.distorted or len(p) == 0:
        return p.copy()
    rays = np.column_stack([(p[:, 0] - intr.cx) / intr.fx, (p[:, 1] - intr.cy) / intr.fy, np.ones(len(p))])
    z = np.zeros(3)
    if intr.distortion_model == "equidistant":
        out, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), z, z, intr.K, intr.D)
    else:
        out, _ = cv2.projectPoints(rays, z, z, intr.K, intr.D)
    return out.reshape(-1, 2).astype(np.float64)


@lru_cache(maxsize=32)
def undistort_maps(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the undistorted image on K, the pixel of the distorted image along the same ray.

    Returns:
        map_x, map_y: (H, W) float32 pixel coordinates in the distorted image (``cv2.remap``'s maps); read-only,
        cached per intrinsics.
    """
    mx, my = rectify_maps(intr, intr.K, (intr.width, intr.height))
    for m in (mx, my):
        m.flags.writeable = False
    return mx, my


def rectify_maps(intr: Intrinsics, K_new: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of a pinhole image with camera matrix ``K_new`` (3, 3) and ``size`` (W, H), the pixel of the
    distorted image (``intr``) along the same ray: (H, W) float32 maps (``cv2.initUndistortRectifyMap``, R = I;
    ``cv2.fisheye``'s for ``equidistant``)."""
    cv2 = _cv()
    if intr.distortion_model == "equidistant":
        return cv2.fisheye.initUndistortRectifyMap(intr.K, intr.D, np.eye(3), K_new, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(intr.K, intr.D, None, K_new, size, cv2.CV_32FC1)


@lru_cache(maxsize=16)
def distortion_canvas(intr: Intrinsics) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
    """How to make a distorted image from an ideal one (a simulator's render, a board image): the padded pinhole
    canvas to draw the ideal image on and, for each pixel of the distorted image, where to read it on that canvas
    (the inverse mapping: remap the canvas with these maps).

    Returns:
        canvas: pinhole intrinsics (same fx, fy; principal point shifted by the padding) whose image holds the ray
            of every pixel of the distorted image (plus one pixel);
        map_x, map_y: (H, W) float32 canvas pixel of each distorted pixel (``cv2.undistortPoints`` of the pixel
            grid with P = K, shifted by the padding).
    """
    H, W = intr.shape
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    ideal = undistort_points(intr, np.column_stack([uu.ravel(), vv.ravel()]))
    if not np.isfinite(ideal).all():
        raise ValueError(f"lens distortion {list(intr.d)} folds the image over (no inverse); use smaller coefficients")
    lo = np.floor(ideal.min(axis=0)) - 1
    hi = np.ceil(ideal.max(axis=0)) + 1
    pad_l, pad_t = (max(0, int(-v)) for v in lo)
    pad_r, pad_b = max(0, int(hi[0]) - (W - 1)), max(0, int(hi[1]) - (H - 1))
    canvas = Intrinsics(W + pad_l + pad_r, H + pad_t + pad_b, intr.fx, intr.fy, intr.cx + pad_l, intr.cy + pad_t)
    mx = (ideal[:, 0] + pad_l).reshape(H, W).astype(np.float32)
    my = (ideal[:, 1] + pad_t).reshape(H, W).astype(np.float32)
    for m in (mx, my):
        m.flags.writeable = False
    return canvas, mx, my


SMOOTH_ABS = 0.01  # m: four source pixels within this (+ SMOOTH_REL of the depth) are one surface: interpolated
SMOOTH_REL = 0.005


def remap_depth(depth: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Edge-aware remap of an (H, W) float32 z-depth image (m, 0 invalid) -> (h, w) float32 at the maps' (h, w).

    Bilinear where the four source pixels around the map's position are valid and agree within ``SMOOTH_ABS`` +
    ``SMOOTH_REL`` x depth (one surface: the depth along the exact ray, not the nearest pixel's, which would be up
    to half a pixel off and leave a saw-tooth on every slanted plane that point-to-plane ICP feels); nearest
    neighbour everywhere else (depth edges, holes: never blended across, no flying pixels); 0 where the source is
    outside the image.
    """
    cv2 = _cv()
    d = np.ascontiguousarray(depth, dtype=np.float32)
    near = cv2.remap(d, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    lin = cv2.remap(d, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    H, W = d.shape
    z = np.where(d > 0, d, np.nan)  # the 2 x 2 block from (v, u) to (v + 1, u + 1): its spread, inf if one is invalid
    blocks = np.stack([z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]])
    spread = np.full((H, W), np.inf, np.float32)
    spread[:-1, :-1] = np.nan_to_num(blocks.max(axis=0) - blocks.min(axis=0), nan=np.inf)
    x0 = np.floor(map_x).astype(np.int64)
    y0 = np.floor(map_y).astype(np.int64)
    ok = (x0 >= 0) & (x0 < W - 1) & (y0 >= 0) & (y0 < H - 1)
    s = np.full(map_x.shape, np.inf, np.float32)
    s[ok] = spread[y0[ok], x0[ok]]
    smooth = s < SMOOTH_ABS + SMOOTH_REL * near
    return np.where(smooth, lin, near).astype(np.float32)


def remap_nearest(img: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Nearest-neighbour remap of an (H, W) float32 image (depth, m): 0 where the source is outside the image."""
    cv2 = _cv()
    src = np.ascontiguousarray(img, dtype=np.float32)
    return cv2.remap(src, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def remap_linear(rgb: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Bilinear remap of an (H, W, 3) uint8 colour image (border replicated; the caller masks outside pixels)."""
    cv2 = _cv()
    return cv2.remap(np.ascontiguousarray(rgb), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def inside(intr: Intrinsics, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of the undistorted image whose source lies in the distorted image (nearest pixel)."""
    return (map_x > -0.5) & (map_x < intr.width - 0.5) & (map_y > -0.5) & (map_y < intr.height - 0.5)


def undistort_depth(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H, W) float32 z-depth (m, 0 invalid) of the distorted image -> the same on K (:func:`remap_depth`)."""
    if not intr.distorted:
        return depth
    mx, my = undistort_maps(intr)
    return np.where(inside(intr, mx, my), remap_depth(depth, mx, my), np.float32(0.0)).astype(np.float32)


def undistort_rgb(rgb: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) uint8 colour of the distorted image -> the same on K (bilinear; black outside the image)."""
    if not intr.distorted:
        return rgb
    mx, my = undistort_maps(intr)
    out = remap_linear(rgb, mx, my)
    out[~inside(intr, mx, my)] = 0
    return out


def undistort_view(view: AveragedView) -> AveragedView:
    """An averaged view remapped onto its K (see the module doc); the view itself when it has no distortion.

    Returns:
        a new :class:`~vbm.mapping.average.AveragedView`: ``intrinsics`` K without distortion; depth (H, W) float32
        m edge-aware (:func:`remap_depth`), count (H, W) int32 and std (H, W) float32 m by nearest neighbour (0
        where the ray leaves the distorted image); rgb (H, W, 3) uint8 bilinear; ``camera_intrinsics`` the
        intrinsics before (the lens included); the other fields as they were.
    """
    intr = view.intrinsics
    if not intr.distorted:
        return view
    mx, my = undistort_maps(intr)
    ok = inside(intr, mx, my)
    depth = np.where(ok, remap_depth(view.depth, mx, my), np.float32(0.0)).astype(np.float32)
    count = np.where(ok, remap_nearest(np.asarray(view.count, np.float32), mx, my), 0).astype(np.int32)
    std = np.where(ok, remap_nearest(view.std, mx, my), np.float32(0.0)).astype(np.float32)
    rgb = remap_linear(view.rgb, mx, my)
    rgb[~ok] = 0
    return replace(view, intrinsics=intr.pinhole(), depth=depth, rgb=rgb, count=count, std=std, camera_intrinsics=intr)


def undistort_views(views: list[AveragedView], on: bool = True) -> list[AveragedView]:
    """:func:`undistort_view` of each view (``on``: ``mapping.undistort``; off, the views are returned as they are
    and their distortion is ignored downstream: the loss the switch is there to show)."""
    return [undistort_view(v) for v in views] if on else list(views)
