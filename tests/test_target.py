"""The target (issue 25, item 3): the object to grasp given to the planner (``--target``, the key
``<ns>/planner/target``) instead of the colour detector; ``no_target`` / ``unreachable``; goals carry it;
recordings keep it and replay exactly."""

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.common.keys import Keys
from vbm.execution.messages import Goal, MessageError
from vbm.execution.target import TargetBoard, decode_target, encode_target, parse_target
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.nbs_map import NbsMapPlanner, check_target
from vbm.policy.planner import NoTarget, PlanInputs, PlanningError, Target, Unreachable

DATA = Path(__file__).parent / "data"
CUBE0 = Target(-0.5407940649601354, -0.2659246229887545, 0.6375, 0.075)  # seed 0's cube (sample_scene), true
FLOOR = Target(1.8, 1.8, 0.6375)  # seed 0: bare floor there
HIGH = Target(CUBE0.x, CUBE0.y, 1.2)  # on the table, but no reach map (IRM) for a grasp at 1.2 m


@pytest.fixture(scope="module")
def seed0():
    m = np.load(DATA / "ortho_seed0.npz")
    return OrthoMap(m["rgb"], m["height"], m["known"]), tuple(float(v) for v in m["robot_pose"])


@pytest.fixture(scope="module")
def policy():
    from vbm.policy.plan import Policy

    return Policy(selector="hybrid")


def _big_table(om: OrthoMap) -> OrthoMap:
    """A 2.6 m square table (0.6 m) over the room's centre: nothing reaches its middle."""
    c = om.workspace.cell_centres()
    sq = (np.abs(c[..., 0] - 0.6) < 1.3) & (np.abs(c[..., 1] - 0.6) < 1.3)
    rgb, height = om.rgb.copy(), om.height.copy()
    rgb[sq], height[sq] = (150, 100, 60), 0.6
    return OrthoMap(rgb, height, om.known, om.workspace)


def test_target_type_is_strict_and_round_trips():
    t = Target(1, 2, 0.6)
    assert (t.x, t.y, t.z, t.size) == (1.0, 2.0, 0.6, 0.075) and t.top == pytest.approx(0.6375)
    assert Target.from_dict(json.loads(json.dumps(CUBE0.to_dict()))) == CUBE0  # exact through JSON
    for bad in (
        {"x": 1, "y": 2},
        {"x": 1, "y": 2, "z": 0.6, "size": 0.07, "yaw": 0},
        {"x": "1", "y": 2, "z": 0.6, "size": 0.07},
        {"x": True, "y": 2, "z": 0.6, "size": 0.07},
        {"x": float("nan"), "y": 2, "z": 0.6, "size": 0.07},
        {"x": 1, "y": 2, "z": 0.6, "size": 0.0},
        {"x": 10**400, "y": 2, "z": 0.6, "size": 0.07},
        [1, 2, 0.6],
    ):
        with pytest.raises(ValueError):
            Target.from_dict(bad)
    assert parse_target("-0.5, 0.25,0.64") == Target(-0.5, 0.25, 0.64)
    assert parse_target("1,2,0.6,0.05").size == 0.05
    for bad in ("1,2", "1,2,x", "1,2,3,4,5", "1,2,nan", "1,2,0.6,-1"):
        with pytest.raises(ValueError, match="--target"):
            parse_target(bad)


def test_a_given_target_at_the_cube_gives_the_colour_detectors_decision(seed0, policy):
    """On ``ortho_seed0.npz`` (the simulator's render of seed 0, no detail crop): the object the colour detector
    finds, given back as the target, gives exactly its decision (learned planner and nbs-map); the cube's true
    position (6 mm from the detected centroid) gives a decision as good: the same candidate count, the same
    yaw, the chosen pose within 2 cells (6.7 cm)."""
    om, robot = seed0
    colour = policy.plan(om, robot, rank=5)
    assert colour.target is not None and colour.extra["target_source"] == "colour"
    found = colour.target
    assert math.hypot(found.x - CUBE0.x, found.y - CUBE0.y) < 0.01 and abs(found.z - CUBE0.z) < 1e-6
    again = policy.plan(om, robot, rank=5, target=found)
    assert again.extra["target_source"] == "given" and again.decision() == colour.decision()
    true = policy.plan(om, robot, rank=5, target=CUBE0)
    assert true.target == CUBE0 and true.n_valid == colour.n_valid
    assert true.chosen_kvu[0] == colour.chosen_kvu[0]
    assert np.abs(np.subtract(true.chosen_kvu[1:], colour.chosen_kvu[1:])).max() <= 2
    nbs = NbsMapPlanner()
    c = nbs.plan(PlanInputs(om, robot), 5)
    assert nbs.plan(PlanInputs(om, robot, target=c.target), 5).decision() == c.decision()
    t = nbs.plan(PlanInputs(om, robot, target=CUBE0), 5)
    assert t.target == CUBE0 and abs(t.n_valid - c.n_valid) < 0.1 * c.n_valid
    assert np.abs(np.subtract(t.chosen_kvu, c.chosen_kvu)).max() <= 2


