"""The simulated robot: goal validation with reasons, execution statuses, retries, and being killed mid-goal."""

import math
import os
import signal
import subprocess
import sys
import time

import pytest

from vbm.execution.messages import ACCEPTED, FAILED, GRASPING, NAVIGATING, REJECTED, SUCCEEDED, Goal
from vbm.execution.transport import PlannerLink
from vbm.execution.zconfig import loopback_settings, open_session
from vbm.sim.bench.loopback import session_pair, wait_until
from vbm.sim.robot.server import SimRobotServer, reset_sim_robot
from vbm.sim.world.baselines import nbs
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene

SEED = 3


@pytest.fixture(scope="module")
def live():
    """(scene, planner link, robot server, planner session) with the scene loaded into the robot."""
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        pl = PlannerLink(ps, s.keys)
        try:
            assert pl.wait_robot(5.0)
            scene = sample_scene(SceneConfig(), SEED)
            pose = reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=10.0)  # the queryable propagates
            assert pose == scene.robot
            yield scene, pl, robot, ps
        finally:
            pl.close()
            robot.stop()


def _states(pl, gid):
    return [st.state for st, _ in pl.board.history(gid)]


def test_valid_goal_runs_through_all_states(live):
    scene, pl, robot, _ = live
    choice = nbs(scene)
    ack = pl.send_goal(Goal("ok-1", *choice.pose), ack_timeout=2.0)
    assert ack.accepted
    res = pl.wait_result("ok-1", 10.0)
    assert res.status.state == SUCCEEDED, res.status
    assert _states(pl, "ok-1") == [ACCEPTED, NAVIGATING, GRASPING, SUCCEEDED]
    assert res.status.detail["path_length_m"] == pytest.approx(choice.path_length_m, abs=1e-9)
    assert robot.pose == choice.pose
    # a retry of the same id is answered from memory, not executed again
    assert pl.send_goal(Goal("ok-1", *choice.pose), ack_timeout=2.0).accepted
    time.sleep(0.3)  # the robot says the four statuses again: repeats, not new states
    assert _states(pl, "ok-1") == [ACCEPTED, NAVIGATING, GRASPING, SUCCEEDED]
    assert len(robot._seen["ok-1"]) == 4 and robot.pose == choice.pose


@pytest.mark.parametrize(
    "gid, pose, code",
    [
        ("nan", (float("nan"), 0.0, 0.0), "not_finite"),
        ("inf", (0.0, 0.0, float("inf")), "not_finite"),
        ("out", (2.3, 0.0, 0.0), "outside_workspace"),
        ("far", (50.0, -50.0, 0.0), "outside_workspace"),
        ("table", None, "in_collision"),
    ],
)
def test_bad_goals_are_rejected_with_a_reason(live, gid, pose, code):
    scene, pl, _, _ = live
    pose = pose or (scene.table.cx, scene.table.cy, 0.0)
    ack = pl.send_goal(Goal(gid, *pose), ack_timeout=2.0)
    assert ack.status.state == REJECTED and ack.status.reason_code == code, ack.status.reason


def test_malformed_goals_are_rejected(live):
    _, pl, _, _ = live
    pl.publish_raw_goal(b'{"type": "goal", "id": "bad-x", "x": "one", "y": 0, "yaw": 0}')
    got = pl.board.wait("bad-x", {REJECTED}, 2.0)
    assert got and got[0].reason_code == "malformed" and "'x'" in got[0].reason
    pl.publish_raw_goal(b"\x00\x01 not json")
    got = pl.board.wait(None, {REJECTED}, 2.0)
    assert got and got[0].reason.startswith("malformed: goal: not JSON")


def test_unreachable_grasp_fails_after_driving(live):
    scene, pl, _, _ = live
    # a free, reachable pose far from the cube: accepted, driven to, then the IK fails
    from vbm.common.workspace import DEFAULT_WORKSPACE as WS
    from vbm.sim.robot.server import check_on_scene
    from vbm.sim.world.navigation import cost_to_all

    dist = cost_to_all(scene)
    pose = next(
        (float(x), float(y), 0.0)
        for v in range(0, 160, 5)
        for u in range(0, 160, 5)
        for x, y in [WS.pix_to_world((v, u))]
        if math.isfinite(dist[v, u])
        and math.dist((x, y), scene.cube[:2]) > 2.0
        and check_on_scene((x, y, 0.0), scene, WS) is None
    )
    ack = pl.send_goal(Goal("far-ik", *pose), ack_timeout=2.0)
    assert ack.accepted, ack.status
    res = pl.wait_result("far-ik", 10.0)
    assert res.status.state == FAILED and res.status.reason_code == "ik_failed"
    assert 0 < res.status.detail["path_length_m"] < math.inf


