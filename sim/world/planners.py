"""Planners that read the simulator's true state: the paper's NBS baseline as a live-loop planner.

``nbs`` (label ``nbs (true state)``): IRM A_valid + navigation cost on the true boxes. Candidates are ranked
by (navigation cost rounded to 1e-9 m, turn from the robot's yaw, grid index:
:func:`vbm.policy.navigation.rank_by_cost`), so the first one is
:func:`vbm.sim.world.baselines.nbs`'s choice. It needs ``PlanInputs.scene`` (the scene as ``SceneState.to_dict()``
or a :class:`~vbm.sim.world.scene.SceneState`); the map-only twin is ``nbs-map`` (:mod:`vbm.policy.nbs_map`).
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.navigation import rank_by_cost
from vbm.policy.planner import Plan, PlanInputs
from vbm.sim.world.irm import irm_for
from vbm.sim.world.navigation import nav_graph
from vbm.sim.world.oracle import a_valid
from vbm.sim.world.scene import SceneState


class NbsTruthPlanner:
    """NBS on the simulator's true state (see module doc)."""

    name = "nbs"
    label = "nbs (true state)"
    needs_true_state = True

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE, config=None):
        """``config`` (the tree) is not read: the baseline has no parameters."""
        self.ws = ws
        self._lock = threading.Lock()  # the plan queryable may call in from a zenoh thread

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        if inputs.scene is None:
            raise ValueError("nbs (true state) needs the simulator's scene in PlanInputs.scene")
        with self._lock:
            t0 = time.perf_counter()
            ws = self.ws
            scene = inputs.scene if isinstance(inputs.scene, SceneState) else SceneState.from_dict(inputs.scene)
            scene = dataclasses.replace(scene, robot=tuple(float(v) for v in inputs.robot_pose))
            mask = a_valid(scene, ws, irm_for(scene.grasp_height))
            cands = np.argwhere(mask)
            rv, ru = (int(i) for i in ws.world_to_pix(np.array(scene.robot[:2])))
            dist = nav_graph(scene, ws).dijkstra((rv, ru))
            cost = dist[cands[:, 1], cands[:, 2]] if len(cands) else np.zeros(0)
            keep = np.isfinite(cost)
            cands, cost = cands[keep], cost[keep]
            order = rank_by_cost(cost, cands[:, 0], scene.robot[2], ws, n)
            kvu = cands[order].astype(np.int64)
            poses = ws.index_to_pose(kvu) if len(kvu) else np.zeros((0, 3))
            return Plan(
                method=self.label,
                poses=poses,
                kvu=kvu.reshape(-1, 3),
                scores=cost[order].astype(np.float64),
                n_valid=int(len(cands)),
                mask=mask,
                time_s=time.perf_counter() - t0,
                extra={"a_valid": int(mask.sum()), "reachable": int(len(cands))},
            )
