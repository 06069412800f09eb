import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.policy.irm import load_irm
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.irm import irm_for
from vbm.sim.world.oracle import a_valid, free_mask, reach_mask
from vbm.sim.world.scene import Box, SceneState, sample_scene


def test_irm_is_shipped_and_sane():
    irm = load_irm(0.6375)
    # reachable in front of the base, not far away
    assert irm.lookup(np.array([0.75, 0.0])) and irm.lookup(np.array([0.25, 0.6]))
    assert not irm.lookup(np.array([2.0, 0.0])) and not irm.lookup(np.array([-1.5, 0.0]))
    assert 0.05 < irm.fraction < 0.6


def test_a_valid_is_reach_and_free():
    sc = sample_scene(SceneConfig(), 4)
    irm = irm_for(sc.grasp_height)
    m = a_valid(sc)
    assert m.shape == (8, 160, 160) and m.dtype == bool and m.any()
    assert (m == (reach_mask(sc, irm) & free_mask(sc))).all()


def test_fast_mask_agrees_with_full_check():
    from vbm.sim.studies.evaluate import evaluate_oracle

    res = evaluate_oracle(scenes=4, seed=500, poses_per_scene=30, progress=False)
    assert res["poses"] == 120 and res["true_pos"] > 20 and res["true_neg"] > 20
    assert res["agreement"] >= 0.98, res["disagreements"]


def test_unreachable_object_gives_empty_mask_not_crash():
    # a 2.4 m deep table with the cube in its middle: nothing reaches 1.2 m across the edge
    table = Box(0.0, 0.0, 0.0, 2.4, 2.4, 0.6)
    sc = SceneState(table=table, cube=(0.0, 0.0, 0.0), cube_size=0.075, robot=(-2.0, -2.0, 0.0))
    assert not a_valid(sc).any()
    from vbm.sim.world.baselines import nbs, pbs

    assert nbs(sc).pose is None and pbs(sc).pose is None


def test_full_check_reports_collision(world):
    sc = sample_scene(SceneConfig(), 4)
    world.load(sc)
    r = world.check_pose((sc.table.cx, sc.table.cy, 0.0))  # inside the table
    assert not r["ok"] and not r["collision_free"]
    kvu = np.argwhere(a_valid(sc))[0]
    assert world.check_pose(tuple(WS.index_to_pose(kvu)))["ok"]
