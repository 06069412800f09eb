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


def test_cheaper_poses_stage1_left_out_join_its_region(world):
    """A stage 1 that proposes only the most expensive pose the checks keep: the cheaper poses it left out get the
    same checks and join (``policy.check_cheaper``), so the hybrid picks the cheapest pose the checks keep anywhere,
    as with no stage 1 at all; off, it drives to the one pose proposed."""
    from vbm.policy.hybrid import cost_map_from_ortho
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    ws = DEFAULT_WORKSPACE
    scene = sample_scene(SceneConfig(), 3)
    world.load(scene)
    om, robot = render_ortho(world, ws), np.array(scene.robot)
    stamped = stamp_self_cells(om, robot)[0]
    region = map_checks(stamped, robot, np.ones((ws.n_rot, *ws.shape), np.float32))[0] > 0
    dist = cost_map_from_ortho(stamped, robot)
    kvu = np.argwhere(region)
    far = tuple(kvu[np.argmax(dist[kvu[:, 1], kvu[:, 2]])])

    class FarOnly:
        def predict(self, ortho, robot):
            out = np.zeros((ws.n_rot, *ws.shape), np.float32)
            out[far] = 1.0
            return out

    p = Policy(stage1=FarOnly(), selector="hybrid").plan(om, robot, keep_map=True)
    k, v, u = p.chosen_kvu
    p_cost = dist[v, u]
    assert p.extra["cheaper"] > 0 and "fallback" not in p.extra and world.check_pose(p.chosen)["ok"]
    assert dist[v, u] == dist[region.any(axis=0)].min() < dist[far[1], far[2]]
    kept = p.stage1_map > 0  # the checked poses around the one proposed (widened by 2 cells) and every cheaper one
    k0, v0, u0 = far
    patch = np.zeros_like(region)
    patch[k0, max(v0 - 2, 0) : v0 + 3, max(u0 - 2, 0) : u0 + 3] = True
    best = dist[(region & patch).any(axis=0)].min()
    assert not (kept & ~region).any() and not (region & (dist < best)[None] & ~kept).any()
    alone = PolicySettings(map_fallback=False)  # the cheaper poses do not hang on the fallback
    assert np.array_equal(
        Policy(stage1=FarOnly(), selector="hybrid", settings=alone).plan(om, robot).chosen_kvu, p.chosen_kvu
    )
    blind = Policy(stage1=Blind(), selector="hybrid").plan(om, robot)  # the same pose as the map's checks alone
    assert np.array_equal(blind.chosen_kvu, p.chosen_kvu)
    off = Policy(stage1=FarOnly(), selector="hybrid", settings=PolicySettings(check_cheaper=False)).plan(om, robot)
    k, v, u = off.chosen_kvu
    assert patch[k, v, u] and dist[v, u] == best > p_cost and "cheaper" not in off.extra  # the proposed one's patch
