"""vbm-nav2 against the Nav2 stand-in: NavigateToPose CDR as zenoh-bridge-ros2dds carries it.

The stand-in (:mod:`vbm.execution.nav2.standin`) speaks the keys and CDR of the bridge, built from the
NavigateToPose / action_msgs definitions and decoded with rosbags; it runs in its own zenoh session here (and
as its own process in the end-to-end test)."""

from __future__ import annotations

import logging
import subprocess
import sys
import time

import pytest

from vbm.common.config import Nav2Settings, ZenohSettings
from vbm.common.geometry import se2_compose, se2_invert
from vbm.common.keys import ActionKeys
from vbm.execution.messages import Goal
from vbm.execution.nav2 import wire
from vbm.execution.nav2.adapter import Nav2Adapter
from vbm.execution.nav2.standin import StandInRobot
from vbm.execution.transport import PlannerLink
from vbm.execution.zconfig import free_port, open_session

FAST = Nav2Settings(probe_s=0.2, probe_misses=2, pose_period_s=0.05, feedback_period_s=0.05)


def _goal(i: int, x: float = 1.0, **kw) -> Goal:
    return Goal(f"g{i}-{time.time_ns()}", x, 0.5, 0.3, deadline_ns=time.time_ns() + int(3e9), **kw)


@pytest.fixture()
def rig():
    """A planner link, the stand-in (own session) and the adapter (own session) on one loopback endpoint."""
    zs = ZenohSettings(endpoint=f"tcp/127.0.0.1:{free_port()}")
    client = zs.model_copy(update={"mode": "client"})
    ps, ss, rs = open_session(zs, "planner"), open_session(client, "client"), open_session(client, "robot")
    link = PlannerLink(ps, zs.keys, publish_ros_goal=False)
    standin = StandInRobot(ss, ActionKeys(), speed=4.0).start()
    adapter = Nav2Adapter(rs, zs.keys, FAST).start()
    assert link.wait_robot(10), "the adapter never came online"
    yield link, standin, adapter, ss
    adapter.stop()
    standin.stop()
    link.close()
    for s in (rs, ss, ps):
        s.close()


def test_wire_round_trips_for_humble_and_jazzy():
    u = wire.new_uuid()
    req = wire.decode_send_goal(wire.encode_send_goal(u, (1.0, -2.0, 0.5), "map", 7, "bt.xml"))
    assert req.goal_id == u and req.frame_id == "map" and req.behavior_tree == "bt.xml"
    assert req.pose == pytest.approx((1.0, -2.0, 0.5))
    for distro in wire.DISTROS:
        res = wire.decode_get_result(wire.encode_get_result_response(wire.Result(6, 9000, "no"), distro), distro)
        assert res.status == wire.STATUS_ABORTED and (res.error_code, res.error_msg) == (
            (9000, "no") if distro == "jazzy" else (0, "")
        )
    assert wire.decode_cancel_request(wire.encode_cancel(u)) == u
    with pytest.raises(wire.Nav2WireError):
        wire.encode_cancel(bytes(16))  # would cancel every goal of the server
    for junk in (b"", b"\x00\x01\x00\x00", b"garbage!", b"\x00\x01\x00\x00" + b"\xff" * 40):
        with pytest.raises(wire.Nav2WireError):
            wire.decode_feedback(junk)


def test_planar_frames_compose_and_invert():
    a = (1.0, 2.0, 0.7)
    p = (0.3, -0.4, 0.2)
    back = se2_compose(se2_invert(a), se2_compose(a, p))
    assert back == pytest.approx(p)


def test_goals_succeed_with_statuses_in_order_in_the_map_frame(rig):
    link, standin, adapter, _ = rig
    for i in range(3):
        g = _goal(i, 0.5 + 0.4 * i)
        ack = link.send_goal(g, 1.0, 1)
        assert ack.accepted, ack
        res = link.wait_result(g.id, 10)
        assert res.status is not None and res.status.state == "succeeded", res
        assert [s.state for s in res.progress] == ["accepted", "navigating", "succeeded"]
        assert res.progress[1].detail["distance_remaining_m"] >= 0
    got = standin.server.received
    assert len(got) == 3 and all(r.frame_id == "map" for r in got)
    assert got[-1].pose == pytest.approx((1.3, 0.5, 0.3))
    time.sleep(0.3)  # the robot stands: amcl_pose and tf (map -> odom -> base_link) agree from here on
    pose = link.board.wait_pose(time.perf_counter(), 2.0)
    assert pose is not None and pose.odom == pytest.approx(pose.pose, abs=1e-9)  # the stand-in: map -> odom = I


