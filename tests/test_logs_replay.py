"""MCAP recording (foxglove schemas, chunked + compressed) and vbm-replay (exact, robust to torn files)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.logs.replay import ReplayError, read_recording, replay
from vbm.logs.replay_cli import app as replay_app


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A small recording made by vbm-run (3 episodes)."""
    from vbm.execution.run_cli import app

    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    res = CliRunner().invoke(app, ["--episodes", "3", "--seed", "5", "--record", str(path), "--quiet"])
    assert res.exit_code == 0, res.output
    return path


def test_replay_reproduces_every_decision(recording, tmp_path):
    rep = replay(recording)
    assert rep["complete"] and rep["stopped"] is None
    assert rep["decisions"] == 3 and rep["matched"] == 3 and rep["reproduction_rate"] == 1.0
    res = CliRunner().invoke(replay_app, [str(recording), "--check", "--json", str(tmp_path / "rep.json")])
    assert res.exit_code == 0, res.output
    assert "3/3 decisions reproduced (100.0 %)" in res.output
    assert json.loads((tmp_path / "rep.json").read_text())["matched"] == 3


def test_recording_uses_foxglove_schemas_and_compressed_chunks(recording):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {summary.schemas[c.schema_id].name for c in summary.channels.values() if c.schema_id}
        assert {
            "foxglove.RawImage",
            "foxglove.PoseInFrame",
            "foxglove.PosesInFrame",
            "foxglove.FrameTransform",
        } <= schemas
        assert {"foxglove.Grid", "foxglove.Log"} <= schemas
        assert summary.chunk_indexes and all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        names = {m.name for m in reader.iter_metadata()}
        assert {"config", "versions"} <= names
        n = 0
        for _, channel, _, msg in reader.iter_decoded_messages(topics=["/ortho/height", "/robot/pose"]):
            n += 1
            if channel.topic == "/ortho/height":
                assert msg.encoding == "32FC1" and msg.width == 160 and msg.step == 640
            else:
                assert msg.frame_id == "map"  # the one world frame name (Nav2's)
        assert n >= 6


def test_truncated_and_corrupt_files_replay_what_is_readable(recording, tmp_path):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    rep = replay(cut)
    assert rep["stopped"] and not rep["complete"]
    assert 1 <= rep["decisions"] <= 3 and rep["matched"] == rep["decisions"]
    res = CliRunner().invoke(replay_app, [str(cut), "--check"])
    assert res.exit_code == 1 and "warning:" in res.output and "Traceback" not in res.output

    bad = bytearray(data)
    mid = len(bad) // 2
    bad[mid : mid + 64] = bytes(64)
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    res = CliRunner().invoke(replay_app, [str(tmp_path / "bad.mcap"), "--check"])
    assert res.exit_code == 1 and "Traceback" not in res.output and "skipped" in res.output
    assert replay(tmp_path / "bad.mcap")["decisions"] >= 1  # the damaged chunk is skipped, the rest replayed

    head = tmp_path / "head.mcap"
    head.write_bytes(data[:20])
    with pytest.raises(ReplayError, match="nothing readable"):
        replay(head)
    for name, content in (("empty.mcap", b""), ("text.mcap", b"not an mcap file at all")):
        (tmp_path / name).write_bytes(content)
        res = CliRunner().invoke(replay_app, [str(tmp_path / name)])
        assert res.exit_code == 2 and "not an MCAP file" in res.output
    res = CliRunner().invoke(replay_app, [str(tmp_path / "missing.mcap")])
    assert res.exit_code == 2 and "no such file" in res.output


