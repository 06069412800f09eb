"""The camera contract: what every RGB-D source (simulated rig, RealSense, Orbbec, an MCAP replay) provides.

A source is anything with

* ``id``: a unique camera name (``"cam0"``), the key in calib files and topic names;
* ``intrinsics``: a pinhole :class:`Intrinsics` of the depth image (RGB registered to depth, same size);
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


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (OpenCV convention: pixel (0, 0) centre at u = v = 0), no distortion.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"intrinsics: image size must be positive, got {self.width} x {self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise CameraError(f"intrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view ``hfov_deg``."""
        f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
        return Intrinsics(width, height, float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention kept)."""
        w, h = int(round(self.width * factor)), int(round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(w, h, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy")}

    @staticmethod
    def from_dict(d: dict) -> Intrinsics:
        try:
            return Intrinsics(
                int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"])
            )
        except KeyError as exc:
            raise CameraError(f"intrinsics: missing field {exc.args[0]!r}") from None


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
