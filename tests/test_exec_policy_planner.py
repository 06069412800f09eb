"""The learned-policy adapter plugs policy.plan into the live loop (stage 1 stood in by the true A_valid)."""

import numpy as np
import pytest

pytest.importorskip("torch")


def test_policy_adapter_ranks_the_policy_choice_first(world):
    from vbm.common.workspace import DEFAULT_WORKSPACE as WS
    from vbm.policy.planner import PlanInputs
    from vbm.policy.vbm_planner import PolicyPlanner
    from vbm.sim.studies.plan_eval import OracleStage1
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    stage1 = OracleStage1()
    planner = PolicyPlanner(WS, "hybrid", stage1=stage1)
    assert planner.name == "vbm-hybrid" and not planner.needs_true_state
    sc = sample_scene(SceneConfig(), 2)
    world.load(sc)
    stage1.set_scene(sc, WS)
    inputs = PlanInputs(render_ortho(world), sc.robot)
    plan = planner.plan(inputs, 5)
    direct = planner.policy.plan(inputs.ortho, sc.robot)
    assert plan.chosen == direct.chosen and 1 < len(plan.poses) <= 5
    assert np.array_equal(plan.kvu[0], direct.chosen_kvu) and plan.mask is not None
    assert plan.decision() == planner.plan(inputs, 5).decision()  # deterministic: replayable
    assert world.check_pose(plan.chosen)["ok"]


def test_missing_checkpoint_is_not_available(tmp_path):
    from vbm.policy.vbm_planner import PolicyPlanner

    with pytest.raises(ValueError, match="not available"):
        PolicyPlanner(selector="gnn", stage1=object(), stage2_path=tmp_path / "none.pt")
