"""Inverse reachability map (IRM) of the Husky + Panda for a top-down grasp at a given height.

Stored in the base frame: ``reach[i, j]`` is True if the grasp point at base-frame position
``(x0 + j * res, y0 + i * res)`` (metres; x forward, y left) and height ``grasp_height`` above the floor is
reached by IK within the tolerances of :mod:`sim.robot`. Placing it at an object gives, for any base pose
(x, y, yaw), whether the object is reachable: look the object up in the base frame.

The map is computed once by ``vbm-irm`` (about a minute) and shipped with the planner in
``policy/data/irm_h<mm>.npz`` (:mod:`vbm.policy.irm` reads it; the IRM type and lookup live there).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from vbm.policy.irm import IRM, IRMError, irm_path, load_irm, save_irm
from vbm.sim.world import robot as R

IRM_RES = 0.01  # m
IRM_EXTENT = (-0.9, 1.4, -1.2, 1.2)  # x0, x1, y0, y1 in the base frame, m
IRM_MAX_RADIUS = 1.05  # beyond this distance from the mount the Panda cannot reach; not solved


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


def save_computed(irm: IRM, path: Path, info: dict | None = None) -> None:
    """Save a computed IRM with the IK settings it was solved with (the shipped-file format of
    :func:`vbm.policy.irm.save_irm`)."""
    save_irm(
        irm,
        path,
        {
            "ik_pos_tol": R.IK_POS_TOL,
            "ik_orn_tol": R.IK_ORN_TOL,
            "arm_mount": np.array(R.ARM_MOUNT),
            "time_s": (info or {}).get("time_s", float("nan")),
        },
    )


def irm_for(grasp_height: float) -> IRM:
    """The IRM for a grasp height: the shipped one (:func:`vbm.policy.irm.load_irm`), or computed with IK,
    saved next to the shipped ones and loaded (about a minute) when none is shipped for that height."""
    try:
        return load_irm(grasp_height)
    except IRMError:
        irm, info = compute_irm(grasp_height)
        save_computed(irm, irm_path(grasp_height), info)
        return load_irm(grasp_height)
