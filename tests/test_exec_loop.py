"""The live loop: planner ranking, vbm-run end to end, faults (robot dies mid-goal, no robot), plan queryable."""

import json
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.common import registry
from vbm.common.config import RunSettings
from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.execution.loop import LiveLoop, LoopError
from vbm.execution.transport import PlannerLink, request_plan
from vbm.execution.zconfig import loopback_settings, open_session
from vbm.logs.recorder import McapRecorder
from vbm.logs.replay import read_recording
from vbm.mapping.source import MapSource
from vbm.policy.planner import PlanInputs, Planner
from vbm.sim.bench.loopback import session_pair, wait_until
from vbm.sim.rig.sources import SimOrthoSource
from vbm.sim.robot.server import SimRobotServer
from vbm.sim.world.baselines import nbs
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.episodes import SimEpisodes
from vbm.sim.world.ortho import render_ortho
from vbm.sim.world.planners import NbsTruthPlanner
from vbm.sim.world.scene import sample_scene


def _said(robot: SimRobotServer, state: str) -> bool:
    """Has the simulated robot published a status of this state (for any goal)?"""
    return any(st.state == state for sts in list(robot._seen.values()) for st in sts)


def test_planner_ranking_starts_with_the_nbs_baseline(world):
    planner = registry.make("planner", "nbs", WS)
    assert isinstance(planner, Planner) and planner.label == "nbs (true state)"
    for seed in range(4):
        sc = sample_scene(SceneConfig(), seed)
        world.load(sc)
        plan = planner.plan(PlanInputs(render_ortho(world), sc.robot, sc), 10)
        ref = nbs(sc)
        assert tuple(plan.kvu[0]) == ref.kvu and plan.chosen == ref.pose
        assert plan.scores[0] == pytest.approx(ref.path_length_m, abs=1e-9)
        assert (np.diff(plan.scores) >= -1e-9).all() and len(plan.poses) == 10
        again = planner.plan(PlanInputs(render_ortho(world), sc.robot, sc), 10)
        assert again.decision() == plan.decision()  # deterministic
    with pytest.raises(ValueError, match="not available"):
        registry.make("planner", "nope", WS)


def test_vbm_run_end_to_end(tmp_path):
    from vbm.execution.run_cli import app

    out = tmp_path / "r.json"
    args = ["--episodes", "2", "--seed", "0", "--record", str(tmp_path / "r.mcap"), "--json", str(out)]
    res = CliRunner().invoke(app, [*args, "--plot", str(tmp_path / "r.png")])
    assert res.exit_code == 0, res.output
    # the default planner is the better visual one on Table I: stage 1 + the stage-2 GNN
    assert "planner: vbm-net (stage 1 equivariant Transporter + stage 2 GNN)" in res.output
    assert "episode   1 seed    1" in res.output
    data = json.loads(out.read_text())
    assert {"episodes", "success_rate", "latency_s", "goals_acked", "planner", "map_source"} <= set(data)
    assert len(data["episodes"]) == 2 and data["success_rate"] == 1.0 and data["goals_acked"] == 2
    for stage in ("map", "plan", "e2e", "ack", "execute"):
        assert data["latency_s"][stage]["n"] == 2
    assert (tmp_path / "r.png").stat().st_size > 20_000
    rec = read_recording(tmp_path / "r.mcap")
    assert rec.complete and sorted(rec.decisions) == [0, 1]
    _score_live(tmp_path, out)


def _score_live(tmp_path, run):
    """``vbm-eval live``: the run's first goals scored against each room's truth, as Table I scores them."""
    from vbm.sim.studies.cli import app as eval_app

    score = tmp_path / "s.json"
    res = CliRunner().invoke(eval_app, ["live", str(run), "--json", str(score), "--quiet"])
    assert res.exit_code == 0, res.output
    s = json.loads(score.read_text())
    assert s["episodes"] == 2 and [r["seed"] for r in s["per_episode"]] == [0, 1]
    assert s["grasp_rate"] == 1.0 and 0 <= s["success_rate"] <= s["first_goal_valid_rate"] <= 1
    for r in s["per_episode"]:
        assert r["cost_m"] >= r["nbs_cost_m"] - 0.05 or not r["valid"], r  # NBS is the cheapest valid pose
    assert "success (as Table I)" in res.output
    assert s["tight_episodes"] == sum(r["success_margin_mm"] < 3.0 for r in s["per_episode"])
    assert "tight rooms (" in res.output
    # a first goal moved out of the room is invalid and no success
    data = json.loads(run.read_text())
    data["episodes"][0]["attempts"][0]["pose"] = [9.0, 9.0, 0.0]
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps(data))
    res = CliRunner().invoke(eval_app, ["live", str(moved), "--json", str(score), "--quiet"])
    assert res.exit_code == 0, res.output
    row = json.loads(score.read_text())["per_episode"][0]
    assert row["valid"] is False and row["optimal"] is False and row["cost_m"] == float("inf"), row
    # bad input: one line, exit 2
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "empty.json").write_text("{}")
    for f, says in (("bad.json", "is not a JSON file"), ("empty.json", "has no episodes"), ("none.json", "no run")):
        res = CliRunner().invoke(eval_app, ["live", str(tmp_path / f), "--quiet"])
        assert res.exit_code == 2 and says in res.output, res.output