def test_goal_before_any_scene_is_rejected():
    with session_pair() as (s, ps, rs):
        with SimRobotServer(rs, s.keys), PlannerLink(ps, s.keys) as pl:
            assert pl.wait_robot(5.0)
            ack = pl.send_goal(Goal("early", 0.0, 0.0, 0.0), ack_timeout=2.0)
            assert ack.status.state == REJECTED and ack.status.reason_code == "no_scene"


def test_robot_process_killed_mid_goal_planner_times_out():
    """vbm-robot --sim as a process, driving slowly; SIGKILL while it drives: the planner returns quickly."""
    s = loopback_settings()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open_session(s, "planner") as ps, PlannerLink(ps, s.keys) as pl:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "vbm.sim.robot.cli",
                "--sim",
                "--endpoint",
                s.endpoint,
                "--drive-speed",
                "0.05",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=env,
        )
        try:
            assert pl.wait_robot(30.0), "vbm-robot did not come online"
            scene = sample_scene(SceneConfig(), SEED)
            reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=20.0)
            ack = pl.send_goal(Goal("doomed", *nbs(scene).pose), ack_timeout=2.0)
            assert ack.accepted
            assert pl.board.wait("doomed", {NAVIGATING}, 5.0)
            os.kill(proc.pid, signal.SIGKILL)
            t0 = time.perf_counter()
            res = pl.wait_result("doomed", timeout=20.0)
            assert res.status is None and res.reason.startswith("robot_offline"), res.reason
            assert time.perf_counter() - t0 < 5.0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)
            proc.stderr.close()


def test_robot_cli_errors_are_one_line(tmp_path):
    from typer.testing import CliRunner

    from vbm.sim.robot.cli import app

    res = CliRunner().invoke(app, [])
    assert res.exit_code == 2 and "only --sim" in res.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("zenoh:\n  endpoint: nowhere\n")
    res = CliRunner().invoke(app, ["--sim", "--config", str(bad)])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output
    bad.write_text("run:\n  ack_timeout_s: -1\n")
    res = CliRunner().invoke(app, ["--sim", "--config", str(bad)])
    assert res.exit_code == 2 and "ack_timeout_s" in res.output


def test_a_goal_past_its_deadline_is_rejected_as_stale():
    """A goal the planner has given up on (its deadline passed, e.g. behind a flood) is not executed."""
    import time

    with session_pair() as (s, ps, rs):
        with SimRobotServer(rs, s.keys), PlannerLink(ps, s.keys) as pl:
            assert pl.wait_robot(5.0)
            old = Goal("late", 0.0, 0.0, 0.0, stamp_ns=0, deadline_ns=time.time_ns() - 1_000_000_000)
            ack = pl.send_goal(old, ack_timeout=2.0)
            assert ack.status.state == REJECTED and ack.status.reason_code == "stale", ack.status
            assert "deadline passed" in ack.status.reason


def test_robot_cli_serves_cameras_and_writes_their_truth_and_mocap_files(tmp_path):
    """vbm-robot --sim --cameras N --calib-out --mocap-out: both calib files, the mocap one perturbed."""
    import numpy as np
    from typer.testing import CliRunner

    from vbm.calib.calibfile import load_calib
    from vbm.execution.zconfig import free_port
    from vbm.sim.robot.cli import app

    truth, mocap = tmp_path / "truth.yaml", tmp_path / "mocap.yaml"
    args = ["--sim", "--cameras", "2", "--calib-out", str(truth), "--mocap-out", str(mocap), "--perturb", "0.05,3"]
    res = CliRunner().invoke(app, [*args, "--duration", "0.3", "--endpoint", f"tcp/127.0.0.1:{free_port()}"])
    assert res.exit_code == 0, res.output
    t, m = load_calib(truth), load_calib(mocap)
    assert sorted(t) == sorted(m) == ["cam0", "cam1"]
    d = [np.linalg.norm(t[c].T_world_camera[:3, 3] - m[c].T_world_camera[:3, 3]) for c in t]
    assert all(abs(x - 0.05) < 1e-6 for x in d), d  # 5 cm each, as asked
    bad = CliRunner().invoke(app, ["--sim", "--cameras", "1", "--mocap-out", str(mocap), "--perturb", "x"])
    assert bad.exit_code != 0 and "--perturb" in bad.output