def test_a_different_decision_is_caught(tmp_path, world):
    """Record a plan that the planner would not make: replay must report it and --check must fail."""
    from vbm.logs.recorder import McapRecorder
    from vbm.policy.planner import PlanInputs
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.planners import NbsTruthPlanner
    from vbm.sim.world.scene import sample_scene

    sc = sample_scene(SceneConfig(), 7)
    world.load(sc)
    planner = NbsTruthPlanner()
    inputs = PlanInputs(render_ortho(world), sc.robot, sc)
    plan = planner.plan(inputs, 5)
    plan.poses = plan.poses.copy()
    plan.poses[2, 0] += 1e-12  # the smallest of changes
    path = tmp_path / "tampered.mcap"
    with McapRecorder(path, {"test": True}) as rec:
        rec.episode_start(0, 7, sc)
        from vbm.mapping.source import MapFrame

        rec.map_frame(0, MapFrame(inputs.ortho, {}, "sim-ortho"), 123)
        rec.plan(0, inputs, plan, planner, 5, 123, "sim-ortho")
    rep = replay(path)
    assert rep["decisions"] == 1 and rep["matched"] == 0
    assert "poses[2]" in rep["results"][0]["diffs"][0]
    res = CliRunner().invoke(replay_app, [str(path), "--check"])
    assert res.exit_code == 1 and "DIFFERENT" in res.output


def test_camera_frames_are_recorded_with_calibration_and_transform(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from vbm.logs.recorder import McapRecorder

    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 2.5)
    frame = {
        "camera": "c0",
        "rgb": np.full((48, 64, 3), 7, np.uint8),
        "depth": np.linspace(0.5, 3.0, 48 * 64, dtype=np.float32).reshape(48, 64),
        "K": [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]],
        "T_world_camera": T,
        "stamp_ns": 99,
    }
    with McapRecorder(tmp_path / "cam.mcap", {}) as rec:
        rec.camera_frame(frame, 99)
    with open(tmp_path / "cam.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = ["/cams/c0/color", "/cams/c0/depth", "/cams/c0/calibration", "/tf_static"]
        got = {ch.topic: m for _, ch, _, m in reader.iter_decoded_messages(topics=topics)}
    depth = np.frombuffer(got["/cams/c0/depth"].data, "<f4").reshape(48, 64)
    assert np.array_equal(depth, frame["depth"]) and got["/cams/c0/color"].encoding == "rgb8"
    assert list(got["/cams/c0/calibration"].K) == [50.0, 0, 32, 0, 50.0, 24, 0, 0, 1]
    static = got["/tf_static"]  # the fixed camera, under the drivers' frame name
    assert static.child_frame_id == "c0_color_optical_frame" and static.translation.z == 2.5
    assert read_recording(tmp_path / "cam.mcap").complete


def test_replay_remakes_the_map_from_recorded_camera_frames(tmp_path, monkeypatch):
    """A map source that records its camera frames gets its mapping re-run by vbm-replay."""
    import time

    from scipy.spatial.transform import Rotation

    from vbm.common import registry
    from vbm.execution.loop import LiveLoop
    from vbm.execution.transport import PlannerLink
    from vbm.logs.recorder import McapRecorder
    from vbm.mapping.orthomap import OrthoMap
    from vbm.mapping.source import MapFrame
    from vbm.policy.nbs_map import NbsMapPlanner
    from vbm.sim.bench.loopback import session_pair
    from vbm.sim.rig.sources import SimOrthoSource
    from vbm.sim.robot.server import SimRobotServer
    from vbm.sim.world.episodes import SimEpisodes

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [2.1, 0.3, -0.7]).as_matrix()
    T[:3, 3] = (0.1, -0.2, 2.6)

    class ToyRig:
        """'Camera' frames that are the ortho map itself (rgb, depth = height)."""

        name, label = "toy-rig", "toy rig (test)"

        def __init__(self):
            self.inner = SimOrthoSource()

        def load(self, scene):
            self.inner.load(scene)

        def capture(self):
            om = self.inner.capture().ortho
            om.detail = om.fine = None  # the toy camera is the coarse map: no detail crop, no fine layer
            frames = [{"camera": "top", "rgb": om.rgb, "depth": om.height, "K": np.eye(3), "T_world_camera": T}]
            return MapFrame(om, {"capture": 0.0}, self.label, frames, t_last_input=time.perf_counter())

        def close(self):
            self.inner.close()

    def remake(frames, ws, config=None):
        (f,) = frames
        assert np.array_equal(f["T_world_camera"], T)  # the camera pose comes back bit for bit
        return OrthoMap(rgb=f["rgb"], height=f["depth"], workspace=ws)

    path = tmp_path / "rig.mcap"
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        src = ToyRig()
        try:
            with PlannerLink(ps, s.keys) as pl, McapRecorder(path, {"map_source": src.label}) as rec:
                loop = LiveLoop(pl, src, NbsMapPlanner(), recorder=rec)
                loop.wait_robot()
                for ep in range(2):
                    assert SimEpisodes().episode(loop, ep, 10 + ep).success
        finally:
            robot.stop()
            src.close()
    monkeypatch.setitem(registry._EXTRA["map_replayer"], "toy-rig", remake)
    rep = replay(path)
    assert rep["maps_remade"] == 2 and rep["maps_matched"] == 2 and rep["matched"] == 2, rep["results"]
    assert "re-made from the recorded camera frames" in rep["map_replay"]

    def remake_wrong(frames, ws, config=None):
        om = remake(frames, ws)
        om.height = om.height + np.float32(0.001)
        return om

    monkeypatch.setitem(registry._EXTRA["map_replayer"], "toy-rig", remake_wrong)
    rep = replay(path)
    assert rep["maps_matched"] == 0 and "ortho map" in rep["results"][0]["diffs"][0]

    def remake_with_detail(frames, ws, config=None):  # a detail crop the recorded map did not have is a difference too
        om = remake(frames, ws)
        om.detail = OrthoMap(om.rgb[:8, :8].copy(), om.height[:8, :8].copy(), workspace=crop_of(ws))
        return om

    def crop_of(ws):
        return ws.model_copy(update={"x_max": ws.x_min + 8 * ws.pixel, "y_min": ws.y_max - 8 * ws.pixel})

    monkeypatch.setitem(registry._EXTRA["map_replayer"], "toy-rig", remake_with_detail)
    assert replay(path)["maps_matched"] == 0


