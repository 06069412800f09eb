"""Zenoh transport: config, key layout, messages, ack with timeout/retry, liveliness, plan queryable, ROS 2."""

import json
import math
import threading
import time

import pytest

from vbm.common.config import ZenohSettings
from vbm.common.keys import KeyError_, Keys
from vbm.common.rosmsg import decode_pose_stamped, encode_pose_stamped
from vbm.execution.messages import ACCEPTED, FAILED, SUCCEEDED, Goal, MessageError, RobotPose, Status
from vbm.execution.transport import PlannerLink, RobotLink, request_plan
from vbm.execution.zconfig import SessionError, loopback_settings, open_session
from vbm.sim.bench.loopback import session_pair, wait_until


# ------------------------------------------------------------------------------------------ pure
def test_key_layout():
    k = Keys(robot="r1")
    assert (k.goal, k.status, k.pose, k.alive) == ("vbm/r1/goal", "vbm/r1/status", "vbm/r1/pose", "vbm/r1/alive")
    assert k.plan == "vbm/planner/plan" and k.trigger == "vbm/planner/trigger"
    assert (k.cam_view("cam0"), k.cam_alive("cam0")) == ("vbm/cams/cam0/view", "vbm/cams/cam0/alive")
    assert k.cam_topic("cam0", "color") == "cam0/color/image_raw"  # the bridged ROS 2 topic /cam0/color/image_raw
    assert k.cam_topic("cam0", "info") == "cam0/color/camera_info"
    with pytest.raises(KeyError_):
        k.cam_view("cam/0")
    assert k.ros_goal_key == "goal_pose"
    for bad in ("a/b", "*", "", "x y"):
        with pytest.raises(KeyError_):
            Keys(robot=bad)


def test_settings_roles_and_validation():
    s = ZenohSettings()
    assert s.endpoint == "tcp/127.0.0.1:7447" and not s.multicast_scouting
    assert s.endpoints("planner") == (["tcp/127.0.0.1:7447"], [])
    assert s.endpoints("robot") == ([], ["tcp/127.0.0.1:7447"])
    cfg = s.zenoh_config("robot")
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    with pytest.raises(ValueError, match="endpoint"):
        ZenohSettings(endpoint="127.0.0.1:7447")
    with pytest.raises(ValueError):
        ZenohSettings(robot="a/b")


def test_messages_round_trip_and_strict_decoding():
    g = Goal("e0-a0", 1.0, -2.0, 0.5, episode=0)
    assert Goal.decode(g.encode()) == g
    st = Status("e0-a0", FAILED, "ik_failed: x", detail={"path_length_m": 1.5})
    assert Status.decode(st.encode()) == st and st.reason_code == "ik_failed" and st.is_final
    p = RobotPose(0.1, 0.2, 0.3)
    assert RobotPose.decode(p.encode()) == p
    # NaN survives encoding (so the robot's validator sees and rejects it) but a pose must be finite
    assert math.isnan(Goal.decode(Goal("n", float("nan"), 0, 0).encode()).x)
    for bad, match in [
        (b"\xff\xfe", "not JSON"),
        (b"[1, 2]", "JSON object"),
        (b'{"type": "status"}', "'type'"),
        (b'{"type": "goal", "id": "a", "x": "1", "y": 0, "yaw": 0}', "'x'"),
        (b'{"type": "goal", "id": "", "x": 1, "y": 0, "yaw": 0}', "'id'"),
        (b'{"type": "goal", "v": 9, "id": "a", "x": 1, "y": 0, "yaw": 0}', "version"),
        (b'{"type": "goal", "id": "a", "x": 1, "y": 0, "yaw": 0, "frame_id": "odom"}', "frame_id"),
        (b'{"type": "goal", "id": "a", "x": ' + b"9" * 5000 + b', "y": 0, "yaw": 0}', "unreadable"),  # huge int
        (b"[" * 20000 + b"]" * 20000, "unreadable|exceeds"),  # deep nesting
        (b"[" * 3000 + b"]" * 3000, "unreadable"),
        (b'{"type": "goal", "id": "' + b"x" * 200 + b'", "x": 1, "y": 0, "yaw": 0}', "at most 128"),
        (b'{"type": "goal", "id": "' + b"x" * 100_000 + b'"}', "exceeds"),  # a 100 kB message
    ]:
        with pytest.raises(MessageError, match=match):
            Goal.decode(bad)
    assert Goal.peek_id(b'{"type": "goal", "id": "abc", "x": "oops"}') == "abc"
    assert Goal.peek_id(b"garbage") is None
    assert Goal.peek_id(b"[" * 3000 + b"]" * 3000) is None and Goal.peek_id(b'{"id": "' + b"x" * 200 + b'"}') is None