def test_vbm_run_config_errors_are_one_line(tmp_path):
    from vbm.execution.run_cli import app

    bad = tmp_path / "c.yaml"
    bad.write_text("run:\n  planner: magic\n")
    res = CliRunner().invoke(app, ["--config", str(bad), "--episodes", "1"])
    assert res.exit_code == 2 and "planner 'magic' is not available" in res.output
    bad.write_text("scene:\n  table_height: 9\n")
    res = CliRunner().invoke(app, ["--config", str(bad)])
    assert res.exit_code == 2 and "table_height" in res.output
    for opt, path in (("--record", "/proc/x/y.mcap"), ("--json", str(tmp_path)), ("--plot", "/proc/p.png")):
        res = CliRunner().invoke(app, ["--episodes", "1", opt, path])  # refused before any work, one line
        assert res.exit_code == 2 and f"{opt} " in res.output and "Traceback" not in res.output, res.output


def test_no_robot_online_is_a_clear_error():
    s = loopback_settings()
    with open_session(s, "planner") as ps, PlannerLink(ps, s.keys) as pl:
        src = SimOrthoSource()
        try:
            loop = LiveLoop(pl, src, NbsTruthPlanner(), RunSettings(robot_timeout_s=0.3), serve_plans=False)
            t0 = time.perf_counter()
            with pytest.raises(LoopError, match="no robot online"):
                loop.wait_robot()
            assert time.perf_counter() - t0 < 2.0
        finally:
            src.close()


def test_robot_dies_mid_goal_episode_ends_and_recording_stays_readable(tmp_path):
    path = tmp_path / "crash.mcap"
    run = RunSettings(result_timeout_s=20.0)
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys, drive_speed_m_s=0.02).start()  # drives slowly: time to die
        src = SimOrthoSource()
        assert isinstance(src, MapSource)
        rec = McapRecorder(path, {"test": True})
        try:
            with PlannerLink(ps, s.keys) as pl:
                loop = LiveLoop(pl, src, NbsTruthPlanner(), run, recorder=rec)
                loop.wait_robot()

                def crash_while_driving():  # not on a timer: under load the goal may not be out yet
                    if wait_until(lambda: _said(robot, "navigating"), 30.0, period=0.001):
                        robot.crash()

                threading.Thread(target=crash_while_driving, daemon=True).start()
                t0 = time.perf_counter()
                r = SimEpisodes().episode(loop, 0, 1)
                assert time.perf_counter() - t0 < 8.0
                assert not r.success and r.outcome == "robot_offline", r
                assert r.attempts[0].ack == "accepted"
        finally:
            robot.stop()
            src.close()
        # the recorder was never closed (as after a crash of the planner): the file still reads
        got = read_recording(path)
        assert not got.complete and "footer" in got.stopped
        assert got.outcomes[0]["outcome"] == "robot_offline" and 0 in got.decisions
        rec.close()