def test_map_from_world_moves_goals_and_poses():
    zs = ZenohSettings(endpoint=f"tcp/127.0.0.1:{free_port()}")
    client = zs.model_copy(update={"mode": "client"})
    ps, ss, rs = open_session(zs, "planner"), open_session(client, "client"), open_session(client, "robot")
    link = PlannerLink(ps, zs.keys, publish_ros_goal=False)
    standin = StandInRobot(ss, ActionKeys(), speed=0.0, start=(5.0, 3.0, 0.0)).start()
    adapter = Nav2Adapter(rs, zs.keys, FAST, map_from_world=(5.0, 3.0, 0.0)).start()
    try:
        assert link.wait_robot(10)
        p = link.board.wait_pose(0.0, 5.0)
        assert p is not None and (p.x, p.y) == pytest.approx((0.0, 0.0), abs=1e-9)  # map (5, 3) is the world origin
        g = _goal(0, 1.0)
        assert link.send_goal(g, 1.0, 1).accepted
        res = link.wait_result(g.id, 10)
        assert res.status is not None and res.status.state == "succeeded", res
        assert standin.server.received[-1].pose[:2] == pytest.approx((6.0, 3.5))
    finally:
        adapter.stop()
        standin.stop()
        link.close()
        for s in (rs, ss, ps):
            s.close()


@pytest.mark.parametrize(
    "mode, state, reason", [("reject", "rejected", "nav2_rejected"), ("abort", "failed", "nav_aborted")]
)
def test_rejected_and_aborted_goals_are_named_within_a_second(rig, mode, state, reason):
    link, standin, _, _ = rig
    standin.mode = mode
    g = _goal(0, 0.8)
    t0 = time.perf_counter()
    ack = link.send_goal(g, 1.0, 0)
    final = ack.status if state == "rejected" else link.wait_result(g.id, 5).status
    assert final.state == state and final.reason.startswith(reason), final
    assert time.perf_counter() - t0 < 1.0


def test_cancel_and_planner_loss_become_cancel_goal(rig):
    link, standin, adapter, _ = rig
    standin.speed = 0.5  # 4 s for 2 m: time to cancel
    g = _goal(0, 2.0)
    assert link.send_goal(g, 1.0, 0).accepted
    time.sleep(0.3)
    link.cancel(g.id)
    res = link.wait_result(g.id, 5)
    assert res.status.state == "failed" and res.status.reason.startswith("cancelled: by the planner")
    g2 = _goal(1, -1.0)
    assert link.send_goal(g2, 1.0, 0).accepted
    time.sleep(0.3)
    adapter._on_planner(False)  # what the planner's token going away does
    res = link.wait_result(g2.id, 5)
    assert res.status.state == "failed" and res.status.reason.startswith("planner_lost")


def test_busy_stale_and_retried_goals(rig):
    link, standin, _, _ = rig
    standin.speed = 1.0
    g = _goal(0, 2.0)
    assert link.send_goal(g, 1.0, 0).accepted
    other = _goal(1, 1.0)
    ack = link.send_goal(other, 1.0, 0)
    assert ack.status.state == "rejected" and ack.status.reason.startswith("busy")
    assert link.send_goal(g, 1.0, 0).accepted  # a retry of the running goal: the same ack again
    assert link.wait_result(g.id, 10).status.state == "succeeded"
    late = Goal(f"late-{time.time_ns()}", 1.0, 0.0, 0.0, deadline_ns=time.time_ns() - int(1e9))
    ack = link.send_goal(late, 1.0, 0)
    assert ack.status.state == "rejected" and ack.status.reason.startswith("stale")
    assert len(standin.server.received) == 1  # neither the busy, the retried nor the stale goal reached Nav2


def _until(cond, timeout: float) -> bool:
    deadline = time.perf_counter() + timeout
    while not cond():
        if time.perf_counter() > deadline:
            return False
        time.sleep(0.02)
    return True