def test_ros2_pose_stamped_cdr_round_trip():
    data = encode_pose_stamped((1.25, -0.5, 2.0), 1_700_000_000_123_456_789)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header, as ROS 2 sends it
    d = decode_pose_stamped(data)
    assert (d["x"], d["y"], d["z"]) == (1.25, -0.5, 0.0)
    assert d["yaw"] == pytest.approx(2.0, abs=1e-12)
    assert d["stamp_ns"] == 1_700_000_000_123_456_789 and d["frame_id"] == "map"


def test_open_session_error_is_one_line():
    s = loopback_settings()
    with open_session(s, "planner"):
        with pytest.raises(SessionError, match="cannot open zenoh session"):
            open_session(s, "planner").close()  # same port twice


# ------------------------------------------------------------------------------------------ live
class EchoRobot:
    """Acks every goal (optionally ignoring the first ``drop`` copies), then reports success."""

    def __init__(self, session, keys, drop: int = 0, finish: bool = True):
        self.got: list[bytes] = []
        self.drop = drop
        self.finish = finish
        self.link = RobotLink(session, keys, self.on_goal)

    def on_goal(self, payload: bytes) -> None:
        self.got.append(payload)
        if len(self.got) <= self.drop:
            return
        g = Goal.decode(payload)
        self.link.publish_status(Status(g.id, ACCEPTED))
        if self.finish:
            self.link.publish_status(Status(g.id, SUCCEEDED, detail={"path_length_m": 1.0}))


def test_goal_ack_result_and_liveliness():
    with session_pair() as (s, ps, rs):
        keys = s.keys
        with PlannerLink(ps, keys) as pl:
            robot = EchoRobot(rs, keys)
            assert pl.wait_robot(3.0)
            acks = []
            for i in range(10):
                ack = pl.send_goal(Goal(f"g{i}", 0.5, 0.5, 0.0), ack_timeout=1.0, retries=2)
                assert ack.accepted and ack.tries == 1
                acks.append(ack.ack_s)
                res = pl.wait_result(f"g{i}", 2.0)
                assert res.status.state == SUCCEEDED and res.status.detail["path_length_m"] == 1.0
            assert sorted(acks)[5] < 0.05  # loopback ack, far below the 20 ms goal in practice
            robot.link.close()
            assert wait_until(lambda: pl.board.alive is False, 3.0)


def test_ack_retry_then_timeout_without_hanging():
    with session_pair() as (s, ps, rs):
        with PlannerLink(ps, s.keys) as pl:
            robot = EchoRobot(rs, s.keys, drop=1)
            assert pl.wait_robot(3.0)
            ack = pl.send_goal(Goal("r0", 0.0, 0.0, 0.0), ack_timeout=0.3, retries=2)
            assert ack.accepted and ack.tries == 2 and len(robot.got) == 2
            robot.link.close()
            assert wait_until(lambda: pl.board.alive is False, 3.0)
            t0 = time.perf_counter()
            ack = pl.send_goal(Goal("r1", 0.0, 0.0, 0.0), ack_timeout=0.2, retries=2)
            assert ack.status is None and ack.reason.startswith("robot_offline")
            assert time.perf_counter() - t0 < 1.0


