"""The frame tree (REP 105, common/frames.py): recordings hold map -> odom -> base_link where the robot reports
odometry, the cameras under their driver names, and the planner publishes live TF (execution/tf_live.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from vbm.common.config import ZenohSettings
from vbm.common.frames import camera_frame
from vbm.common.geometry import se2_compose, se2_invert, se2_matrix
from vbm.common.keys import ActionKeys
from vbm.common.rosmsg import TF_MESSAGE, typestore
from vbm.execution.messages import Goal, MessageError, RobotPose
from vbm.execution.tf_live import LiveTF
from vbm.execution.zconfig import free_port, open_session


def test_pose_messages_carry_odometry_strictly():
    p = RobotPose(1.0, 2.0, 0.5, odom=(0.1, 0.2, 0.3))
    back = RobotPose.decode(p.encode())
    assert back.odom == (0.1, 0.2, 0.3) and back.pose == (1.0, 2.0, 0.5)
    assert b"odom" not in RobotPose(1.0, 2.0, 0.5).encode()  # the message robots without odometry send
    for bad in ('{"x": 1}', "[1, 2, 3]", '{"x": 1, "y": 2, "yaw": "a"}', '{"x": 1, "y": 2, "yaw": NaN}'):
        data = f'{{"type": "pose", "v": 1, "x": 0, "y": 0, "yaw": 0, "stamp_ns": 1, "odom": {bad}}}'
        with pytest.raises(MessageError):
            RobotPose.decode(data)


def _tf_messages(path, topic):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [m for _, ch, _, m in reader.iter_decoded_messages(topics=[topic])]


def _planar(m) -> tuple[float, float, float]:
    from scipy.spatial.transform import Rotation

    r = m.rotation
    yaw = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_euler("xyz")[2]
    return (m.translation.x, m.translation.y, yaw)


def test_recordings_hold_map_odom_base_link_and_the_world_under_the_map(tmp_path):
    from vbm.logs.recorder import McapRecorder

    map_from_world = (1.0, -2.0, 0.4)
    path = tmp_path / "frames.mcap"
    with McapRecorder(path, {}, world_frame="rig", map_frame="map", map_from_world=map_from_world) as rec:
        rec.robot_pose((0.5, 0.6, 0.7), odom=(0.2, 0.1, 0.3))
        rec.robot_pose((0.5, 0.6, 0.7))  # a robot without odometry: world -> base_link
        frame = {"camera": "cam3", "rgb": np.zeros((4, 4, 3), np.uint8), "depth": np.ones((4, 4), np.float32)}
        rec.camera_frame(frame | {"K": np.eye(3), "T_world_camera": np.eye(4)}, 1)
    tf = _tf_messages(path, "/tf")
    pairs = [(m.parent_frame_id, m.child_frame_id) for m in tf]
    assert pairs == [("map", "odom"), ("odom", "base_link"), ("rig", "base_link")]
    map_odom, odom_base = _planar(tf[0]), _planar(tf[1])
    assert se2_compose(map_odom, odom_base) == pytest.approx(se2_compose(map_from_world, (0.5, 0.6, 0.7)))
    static = {(m.parent_frame_id, m.child_frame_id): m for m in _tf_messages(path, "/tf_static")}
    assert set(static) == {("map", "rig"), ("rig", "cam3_color_optical_frame")}
    assert _planar(static[("map", "rig")]) == pytest.approx(map_from_world)
    cal = _tf_messages(path, "/cams/cam3/calibration")[0]
    assert cal.frame_id == camera_frame("cam3") == "cam3_color_optical_frame"


def test_the_planner_publishes_the_rig_the_robot_and_the_goal_on_live_tf():
    zs = ZenohSettings(endpoint=f"tcp/127.0.0.1:{free_port()}")
    ps, vs = open_session(zs, "planner"), open_session(zs.model_copy(update={"mode": "client"}), "client")
    keys = ActionKeys(ros_namespace="bot1")
    got: dict[str, dict] = {"tf": {}, "tf_static": {}}
    lock = threading.Lock()
    ts = typestore()

    def on(kind):
        def cb(sample):
            msg = ts.deserialize_cdr(bytes(sample.payload.to_bytes()), TF_MESSAGE)
            with lock:
                for t in msg.transforms:
                    got[kind][(t.header.frame_id, t.child_frame_id)] = t.transform

        return cb

    subs = [vs.declare_subscriber(keys.tf, on("tf")), vs.declare_subscriber(keys.tf_static, on("tf_static"))]
    pose = {"p": RobotPose(0.3, 0.4, 0.5, frame_id="rig")}
    tf = LiveTF(ps, keys, "rig", "map", (1.0, 0.0, 0.0), lambda: pose["p"], period_s=0.05).start()
    try:
        T_cam = np.eye(4)
        T_cam[:3, 3] = (1.0, 2.0, 2.5)
        tf.cameras_of(type("F", (), {"frames": [{"camera": "cam0", "T_world_camera": T_cam}]})())
        tf.goal(Goal("g1", 1.5, -0.5, 0.25))
        deadline = time.time() + 5
        while time.time() < deadline:
            with lock:
                if len(got["tf_static"]) == 2 and len(got["tf"]) == 2:
                    break
            time.sleep(0.05)
        with lock:
            assert set(got["tf_static"]) == {("map", "rig"), ("rig", "cam0_color_optical_frame")}
            assert got["tf_static"][("rig", "cam0_color_optical_frame")].translation.z == 2.5
            assert set(got["tf"]) == {("rig", "vbm_goal"), ("rig", "base_link")}
            assert got["tf"][("rig", "vbm_goal")].translation.x == 1.5
        pose["p"] = RobotPose(0.3, 0.4, 0.5, frame_id="rig", odom=(0.0, 0.0, 0.0))  # the robot's own TF now
        time.sleep(0.3)  # what was on its way
        with lock:
            got["tf"].clear()
        time.sleep(0.4)
        with lock:
            assert set(got["tf"]) == {("rig", "vbm_goal")}, "a robot with odometry has its own base on /tf"
        assert se2_invert(se2_invert((1.0, 2.0, 0.3))) == pytest.approx((1.0, 2.0, 0.3))
        assert np.allclose(se2_matrix((0, 0, np.pi / 2))[:2, :2], [[0, -1], [1, 0]])
    finally:
        tf.close()
        for s in subs:
            s.undeclare()
        vs.close()
        ps.close()
