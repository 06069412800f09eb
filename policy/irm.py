"""Inverse reachability map (IRM) lookup: from which base poses is an object at a given height reached?

Stored in the base frame: ``reach[i, j]`` is True if the grasp point at base-frame position
``(x0 + j * res, y0 + i * res)`` (metres; x forward, y left) and height ``grasp_height`` above the floor is
reached by a top-down grasp. Placing it at an object gives, for any base pose (x, y, yaw), whether the
object is reachable: look the object up in the base frame.

The maps are computed with the robot's IK by the simulator (``vbm-irm --robot ROBOT.yaml --table-heights ...``,
about a minute per height) and shipped beside the robot's description, in its data folder
(``robots/NAME/irm_h<mm>.npz``); the planner only reads them. For a measured grasp height the planner takes the
map of the nearest shipped height (within a tolerance), or between two shipped heights the poses both reach
(:func:`snap_irm`: a conservative interpolation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from vbm.common.robot_description import RobotDescription, active_robot


class IRMError(FileNotFoundError):
    """No IRM is shipped for what was asked; the message says which heights are."""


@dataclass(frozen=True)
class IRM:
    """Base-frame reachability grid (see module doc)."""

    reach: np.ndarray  # (Ny, Nx) bool
    x0: float
    y0: float
    res: float
    grasp_height: float

    def lookup(self, rel_xy: np.ndarray) -> np.ndarray:
        """(..., 2) object positions in the base frame (m) -> (...) bool reachable (nearest cell)."""
        rel_xy = np.asarray(rel_xy, dtype=np.float64)
        j = np.round((rel_xy[..., 0] - self.x0) / self.res).astype(np.int64)
        i = np.round((rel_xy[..., 1] - self.y0) / self.res).astype(np.int64)
        ny, nx = self.reach.shape
        ok = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        out = np.zeros(rel_xy.shape[:-1], dtype=bool)
        out[ok] = self.reach[i[ok], j[ok]]
        return out

    @property
    def fraction(self) -> float:
        return float(self.reach.mean())

    @cached_property
    def radius(self) -> float:
        """Metres: no object farther than this from a base reaches (:meth:`lookup` takes the nearest cell, so a
        reachable cell's centre distance plus half its diagonal); 0 when nothing reaches."""
        i, j = np.nonzero(self.reach)
        if not len(i):
            return 0.0
        d = np.hypot(self.x0 + j * self.res, self.y0 + i * self.res).max()
        return float(d + self.res * math.sqrt(0.5))

    def eroded(self, cells: int) -> IRM:
        """The same map with its reachable region shrunk by ``cells`` in every direction."""
        return IRM(erode(self.reach, cells), self.x0, self.y0, self.res, self.grasp_height)


def irm_dir(robot: RobotDescription | None = None) -> Path:
    """The folder of a robot's IRMs: its description's data folder (None: the active robot)."""
    return (robot or active_robot()).data_dir


def irm_path(grasp_height: float, robot: RobotDescription | None = None) -> Path:
    """Where the shipped IRM for a grasp height (m) of a robot (None: the active one) lives."""
    return irm_dir(robot) / f"irm_h{int(round(grasp_height * 1000)):04d}.npz"


def shipped_heights(robot: RobotDescription | None = None) -> list[float]:
    """Grasp heights (m) with a shipped IRM, ascending."""
    return sorted(int(p.stem[5:]) / 1000.0 for p in irm_dir(robot).glob("irm_h*.npz"))


def save_irm(irm: IRM, path: Path, meta: dict | None = None) -> None:
    """Write an IRM (bit-packed) with optional scalar/array metadata (IK tolerances, arm mount, timing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        reach=np.packbits(irm.reach, axis=None),
        shape=np.array(irm.reach.shape),
        x0=irm.x0,
        y0=irm.y0,
        res=irm.res,
        grasp_height=irm.grasp_height,
        **(meta or {}),
    )


def erode(reach: np.ndarray, cells: int) -> np.ndarray:
    """Shrink the reachable region by ``cells`` in every direction (square structuring element)."""
    from scipy.ndimage import binary_erosion

    if cells <= 0:
        return reach
    return binary_erosion(reach, structure=np.ones((2 * cells + 1, 2 * cells + 1), bool), border_value=0)


_CACHE: dict[tuple, IRM] = {}


def load_irm(grasp_height: float, robot: RobotDescription | None = None) -> IRM:
    """The shipped IRM for a grasp height (m) of a robot (None: the active one), eroded by its ``irm.erode``
    cells (cached per process).

    Raises:
        IRMError: none shipped for that height (``vbm-irm --robot ROBOT.yaml --table-heights H`` computes one).
    """
    robot = robot or active_robot()
    key = (robot, str(robot.data_dir), round(grasp_height, 3))  # frozen: hashable, found by identity
    if key in _CACHE:
        return _CACHE[key]
    path = irm_path(grasp_height, robot)
    if not path.exists():
        raise IRMError(
            f"no IRM of robot {robot.name} for grasp height {grasp_height} m at {path} "
            f"(shipped: {shipped_heights(robot)}); compute it with vbm-irm --robot"
        )
    d = np.load(path)
    shape = tuple(int(s) for s in d["shape"])
    reach = np.unpackbits(d["reach"], count=shape[0] * shape[1]).reshape(shape).astype(bool)
    irm = IRM(erode(reach, robot.irm.erode), float(d["x0"]), float(d["y0"]), float(d["res"]), float(d["grasp_height"]))
    _CACHE[key] = irm
    return irm


def _between(lo: IRM, hi: IRM, grasp_height: float) -> IRM:
    """Poses that reach at both bracketing heights (same grid): the conservative map between them."""
    if lo.reach.shape != hi.reach.shape or (lo.x0, lo.y0, lo.res) != (hi.x0, hi.y0, hi.res):
        raise IRMError(f"IRMs at {lo.grasp_height} and {hi.grasp_height} m lie on different grids: recompute them")
    return IRM(lo.reach & hi.reach, lo.x0, lo.y0, lo.res, grasp_height)


def snap_irm(
    grasp_height: float, tol: float = 0.03, margin_m: float = 0.0, robot: RobotDescription | None = None
) -> IRM:
    """The IRM for a measured grasp height (m): the shipped one nearest to it (within ``tol``), else, between
    two shipped heights, the poses both reach; shrunk by ``margin_m`` (an object's position on a 3 cm map is
    uncertain by about a centimetre).

    Raises:
        IRMError: no shipped IRM within ``tol`` and none on both sides.
    """
    robot = robot or active_robot()
    heights = shipped_heights(robot)
    if not heights:
        raise IRMError(f"no IRM shipped in {irm_dir(robot)} (run vbm-irm --robot)")
    best = min(heights, key=lambda h: abs(h - grasp_height))
    if abs(best - grasp_height) <= tol:
        irm, tag = load_irm(best, robot), best
    else:
        lo = [h for h in heights if h < grasp_height]
        hi = [h for h in heights if h > grasp_height]
        if not lo or not hi:
            raise IRMError(
                f"no IRM of robot {robot.name} within {tol} m of grasp height {grasp_height:.3f} m (have {heights})"
            )
        tag = (lo[-1], hi[0])
        key = (robot, str(robot.data_dir), tag)
        if key not in _SHRUNK:
            _SHRUNK[key] = _between(load_irm(lo[-1], robot), load_irm(hi[0], robot), grasp_height)
        irm = _SHRUNK[key]
    cells = int(round(margin_m / irm.res))
    if cells <= 0:
        return irm
    key = (robot, str(robot.data_dir), tag, cells)
    if key not in _SHRUNK:
        _SHRUNK[key] = irm.eroded(cells)
    return _SHRUNK[key]


_SHRUNK: dict[tuple, IRM] = {}