def test_export_to_a_ros2_bag_that_rosbags_reads(recording, tmp_path):
    """vbm-replay --export-ros2: a rosbag2 (MCAP storage) of ROS 2 types, read back with rosbags' AnyReader."""
    from rosbags.highlevel import AnyReader
    from typer.testing import CliRunner

    from vbm.logs.replay_cli import app

    out = tmp_path / "bag"
    res = CliRunner().invoke(app, [str(recording), "--export-ros2", str(out)])
    assert res.exit_code == 0, res.output
    types, heights = {}, []
    with AnyReader([out]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            types[conn.topic] = conn.msgtype
            if conn.topic == "/ortho/height":
                heights.append(msg)
    assert types["/ortho/rgb"] == "sensor_msgs/msg/Image" and types["/tf"] == "tf2_msgs/msg/TFMessage"
    assert types["/robot/pose"] == "geometry_msgs/msg/PoseStamped" and types["/vbm/decision"] == "std_msgs/msg/String"
    assert heights and heights[0].encoding == "32FC1" and (heights[0].width, heights[0].height) == (160, 160)
    again = CliRunner().invoke(app, [str(recording), "--export-ros2", str(out)])
    assert again.exit_code == 2 and "exists" in again.output  # never overwrites
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(recording.read_bytes()[:5000])
    res = CliRunner().invoke(app, [str(bad), "--export-ros2", str(tmp_path / "bag2")])
    assert res.exit_code == 2 and "cannot be read to the end" in res.output and not (tmp_path / "bag2").exists()


def test_check_fails_when_a_started_episode_has_no_decision(recording, tmp_path):
    """An episode whose start (and inputs) were recorded but whose decision is missing makes --check fail."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from typer.testing import CliRunner

    from vbm.logs.replay_cli import app

    cut = tmp_path / "cut.mcap"
    with open(recording, "rb") as f, open(cut, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        ids = {}
        dropped = False
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.topic == "/vbm/decision" and not dropped:
                dropped = True  # the first episode's decision is lost
                continue
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data) if schema else 0
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            w.add_message(ids[channel.id], msg.log_time, msg.data, msg.publish_time)
        w.finish()
    res = CliRunner().invoke(app, [str(cut), "--check"])
    assert res.exit_code == 1 and "have inputs but no decision" in res.output
    assert CliRunner().invoke(app, [str(recording), "--check"]).exit_code == 0


def test_a_malformed_message_or_broken_config_is_skipped_and_the_rest_is_read(recording, tmp_path):
    bad = tmp_path / "bad.mcap"
    from vbm.sim.studies.faults import rewrite_messages

    rewrite_messages(
        recording,
        bad,
        lambda topic, data, i: b'{"episode": ' if topic == "/vbm/decision" and i == 1 else data,
        config_json="{not json",
    )
    rep = replay(bad)
    assert rep["decisions"] == 2 and rep["matched"] == 2  # the other two decisions still replay
    assert len(rep["skipped"]) == 2
    assert any("/vbm/decision" in w and "log time" in w for w in rep["skipped"])
    assert any("config" in w for w in rep["skipped"])
    res = CliRunner().invoke(replay_app, [str(bad), "--check"])
    assert res.exit_code == 1 and "skipped" in res.output and "Traceback" not in res.output
    # wrong field types: one line per episode, no traceback
    typed = tmp_path / "typed.mcap"
    rewrite_messages(
        recording, typed, lambda t, d, i: b'{"episode": 0, "workspace": 5}' if t == "/vbm/plan_inputs" else d
    )
    res = CliRunner().invoke(replay_app, [str(typed), "--check"])
    assert res.exit_code == 1 and "DIFFERENT" in res.output and "Traceback" not in res.output, res.output


def test_an_mcap_of_another_program_is_not_a_recording_of_this_stack(tmp_path):
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/chatter", "json", 0)
        w.add_message(cid, 1, b'{"data": "hello"}', 1)
        w.finish()
    with pytest.raises(ReplayError, match="not a recording of this stack"):
        read_recording(other)
    res = CliRunner().invoke(replay_app, [str(other)])
    assert res.exit_code == 2 and "not a recording of this stack" in res.output


def test_repair_makes_a_torn_recording_readable_by_the_mcap_library(recording, tmp_path):
    from mcap.reader import make_reader

    data = recording.read_bytes()
    with open(recording, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    data_end = max(c.chunk_start_offset + c.chunk_length for c in chunks)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: (data_end + len(data)) // 2])  # the writer killed in its summary: no footer
    with open(torn, "rb") as f, pytest.raises(Exception):  # noqa: B017 - what the library says varies
        list(make_reader(f).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    res = CliRunner().invoke(replay_app, [str(torn), "--repair", str(fixed)])
    # the cut is in the summary (the data section is whole): every record kept, exit 0
    assert res.exit_code == 0 and "was torn" in res.output and "only the summary is missing" in res.output
    with open(fixed, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n == read_recording(torn).messages > 0  # every message read before the tear is kept
    assert replay(fixed)["matched"] >= 1
    res = CliRunner().invoke(replay_app, [str(torn), "--repair", str(torn)])
    assert res.exit_code == 2 and "another output file" in res.output
    # cut inside the last chunk: that chunk is lost, exit 1, and the report says so
    with open(recording, "rb") as f:
        last = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    torn.write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    res = CliRunner().invoke(replay_app, [str(torn), "--repair", str(fixed)])
    assert res.exit_code == 1 and "was torn" in res.output and "cut off by the tear" in res.output, res.output
    with open(fixed, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == read_recording(torn).messages > 0


def test_a_recording_keeps_the_config_tree_and_replay_plans_with_it(tmp_path):
    """The whole tree is in the recording (``vbm-replay --dump-config`` prints it) and the replay's planner is
    built from it: a run with the policy's widening at 0 replays exactly, with widening 0."""
    import yaml

    from vbm.execution.run_cli import app

    cfg, path = tmp_path / "c.yaml", tmp_path / "run.mcap"
    cfg.write_text("policy:\n  widen_cells: 0\nrun:\n  planner: vbm-hybrid\n")
    res = CliRunner().invoke(app, ["--config", str(cfg), "--episodes", "2", "--seed", "7", "--record", str(path)])
    assert res.exit_code == 0, res.output
    dumped = CliRunner().invoke(replay_app, [str(path), "--dump-config"])
    assert dumped.exit_code == 0, dumped.output
    tree = yaml.safe_load(dumped.output)
    assert tree["policy"]["widen_cells"] == 0 and tree["run"]["planner"] == "vbm-hybrid"
    assert tree["policy"]["stage1_model"] == "stage1_faster"  # the model auto ran, named: it replays with it
    from vbm.logs.replay import recorded_tree

    assert recorded_tree(read_recording(path)).policy.widen_cells == 0
    rep = replay(path)
    assert rep["decisions"] == 2 and rep["matched"] == 2


def test_a_recording_made_before_the_config_tree_still_replays_exactly():
    """``tests/data/demo_3f4c638.mcap``: the README's demo (5 episodes, seed 0) recorded by the code of
    3f4c638, before recordings stored the tree; it replays on the defaults, decision for decision."""
    from pathlib import Path

    old = Path(__file__).parent / "data" / "demo_3f4c638.mcap"
    res = CliRunner().invoke(replay_app, [str(old), "--check"])
    assert res.exit_code == 0, res.output
    assert "5/5 decisions reproduced" in res.output
    dumped = CliRunner().invoke(replay_app, [str(old), "--dump-config"])
    assert dumped.exit_code == 0 and "widen_cells: 2" in dumped.output


def test_a_tree_recorded_before_ragged_boxes_replays_without_them():
    """A recording's tree without ``policy.ragged_edges`` ran on exact boxes: it replays so; a newer one as recorded."""
    from types import SimpleNamespace

    from vbm.logs.replay import recorded_tree

    old = SimpleNamespace(config={"tree": {"policy": {"widen_cells": 2}}})
    assert recorded_tree(old).policy.ragged_edges is False and recorded_tree(old).policy.ragged_bleed == 0.0
    new = SimpleNamespace(config={"tree": {"policy": {"ragged_edges": True, "runtime": "onnx"}}})
    assert recorded_tree(new).policy.ragged_edges is True and recorded_tree(new).policy.runtime == "onnx"
    bled = SimpleNamespace(config={"tree": {"policy": {"ragged_bleed": 0.005}}})
    assert recorded_tree(bled).policy.ragged_bleed == 0.005
    assert recorded_tree(old).policy.fine_veto is False  # recorded before the fine layer's veto
    assert recorded_tree(SimpleNamespace(config={"tree": {"policy": {"fine_veto": True}}})).policy.fine_veto is True
    assert recorded_tree(old).policy.shadow_cells == 0  # recorded before the floor beside the robot was its shadow
    assert recorded_tree(old).policy.ragged_clearance_sigmas is None  # ... and before ragged maps' own clearance
    assert recorded_tree(old).mapping.outlier_sigma_ratio is None  # ... and before an outlying camera was left out
    assert recorded_tree(SimpleNamespace(config={"tree": {"policy": {"shadow_cells": 1}}})).policy.shadow_cells == 1
    assert recorded_tree(old).policy.object_top_sigmas == 0.0  # ... and before the object's top followed its spread
    top = SimpleNamespace(config={"tree": {"policy": {"object_top_sigmas": 2.0}}})
    assert recorded_tree(top).policy.object_top_sigmas == 2.0
    assert recorded_tree(old).policy.costmap_boxes is False  # ... and before the costmap took the fitted boxes


def test_a_tree_recorded_with_auto_replays_with_the_model_auto_ran_then():
    """Before recordings named the model ``policy.stage1_model: auto`` ran, auto fell back to stage1_families: such
    a tree replays with it; a named model as named; a robot with a model of its own keeps auto (its own)."""
    from types import SimpleNamespace

    from vbm.logs.replay import recorded_tree

    def tree(policy, robot=None):
        t = {"policy": policy, **({} if robot is None else {"robot": {"description": robot}})}
        return recorded_tree(SimpleNamespace(config={"tree": t})).policy.stage1_model

    assert tree({"stage1_model": "auto"}) == "stage1_families"
    assert tree({"stage1_model": "stage1_fast"}) == "stage1_fast"
    assert tree({"stage1_model": "auto"}, robot="box_iiwa") == "auto"
