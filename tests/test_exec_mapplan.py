"""nbs-map: NBS from the ortho map alone agrees with the ground truth and replays exactly."""

import math

import numpy as np
import pytest

from vbm.common import registry
from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.nbs_map import NbsMapPlanner, find_cube
from vbm.policy.planner import PlanInputs, PlanningError
from vbm.sim.robot.server import check_on_scene
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.episodes import SimEpisodes
from vbm.sim.world.oracle import a_valid
from vbm.sim.world.ortho import render_ortho
from vbm.sim.world.scene import sample_scene


def test_map_planner_choices_are_valid_in_the_simulator(world):
    planner = registry.make("planner", "nbs-map", WS)
    assert planner.label == "nbs (on the ortho map)" and not planner.needs_true_state
    for seed in (0, 3, 8, 21):
        sc = sample_scene(SceneConfig(), seed)
        world.load(sc)
        om = render_ortho(world)
        xy, top, n = find_cube(om)
        assert math.dist(xy, sc.cube[:2]) < 0.02 and top == pytest.approx(sc.table.h + sc.cube_size, abs=1e-3)
        plan = planner.plan(PlanInputs(om, sc.robot), 5)
        assert len(plan.poses) == 5 and plan.decision() == planner.plan(PlanInputs(om, sc.robot), 5).decision()
        # the map-only candidates are (almost all) ground-truth valid; the first passes the full check
        truth = a_valid(sc)
        assert truth[plan.mask].mean() > 0.97
        assert check_on_scene(plan.chosen, sc, WS) is None
        assert world.check_pose(plan.chosen)["ok"]


def test_map_without_object_is_a_clear_error():
    om = OrthoMap(rgb=np.full((*WS.shape, 3), 200, np.uint8), height=np.zeros(WS.shape, np.float32))
    with pytest.raises(PlanningError, match="no green object"):
        NbsMapPlanner().plan(PlanInputs(om, (0.0, 0.0, 0.0)), 5)


def test_loop_with_map_planner_records_and_replays(tmp_path):
    from vbm.execution.loop import LiveLoop
    from vbm.execution.transport import PlannerLink
    from vbm.logs.recorder import McapRecorder
    from vbm.logs.replay import replay
    from vbm.sim.bench.loopback import session_pair
    from vbm.sim.rig.sources import SimOrthoSource
    from vbm.sim.robot.server import SimRobotServer

    path = tmp_path / "map.mcap"
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        src = SimOrthoSource()
        try:
            with PlannerLink(ps, s.keys) as pl, McapRecorder(path, {"planner": "nbs-map"}) as rec:
                loop = LiveLoop(pl, src, NbsMapPlanner(), recorder=rec)
                loop.wait_robot()
                r = SimEpisodes().episode(loop, 0, 4)
                assert r.success and r.method == "nbs (on the ortho map)"
        finally:
            robot.stop()
            src.close()
    rep = replay(path)
    assert rep["decisions"] == 1 and rep["matched"] == 1
