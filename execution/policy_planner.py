"""Adapter: the learned policy (:mod:`policy.plan`, issue 3) as a live-loop :class:`~execution.pipeline.Planner`.

``vbm`` = stage 1 (equivariant Transporter) + stage 2 GNN; ``vbm-hybrid`` = stage 1 + the cheapest
candidate on a costmap made from the map. Both need only the ortho map and the robot pose. The ranked
list is the policy's own (``Plan.ranking``: its choice first, then the next ones to try), or where the
policy gives none, its choice then the other reachable candidates by stage-2 score; a rejected or failed
goal falls back to the next. Needs the shipped checkpoints; without
them the planner is "not available" with the reason.
"""

from __future__ import annotations

import threading

import numpy as np
from vbm.execution.pipeline import Plan, PlanInputs
from vbm.mapping.workspace import DEFAULT_WORKSPACE, Workspace

LABELS = {
    "gnn": "vbm-net (stage 1 equivariant Transporter + stage 2 GNN)",
    "hybrid": "vbm-net stage 1 + map costmap selection",
}


class PolicyPlanner:
    needs_true_state = False

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE, selector: str = "gnn", stage1=None, stage2_path=None):
        self.ws = ws
        self.name = "vbm" if selector == "gnn" else f"vbm-{selector}"
        self.label = LABELS.get(selector, f"vbm-net ({selector})")
        try:
            from vbm.policy.plan import Planner

            self.policy = Planner(stage1=stage1, stage2_path=stage2_path, selector=selector)
        except (ImportError, OSError, ValueError, KeyError, RuntimeError) as exc:
            raise ValueError(f"planner {self.name!r} is not available: {str(exc).splitlines()[0]}") from None
        self._lock = threading.Lock()

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        ws = inputs.ortho.workspace
        with self._lock:
            try:
                r = self.policy.plan(inputs.ortho, inputs.robot_pose, keep_map=True, rank=n)
            except TypeError:  # a policy without ranking: rank its candidates here
                r = self.policy.plan(inputs.ortho, inputs.robot_pose, keep_map=True)
        t = float(r.timings.get("total_s", 0.0))
        mask = None if r.stage1_map is None else np.asarray(r.stage1_map) >= 0.5
        empty = Plan(self.label, np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0), 0, mask, t)
        if r.pose is None or len(r.candidates) == 0:
            empty.extra = {"reason": r.reason}
            return empty
        ranking = getattr(r, "ranking", None)
        if ranking is not None and len(ranking):
            kvus = np.asarray(ranking, dtype=np.int64).reshape(-1, 3)[:n]
        else:
            cands = np.asarray(r.candidates, dtype=np.float64).reshape(-1, 3)
            sel = np.asarray(r.selection, dtype=np.float64).reshape(-1)
            kvu = ws.pose_to_index(cands)
            chosen = np.asarray(r.kvu, dtype=np.int64)
            order = [i for i in np.lexsort((np.arange(len(cands)), -sel)) if np.isfinite(sel[i])]
            rest = [kvu[i] for i in order if not np.array_equal(kvu[i], chosen)][: max(0, n - 1)]
            kvus = np.array([chosen, *rest], dtype=np.int64).reshape(-1, 3)
        poses = ws.index_to_pose(kvus)
        poses[0] = np.asarray(r.pose, dtype=np.float64)
        # the score is the rank (finite, exact): the policy's own scores live in different units per selector
        return Plan(
            self.label,
            poses,
            kvus,
            np.arange(len(kvus), dtype=np.float64),
            int(len(r.candidates)),
            mask,
            t,
            dict(r.timings),
        )


def register(table: dict) -> None:
    table["vbm"] = lambda ws: PolicyPlanner(ws, "gnn")
    table["vbm-hybrid"] = lambda ws: PolicyPlanner(ws, "hybrid")
