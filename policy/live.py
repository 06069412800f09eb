"""Planners for the live loop (``vbm-run --planner vbm|vbm-hybrid``), registered into
``execution.pipeline.PLANNERS`` when the shipped checkpoints they need are present.

Both plan from the ortho map and the robot pose only (no simulator state), so they run on the camera
path's maps; they rank the chosen pose first and the next best after it, for re-planning on failure.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from mapping.workspace import DEFAULT_WORKSPACE, Workspace


class PolicyPlanner:
    """Adapter from :class:`policy.plan.Planner` to the live loop's planner protocol."""

    needs_true_state = False

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE, selector: str = "gnn"):
        from policy.plan import Planner

        self.ws = ws
        self.selector = selector
        self.name = "vbm" if selector == "gnn" else "vbm-hybrid"
        self.label = "vbm (stage 1 + GNN)" if selector == "gnn" else "vbm-hybrid (stage 1 + map costmap)"
        self.planner = Planner(selector=selector)
        self._lock = threading.Lock()  # the plan queryable may call in from a zenoh thread

    def plan(self, inputs, n: int):
        from execution.pipeline import Plan

        with self._lock:
            t0 = time.perf_counter()
            p = self.planner.plan(inputs.ortho, inputs.robot_pose, keep_map=True, rank=n)
            kvu = p.ranking if p.ranking is not None else np.zeros((0, 3), np.int64)
            poses = self.ws.index_to_pose(kvu) if len(kvu) else np.zeros((0, 3))
            scores = p.ranking_scores if p.ranking_scores is not None else np.zeros(0)
            return Plan(
                method=self.label,
                poses=poses,
                kvu=kvu.reshape(-1, 3),
                scores=scores,
                n_valid=int(len(p.candidates)),
                mask=None if p.stage1_map is None else p.stage1_map >= 0.5,
                time_s=time.perf_counter() - t0,
                extra={"timings": p.timings, "reason": p.reason},
            )


def register(table: dict) -> None:
    """Add ``vbm`` / ``vbm-hybrid`` where their shipped checkpoints exist."""
    from policy.model import SHIPPED
    from policy.plan import SHIPPED_STAGE2

    if SHIPPED.exists():
        table["vbm-hybrid"] = lambda ws: PolicyPlanner(ws, "hybrid")
        if SHIPPED_STAGE2.exists():
            table["vbm"] = lambda ws: PolicyPlanner(ws, "gnn")
