"""The orthographic top-down map the policy consumes: RGB + height on the workspace grid."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vbm.mapping.workspace import DEFAULT_WORKSPACE, Workspace

OBSTACLE_HEIGHT = 0.10  # m: map cells higher than this are obstacles for the base (floor clutter is lower)


class OrthoMapError(ValueError):
    """An ortho map has the wrong shape, dtype or values."""


@dataclass
class OrthoMap:
    """Top-down orthographic image of the room.

    Attributes:
        rgb: (H, W, 3) uint8 colour of the highest surface in each cell.
        height: (H, W) float32 metres above the floor of the highest surface; 0 on bare floor.
        known: (H, W) bool, False where nothing was observed (height there is 0 and must not be trusted).
        workspace: the grid (H, W = workspace.shape).
    """

    rgb: np.ndarray
    height: np.ndarray
    known: np.ndarray | None = None
    workspace: Workspace = field(default=DEFAULT_WORKSPACE)

    def __post_init__(self) -> None:
        shape = self.workspace.shape
        if self.known is None:
            self.known = np.ones(shape, dtype=bool)
        if self.rgb.shape != (*shape, 3) or self.rgb.dtype != np.uint8:
            raise OrthoMapError(f"rgb must be {(*shape, 3)} uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.height.shape != shape:
            raise OrthoMapError(f"height must be {shape}, got {self.height.shape}")
        if self.known.shape != shape:
            raise OrthoMapError(f"known must be {shape}, got {self.known.shape}")
        self.height = self.height.astype(np.float32, copy=False)
        if not np.isfinite(self.height).all():
            raise OrthoMapError("height has NaN or inf values; mark unknown cells with known=False instead")
