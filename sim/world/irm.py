"""Inverse reachability map (IRM) of a robot description for a top-down grasp at a given height.

Stored in the base frame: ``reach[i, j]`` is True if the grasp point at base-frame position
``(x0 + j * res, y0 + i * res)`` (metres; x forward, y left) and height ``grasp_height`` above the floor is
reached by IK within the description's tolerances (``grasp.ik_pos_tol``, ``grasp.ik_orn_tol``) and the arm does
not hit the base. Placing it at an object gives, for any base pose (x, y, yaw), whether the object is reachable:
look the object up in the base frame.

The grid is the description's ``irm`` section (extent, step); points farther than ``arm.max_reach`` from the
mount are not solved. ``vbm-irm --robot ROBOT.yaml --table-heights ...`` computes the maps (about a minute per
height) into the description's data folder (:func:`vbm.policy.irm.irm_path`), where the planner reads them.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from vbm.common.robot_description import RobotDescription, active_robot
from vbm.policy.irm import IRM, IRMError, irm_path, load_irm, save_irm
from vbm.sim.world import robot as R


def compute_irm(
    grasp_height: float, res: float | None = None, progress: bool = True, robot: RobotDescription | None = None
) -> tuple[IRM, dict]:
    """Solve the grasp IK on the description's base-frame grid (base at the origin, no obstacles).

    Args:
        grasp_height: grasp point height above the floor, m.
        res: grid step, m (None: the description's ``irm.res``).
        robot: the description (None: the active one).
    Returns:
        (IRM, info) with info = {points, reachable, time_s}.
    """
    import pybullet as p
    from tqdm import tqdm

    robot = robot or active_robot()
    res = robot.irm.res if res is None else res
    with R.quiet_stdout():
        cid = p.connect(p.DIRECT)
    try:
        sim = R.SimRobot(cid, robot)
        sim.set_base((0.0, 0.0, 0.0))
        x0, x1, y0, y1 = robot.irm.extent
        xs = np.arange(x0, x1 + 1e-9, res)
        ys = np.arange(y0, y1 + 1e-9, res)
        reach = np.zeros((len(ys), len(xs)), dtype=bool)
        mount = np.array(robot.arm.mount[:2])
        todo = [
            (i, j)
            for i in range(len(ys))
            for j in range(len(xs))
            if math.hypot(xs[j] - mount[0], ys[i] - mount[1]) <= robot.arm.max_reach
        ]
        t0 = time.perf_counter()
        for i, j in tqdm(todo, desc=f"IRM {robot.name} h={grasp_height:.3f}", disable=not progress, mininterval=1.0):
            tgt = np.array([xs[j], ys[i], grasp_height])
            ok, *_ = sim.solve_grasp(tgt, R.grasp_yaw_for(mount, tgt[:2], None))
            reach[i, j] = ok and not sim.arm_hits_base()
        info = {"points": len(todo), "reachable": int(reach.sum()), "time_s": time.perf_counter() - t0}
    finally:
        p.disconnect(cid)
    return IRM(reach=reach, x0=float(xs[0]), y0=float(ys[0]), res=res, grasp_height=grasp_height), info


def save_computed(irm: IRM, path: Path, info: dict | None = None, robot: RobotDescription | None = None) -> None:
    """Save a computed IRM with the IK settings and the robot it was solved with (the shipped-file format of
    :func:`vbm.policy.irm.save_irm`)."""
    robot = robot or active_robot()
    save_irm(
        irm,
        path,
        {
            "ik_pos_tol": robot.grasp.ik_pos_tol,
            "ik_orn_tol": robot.grasp.ik_orn_tol,
            "arm_mount": np.array(robot.arm.mount),
            "robot": robot.name,
            "robot_hash": robot.hash,
            "time_s": (info or {}).get("time_s", float("nan")),
        },
    )


def irm_for(grasp_height: float, robot: RobotDescription | None = None) -> IRM:
    """The IRM for a grasp height: the shipped one (:func:`vbm.policy.irm.load_irm`), or computed with IK,
    saved next to the shipped ones and loaded (about a minute) when none is shipped for that height."""
    robot = robot or active_robot()
    try:
        return load_irm(grasp_height, robot)
    except IRMError:
        irm, info = compute_irm(grasp_height, robot=robot)
        save_computed(irm, irm_path(grasp_height, robot), info, robot)
        return load_irm(grasp_height, robot)
