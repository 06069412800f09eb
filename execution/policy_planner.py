"""Adapter: the learned policy (:mod:`policy.plan`, issue 3) as a live-loop :class:`~execution.pipeline.Planner`.

``vbm`` = stage 1 (equivariant Transporter) + stage 2 GNN; ``vbm-hybrid`` = stage 1 + the cheapest
candidate on a costmap made from the map. Both need only the ortho map and the robot pose. The ranked
list is the policy's choice first, then the other candidates by stage-2 score (ties: stage-1 order), so
a rejected or failed goal falls back to the policy's next best. Needs the shipped checkpoints; without
them the planner is "not available" with the reason.
"""

from __future__ import annotations

import threading

import numpy as np

from execution.pipeline import Plan, PlanInputs
from mapping.workspace import DEFAULT_WORKSPACE, Workspace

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
            from policy.plan import Planner

            self.policy = Planner(stage1=stage1, stage2_path=stage2_path, selector=selector)
        except (ImportError, OSError, ValueError, KeyError, RuntimeError) as exc:
            raise ValueError(f"planner {self.name!r} is not available: {str(exc).splitlines()[0]}") from None
        self._lock = threading.Lock()

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        ws = inputs.ortho.workspace
        with self._lock:
            r = self.policy.plan(inputs.ortho, inputs.robot_pose, keep_map=True)
        t = float(r.timings.get("total_s", 0.0))
        mask = None if r.stage1_map is None else np.asarray(r.stage1_map) >= 0.5
        if r.pose is None or len(r.candidates) == 0:
            return Plan(
                self.label, np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0), 0, mask, t, {"reason": r.reason}
            )
        cands = np.asarray(r.candidates, dtype=np.float64).reshape(-1, 3)
        sel = np.asarray(r.selection, dtype=np.float64).reshape(-1)
        kvu = ws.pose_to_index(cands)
        chosen_kvu = np.asarray(r.kvu, dtype=np.int64)
        order = np.lexsort((np.arange(len(cands)), -sel))
        rest = [i for i in order if not np.array_equal(kvu[i], chosen_kvu)][: max(0, n - 1)]
        poses = np.vstack([np.asarray(r.pose, dtype=np.float64)[None], cands[rest]])
        kvus = np.vstack([chosen_kvu[None], kvu[rest]]).astype(np.int64)
        best = float(sel[order[0]]) if len(order) else 0.0
        scores = np.concatenate([[best], sel[rest]])
        return Plan(self.label, poses, kvus, scores, int(len(cands)), mask, t, dict(r.timings))


def register(table: dict) -> None:
    table["vbm"] = lambda ws: PolicyPlanner(ws, "gnn")
    table["vbm-hybrid"] = lambda ws: PolicyPlanner(ws, "hybrid")
