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
        # the table top is seen at its height (the tiny rig sees 41-50 % of its cells, by the noise draw), the robot
        # (self-stamped) at its own
        from vbm.common.geometry import points_in_rect

        top = points_in_rect(WS.cell_centres(), np.asarray(sc.table.rect), pad=-0.05)
        seen = top & om.known
        assert seen.sum() > 0.3 * top.sum() and abs(np.median(om.height[seen]) - sc.table.h) < 0.02
        rv, ru = WS.world_to_pix(np.array(sc.robot[:2]))
        assert om.height[rv, ru] > 0.3
    finally:
        src.close()


def test_unknown_map_source_is_a_clear_error():
    import pytest

    with pytest.raises(ValueError, match="sim-rig"):
        registry.make("map_source", "kinect-9000", WS)


def test_a_camera_that_disagrees_with_the_rig_is_left_out_of_the_simulated_rigs_maps(monkeypatch):
    """The refinement flags a camera (``agrees: false``): the simulated rig, as the live loop does, maps the room
    from the others and states only their 1-sigma."""
    import vbm.sim.rig.mapper as mapper_mod
    from vbm.sim.rig.render import RigConfig

    refine = mapper_mod.refine

    def flag_cam3(*args, **kwargs):
        res = refine(*args, **kwargs)
        res.quality["cameras"]["cam3"]["agrees"] = False
        return res

    monkeypatch.setattr(mapper_mod, "refine", flag_cam3)
    m = mapper_mod.SimRigMapper(WS, n_frames=8, extrinsics="refined", rig_cfg=RigConfig(width=320, height=240))
    try:
        m.load(sample_scene(SceneConfig(), 2))
        om, _, frames = m.capture()
        assert "cam3" not in m.extrinsics and "cam3" not in m.sigma and len(m.extrinsics) == 7
        assert sorted(f["camera"] for f in frames) == sorted(m.extrinsics) and om.known.any()
    finally:
        m.close()


def test_a_rooms_map_does_not_depend_on_the_rooms_mapped_before_it():
    # vbm-eval plan --map sim-rig shards: each shard calibrates on the run's first room, then maps its own rooms
    from vbm.logs.replay import same_map
    from vbm.sim.rig.mapper import SimRigMapper
    from vbm.sim.rig.render import RigConfig

    a, b = sample_scene(SceneConfig(), 2), sample_scene(SceneConfig(), 3)
    maps = []
    for rooms in ((a, b), (b,)):
        m = SimRigMapper(WS, n_frames=2, extrinsics="mocap", rig_cfg=RigConfig(width=160, height=120))
        try:
            m.calibrate_on(a)
            for sc in rooms:
                m.load(sc)
                om = m.capture()[0]
            maps.append(om)
        finally:
            m.close()
    assert same_map(*maps)
    m = SimRigMapper(WS, n_frames=2, extrinsics="mocap", rig_cfg=RigConfig(width=160, height=120))
    try:
        m.load(b)
        first, again = m.capture()[0], m.capture()[0]
    finally:
        m.close()
    assert not same_map(first, again)  # a room captured again gets new noise
