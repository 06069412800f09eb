"""The learned policy (:mod:`vbm.policy.plan`) as a registered :class:`~vbm.policy.planner.Planner`.

``vbm`` = stage 1 (equivariant Transporter) + stage 2 GNN; ``vbm-hybrid`` = stage 1 + the cheapest
candidate on a costmap made from the map. Both need only the ortho map and the robot pose (and the target, if
one is given: :attr:`vbm.policy.planner.PlanInputs.target`; else the green cube found by colour). The ranked
list is the policy's own (its choice first, then the next ones to try: the :class:`Plan` it returns); a
rejected or failed goal falls back to the next. Needs the shipped checkpoints; without them the planner is
"not available" with the reason.
"""

from __future__ import annotations

import threading

from vbm.common.config import Config, PolicySettings
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.policy.planner import Plan, PlanInputs


class PolicyPlanner:
    needs_true_state = False

    def __init__(
        self,
        ws: Workspace = DEFAULT_WORKSPACE,
        selector: str = "gnn",
        stage1=None,
        stage2_path=None,
        settings: PolicySettings | None = None,
    ):
        self.ws = ws
        self.name = "vbm" if selector == "gnn" else f"vbm-{selector}"
        try:
            from vbm.policy.plan import Policy

            self.policy = Policy(stage1=stage1, stage2_path=stage2_path, selector=selector, settings=settings)
        except (ImportError, OSError, ValueError, KeyError, RuntimeError) as exc:
            raise ValueError(f"planner {self.name!r} is not available: {str(exc).splitlines()[0]}") from None
        self.label = self.policy.label
        self._lock = threading.Lock()

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        with self._lock:
            return self.policy.plan(inputs.ortho, inputs.robot_pose, keep_map=True, rank=n, target=inputs.target)


def gnn_planner(ws: Workspace = DEFAULT_WORKSPACE, config: Config | None = None) -> PolicyPlanner:
    """``vbm``: stage 1 + the stage-2 GNN (with the tree's ``policy`` section)."""
    return PolicyPlanner(ws, "gnn", settings=None if config is None else config.policy)


def hybrid_planner(ws: Workspace = DEFAULT_WORKSPACE, config: Config | None = None) -> PolicyPlanner:
    """``vbm-hybrid``: stage 1 + the cheapest candidate on the map-made costmap (with the ``policy`` section)."""
    return PolicyPlanner(ws, "hybrid", settings=None if config is None else config.policy)
