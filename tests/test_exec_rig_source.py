import numpy as np

from vbm.common import registry
from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene


def test_sim_rig_source_maps_the_room_from_cameras():
    from vbm.sim.rig.render import RigConfig
    from vbm.sim.rig.sources import SimRigSource

    assert "sim-rig" in registry.names("map_source")
    src = SimRigSource(WS, n_frames=3, extrinsics="truth", rig_cfg=RigConfig(width=160, height=120), robot_stamp=True)
    try:
        sc = sample_scene(SceneConfig(), 2)
        src.load(sc)
        frame = src.capture()
        om = frame.ortho
        assert om.rgb.shape == (160, 160, 3) and len(frame.frames) == 8
        assert {"fuse", "project", "robot_stamp"} <= set(frame.timings)
        # true extrinsics state no error: every camera 0, the map 0 (the planner's clearance 0 on it)
        assert [f["sigma_m"] for f in frame.frames] == [0.0] * 8 and om.sigma_m == 0.0
        # the table top is seen at its height, the robot (self-stamped) at its own
        v, u = WS.world_to_pix(np.array([sc.table.cx, sc.table.cy]))
        assert om.known[v, u] and abs(om.height[v, u] - sc.table.h) < 0.05
        rv, ru = WS.world_to_pix(np.array(sc.robot[:2]))
        assert om.height[rv, ru] > 0.3
    finally:
        src.close()


def test_unknown_map_source_is_a_clear_error():
    import pytest

    with pytest.raises(ValueError, match="sim-rig"):
        registry.make("map_source", "kinect-9000", WS)