def test_plan_queryable_answers_with_the_loop_plan():
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        src = SimOrthoSource()
        try:
            with PlannerLink(ps, s.keys) as pl:
                loop = LiveLoop(pl, src, NbsTruthPlanner())
                loop.wait_robot()
                r = SimEpisodes().episode(loop, 0, 2)
                assert r.success
                reply = None
                for _ in range(40):
                    try:
                        reply = request_plan(rs, s.keys, {"n": 3}, timeout=1.0)
                        break
                    except TimeoutError:
                        time.sleep(0.05)
                assert reply["method"] == "nbs (true state)"
                assert tuple(reply["pose"]) == loop.last_plan.chosen and len(reply["candidates"]) == 3
                with pytest.raises(RuntimeError, match="robot_pose: not_finite"):
                    request_plan(rs, s.keys, {"robot_pose": [float("nan"), 0, 0]}, timeout=2.0)
                with pytest.raises(RuntimeError, match="robot_pose: outside_workspace"):
                    request_plan(rs, s.keys, {"robot_pose": [9.0, 0, 0]}, timeout=2.0)
                with pytest.raises(RuntimeError, match="robot_pose: malformed"):
                    request_plan(rs, s.keys, {"robot_pose": [1, 2]}, timeout=2.0)
                table = sample_scene(SceneConfig(), 2).table  # the robot asked to stand in the table
                with pytest.raises(RuntimeError, match="robot_pose: in_collision"):
                    request_plan(rs, s.keys, {"robot_pose": [table.cx, table.cy, 0.0]}, timeout=2.0)
                for bad in (-1, 10**9, "3", True):
                    with pytest.raises(RuntimeError, match="n must be an integer in 1..1000"):
                        request_plan(rs, s.keys, {"n": bad}, timeout=2.0)
        finally:
            robot.stop()
            src.close()


def test_vbm_run_keeps_its_results_when_the_external_robot_goes_away(tmp_path):
    """An external robot that dies after its first success: vbm-run stops, still writes JSON, exits 1."""
    from vbm.execution.run_cli import app

    s = loopback_settings()
    rs = open_session(s, "robot")  # connects (with retries) once vbm-run listens
    robot = SimRobotServer(rs, s.keys).start()
    done = threading.Event()

    def kill_after_first_success():  # after it said "succeeded", not merely handled a goal
        if wait_until(lambda: _said(robot, "succeeded"), 30.0, period=0.001):
            time.sleep(0.3)  # the planner receives that status before the robot vanishes
            robot.crash()
        done.set()

    threading.Thread(target=kill_after_first_success, daemon=True).start()
    try:
        out, cfg = tmp_path / "r.json", tmp_path / "wait.yaml"
        cfg.write_text("run:\n  robot_wait_s: 1.0\n")  # the robot does not come back: 1 s, not the default 30 s
        args = ["--robot", "external", "--world", "sim", "--endpoint", s.endpoint, "--episodes", "20"]
        args += ["--json", str(out), "--config", str(cfg)]
        res = CliRunner().invoke(app, [*args, "--record", str(tmp_path / "r.mcap")])
        assert res.exit_code == 1, res.output
        assert "stopped after" in res.output and "Traceback" not in res.output
        data = json.loads(out.read_text())
        assert data["episodes"][0]["success"] and data["stopped"].startswith("stopped after")
        assert read_recording(tmp_path / "r.mcap").complete
    finally:
        done.wait(35)
        robot.stop()
        rs.close()


class KeyLayoutRobot:
    """A robot that only speaks the key layout (pose, goal, status, liveliness; no sim/reset queryable): it
    publishes its pose, accepts every goal, 'drives' there and reports success."""

    def __init__(self, settings, start):
        from vbm.execution.transport import RobotLink

        self.session = open_session(settings, "robot")
        self.goals = []
        self.pose = start
        self.link = RobotLink(self.session, settings.keys, on_goal=self._goal)
        self._lock = threading.Lock()  # one pose publisher at a time: the latest pose is the one published last
        self._stop = threading.Event()
        threading.Thread(target=self._publish, daemon=True).start()

    def _goal(self, payload: bytes) -> None:
        from vbm.execution.messages import ACCEPTED, SUCCEEDED, Goal, RobotPose, Status

        g = Goal.decode(payload)
        self.goals.append(g)
        self.link.publish_status(Status(g.id, ACCEPTED))
        with self._lock:
            self.pose = g.pose
            self.link.publish_pose(RobotPose(*g.pose))
        self.link.publish_status(Status(g.id, SUCCEEDED, detail={"path_length_m": 1.0}))

    def _publish(self) -> None:
        from vbm.execution.messages import RobotPose

        while not self._stop.wait(0.05):
            with self._lock:
                self.link.publish_pose(RobotPose(*self.pose))

    def close(self) -> None:
        self._stop.set()
        self.link.close()
        self.session.close()


@pytest.fixture
def static_map(world):
    """A registered map source ``static`` that is not the simulator's: one fixed ortho map (seed 3)."""
    from vbm.mapping.source import MapFrame

    sc = sample_scene(SceneConfig(), 3)
    world.load(sc)
    om = render_ortho(world)

    class StaticMap:  # e.g. a map made elsewhere
        name, label = "static", "static map"

        def __init__(self, ws, config=None):
            pass

        def capture(self):
            return MapFrame(om, {"map": 0.0}, self.label)

        def close(self):
            pass

    registry.register("map_source", "static", StaticMap)
    yield sc
    registry.unregister("map_source", "static")


