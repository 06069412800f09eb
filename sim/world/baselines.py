"""The paper's baselines as functions of the simulator state: FBP, PBS, NBS.

* FBP (fixed base poses): a fixed set of poses around the table, facing it (``fbp_poses``); the robot
  drives to the closest (Euclidean) one, tries the grasp (full pybullet check) and on failure drives on
  to the next closest; the path length is the whole distance driven. Needs the table pose only.
* PBS (proximity-based): A_valid from the IRM and the true state; the pose closest to the robot in
  Euclidean distance (position; ties broken by the smaller turn).
* NBS (navigation-cost-based): A_valid; the pose with the lowest navigation cost (ties: smaller turn).
  Timed two ways: the paper's (one A* per candidate cell) and one Dijkstra pass to all cells.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from vbm.common.robot_description import active_robot
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.irm import IRM
from vbm.policy.navigation import NavGraph, rank_by_cost
from vbm.sim.world.navigation import nav_graph
from vbm.sim.world.oracle import a_valid
from vbm.sim.world.scene import SceneState

FBP_GAP = 0.05  # m between the front bumper and the table edge
FBP_LONG = (-0.6, -0.3, 0.0, 0.3, 0.6)  # offsets along the long sides, m
FBP_SHORT = (-0.2, 0.2)  # offsets along the short sides, m


@dataclass
class Choice:
    """A baseline's decision.

    Attributes:
        pose: (x, y, yaw) world pose or None if the method found none.
        path_length_m: distance driven (inf if unreachable).
        planning_time_s: wall time of the decision.
        tries: for FBP, how many fixed poses were tried.
        kvu: grid index of the pose (None for FBP's off-grid poses).
    """

    pose: tuple[float, float, float] | None
    path_length_m: float
    planning_time_s: float
    tries: int = 1
    kvu: tuple[int, int, int] | None = None
    extra: dict = field(default_factory=dict)


def fbp_poses(scene: SceneState) -> np.ndarray:
    """(14, 3) fixed poses (x, y, yaw) around the table, each facing the table centre line."""
    t = scene.table
    hx, hy = t.lx / 2, t.ly / 2
    stand = max(cx + hx for cx, _, hx, _ in active_robot().base.footprint) + FBP_GAP  # base front to table edge
    local = []
    for ox in FBP_LONG:
        local.append((ox, hy + stand, -math.pi / 2))  # +y side, facing -y
        local.append((ox, -hy - stand, math.pi / 2))
    for oy in FBP_SHORT:
        local.append((hx + stand, oy, math.pi))
        local.append((-hx - stand, oy, 0.0))
    local = np.array(local)
    c, s = math.cos(t.yaw), math.sin(t.yaw)
    x = t.cx + c * local[:, 0] - s * local[:, 1]
    y = t.cy + s * local[:, 0] + c * local[:, 1]
    return np.stack([x, y, np.mod(local[:, 2] + t.yaw, 2 * math.pi)], axis=1)


def _pick(cands: np.ndarray, key: np.ndarray, ws: Workspace, robot_yaw: float) -> tuple[int, int, int]:
    """Lowest key, ties (within 1e-9) broken by the smaller turn from the robot's yaw, then index order
    (:func:`vbm.policy.navigation.rank_by_cost`, ``ties="window"``)."""
    i = rank_by_cost(key, cands[:, 0], robot_yaw, ws, n=1, ties="window")[0]
    return tuple(int(c) for c in cands[i])


def pbs(
    scene: SceneState,
    ws: Workspace = DEFAULT_WORKSPACE,
    irm: IRM | None = None,
    graph: NavGraph | None = None,
) -> Choice:
    """Proximity-based selection (see module doc). The path length is measured afterwards."""
    t0 = time.perf_counter()
    mask = a_valid(scene, ws, irm)
    cands = np.argwhere(mask)
    if len(cands) == 0:
        return Choice(None, math.inf, time.perf_counter() - t0)
    xy = ws.pix_to_world(cands[:, 1:])
    d = np.hypot(xy[:, 0] - scene.robot[0], xy[:, 1] - scene.robot[1])
    kvu = _pick(cands, d, ws, scene.robot[2])
    dt = time.perf_counter() - t0
    graph = graph or nav_graph(scene, ws)
    rv, ru = ws.world_to_pix(np.array(scene.robot[:2]))
    length = graph.dijkstra((int(rv), int(ru)))[kvu[1], kvu[2]]
    return Choice(tuple(ws.index_to_pose(np.array(kvu)).tolist()), float(length), dt, kvu=kvu)


def nbs(
    scene: SceneState, ws: Workspace = DEFAULT_WORKSPACE, irm: IRM | None = None, use_astar: bool = False
) -> Choice:
    """Navigation-cost-based selection; ``use_astar`` plans one A* per candidate cell instead of Dijkstra."""
    t0 = time.perf_counter()
    mask = a_valid(scene, ws, irm)
    cands = np.argwhere(mask)
    graph = nav_graph(scene, ws)
    rv, ru = (int(i) for i in ws.world_to_pix(np.array(scene.robot[:2])))
    if len(cands) == 0:
        return Choice(None, math.inf, time.perf_counter() - t0)
    if use_astar:
        cells = np.unique(cands[:, 1:], axis=0)
        cost_cell = {(int(v), int(u)): graph.astar((rv, ru), (int(v), int(u))) for v, u in cells}
        cost = np.array([cost_cell[(int(v), int(u))] for v, u in cands[:, 1:]])
    else:
        dist = graph.dijkstra((rv, ru))
        cost = dist[cands[:, 1], cands[:, 2]]
    if not np.isfinite(cost).any():
        return Choice(None, math.inf, time.perf_counter() - t0, extra={"unreachable": True})
    kvu = _pick(cands, cost, ws, scene.robot[2])
    dt = time.perf_counter() - t0
    return Choice(
        tuple(ws.index_to_pose(np.array(kvu)).tolist()),
        float(cost.min()),
        dt,
        kvu=kvu,
        extra={
            "candidates": int(len(cands)),
            "astar_calls": int(len(np.unique(cands[:, 1:], axis=0))) if use_astar else 0,
        },
    )


def fbp(scene: SceneState, world, ws: Workspace = DEFAULT_WORKSPACE) -> Choice:
    """Fixed base poses, tried closest first with the full check in ``world`` (a loaded SimWorld)."""
    t0 = time.perf_counter()
    poses = fbp_poses(scene)
    order = np.argsort(np.hypot(poses[:, 0] - scene.robot[0], poses[:, 1] - scene.robot[1]), kind="stable")
    graph = nav_graph(scene, ws)
    here = tuple(int(i) for i in ws.world_to_pix(np.array(scene.robot[:2])))
    driven = 0.0
    for n, i in enumerate(order, start=1):
        goal = tuple(int(j) for j in ws.world_to_pix(poses[i, :2]))
        if not ws.inside(np.array(goal)):
            continue
        leg = graph.dijkstra(here)[goal]
        if not np.isfinite(leg):
            continue  # the planner finds no path: skip without driving
        driven += float(leg)
        here = goal
        if world.check_pose(tuple(poses[i])).get("ok"):
            return Choice(tuple(float(v) for v in poses[i]), driven, time.perf_counter() - t0, tries=n)
    return Choice(None, math.inf, time.perf_counter() - t0, tries=len(order))
