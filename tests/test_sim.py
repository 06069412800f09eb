import math

import numpy as np
import pytest

from vbm.common.geometry import rects_overlap
from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.policy.robot import CIRCUMSCRIBED_RADIUS, footprint_collides
from vbm.sim.world import robot as R
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import SceneError, sample_scene


def test_scenes_are_deterministic_and_valid():
    cfg = SceneConfig()
    for seed in range(20):
        a, b = sample_scene(cfg, seed), sample_scene(cfg, seed)
        assert a == b
        t = a.table
        assert (t.lx, t.ly) == (1.6, 0.8)
        # robot: within 3 m of the table, collision free, footprint inside the workspace
        assert math.hypot(a.robot[0] - t.cx, a.robot[1] - t.cy) <= 3.0
        assert not footprint_collides(np.array(a.robot), a.box_rects)
        assert WS.contains_xy(np.array(a.robot[:2]), margin=CIRCUMSCRIBED_RADIUS)
        # cube on the table, obstacles off the table
        assert rects_overlap(np.array([a.cube[0], a.cube[1], 0, 0.01, 0.01]), t.rect)
        for o in a.obstacles:
            assert not rects_overlap(o.rect, t.rect)
    assert sample_scene(cfg, 1) != sample_scene(cfg, 2)


def test_fixed_table_yaw_and_counts():
    cfg = SceneConfig(table_yaw_deg=(30.0, 30.0), n_obstacles=(3, 3))
    sc = sample_scene(cfg, 5)
    assert sc.table.yaw == pytest.approx(math.radians(30)) and len(sc.obstacles) == 3


def test_too_many_obstacles_is_a_scene_error():
    cfg = SceneConfig(n_obstacles=(40, 40), obstacle_size=(0.2, 0.3), max_tries=5)
    with pytest.raises(SceneError, match="n_obstacles"):
        sample_scene(cfg, 0)


def test_ortho_fast_matches_rays_and_shows_robot(world):
    from vbm.sim.world.bullet import COLOUR_CUBE
    from vbm.sim.world.ortho import render_ortho

    for seed in (0, 3):
        sc = sample_scene(SceneConfig(), seed)
        world.load(sc)
        fast, rays = render_ortho(world), render_ortho(world, method="rays")
        assert fast.rgb.shape == (160, 160, 3) and fast.height.dtype == np.float32
        same = np.isclose(fast.height, rays.height, atol=1e-3) & (fast.rgb == rays.rgb).all(-1)
        assert same.mean() > 0.998
        # the robot is visible: base colour around its centre, above the floor
        v, u = WS.world_to_pix(np.array(sc.robot[:2]))
        patch = fast.rgb[v - 3 : v + 4, u - 3 : u + 4].reshape(-1, 3)
        assert any(tuple(c) in (R.COLOUR_BASE, R.COLOUR_ARM) for c in patch)
        assert fast.height[v, u] > 0.3
        # the cube is green, on the table
        cv, cu = WS.world_to_pix(np.array(sc.cube[:2]))
        assert tuple(fast.rgb[cv, cu]) == COLOUR_CUBE
        assert fast.height[cv, cu] == pytest.approx(sc.table.h + sc.cube_size, abs=1e-3)
