"""The learned policy (:mod:`vbm.policy.plan`) as a registered :class:`~vbm.policy.planner.Planner`.

``vbm`` = stage 1 (equivariant Transporter) + stage 2 GNN; ``vbm-hybrid`` = stage 1 + the cheapest
candidate on a costmap made from the map. Both need only the ortho map and the robot pose. The ranked
list is the policy's own (``Decision.ranking``: its choice first, then the next ones to try); a rejected or
failed goal falls back to the next. Needs the shipped checkpoints; without them the planner is "not available"
with the reason.
"""

from __future__ import annotations

import threading

import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.planner import Plan, PlanInputs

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
            from vbm.policy.plan import Policy

            self.policy = Policy(stage1=stage1, stage2_path=stage2_path, selector=selector)
        except (ImportError, OSError, ValueError, KeyError, RuntimeError) as exc:
            raise ValueError(f"planner {self.name!r} is not available: {str(exc).splitlines()[0]}") from None
        self._lock = threading.Lock()

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        ws = inputs.ortho.workspace
        with self._lock:
            r = self.policy.plan(inputs.ortho, inputs.robot_pose, keep_map=True, rank=n)
        t = float(r.timings.get("total_s", 0.0))
        mask = None if r.stage1_map is None else np.asarray(r.stage1_map) >= 0.5
        if r.pose is None or len(r.candidates) == 0:
            empty = Plan(self.label, np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0), 0, mask, t)
            empty.extra = {"reason": r.reason}
            return empty
        kvus = np.asarray(r.ranking, dtype=np.int64).reshape(-1, 3)[:n]  # the choice first, then the next ones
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


def gnn_planner(ws: Workspace = DEFAULT_WORKSPACE) -> PolicyPlanner:
    """``vbm``: stage 1 + the stage-2 GNN."""
    return PolicyPlanner(ws, "gnn")


def hybrid_planner(ws: Workspace = DEFAULT_WORKSPACE) -> PolicyPlanner:
    """``vbm-hybrid``: stage 1 + the cheapest candidate on the map-made costmap."""
    return PolicyPlanner(ws, "hybrid")