def _status_listener(session, keys):
    """Every status on the robot's key, decoded, as a list that fills up (what any listener sees)."""
    from vbm.execution.messages import Status

    got = []
    sub = session.declare_subscriber(keys.status, lambda smp: got.append(Status.decode(smp.payload.to_bytes())))
    return got, sub


def test_forged_statuses_are_not_believed(live):
    """A third party puts statuses on the robot's key: for a goal the planner never sent, or out of order."""
    from vbm.execution.messages import Status

    scene, pl, _, ps = live
    forger = ps.declare_publisher(pl.keys.status)
    before = pl.board.ignored
    forger.put(Status("never-sent", ACCEPTED).encode())
    forger.put(Status("never-sent", SUCCEEDED).encode())
    pl.board.expect("mine")  # as send_goal does, before the goal is out
    forger.put(Status("mine", SUCCEEDED).encode())  # an end before any ack
    assert wait_until(lambda: pl.board.ignored == before + 3)
    assert pl.board.history("never-sent") == [] and pl.board.history("mine") == []
    assert pl.board.wait("never-sent", {SUCCEEDED}, 0.2) is None
    forger.undeclare()
    ack = pl.send_goal(Goal("after-forgery", *nbs(scene).pose), ack_timeout=2.0)  # the real robot still works
    assert ack.accepted and pl.wait_result("after-forgery", 10.0).status.state == SUCCEEDED


def test_a_reused_id_with_another_pose_is_a_conflict_and_yaw_is_normalised(live):
    scene, pl, robot, ps = live
    got, sub = _status_listener(ps, pl.keys)
    try:
        x, y, yaw = nbs(scene).pose
        ack = pl.send_goal(Goal("reuse", x, y, yaw + 6 * math.pi), ack_timeout=2.0)  # three turns more
        assert ack.accepted and pl.wait_result("reuse", 10.0).status.state == SUCCEEDED
        assert abs(math.remainder(robot.pose[2] - yaw, 2 * math.pi)) < 1e-9 and -math.pi < robot.pose[2] <= math.pi
        pl.publish_goal(Goal("reuse", x + 0.3, y, yaw))
        assert wait_until(lambda: any(st.reason_code == "conflict" for st in got if st.goal_id == "reuse"))
        assert robot.pose[:2] == (x, y)  # the new pose was not driven to
    finally:
        sub.undeclare()


def test_goals_that_crash_a_decoder_still_get_a_status(live):
    _, pl, _, _ = live
    pl.publish_raw_goal(b'{"type": "goal", "v": 1, "id": "huge", "x": 1' + b"0" * 400 + b', "y": 0, "yaw": 0}')
    got = pl.board.wait("huge", {REJECTED}, 2.0)
    assert got and got[0].reason_code == "malformed" and "too large" in got[0].reason


def test_a_busy_robot_answers_busy_and_a_flood_stays_bounded():
    """While a goal runs (driving at 0.5 m/s), another goal is answered ``busy`` at once; a flood of 300
    goals leaves at most ``max_waiting`` queued, and the running goal still ends."""
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys, drive_speed_m_s=0.5, max_waiting=4).start()
        try:
            with PlannerLink(ps, s.keys) as pl:
                assert pl.wait_robot(5.0)
                scene = sample_scene(SceneConfig(), SEED)
                reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=10.0)
                choice = nbs(scene)
                assert choice.path_length_m > 0.5
                assert pl.send_goal(Goal("long", *choice.pose), ack_timeout=2.0).accepted
                ack = pl.send_goal(Goal("second", *choice.pose), ack_timeout=2.0)
                assert ack.status.state == REJECTED and ack.status.reason_code == "busy", ack.status
                assert "long" in ack.status.reason
                t0 = time.perf_counter()
                for i in range(300):
                    pl.publish_goal(Goal(f"flood-{i}", *choice.pose))
                flood_s = time.perf_counter() - t0
                assert robot._q.qsize() <= 4
                assert wait_until(lambda: len(pl.board.history("flood-299")) == 1, timeout=5.0)
                assert all(pl.board.history(f"flood-{i}")[0][0].reason_code == "busy" for i in range(0, 300, 37))
                res = pl.wait_result("long", 30.0)
                assert res.status is not None and res.status.state == SUCCEEDED, (res.reason, flood_s)
        finally:
            robot.stop()