def test_a_target_on_the_floor_or_outside_is_no_target(seed0, policy):
    om, robot = seed0
    assert check_target(om, CUBE0) > 0.6  # the cube (and the table) under it
    for target, says in (
        (FLOOR, "off the table"),
        (Target(3.0, 0.0, 0.6375), "outside the workspace"),
        (Target(CUBE0.x, CUBE0.y, -0.1), "outside the workspace"),
    ):
        for plan in (
            lambda t: policy.plan(om, robot, target=t),
            lambda t: NbsMapPlanner().plan(PlanInputs(om, robot, target=t), 3),
        ):
            with pytest.raises(NoTarget, match=says) as err:
                plan(target)
            assert err.value.code == "no_target" and isinstance(err.value, PlanningError)
    unknown = OrthoMap(om.rgb, om.height, np.zeros_like(om.known), om.workspace)
    with pytest.raises(NoTarget, match="only unknown cells"):
        check_target(unknown, CUBE0)


def test_a_target_no_pose_reaches_is_unreachable(seed0, policy):
    om, robot = seed0
    big = _big_table(om)
    middle = Target(0.6, 0.6, 0.6375)
    for o, target in ((om, HIGH), (big, middle)):
        for plan in (
            lambda o, t: policy.plan(o, robot, target=t),
            lambda o, t: NbsMapPlanner().plan(PlanInputs(o, robot, target=t), 3),
        ):
            with pytest.raises(Unreachable) as err:
                plan(o, target)
            assert err.value.code == "unreachable", err.value
    # a given target that poses reach plans as usual
    assert NbsMapPlanner().plan(PlanInputs(om, robot, target=CUBE0), 3).chosen is not None


def test_goal_round_trip_with_a_target():
    g = Goal("g1", 1.0, -0.5, 0.25, episode=2, target=CUBE0)
    back = Goal.decode(g.encode())
    assert back == g and back.target == CUBE0
    plain = Goal("g2", 1.0, -0.5, 0.25)
    assert b"target" not in plain.encode() and Goal.decode(plain.encode()).target is None  # old goals
    obj = json.loads(g.encode())
    obj["target"] = None
    assert Goal.decode(json.dumps(obj)).target is None
    for bad in ([1, 2, 3], {"x": 1, "y": 2, "z": 0.6}, {**CUBE0.to_dict(), "size": -1}, {**CUBE0.to_dict(), "q": 1}):
        obj["target"] = bad
        with pytest.raises(MessageError, match="goal: field 'target'"):
            Goal.decode(json.dumps(obj))


def _pose_stamped(x, y, z, frame="map") -> bytes:
    from vbm.common.rosmsg import typestore

    ts = typestore()
    T = ts.types
    msg = T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id=frame),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )
    return bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))


MALFORMED = (
    b"",
    b"not json",
    b"[1, 2, 3]",
    b'{"type": "goal", "x": 1, "y": 2, "z": 0.6}',
    b'{"type": "target", "x": 1, "y": 2}',
    b'{"type": "target", "x": 1, "y": 2, "z": 0.6, "frame_id": "odom"}',
    b'{"type": "target", "x": NaN, "y": 2, "z": 0.6}',
    b'{"type": "target", "x": 1, "y": 2, "z": 0.6, "size": 0}',
    b'{"type": "target", "x": 1, "y": 2, "z": 0.6, "colour": "red"}',
    b'{"type": "target", "v": 2, "x": 1, "y": 2, "z": 0.6}',
    b"\x00\x01\x00\x00garbage",
    b"{" * 100_000,
)


def test_target_payloads_json_cdr_and_malformed(caplog):
    key = Keys().target
    assert key == "vbm/planner/target" and Keys(namespace="lab").target == "lab/planner/target"
    wire = b'{"type":"target","x":-0.54,"y":-0.27,"z":0.6375,"size":0.05,"frame_id":"map"}'
    assert decode_target(wire) == Target(-0.54, -0.27, 0.6375, 0.05)
    assert decode_target(encode_target(CUBE0)) == CUBE0
    assert decode_target(_pose_stamped(0.1, 0.2, 0.65)) == Target(0.1, 0.2, 0.65)  # the default size
    with pytest.raises(MessageError, match="frame_id"):
        decode_target(_pose_stamped(0.1, 0.2, 0.65, "odom"))
    board = TargetBoard()
    assert board.latest() is None  # the colour detector
    assert board.take(key, wire) and board.latest().size == 0.05
    with caplog.at_level(logging.WARNING, logger="vbm.execution.target"):
        for payload in (*MALFORMED, _pose_stamped(0.1, 0.2, 0.65, "odom")):
            assert board.take(key, payload) is False  # never raises
    assert board.bad_messages == len(MALFORMED) + 1 and board.bad_by_key[key] == board.bad_messages
    assert board.latest().size == 0.05  # the last good one stays
    assert sum("bad message on vbm/planner/target" in r.message for r in caplog.records) == 1  # once a second
    assert board.take(key, _pose_stamped(0.1, 0.2, 0.65)) and board.latest() == Target(0.1, 0.2, 0.65)