class _Lines(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


def test_malformed_replies_feedback_status_and_poses_are_logged_once_each_and_survived(rig):
    """34 malformed messages on 6 keys: no traceback, each logged once with its key, and the adapter goes on."""
    import zenoh

    link, standin, adapter, ss = rig
    ak = ActionKeys()
    handler = _Lines()
    logging.getLogger("vbm").addHandler(handler)
    good_fb = wire.encode_feedback(wire.new_uuid(), (0.0, 0.0, 0.0), "map", 1, 1.0, 1.0, 1.0)
    junk = [b"", b"x", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00" + b"\xff" * 64, b"\x01" * 70000, b'{"json": 1}']
    junk += [good_fb[: len(good_fb) // 2], b"\x00\x00\x00\x00" + b"\x00" * 3, b"\x00\x01\x00\x00" + b"\x10\x00\x00\x00"]
    u = wire.new_uuid()
    bad_numbers = [
        wire.encode_feedback(u, (float("nan"), 0.0, 0.0), "map", 1, 1.0, 1.0, 1.0),
        wire.encode_feedback(u, (0.0, 0.0, 0.0), "map", 1, -5.0, 1.0, 1.0),
        wire.encode_pose_cov((float("inf"), 0.0, 0.0), "map", 1),
        wire.encode_pose_cov((0.0, 0.0, 0.0), "odom", 1),  # another frame
    ]
    sent = 0
    try:
        block = zenoh.CongestionControl.BLOCK
        pubs = {
            k: ss.declare_publisher(k, encoding=zenoh.Encoding.APPLICATION_CDR, congestion_control=block)
            for k in (ak.feedback, ak.status, ak.amcl_pose)
        }
        time.sleep(0.5)
        for pub in pubs.values():
            for j in junk:
                pub.put(j)
                sent += 1
        for b in bad_numbers[:2]:
            pubs[ak.feedback].put(b)
            sent += 1
        for b in bad_numbers[2:]:
            pubs[ak.amcl_pose].put(b)
            sent += 1
        keys3 = (ak.feedback, ak.status, ak.amcl_pose)
        assert _until(lambda: sum(adapter.bad.by_key.get(k, 0) for k in keys3) >= sent, 5)
        # the action server's replies, garbled: get_result answers junk (the robot goes offline: nothing answers
        # properly), then send_goal does while get_result answers well again (online again; the goal is refused)
        standin.stop()
        garbled = ss.declare_queryable(ak.get_result, lambda q: q.reply(ak.get_result, b"\x00\x01\x00\x00\x07"))
        assert _until(lambda: link.board.alive is False, 5), "junk answers must not keep the robot online"
        garbled.undeclare()
        unknown = wire.encode_get_result_response(wire.Result(wire.STATUS_UNKNOWN))
        good = ss.declare_queryable(ak.get_result, lambda q: q.reply(ak.get_result, unknown))
        junk_goal = ss.declare_queryable(ak.send_goal, lambda q: q.reply(ak.send_goal, b"\x00\x01\x00\x00\x07"))
        assert _until(lambda: link.board.alive is True, 5)
        g = _goal(9, 0.5)
        ack = link.send_goal(g, 1.0, 0)
        assert ack.status is not None and ack.status.reason.startswith("nav2_bad_reply"), ack
        for q in (good, junk_goal):
            q.undeclare()
        for p in pubs.values():
            p.undeclare()
    finally:
        logging.getLogger("vbm").removeHandler(handler)
    by_key = adapter.bad.by_key
    assert sum(by_key.get(k, 0) for k in (ak.feedback, ak.status, ak.amcl_pose)) == sent >= 20
    assert by_key[ak.send_goal] == 1 and by_key[ak.get_result] >= 2
    assert adapter.bad.total >= 30
    bad_lines = [r for r in handler.records if "bad message on" in r.getMessage()]
    assert len(bad_lines) == adapter.bad.total  # each one logged, once
    assert all(any(k in r.getMessage() for k in by_key) for r in bad_lines)
    assert not any(r.exc_info for r in handler.records)  # no traceback
    assert all(t.is_alive() for t in adapter._threads)


def test_three_processes_and_a_server_killed_mid_goal(tmp_path):
    """The stand-in and vbm-nav2 as processes: goals succeed; the stand-in dying mid-goal takes the robot offline."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    zs = ZenohSettings(endpoint=ep)
    ps = open_session(zs, "planner")
    link = PlannerLink(ps, zs.keys, publish_ros_goal=False)
    bin_ = f"{sys.prefix}/bin"
    log_file = tmp_path / "goals.jsonl"
    standin = subprocess.Popen(
        [f"{bin_}/vbm-nav2-standin", "--endpoint", ep, "--mode", "die", "--speed", "2", "--log", str(log_file)]
    )
    adapter = subprocess.Popen([f"{bin_}/vbm-nav2", "--endpoint", ep], stderr=subprocess.PIPE, text=True)
    try:
        assert link.wait_robot(20)
        g = _goal(0, 1.5)
        assert link.send_goal(g, 1.0, 1).accepted
        res = link.wait_result(g.id, 10)
        assert res.status is None and res.reason.startswith("robot_offline"), res
        assert standin.wait(5) == 3
        assert adapter.poll() is None  # the adapter stays up, offline
        assert log_file.read_text().count('"frame_id": "map"') == 1
    finally:
        for p in (standin, adapter):
            if p.poll() is None:
                p.terminate()
        adapter.wait(10)
        link.close()
        ps.close()
    assert adapter.returncode == 0
    assert "Traceback" not in adapter.stderr.read()


def test_vbm_eval_nav2_runs_the_three_processes_on_a_saved_map(tmp_path):
    """``vbm-eval nav2 --robot standin --map file:...``: planner, vbm-nav2 and the stand-in as processes; every goal
    a valid NavigateToPose in frame map, statuses in order, the recording replays exactly."""
    import json

    from typer.testing import CliRunner

    from vbm.sim.studies.cli import app

    js = tmp_path / "nav2.json"
    args = ["nav2", "--robot", "standin", "--map", "file:tests/data/ortho_seed0.npz", "--rooms", "2"]
    args += ["--start=-1.7553,-0.6215,0.7809", "--out", str(tmp_path / "out"), "--json", str(js)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["base_goals_reached"] == 2 and d["nav2_goals_valid_in_map"] == d["nav2_goal_requests"] == 2, d
    assert d["goals_statuses_in_order"] == "2/2" and d["replay_check_exit"] == 0 and d["tracebacks_in_logs"] == 0
    bad = CliRunner().invoke(app, ["nav2", "--robot", "standin", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "give a saved map" in bad.output
