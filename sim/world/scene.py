"""Random scenes as plain data (no pybullet): table, cube, obstacles, robot start pose.

Everything is in the world frame (metres, radians). Sampling is seeded and deterministic.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from vbm.common.geometry import rect_corners, rects_overlap
from vbm.common.robot_description import active_robot
from vbm.policy.robot import footprint_collides
from vbm.sim.world.config import SceneConfig


class SceneError(ValueError):
    """A scene could not be drawn with the given config; the message names the field to change."""


@dataclass(frozen=True)
class Box:
    """A box standing on the floor: centre (cx, cy), yaw (rad), full sizes lx, ly, height h (m)."""

    cx: float
    cy: float
    yaw: float
    lx: float
    ly: float
    h: float

    @property
    def rect(self) -> np.ndarray:
        """(5,) footprint rectangle (cx, cy, yaw, hx, hy)."""
        return np.array([self.cx, self.cy, self.yaw, self.lx / 2, self.ly / 2])


@dataclass(frozen=True)
class SceneState:
    """The full ground-truth state of one scene.

    Attributes:
        table: the table block (top at ``table.h``).
        cube: (x, y, yaw) of the cube centre on the table; its centre height is ``table.h + cube_size/2``.
        cube_size: cube edge, m.
        obstacles: boxes on the floor.
        robot: (x, y, yaw) start pose of the base.
        seed: the seed it was drawn with (-1 if built by hand).
    """

    table: Box
    cube: tuple[float, float, float]
    cube_size: float
    obstacles: tuple[Box, ...] = field(default_factory=tuple)
    robot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = -1

    @property
    def boxes(self) -> tuple[Box, ...]:
        """Table first, then obstacles: everything the base must not touch."""
        return (self.table, *self.obstacles)

    @property
    def box_rects(self) -> np.ndarray:
        """(N, 5) footprint rectangles of :attr:`boxes`."""
        return np.stack([b.rect for b in self.boxes])

    @property
    def grasp_height(self) -> float:
        """Height of the grasp target (cube centre) above the floor, m."""
        return self.table.h + self.cube_size / 2

    def to_dict(self) -> dict:
        d = asdict(self)
        d["obstacles"] = [asdict(o) for o in self.obstacles]
        return d

    @staticmethod
    def from_dict(d: dict) -> SceneState:
        return SceneState(
            table=Box(**d["table"]),
            cube=tuple(d["cube"]),
            cube_size=float(d["cube_size"]),
            obstacles=tuple(Box(**o) for o in d["obstacles"]),
            robot=tuple(d["robot"]),
            seed=int(d.get("seed", -1)),
        )


def _inside_ws(rect: np.ndarray, cfg: SceneConfig, margin: float = 0.0) -> bool:
    ws = cfg.workspace
    cs = rect_corners(rect)
    return bool(
        (cs[:, 0] >= ws.x_min + margin).all()
        and (cs[:, 0] <= ws.x_max - margin).all()
        and (cs[:, 1] >= ws.y_min + margin).all()
        and (cs[:, 1] <= ws.y_max - margin).all()
    )


def sample_scene(cfg: SceneConfig, seed: int) -> SceneState:
    """Draw one scene.

    Order: table (yaw, centre), cube on the table, obstacles on the floor (not touching the table or
    each other), robot start pose within ``cfg.robot_max_dist`` of the table centre, collision free,
    footprint inside the workspace.

    Raises:
        SceneError: if an item cannot be placed in ``cfg.max_tries`` tries.
    """
    rng = np.random.default_rng(seed)
    ws = cfg.workspace
    ylo, yhi = np.deg2rad(cfg.table_yaw_deg)
    r = cfg.table_center_range
    table = Box(
        cx=float(rng.uniform(-r, r)),
        cy=float(rng.uniform(-r, r)),
        yaw=float(rng.uniform(ylo, yhi)) if yhi > ylo else float(ylo),
        lx=cfg.table_length,
        ly=cfg.table_width,
        h=cfg.table_height,
    )
    m = cfg.cube_edge_margin + cfg.cube_size / 2
    lx = float(rng.uniform(-cfg.table_length / 2 + m, cfg.table_length / 2 - m))
    ly = float(rng.uniform(-cfg.table_width / 2 + m, cfg.table_width / 2 - m))
    c, s = math.cos(table.yaw), math.sin(table.yaw)
    cube = (table.cx + c * lx - s * ly, table.cy + s * lx + c * ly, float(rng.uniform(-math.pi, math.pi)))

    n_obs = int(rng.integers(cfg.n_obstacles[0], cfg.n_obstacles[1] + 1))
    obstacles: list[Box] = []
    for i in range(n_obs):
        for _ in range(cfg.max_tries):
            sx, sy = rng.uniform(*cfg.obstacle_size, size=2)
            cand = Box(
                cx=float(rng.uniform(ws.x_min, ws.x_max)),
                cy=float(rng.uniform(ws.y_min, ws.y_max)),
                yaw=float(rng.uniform(0, math.pi)),
                lx=float(sx),
                ly=float(sy),
                h=float(rng.uniform(*cfg.obstacle_height)),
            )
            others = np.stack([b.rect for b in (table, *obstacles)])
            if _inside_ws(cand.rect, cfg) and not rects_overlap(cand.rect, others, clearance=0.05).any():
                obstacles.append(cand)
                break
        else:
            raise SceneError(
                f"n_obstacles: could not place obstacle {i + 1} of {n_obs} in {cfg.max_tries} tries "
                f"(seed {seed}); use fewer or smaller obstacles"
            )

    rects = np.stack([b.rect for b in (table, *obstacles)])
    robot = active_robot()
    for _ in range(cfg.max_tries):
        rad = cfg.robot_max_dist * math.sqrt(rng.uniform())
        ang = rng.uniform(-math.pi, math.pi)
        pose = np.array([table.cx + rad * math.cos(ang), table.cy + rad * math.sin(ang), rng.uniform(0, 2 * math.pi)])
        if not ws.contains_xy(pose[:2], margin=robot.circumscribed_radius):
            continue
        if footprint_collides(pose, rects, clearance=robot.base.start_clearance):
            continue
        break
    else:
        raise SceneError(f"robot_max_dist: no collision-free start pose found in {cfg.max_tries} tries (seed {seed})")
    return SceneState(
        table=table,
        cube=cube,
        cube_size=cfg.cube_size,
        obstacles=tuple(obstacles),
        robot=(float(pose[0]), float(pose[1]), float(pose[2])),
        seed=seed,
    )
