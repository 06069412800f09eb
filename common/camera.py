"""The camera contract: what every RGB-D source (simulated rig, RealSense, Orbbec, an MCAP replay) provides.

A source is anything with

* ``id``: a unique camera name (``"cam0"``), the key in calib files and topic names;
* ``intrinsics``: the :class:`Intrinsics` of the depth image (RGB registered to depth, same size): K and the lens
  distortion (:data:`DISTORTION_MODELS`; undone by :func:`vbm.mapping.undistort.undistort_view` where views enter
  the mapping path);
* ``frames(n)``: an iterator of up to ``n`` :class:`RGBDFrame` (timestamped; RGB uint8, depth float32 m);
* ``close()``.

Depth follows the project convention: float32 metres along the optical axis (z-depth), 0 or NaN invalid.
A driver that delivers 16UC1 millimetres converts with :func:`depth_from_mm`. Camera axes are OpenCV's
(x right, y down, z forward); extrinsics are ``T_world_camera`` (4 x 4) and live in the calib file
(:mod:`calib.calibfile`), not in the source.

A real driver fits behind :class:`CameraSource` by wrapping its pipeline: ``frames`` pulls aligned
colour + depth pairs, stamps them with the device time in seconds, and yields :class:`RGBDFrame`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class CameraError(ValueError):
    """A frame or intrinsics do not satisfy the camera contract; the message names the camera."""


DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}
"""ROS ``sensor_msgs/CameraInfo`` distortion models and their number of coefficients (OpenCV's order):

* ``plumb_bob``: (k1, k2, t1, t2, k3), Brown-Conrady radial + tangential (OpenCV's 5-coefficient model);
* ``rational_polynomial``: (k1, k2, t1, t2, k3, k4, k5, k6), radial as a ratio of polynomials (OpenCV's 8);
* ``equidistant``: (k1, k2, k3, k4), Kannala-Brandt fisheye (OpenCV's ``cv2.fisheye``).
"""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (OpenCV convention: pixel (0, 0) centre at u = v = 0) with the lens distortion of the image.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
        distortion_model: one of :data:`DISTORTION_MODELS` (``plumb_bob`` by default).
        d: the model's coefficients (OpenCV's order, unitless, on normalised image coordinates), a tuple of
            floats; empty (the default) means zeros of the model's length: no distortion. A pixel (u, v) of the
            image is ``K @ distort(x, y, 1)`` of the ray (x, y, 1) in the camera frame (OpenCV axes).

    Raises:
        CameraError: a bad size or focal length, an unknown model, or ``d`` of the wrong length or not finite
            (one line).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    d: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"intrinsics: image size must be positive, got {self.width} x {self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise CameraError(f"intrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        n = DISTORTION_MODELS.get(self.distortion_model)
        if n is None:
            raise CameraError(
                f"intrinsics: unknown distortion model {self.distortion_model!r} (use one of "
                f"{', '.join(DISTORTION_MODELS)})"
            )
        try:
            d = tuple(float(v) for v in np.asarray(self.d, dtype=np.float64).reshape(-1))
        except (TypeError, ValueError):
            raise CameraError(f"intrinsics: distortion coefficients {self.d!r} are not numbers") from None
        if not d:
            d = (0.0,) * n
        if len(d) != n:
            raise CameraError(
                f"intrinsics: {self.distortion_model} takes {n} distortion coefficients, got {len(d)}: {list(d)}"
            )
        if not all(np.isfinite(d)):
            raise CameraError(f"intrinsics: distortion coefficients must be finite, got {list(d)}")
        object.__setattr__(self, "d", d)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """(n,) float64 distortion coefficients of :attr:`distortion_model` (OpenCV's order)."""
        return np.array(self.d, dtype=np.float64)

    @property
    def distorted(self) -> bool:
        """Whether the image has lens distortion (any coefficient is not 0)."""
        return any(v != 0.0 for v in self.d)

    def pinhole(self) -> Intrinsics:
        """The same K without distortion (what an image undistorted onto K has)."""
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view ``hfov_deg``."""
        f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
        return Intrinsics(width, height, float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    @staticmethod
    def from_matrix(K, width: int, height: int, distortion_model: str | None = None, d=None) -> Intrinsics:
        """From a (3, 3) camera matrix ``K`` (pixels), the image size and (optionally) the lens distortion, as a
        recorded frame or a CameraInfo carries them (``d`` None or empty: none)."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return Intrinsics(
            int(width),
            int(height),
            float(K[0, 0]),
            float(K[1, 1]),
            float(K[0, 2]),
            float(K[1, 2]),
            distortion_model or "plumb_bob",
            () if d is None else tuple(np.asarray(d, dtype=np.float64).reshape(-1)),
        )

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention kept; distortion acts on
        normalised coordinates, so ``d`` is unchanged)."""
        w, h = int(round(self.width * factor)), int(round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(
            w,
            h,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.distortion_model,
            self.d,
        )

    def to_dict(self) -> dict:
        """``width height fx fy cx cy``, plus ``distortion_model`` and ``d`` (a list) when the image is distorted
        (so an undistorted camera's dict is what it always was)."""
        out = {k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy")}
        if self.distorted:
            out["distortion_model"] = self.distortion_model
            out["d"] = list(self.d)
        return out

    @staticmethod
    def from_dict(d: dict) -> Intrinsics:
        """Inverse of :meth:`to_dict` (``distortion_model`` and ``d`` optional; ``D`` is read as ``d``)."""
        try:
            return Intrinsics(
                int(d["width"]),
                int(d["height"]),
                float(d["fx"]),
                float(d["fy"]),
                float(d["cx"]),
                float(d["cy"]),
                str(d.get("distortion_model") or "plumb_bob"),
                tuple(d.get("d", d.get("D")) or ()),
            )
        except KeyError as exc:
            raise CameraError(f"intrinsics: missing field {exc.args[0]!r}") from None


def plumb_bob_from_modified_brown_conrady(
    coeffs, width: int, height: int, fx: float, fy: float, cx: float, cy: float
) -> tuple[tuple[float, ...], float]:
    """librealsense's (modified / inverse) Brown-Conrady coefficients -> the ROS ``plumb_bob`` of the same lens.

    librealsense projects both ``RS2_DISTORTION_MODIFIED_BROWN_CONRADY`` and ``..._INVERSE_BROWN_CONRADY`` with
    ``coeffs`` = (k1, k2, p1, p2, k3) as OpenCV does, except that the tangential terms act on the radially distorted
    point (``rs2_project_point_to_pixel``). With p1 = p2 = 0 that is ``plumb_bob`` exactly; otherwise the
    ``plumb_bob`` coefficients are fitted (linear least squares in pixels, on a 41 x 31 grid of rays spanning the
    image and 5 % beyond).

    Returns:
        (d: plumb_bob (k1, k2, t1, t2, k3), the largest fit residual over the grid in pixels: 0 when exact).
    """
    c = [float(v) for v in coeffs][:5]
    k1, k2, p1, p2, k3 = c + [0.0] * (5 - len(c))
    if p1 == 0.0 and p2 == 0.0:
        return (k1, k2, 0.0, 0.0, k3), 0.0
    u = np.linspace(-0.05 * width, 1.05 * width, 41) - 0.5
    v = np.linspace(-0.05 * height, 1.05 * height, 31) - 0.5
    uu, vv = np.meshgrid(u, v)
    x, y = ((uu - cx) / fx).ravel(), ((vv - cy) / fy).ravel()
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xf, yf = x * f, y * f
    xd = xf + 2 * p1 * xf * yf + p2 * (r2 + 2 * xf * xf)  # librealsense's forward model
    yd = yf + 2 * p2 * xf * yf + p1 * (r2 + 2 * yf * yf)
    ax = np.column_stack([x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3]) * fx
    ay = np.column_stack([y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3]) * fy
    A = np.vstack([ax, ay])
    b = np.concatenate([(xd - x) * fx, (yd - y) * fy])
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    res = np.abs(A @ sol - b).reshape(2, -1)
    return tuple(float(s) for s in sol), float(np.hypot(res[0], res[1]).max())


@dataclass
class RGBDFrame:
    """One registered colour + depth pair.

    Attributes:
        camera_id: the source's id.
        stamp: capture time, seconds (device or simulation clock).
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metres along the optical axis; 0 or NaN invalid.
    """

    camera_id: str
    stamp: float
    rgb: np.ndarray
    depth: np.ndarray


@runtime_checkable
class CameraSource(Protocol):
    """What the mapping path needs from a camera."""

    @property
    def id(self) -> str: ...

    @property
    def intrinsics(self) -> Intrinsics: ...

    def frames(self, n: int) -> Iterator[RGBDFrame]:
        """Up to ``n`` consecutive frames (fewer, or none, if the device delivers fewer)."""
        ...

    def close(self) -> None: ...


def depth_from_mm(depth_mm: np.ndarray) -> np.ndarray:
    """16UC1 millimetres (0 invalid) -> float32 metres (0 invalid)."""
    return np.asarray(depth_mm).astype(np.float32) * np.float32(0.001)


def check_frame(frame: RGBDFrame, intr: Intrinsics) -> int:
    """Validate a frame against its camera's intrinsics and the contract.

    Non-finite depth (NaN, +-inf) and negative depth are set to 0 (invalid) in place.

    Returns:
        the number of non-finite or negative depth pixels that were masked (the caller may warn).
    Raises:
        CameraError: wrong dtype or shape (the message names the camera and both sizes).
    """
    cid = frame.camera_id
    H, W = intr.shape
    if not isinstance(frame.depth, np.ndarray) or frame.depth.ndim != 2:
        raise CameraError(f"camera {cid}: depth must be a 2-D array, got {getattr(frame.depth, 'shape', None)}")
    if frame.depth.shape != (H, W):
        raise CameraError(
            f"camera {cid}: depth image is {frame.depth.shape[1]} x {frame.depth.shape[0]} but the intrinsics "
            f"say {W} x {H}"
        )
    if frame.rgb.shape != (H, W, 3):
        raise CameraError(
            f"camera {cid}: rgb image has shape {frame.rgb.shape}, expected {(H, W, 3)} (registered to depth)"
        )
    if frame.rgb.dtype != np.uint8:
        raise CameraError(f"camera {cid}: rgb must be uint8, got {frame.rgb.dtype}")
    if frame.depth.dtype != np.float32:
        if frame.depth.dtype == np.uint16:
            raise CameraError(f"camera {cid}: depth is uint16; convert millimetres with mapping.camera.depth_from_mm")
        frame.depth = frame.depth.astype(np.float32)
    if frame.depth.size and frame.depth.min() >= 0 and frame.depth.max() < np.inf:  # NaN fails both: the slow path
        return 0
    bad = ~np.isfinite(frame.depth)
    bad |= frame.depth < 0
    # NaN is a legal "invalid" marker; count only the others as suspicious
    n_bad = int(bad.sum() - np.isnan(frame.depth).sum())
    if bad.any():
        frame.depth = np.where(bad, np.float32(0), frame.depth)
    return n_bad