def test_ack_timeout_when_nobody_listens():
    s = loopback_settings()
    with open_session(s, "planner") as ps, PlannerLink(ps, s.keys) as pl:
        t0 = time.perf_counter()
        ack = pl.send_goal(Goal("x", 0.0, 0.0, 0.0), ack_timeout=0.1, retries=2)
        dt = time.perf_counter() - t0
        assert ack.status is None and ack.tries == 3 and ack.reason.startswith("ack_timeout")
        assert 0.25 < dt < 1.5


def test_result_wait_ends_when_robot_goes_offline():
    with session_pair() as (s, ps, rs):
        with PlannerLink(ps, s.keys) as pl:
            robot = EchoRobot(rs, s.keys, finish=False)
            assert pl.wait_robot(3.0)
            assert pl.send_goal(Goal("k", 0.0, 0.0, 0.0), 1.0).accepted
            threading.Timer(0.2, robot.link.close).start()
            t0 = time.perf_counter()
            res = pl.wait_result("k", timeout=10.0)
            assert res.status is None and res.reason.startswith("robot_offline")
            assert time.perf_counter() - t0 < 3.0
            res = pl.wait_result("never", timeout=0.1)
            assert res.reason.startswith("robot_offline")


def test_plan_queryable_and_ros_goal_key():
    with session_pair() as (s, ps, rs):
        with PlannerLink(ps, s.keys, publish_ros_goal=True) as pl:
            pl.serve_plans(lambda req: 1 / 0 if req.get("boom") else {"pose": [1.0, 2.0, 0.5], "echo": req})
            got = None
            for _ in range(20):  # the queryable declaration takes a moment to reach the other session
                try:
                    got = request_plan(rs, s.keys, {"robot_pose": [0, 0, 0]}, timeout=2.0)
                    break
                except TimeoutError:
                    time.sleep(0.05)
            assert got == {"pose": [1.0, 2.0, 0.5], "echo": {"robot_pose": [0, 0, 0]}}
            with pytest.raises(RuntimeError, match="ZeroDivisionError"):  # a failing handler: error reply
                request_plan(rs, s.keys, {"boom": 1}, timeout=1.0)

            ros = []
            sub = rs.declare_subscriber(s.keys.ros_goal_key, lambda smp: ros.append(smp.payload.to_bytes()))
            EchoRobot(rs, s.keys)
            assert pl.wait_robot(3.0)
            time.sleep(0.1)
            assert pl.send_goal(Goal("ros", 1.5, -1.0, -2.0, stamp_ns=42), 1.0).accepted
            assert wait_until(lambda: ros, 2.0)
            d = decode_pose_stamped(ros[-1])
            assert (d["x"], d["y"], d["stamp_ns"]) == (1.5, -1.0, 42) and d["yaw"] == pytest.approx(-2.0)
            time.sleep(0.2)
            assert len(ros) == 1 == pl.ros_copies  # once, for the accepted goal
            sub.undeclare()


def test_ros_goal_copy_goes_out_once_per_accepted_goal_and_never_for_a_rejected_one():
    """Two unanswered copies, then the ack: one PoseStamped; a rejected goal: none."""
    with session_pair() as (s, ps, rs):
        with PlannerLink(ps, s.keys, publish_ros_goal=True) as pl:
            ros = []
            sub = rs.declare_subscriber(s.keys.ros_goal_key, lambda smp: ros.append(smp.payload.to_bytes()))
            robot = EchoRobot(rs, s.keys, drop=2)
            assert pl.wait_robot(3.0)
            time.sleep(0.1)
            ack = pl.send_goal(Goal("retried", 1.0, 0.0, 0.0), 0.2, retries=2)
            assert ack.accepted and ack.tries == 3
            robot.link.close()
            no = RobotLink(rs, s.keys, lambda p: no.publish_status(Status(Goal.decode(p).id, "rejected", "busy: x")))
            time.sleep(0.2)
            assert pl.send_goal(Goal("refused", 1.0, 0.0, 0.0), 0.5, retries=0).status.state == "rejected"
            time.sleep(0.2)
            assert len(ros) == 1 == pl.ros_copies
            sub.undeclare()
            no.close()
