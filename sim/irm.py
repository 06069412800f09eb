"""Inverse reachability map (IRM) of the Husky + Panda for a top-down grasp at a given height.

Stored in the base frame: ``reach[i, j]`` is True if the grasp point at base-frame position
``(x0 + j * res, y0 + i * res)`` (metres; x forward, y left) and height ``grasp_height`` above the floor is
reached by IK within the tolerances of :mod:`sim.robot`. Placing it at an object gives, for any base pose
(x, y, yaw), whether the object is reachable: look the object up in the base frame.

The map is computed once by ``vbm-irm`` (about a minute) and cached in ``sim/data/irm_h<mm>.npz``,
shipped with the repo.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from vbm.sim import robot as R

DATA_DIR = Path(__file__).parent / "data"
IRM_RES = 0.01  # m
IRM_EXTENT = (-0.9, 1.4, -1.2, 1.2)  # x0, x1, y0, y1 in the base frame, m
IRM_MAX_RADIUS = 1.05  # beyond this distance from the mount the Panda cannot reach; not solved
IRM_ERODE = 2  # cells (2 cm) taken off the border of the solved region: a safety margin so that the fast
# mask stays inside what the full check reaches (the IK there starts from a cube-aligned hand yaw)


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


def irm_path(grasp_height: float) -> Path:
    return DATA_DIR / f"irm_h{int(round(grasp_height * 1000)):04d}.npz"


def compute_irm(grasp_height: float, res: float = IRM_RES, progress: bool = True) -> tuple[IRM, dict]:
    """Solve the grasp IK on a base-frame grid (base at the origin, no obstacles).

    Returns:
        (IRM, info) with info = {points, reachable, time_s}.
    """
    import pybullet as p
    from tqdm import tqdm

    cid = p.connect(p.DIRECT)
    try:
        robot = R.SimRobot(cid)
        robot.set_base((0.0, 0.0, 0.0))
        x0, x1, y0, y1 = IRM_EXTENT
        xs = np.arange(x0, x1 + 1e-9, res)
        ys = np.arange(y0, y1 + 1e-9, res)
        reach = np.zeros((len(ys), len(xs)), dtype=bool)
        mount = np.array(R.ARM_MOUNT[:2])
        todo = [
            (i, j)
            for i in range(len(ys))
            for j in range(len(xs))
            if math.hypot(xs[j] - mount[0], ys[i] - mount[1]) <= IRM_MAX_RADIUS
        ]
        t0 = time.perf_counter()
        for i, j in tqdm(todo, desc="IRM", disable=not progress, unit="pt", mininterval=1.0):
            tgt = np.array([xs[j], ys[i], grasp_height])
            ok, *_ = robot.solve_grasp(tgt, R.grasp_yaw_for(mount, tgt[:2], None))
            reach[i, j] = ok and not robot.arm_hits_base()
        info = {"points": len(todo), "reachable": int(reach.sum()), "time_s": time.perf_counter() - t0}
    finally:
        p.disconnect(cid)
    return IRM(reach=reach, x0=float(xs[0]), y0=float(ys[0]), res=res, grasp_height=grasp_height), info


def save_irm(irm: IRM, path: Path, info: dict | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        reach=np.packbits(irm.reach, axis=None),
        shape=np.array(irm.reach.shape),
        x0=irm.x0,
        y0=irm.y0,
        res=irm.res,
        grasp_height=irm.grasp_height,
        ik_pos_tol=R.IK_POS_TOL,
        ik_orn_tol=R.IK_ORN_TOL,
        arm_mount=np.array(R.ARM_MOUNT),
        time_s=(info or {}).get("time_s", float("nan")),
    )


def erode(reach: np.ndarray, cells: int = IRM_ERODE) -> np.ndarray:
    """Shrink the reachable region by ``cells`` in every direction (square structuring element)."""
    from scipy.ndimage import binary_erosion

    if cells <= 0:
        return reach
    return binary_erosion(reach, structure=np.ones((2 * cells + 1, 2 * cells + 1), bool), border_value=0)


_CACHE: dict[float, IRM] = {}


def load_irm(grasp_height: float, compute_if_missing: bool = True) -> IRM:
    """The IRM for a grasp height, from the shipped cache (computed and saved if missing), eroded by
    ``IRM_ERODE`` cells."""
    key = round(grasp_height, 3)
    if key in _CACHE:
        return _CACHE[key]
    path = irm_path(grasp_height)
    if path.exists():
        d = np.load(path)
        shape = tuple(int(s) for s in d["shape"])
        reach = np.unpackbits(d["reach"], count=shape[0] * shape[1]).reshape(shape).astype(bool)
        irm = IRM(erode(reach), float(d["x0"]), float(d["y0"]), float(d["res"]), float(d["grasp_height"]))
    elif compute_if_missing:
        irm, info = compute_irm(grasp_height)
        save_irm(irm, path, info)
        irm = IRM(erode(irm.reach), irm.x0, irm.y0, irm.res, irm.grasp_height)
    else:
        raise FileNotFoundError(f"no IRM cached for grasp height {grasp_height} m at {path}; run vbm-irm")
    _CACHE[key] = irm
    return irm