def test_vbm_run_against_a_robot_that_is_not_the_simulator(tmp_path, static_map):
    """Each decision reads the pose key, plans on the map, sends a goal; no world, no sim/reset."""
    from vbm.execution.run_cli import app

    s = loopback_settings()
    robot = KeyLayoutRobot(s, static_map.robot)
    try:
        out = tmp_path / "r.json"
        args = ["--robot", "external", "--endpoint", s.endpoint, "--map", "static", "--planner", "nbs-map"]
        res = CliRunner().invoke(app, [*args, "--episodes", "2", "--json", str(out)])
        assert res.exit_code == 0, res.output
        assert "world: none" in res.output
        data = json.loads(out.read_text())
        assert data["success_rate"] == 1.0 and len(robot.goals) == 2
        assert data["episodes"][0]["start"] == list(static_map.robot)  # the pose came from the pose key
        assert data["episodes"][1]["start"] == list(robot.goals[0].pose)  # ... and follows the robot
        assert data["episodes"][0]["seed"] is None
    finally:
        robot.close()


def test_vbm_run_decides_on_trigger(tmp_path, static_map):
    """--trigger: no goal before a message on <ns>/planner/trigger, then one decision per message."""
    from vbm.execution.run_cli import app

    s = loopback_settings()
    robot = KeyLayoutRobot(s, static_map.robot)
    out = tmp_path / "r.json"
    args = ["--robot", "external", "--endpoint", s.endpoint, "--map", "static", "--planner", "nbs-map"]
    result = {}
    th = threading.Thread(
        target=lambda: result.update(
            res=CliRunner().invoke(app, [*args, "--trigger", "--episodes", "2", "--json", str(out)])
        )
    )
    th.start()
    try:
        assert wait_until(lambda: robot.session.info.peers_zid(), 10.0)
        time.sleep(1.0)
        assert robot.goals == []  # nothing asked for yet
        for n in (1, 2):
            robot.session.put(s.keys.trigger, b"{}")
            assert wait_until(lambda n=n: len(robot.goals) >= n, 20.0), f"no goal after trigger {n}"
        th.join(30)
        assert result["res"].exit_code == 0, result["res"].output
        assert json.loads(out.read_text())["success_rate"] == 1.0 and len(robot.goals) == 2
    finally:
        th.join(30)
        robot.close()


def test_a_bad_reset_reply_is_a_reset_failed_decision_and_the_loop_goes_on(tmp_path):
    """A robot whose reset queryable answers with an error, or without a pose: every decision is
    ``reset_failed`` with the reason, no traceback, exit 0 and the summary written; with no robot at all the
    run ends with a one-line error and still writes its summary."""
    from vbm.execution.messages import dumps
    from vbm.sim.studies.faults import vbm_run_process

    s = loopback_settings()
    out = tmp_path / "run.json"
    rs = open_session(s, "robot")
    replies = iter(["error", "nopose", "badpose"] * 2)

    def reset(query):
        kind = next(replies)
        if kind == "error":
            query.reply_err(dumps({"error": "no such scene"}))
        else:
            query.reply(s.keys.sim_reset, dumps({"ok": True} if kind == "nopose" else {"ok": True, "pose": [1, "x"]}))
        query.drop()

    token = rs.liveliness().declare_token(s.keys.alive)
    queryable = rs.declare_queryable(s.keys.sim_reset, reset)
    try:
        proc = vbm_run_process(
            s.endpoint, tmp_path / "vbm-run.log", "--episodes", "3", "--seed", "1", "--json", str(out)
        )
        code = proc.wait(120)
    finally:
        queryable.undeclare()
        token.undeclare()
        rs.close()
    text = (tmp_path / "vbm-run.log").read_text()
    assert code == 0 and "Traceback" not in text, text
    d = json.loads(out.read_text())
    assert [r["outcome"] for r in d["episodes"]] == ["reset_failed"] * 3, d["episodes"]
    assert "replied with an error" in d["episodes"][0]["reason"] and "pose" in d["episodes"][1]["reason"]
    proc = vbm_run_process(loopback_settings().endpoint, tmp_path / "run2.log", "--episodes", "1", "--json", str(out))
    assert proc.wait(60) == 2
    d = json.loads(out.read_text())
    assert "no robot online" in d["error"] and d["n_episodes"] == 0