def test_the_loop_takes_the_target_from_the_key_and_goes_on_after_no_target_and_unreachable(tmp_path):
    """Over zenoh: decisions on seed 0's room with nbs-map; the latest target on ``<ns>/planner/target`` is the
    next decision's (JSON or CDR); a floor target is ``no_target``, one at 1.2 m ``unreachable``, the loop goes
    on; malformed payloads are counted; the goal carries the target; the recording replays exactly."""
    from vbm.execution.loop import LiveLoop
    from vbm.execution.transport import PlannerLink
    from vbm.logs.recorder import McapRecorder
    from vbm.logs.replay import read_recording, replay
    from vbm.sim.bench.loopback import session_pair, wait_until
    from vbm.sim.rig.sources import SimOrthoSource
    from vbm.sim.robot.server import SimRobotServer
    from vbm.sim.world.episodes import SimEpisodes

    path = tmp_path / "t.mcap"
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        src = SimOrthoSource()
        rec = McapRecorder(path, config={})
        try:
            with PlannerLink(ps, s.keys) as pl:
                loop = LiveLoop(pl, src, NbsMapPlanner(), recorder=rec)
                loop.wait_robot()
                world = SimEpisodes()
                records = [world.episode(loop, 0, 0)]  # no target yet: the colour detector
                sent = 0
                for i, payload in enumerate(
                    (encode_target(FLOOR), _pose_stamped(HIGH.x, HIGH.y, HIGH.z), encode_target(CUBE0)), start=1
                ):
                    for bad in MALFORMED[:6]:
                        rs.put(s.keys.target, bad)
                    rs.put(s.keys.target, payload)
                    sent += 1
                    assert wait_until(lambda n=sent: loop.targets.received >= n, 5.0)
                    records.append(world.episode(loop, i, 0))
                assert wait_until(lambda: loop.targets.bad_messages >= 18, 5.0)
                assert loop.targets.bad_messages == 18
                last_plan = loop.last_plan
        finally:
            loop.close()
            rec.close()
            robot.stop()
            src.close()
    out = [r.to_dict() for r in records]
    assert [r["outcome"] for r in out] == ["succeeded", "no_target", "unreachable", "succeeded"], out
    assert out[0]["target"]["source"] == "colour" and out[3]["target"] == {**CUBE0.to_dict(), "source": "given"}
    assert out[1]["target"]["x"] == FLOOR.x and out[2]["target"]["z"] == HIGH.z
    assert last_plan.target == CUBE0
    r = read_recording(path)
    goals = _goals(path)  # the goals sent: each names the object to grasp (the detected one, then the given)
    assert goals[-1]["target"] == CUBE0.to_dict() and goals[0]["target"]["z"] == pytest.approx(0.6375, abs=1e-6)
    assert r.inputs[0]["target"] is None and r.inputs[3]["target"] == CUBE0.to_dict()
    assert r.decisions[1]["error"] == "no_target" and r.decisions[2]["error"] == "unreachable"
    rep = replay(path)
    assert rep["decisions"] == 4 and rep["matched"] == 4, rep["results"]
    assert rep["episodes_without_decision"] == []


def _goals(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/vbm/goal"])]


def test_vbm_run_with_target_end_to_end_and_replay(tmp_path):
    """``vbm-run --target x,y,z --episodes 1`` (the embedded robot, the default planner): the decision and the
    goal name the target; ``vbm-replay --check`` reproduces it; a bad --target is a one-line error."""
    from vbm.execution.run_cli import app
    from vbm.logs.replay_cli import app as replay_app

    out, path = tmp_path / "r.json", tmp_path / "r.mcap"
    spec = f"{CUBE0.x!r},{CUBE0.y!r},{CUBE0.z!r}"
    res = CliRunner().invoke(app, ["--target", spec, "--episodes", "1", "--json", str(out), "--record", str(path)])
    assert res.exit_code == 0, res.output
    assert "target: " in res.output
    ep = json.loads(out.read_text())["episodes"][0]
    assert ep["outcome"] == "succeeded" and ep["target"] == {**CUBE0.to_dict(), "source": "given"}
    assert _goals(path)[0]["target"] == CUBE0.to_dict()
    rep = CliRunner().invoke(replay_app, [str(path), "--check"])
    assert rep.exit_code == 0 and "1/1 decisions reproduced" in rep.output, rep.output
    bad = CliRunner().invoke(app, ["--target", "1,2", "--episodes", "1", "--json", str(tmp_path / "b.json")])
    assert bad.exit_code == 2 and "--target must be x,y,z" in bad.output and "Traceback" not in bad.output


def test_an_old_recording_without_targets_still_replays():
    from vbm.logs.replay_cli import app as replay_app

    res = CliRunner().invoke(replay_app, [str(DATA / "demo_3f4c638.mcap"), "--check"])
    assert res.exit_code == 0 and "5/5 decisions reproduced" in res.output, res.output