def test_cancel_and_preempt_end_the_running_goal():
    """A cancel request stops the driving robot (failed, cancelled) or drops a queued goal; a goal with
    preempt replaces the running one; the robot stays where it stopped."""
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys, drive_speed_m_s=0.5).start()
        try:
            with PlannerLink(ps, s.keys) as pl:
                assert pl.wait_robot(5.0)
                scene = sample_scene(SceneConfig(), SEED)
                start = reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=10.0)
                pose = nbs(scene).pose
                assert pl.send_goal(Goal("c-1", *pose), ack_timeout=2.0).accepted
                assert wait_until(lambda: NAVIGATING in _states(pl, "c-1"))
                pl.cancel("c-1")
                res = pl.wait_result("c-1", 5.0)
                assert res.status.state == FAILED and res.status.reason_code == "cancelled", res.status
                assert robot.pose == start and robot.running is None
                assert pl.send_goal(Goal("p-1", *pose), ack_timeout=2.0).accepted
                assert wait_until(lambda: NAVIGATING in _states(pl, "p-1"))
                ack = pl.send_goal(Goal("p-2", *pose, preempt=True), ack_timeout=2.0)
                assert ack.accepted, ack.status
                first = pl.wait_result("p-1", 5.0).status
                assert first.state == FAILED and "preempted by goal p-2" in first.reason
                assert pl.wait_result("p-2", 30.0).status.state == SUCCEEDED
        finally:
            robot.stop()


def _final(robot, gid):
    """The robot's own last status of goal ``gid`` (what it said on its status key), or None."""
    said = robot._seen.get(gid) or []
    return said[-1] if said and said[-1].is_final else None


@pytest.mark.parametrize("policy", ["stop", "finish"])
def test_a_robot_whose_planner_goes_away_stops_its_goal(policy):
    """The planner holds ``vbm/planner/alive``; when it goes (the link closed, as a process that ends does), a
    driving robot stops within 0.5 s and the goal fails ``planner_lost`` (``robot.on_planner_lost: stop``, the
    default), or drives on to its end (``finish``)."""
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys, drive_speed_m_s=0.3, on_planner_lost=policy).start()
        try:
            pl = PlannerLink(ps, s.keys)
            assert pl.wait_robot(5.0) and wait_until(lambda: robot.planner_alive is True, timeout=5.0)
            scene = sample_scene(SceneConfig(), SEED)
            reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=10.0)
            choice = nbs(scene)
            assert choice.path_length_m > 0.5  # over 1.5 s of driving
            assert pl.send_goal(Goal("g-1", *choice.pose), ack_timeout=2.0).accepted
            assert wait_until(lambda: NAVIGATING in _states(pl, "g-1"))
            t0 = time.perf_counter()
            pl.close()
            assert wait_until(lambda: _final(robot, "g-1") is not None, timeout=10.0)
            took, last = time.perf_counter() - t0, _final(robot, "g-1")
            assert robot.planner_alive is False
            if policy == "stop":
                assert last.state == FAILED and last.reason_code == "planner_lost", last
                assert took < 0.5, took
                assert robot.pose == scene.robot  # it stopped where it was
            else:
                assert last.state == SUCCEEDED and took > 0.5, (last, took)
        finally:
            robot.stop()


def test_goals_queued_before_the_planner_went_away_are_dropped():
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys)
        try:
            robot._on_planner(True)
            old = robot._generation
            robot._on_planner(False)
            robot._goal(Goal("queued", 0.0, 0.0, 0.0).encode(), old)
            last = _final(robot, "queued")
            assert last.state == REJECTED and last.reason_code == "planner_lost", last
            with pytest.raises(ValueError, match="on_planner_lost"):
                SimRobotServer(rs, s.keys, on_planner_lost="coast")
        finally:
            robot.stop()
