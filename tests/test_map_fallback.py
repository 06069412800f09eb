"""An empty stage-1 region falls back on the planner's own checks (``policy.map_fallback``)."""

import numpy as np

from vbm.common.config import PolicySettings
from vbm.common.workspace import DEFAULT_WORKSPACE
from vbm.policy.plan import FALLBACK_NOTE, Policy, map_checks
from vbm.policy.robot import stamp_self_cells


class Blind:
    """A stage 1 that proposes nothing anywhere (as the shipped one does in a few dense rooms)."""

    def predict(self, ortho, robot):
        return np.zeros((DEFAULT_WORKSPACE.n_rot, *DEFAULT_WORKSPACE.shape), np.float32)


def test_no_stage1_pose_falls_back_on_the_cheapest_pose_the_checks_keep(world):
    """With stage 1 proposing nothing, the plan is the cheapest pose on the map-made costmap of those the
    reach and footprint checks keep on the map, and it executes in the world; the decision says so; off, or
    with no object on the map to reach, there is no pose."""
    from vbm.policy.hybrid import cost_map_from_ortho
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    ws = DEFAULT_WORKSPACE
    scene = sample_scene(SceneConfig(), 3)
    world.load(scene)
    om, robot = render_ortho(world, ws), np.array(scene.robot)
    for selector in ("gnn", "hybrid"):
        p = Policy(stage1=Blind(), selector=selector).plan(om, robot, keep_map=True, rank=3)
        assert p.chosen is not None and p.extra["fallback"] == "map" and FALLBACK_NOTE in p.note
        assert world.check_pose(p.chosen)["ok"]
        region = map_checks(stamp_self_cells(om, robot)[0], robot, np.ones_like(p.stage1_map, np.float32))[0] > 0
        assert np.array_equal(p.stage1_map > 0, region)
        dist = cost_map_from_ortho(stamp_self_cells(om, robot)[0], robot)
        k, v, u = p.chosen_kvu
        assert region[k, v, u] and dist[v, u] == dist[region.any(axis=0)].min()
        assert len(p.poses) == 3  # the next ones to try, by cost
        off = Policy(stage1=Blind(), selector=selector, settings=PolicySettings(map_fallback=False))
        q = off.plan(om, robot)
        assert q.chosen is None and q.reason == "stage 1 proposes no feasible pose" and "fallback" not in q.extra
    green = (om.rgb[..., 1] > 150) & (om.rgb[..., 0] < 100)  # no object: nothing to check the poses against
    plain = type(om)(np.where(green[..., None], om.rgb[0, 0], om.rgb).astype(np.uint8), om.height, om.known, ws)
    assert Policy(stage1=Blind(), selector="hybrid").plan(plain, robot).chosen is None


def test_a_stage1_region_with_poses_is_decided_as_without_the_fallback(world):
    """Where stage 1's region holds a pose that passes the checks the fallback changes nothing."""
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    scene = sample_scene(SceneConfig(), 5)
    world.load(scene)
    om, robot = render_ortho(world, DEFAULT_WORKSPACE), np.array(scene.robot)
    off = Policy(settings=PolicySettings(map_fallback=False))
    on, off = Policy().plan(om, robot, rank=3), off.plan(om, robot, rank=3)
    assert on.chosen is not None and "fallback" not in on.extra
    assert np.array_equal(on.chosen_kvu, off.chosen_kvu) and np.array_equal(on.poses, off.poses)
