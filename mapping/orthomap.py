"""The orthographic top-down map the policy consumes: RGB + height on the workspace grid."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace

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
        detail: optional finer crop of the same room around the object (:mod:`vbm.mapping.detail`): an
            OrthoMap on a small workspace of its own (5 mm cells by default) inside this one, or None. The
            planner locates the object on it (a 3 cm cell leaves the object's position 4 mm off, median).
        sigma_m: optional 1-sigma (m) of where the map puts a surface, from its cameras' calibration (the worst
            camera's stated error at its range: :mod:`vbm.calib.uncertainty`); None where not stated (the
            simulator's exact render, a calib file without quality blocks). The planner's footprint clearance
            follows it (:func:`vbm.policy.plan.clearance_for`).
        fine: optional occupancy of the same workspace on finer cells (:mod:`vbm.mapping.fine`: 2.5 mm), or
            None. The footprint check re-tests on it the poses the map's own cells turn down.
        edge_points: optional (N, 3) float32 world points (m) of the views by the borders of the raised cells
            (:mod:`vbm.mapping.edges`), or None. The planner puts the fitted boxes' edges where they say
            (:func:`vbm.policy.boxes.refine_edges`).
    """

    rgb: np.ndarray
    height: np.ndarray
    known: np.ndarray | None = None
    workspace: Workspace = field(default=DEFAULT_WORKSPACE)
    detail: OrthoMap | None = None
    sigma_m: float | None = None
    fine: object | None = None  # a vbm.mapping.fine.FineLayer (which imports this module)
    edge_points: np.ndarray | None = None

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
        if self.sigma_m is not None:
            if not (np.isfinite(self.sigma_m) and 0.0 <= self.sigma_m < 1.0):
                raise OrthoMapError(f"sigma_m must be a finite 1-sigma in [0, 1) m, got {self.sigma_m}")
            self.sigma_m = float(self.sigma_m)
        if self.detail is not None:
            d = self.detail
            if not isinstance(d, OrthoMap) or d.detail is not None:
                raise OrthoMapError("detail must be an OrthoMap without a detail of its own")
            a, b = d.workspace, self.workspace
            tol = 1e-9
            if a.x_min < b.x_min - tol or a.x_max > b.x_max + tol or a.y_min < b.y_min - tol or a.y_max > b.y_max + tol:
                raise OrthoMapError("detail's workspace must lie inside the map's workspace")
            if a.pixel > b.pixel:
                raise OrthoMapError(f"detail's cells ({a.pixel} m) must be finer than the map's ({b.pixel} m)")
        if self.edge_points is not None:
            e = np.asarray(self.edge_points)
            if e.ndim != 2 or e.shape[1] != 3 or e.dtype != np.float32 or not np.isfinite(e).all():
                raise OrthoMapError(f"edge_points must be (N, 3) finite float32, got {e.shape} {e.dtype}")
            self.edge_points = e
        if self.fine is not None:
            check = getattr(self.fine, "check_grid", None)
            if check is None:
                raise OrthoMapError(f"fine must be a vbm.mapping.fine.FineLayer, not {type(self.fine).__name__}")
            try:
                check(self.workspace)
            except ValueError as exc:  # FineLayerError
                raise OrthoMapError(str(exc)) from None

    @property
    def fully_known(self) -> bool:
        """Every cell observed (the simulator's exact render); a map with unknown cells is one from sensors,
        whose geometry is only as good as its calibration."""
        return bool(np.all(self.known))

    def with_layers(self, rgb: np.ndarray, height: np.ndarray, known: np.ndarray) -> OrthoMap:
        """A new map on the same grid with these layers, the same detail crop, fine layer and stated error (a
        change near the robot, e.g. its own model drawn in, keeps the crop around the object)."""
        return OrthoMap(
            rgb=rgb,
            height=height,
            known=known,
            workspace=self.workspace,
            detail=self.detail,
            sigma_m=self.sigma_m,
            fine=self.fine,
            edge_points=self.edge_points,
        )
