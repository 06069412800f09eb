"""Typed, validated configuration of the simulated world (defaults in code).

All lengths in metres, angles in degrees in the config (radians inside the code).
The tree's ``scene`` section (:class:`vbm.common.config.Config`) holds these fields; bad values raise
:class:`vbm.common.config.ConfigError` naming the key (``scene.n_obstacles``).
"""

from __future__ import annotations

import math
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from vbm.common.cli import effective_config
from vbm.common.config import Config, ConfigError, validate
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace


class SceneConfig(BaseModel):
    """How random scenes are drawn.

    The table is a solid block (a cabinet-style table: the base cannot drive under it) with a green cube on
    top; obstacles are boxes standing on the floor. Robot: see :mod:`sim.robot`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    table_length: float = Field(1.6, gt=0.0, description="table size along its own x, m")
    table_width: float = Field(0.8, gt=0.0, description="table size along its own y, m")
    table_height: float = Field(0.6, gt=0.05, le=1.2, description="table top above the floor, m")
    table_yaw_deg: tuple[float, float] = Field((0.0, 360.0), description="table yaw range, deg")
    table_center_range: float = Field(
        0.6, ge=0.0, description="table centre drawn uniformly in [-r, r]^2 around the workspace centre, m"
    )
    cube_size: float = Field(0.075, gt=0.0, le=0.15, description="edge of the green cube, m")
    cube_edge_margin: float = Field(0.06, ge=0.0, description="min distance of the cube from the table edge, m")
    n_obstacles: tuple[int, int] = Field((0, 4), description="obstacle count range (inclusive)")
    obstacle_size: tuple[float, float] = Field((0.2, 0.6), description="obstacle edge range, m")
    obstacle_height: tuple[float, float] = Field((0.3, 1.2), description="obstacle height range, m")
    robot_max_dist: float = Field(3.0, gt=0.0, description="robot start within this distance of the table centre, m")
    max_tries: int = Field(200, ge=1, description="rejection-sampling tries per placed item")
    workspace: Workspace = DEFAULT_WORKSPACE

    @model_validator(mode="after")
    def _check(self) -> SceneConfig:
        ws = self.workspace
        for name in ("n_obstacles", "obstacle_size", "obstacle_height", "table_yaw_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: lower bound {lo} is above upper bound {hi}")
        if self.n_obstacles[0] < 0:
            raise ValueError(f"n_obstacles: counts must be >= 0, got {self.n_obstacles}")
        if self.obstacle_size[0] <= 0 or self.obstacle_height[0] <= 0:
            raise ValueError("obstacle_size/obstacle_height: must be positive")
        if self.obstacle_height[0] < 0.2:
            raise ValueError("obstacle_height: must be >= 0.2 m (lower boxes would pass under the chassis)")
        if self.cube_size + 2 * self.cube_edge_margin > min(self.table_length, self.table_width):
            raise ValueError("cube_edge_margin: the cube does not fit on the table with this margin")
        diag = math.hypot(self.table_length, self.table_width) / 2.0
        half_ws = min(ws.x_max - ws.x_min, ws.y_max - ws.y_min) / 2.0
        if diag + self.table_center_range > half_ws:
            raise ValueError(
                f"table_length/table_width: a {self.table_length} x {self.table_width} m table "
                f"(placed within {self.table_center_range} m of the centre, any yaw) does not fit the "
                f"{2 * half_ws:.2f} m workspace"
            )
        ws_area = (ws.x_max - ws.x_min) * (ws.y_max - ws.y_min)
        need = self.table_length * self.table_width + self.n_obstacles[1] * self.obstacle_size[1] ** 2
        if need > 0.35 * ws_area:
            raise ValueError(
                f"n_obstacles: up to {self.n_obstacles[1]} obstacles of {self.obstacle_size[1]} m do not fit "
                f"(table + obstacles would cover {need:.1f} of {ws_area:.1f} m^2; limit 35 %)"
            )
        return self


def scene_of(cfg: Config) -> SceneConfig:
    """The tree's ``scene`` section as a SceneConfig on the tree's workspace (one-line errors naming the key)."""
    values = dict(cfg.scene)
    if "workspace" in values:
        raise ConfigError("invalid scene.workspace: set the top-level workspace section instead")
    return validate(SceneConfig, {**values, "workspace": cfg.workspace}, "scene")


def with_scene_defaults(cfg: Config) -> Config:
    """The tree with its ``scene`` section filled in (what ``--dump-config`` of a simulator command prints)."""
    scene = scene_of(cfg).model_dump(mode="json", exclude={"workspace"})
    return cfg.model_copy(update={"scene": scene})


def sim_config(path: Path | None, dump: bool = False, overrides: dict | None = None) -> tuple[Config, SceneConfig]:
    """A simulator command's tree (``--config`` with the flags on top) and its scene family; with ``dump``, print
    the tree with the scene section filled in and exit."""
    cfg = effective_config(path, overrides, dump, extra=with_scene_defaults)
    return cfg, scene_of(cfg)
