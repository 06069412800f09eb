"""The workspace grid: the one definition of bounds, pixel size, orientation bins and pix<->world maps.

Conventions (world frame: metres, z up, origin on the floor at the workspace centre, yaw CCW from +x):

* column ``u = floor((x - x_min) / pixel)``, row ``v = floor((y_max - y) / pixel)``; an image shown with
  row 0 on top is the room seen from above with +x right and +y up.
* a counter-clockwise rotation of the room by 90 deg is ``np.rot90(img, 1, axes=(-2, -1))`` of the image.
* orientation bins ``theta_k = 2 * pi * k / K``, k = 0..K-1.

Every other module imports :data:`DEFAULT_WORKSPACE` or builds a :class:`Workspace`; nobody re-derives
the grid.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

WORLD_FRAME = "map"  # the world frame's default name (Nav2's global frame): goals, poses, ROS 2 goal, MCAP


class Workspace(BaseModel):
    """Square-pixel top-down grid over the room.

    Attributes:
        x_min, x_max, y_min, y_max: bounds in metres (world frame).
        pixel: cell edge in metres.
        z_max: highest height the grid represents, metres.
        n_rot: number K of yaw bins.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    x_min: float = -2.4
    x_max: float = 2.4
    y_min: float = -2.4
    y_max: float = 2.4
    pixel: float = Field(0.03, gt=0.0)
    z_max: float = Field(2.0, gt=0.0)
    n_rot: int = Field(8, ge=1)

    @model_validator(mode="after")
    def _check(self) -> Workspace:
        if self.x_max <= self.x_min:
            raise ValueError("x_max must be greater than x_min")
        if self.y_max <= self.y_min:
            raise ValueError("y_max must be greater than y_min")
        for name, span in (("x", self.x_max - self.x_min), ("y", self.y_max - self.y_min)):
            n = span / self.pixel
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"{name} span {span} m is not a whole number of {self.pixel} m pixels")
        return self

    # ----------------------------------------------------------------- sizes
    @property
    def width(self) -> int:
        """W, number of columns (along +x)."""
        return int(round((self.x_max - self.x_min) / self.pixel))

    @property
    def height(self) -> int:
        """H, number of rows (along -y)."""
        return int(round((self.y_max - self.y_min) / self.pixel))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)

    @property
    def yaws(self) -> np.ndarray:
        """(K,) float64 bin-centre yaws in radians, ``2*pi*k/K``."""
        return 2.0 * np.pi * np.arange(self.n_rot) / self.n_rot

    # -------------------------------------------------------- positions
    def world_to_pix(self, xy: np.ndarray) -> np.ndarray:
        """World positions to pixel indices.

        Args:
            xy: (..., 2) float, metres, world frame.
        Returns:
            (..., 2) int64 ``(v, u)`` = (row, column); may lie outside the grid (see :meth:`inside`).
        """
        xy = np.asarray(xy, dtype=np.float64)
        u = np.floor((xy[..., 0] - self.x_min) / self.pixel + 1e-9)
        v = np.floor((self.y_max - xy[..., 1]) / self.pixel + 1e-9)
        return np.stack([v, u], axis=-1).astype(np.int64)

    def pix_to_world(self, vu: np.ndarray) -> np.ndarray:
        """Pixel indices to the world position of the cell centre.

        Args:
            vu: (..., 2) int or float ``(v, u)``.
        Returns:
            (..., 2) float64 ``(x, y)`` in metres.
        """
        vu = np.asarray(vu, dtype=np.float64)
        x = self.x_min + (vu[..., 1] + 0.5) * self.pixel
        y = self.y_max - (vu[..., 0] + 0.5) * self.pixel
        return np.stack([x, y], axis=-1)

    def inside(self, vu: np.ndarray) -> np.ndarray:
        """(..., 2) pixel indices -> (...,) bool, True where on the grid."""
        vu = np.asarray(vu)
        return (vu[..., 0] >= 0) & (vu[..., 0] < self.height) & (vu[..., 1] >= 0) & (vu[..., 1] < self.width)

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(..., 2) world positions -> (...,) bool, True where at least ``margin`` m inside the bounds."""
        xy = np.asarray(xy, dtype=np.float64)
        return (
            (xy[..., 0] >= self.x_min + margin)
            & (xy[..., 0] <= self.x_max - margin)
            & (xy[..., 1] >= self.y_min + margin)
            & (xy[..., 1] <= self.y_max - margin)
        )

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) float64 world ``(x, y)`` of every cell centre."""
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        return self.pix_to_world(np.stack([v, u], axis=-1))

    # ------------------------------------------------------------- yaw
    def yaw_to_bin(self, yaw: np.ndarray | float) -> np.ndarray:
        """Yaw in radians (any range) -> nearest bin index in [0, K) (int64, same shape)."""
        step = 2.0 * math.pi / self.n_rot
        return np.mod(np.round(np.asarray(yaw, dtype=np.float64) / step), self.n_rot).astype(np.int64)

    def bin_to_yaw(self, k: np.ndarray | int) -> np.ndarray:
        """Bin index -> yaw in radians in [0, 2*pi) (float64, same shape)."""
        return np.mod(np.asarray(k, dtype=np.float64), self.n_rot) * (2.0 * math.pi / self.n_rot)

    # ------------------------------------------------------------ poses
    def pose_to_index(self, pose: np.ndarray) -> np.ndarray:
        """(..., 3) world poses ``(x, y, yaw)`` -> (..., 3) int64 ``(k, v, u)``."""
        pose = np.asarray(pose, dtype=np.float64)
        vu = self.world_to_pix(pose[..., :2])
        k = self.yaw_to_bin(pose[..., 2])
        return np.concatenate([k[..., None], vu], axis=-1)

    def index_to_pose(self, kvu: np.ndarray) -> np.ndarray:
        """(..., 3) ``(k, v, u)`` -> (..., 3) float64 world poses ``(x, y, yaw)`` at cell centre / bin yaw."""
        kvu = np.asarray(kvu)
        xy = self.pix_to_world(kvu[..., 1:3])
        yaw = self.bin_to_yaw(kvu[..., 0])
        return np.concatenate([xy, yaw[..., None]], axis=-1)


DEFAULT_WORKSPACE = Workspace()


def true_box(plane: np.ndarray) -> tuple[int, int, int, int] | None:
    """The rows ``v0:v1`` and columns ``u0:u1`` (ends exclusive) holding every True cell of an (H, W) bool
    array, as ``(v0, v1, u0, u1)``; None when there is none."""
    rows = np.flatnonzero(plane.any(axis=1))
    if not len(rows):
        return None
    cols = np.flatnonzero(plane.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def mask_to_kvu(mask: np.ndarray) -> np.ndarray:
    """``np.argwhere`` of a (K, H, W) bool pose mask: (N, 3) int64 ``(k, v, u)``, the same rows in the same order,
    read off the window of the grid that holds its poses (the planner's masks fill a small part of the grid:
    3-4x faster there)."""
    mask = np.asarray(mask, dtype=bool)
    box = true_box(mask.any(axis=0))
    if box is None:
        return np.zeros((0, 3), np.int64)
    v0, v1, u0, u1 = box
    flat = np.flatnonzero(mask[:, v0:v1, u0:u1])
    k, rest = np.divmod(flat, (v1 - v0) * (u1 - u0))
    v, u = np.divmod(rest, u1 - u0)
    return np.stack([k, v + v0, u + u0], axis=1).astype(np.int64, copy=False)
