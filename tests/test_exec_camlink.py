"""Cameras on the wire: CDR sensor_msgs images (rosbags), the averaged-view queryable, parallel requests."""

import json
import threading
import time

import numpy as np
import pytest

from vbm.common.camera import Intrinsics, RGBDFrame
from vbm.common.rosmsg import (
    WireError,
    decode_camera_info,
    decode_image,
    encode_camera_info,
    encode_image,
)
from vbm.execution.cameras.link import CameraServer, parse_n, request_views
from vbm.sim.bench.loopback import session_pair, wait_until

INTR = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)


class ToyCamera:
    """A camera that sees a flat wall at 2 m (+ noise; one NaN pixel) at ``fps`` frames per second."""

    def __init__(self, name="cam0", fps=30.0, shape=None, seed=0):
        self._id, self.fps, self.shape = name, fps, shape or INTR.shape
        self.rng = np.random.default_rng(seed)
        self.k = 0

    @property
    def id(self):
        return self._id

    @property
    def intrinsics(self):
        return INTR

    def frames(self, n):
        for _ in range(n):
            if self.fps:
                time.sleep(1.0 / self.fps)  # a real camera delivers at its frame rate
            d = (2.0 + 0.005 * self.rng.standard_normal(self.shape)).astype(np.float32)
            d[0, 0] = np.nan
            rgb = np.full((*self.shape, 3), (200, 40, 10), np.uint8)
            self.k += 1
            yield RGBDFrame(self._id, self.k / 30.0, rgb, d)

    def close(self):
        pass


# ------------------------------------------------------------------------------------------ messages
def test_images_round_trip_exactly_in_every_encoding():
    rng = np.random.default_rng(1)
    cases = {
        "rgb8": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
        "32FC1": rng.random((48, 64)).astype(np.float32),
        "16UC1": rng.integers(0, 65536, (48, 64), dtype=np.uint16),
        "mono16": rng.integers(0, 65536, (48, 64), dtype=np.uint16),
    }
    for enc, img in cases.items():
        data = encode_image(img, enc, 1_700_000_000_123_456_789, "cam3_color_optical_frame")
        back, got_enc, stamp = decode_image(data, "cam3")
        assert got_enc == enc and stamp == 1_700_000_000_123_456_789 and back.dtype == img.dtype
        assert np.array_equal(back, img)
    bgr = decode_image(encode_image(cases["rgb8"], "bgr8", 0, "cam3"), "cam3")[0]
    assert np.array_equal(bgr, cases["rgb8"][..., ::-1])  # bgr8 comes back in rgb order
    assert decode_camera_info(encode_camera_info(INTR, 5, "cam3"), "cam3") == INTR


def test_bad_messages_are_one_line_errors_that_name_the_camera():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    good = encode_image(np.zeros((4, 5), np.float32), "32FC1", 0, "cam7")
    with pytest.raises(WireError, match="cam0: message says it is from 'cam7'"):
        decode_image(good, "cam0")  # another camera's frame on cam0's key
    with pytest.raises(WireError, match="not a CDR"):
        decode_image(b"garbage", "cam0")
    with pytest.raises(WireError, match="over the limit"):
        decode_image(good, "cam7", max_bytes=40)
    with pytest.raises(WireError, match="exceeds the"):
        decode_image(good + bytes(2000), "cam7", max_bytes=40)

    def image(**kw):
        hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="cam0")
        fields = {"header": hdr, "height": 4, "width": 5, "encoding": "32FC1", "is_bigendian": 0, "step": 20}
        fields["data"] = np.zeros(80, np.uint8)
        fields.update(kw)
        return bytes(ts.serialize_cdr(T["sensor_msgs/msg/Image"](**fields), "sensor_msgs/msg/Image"))

    with pytest.raises(WireError, match="needs step 20 and 80 bytes"):
        decode_image(image(data=np.zeros(79, np.uint8)), "cam0")  # wrong size
    with pytest.raises(WireError, match="needs step"):
        decode_image(image(step=16), "cam0")
    with pytest.raises(WireError, match="empty or over the limit"):
        decode_image(image(height=0, data=np.zeros(0, np.uint8)), "cam0")
    with pytest.raises(WireError, match="unsupported image encoding"):
        decode_image(image(encoding="yuv422"), "cam0")
    big_endian = image(is_bigendian=1, data=np.frombuffer(np.full(20, 1.5, ">f4").tobytes(), np.uint8))
    assert (decode_image(big_endian, "cam0")[0] == 1.5).all()
    with pytest.raises(WireError, match="not a pinhole"):
        info = encode_camera_info(INTR, 0, "cam0")
        msg = ts.deserialize_cdr(info, "sensor_msgs/msg/CameraInfo")
        msg.k = msg.k.copy()
        msg.k[1] = 3.0
        decode_camera_info(bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo")), "cam0")
    with pytest.raises(WireError, match="must be"):
        encode_image(np.zeros((4, 5, 3), np.uint8), "32FC1", 0, "cam0")


def test_view_query_parameters():
    assert parse_n("", 50) == 50 and parse_n("n=7", 50) == 7
    for bad in ("n=0", "n=-3", "n=abc", "n=1000000"):
        with pytest.raises(ValueError, match="view query"):
            parse_n(bad, 50)


# ------------------------------------------------------------------------------------------ over zenoh
def test_averaged_views_are_served_next_to_the_camera_and_requested_in_parallel():
    with session_pair() as (s, ps, rs):
        cams = [CameraServer(rs, s.keys, ToyCamera(f"cam{i}", seed=i), preview_hz=0).start() for i in range(3)]
        try:
            for _ in range(50):  # the queryables take a moment to reach the planner's session
                if all(
                    r.view is not None for r in request_views(ps, s.keys, ["cam0", "cam1", "cam2"], 1, 1.0).values()
                ):
                    break
                time.sleep(0.05)
            t0 = time.perf_counter()
            got = request_views(ps, s.keys, ["cam0", "cam1", "cam2", "cam9"], n=15, timeout=3.0)
            wall = time.perf_counter() - t0
        finally:
            for c in cams:
                c.stop()
    for i in range(3):
        v = got[f"cam{i}"].view
        assert v is not None, got[f"cam{i}"].error
        assert v.intrinsics == INTR and v.depth.shape == (48, 64) and v.rgb[5, 5].tolist() == [200, 40, 10]
        assert abs(float(np.median(v.depth[v.depth > 0])) - 2.0) < 0.002  # 15 frames averaged
        assert v.depth[0, 0] == 0.0 and int(v.count[10, 10]) == 15 and v.n_frames == 15
    assert got["cam9"].view is None and "cam9: no camera_info" in got["cam9"].error  # not online at all
    # three cameras x 15 frames at 30 fps: 0.5 s each; in parallel the wait is the slowest, plus cam9's timeout
    assert got["cam2"].wait_s < 1.2, [r.wait_s for r in got.values()]
    assert wall < 3.0 + 1.0


def test_a_bad_request_or_a_broken_camera_gets_an_error_reply_and_the_server_stays_up():
    with session_pair() as (s, ps, rs):
        broken = CameraServer(rs, s.keys, ToyCamera("cam1", fps=0, shape=(10, 10)), preview_hz=0).start()
        good = CameraServer(rs, s.keys, ToyCamera("cam0", fps=0), preview_hz=0).start()
        try:
            assert wait_until(lambda: request_views(ps, s.keys, ["cam0"], 1, 0.5)["cam0"].view is not None, 10.0)
            got = request_views(ps, s.keys, ["cam0", "cam1"], n=3, timeout=3.0)
            assert got["cam0"].view is not None
            assert got["cam1"].view is None and "cam1" in got["cam1"].error and "10" in got["cam1"].error
            bad = list(ps.get(f"{s.keys.cam_view('cam0')}?n=0", timeout=3.0))
            assert bad and bad[0].ok is None and "n must be" in bad[0].err.payload.to_bytes().decode()
            assert request_views(ps, s.keys, ["cam0"], n=2, timeout=3.0)["cam0"].view is not None  # still up
        finally:
            broken.stop()
            good.stop()


def test_preview_stream_and_liveliness_on_the_bridge_keys():
    with session_pair() as (s, ps, rs):
        got: dict[str, list] = {"color": [], "depth": [], "info": []}
        subs = [
            ps.declare_subscriber(s.keys.cam_topic("cam0", t), lambda smp, t=t: got[t].append(smp.payload.to_bytes()))
            for t in got
        ]
        alive = []
        tok_sub = ps.liveliness().declare_subscriber(
            s.keys.all_cams_alive, lambda smp: alive.append(str(smp.key_expr)), history=True
        )
        cam = CameraServer(rs, s.keys, ToyCamera("cam0", fps=0), preview_hz=20.0, depth_encoding="16UC1").start()
        try:
            assert wait_until(lambda: all(len(v) >= 2 for v in got.values()), 5.0), {k: len(v) for k, v in got.items()}
            assert wait_until(lambda: "vbm/cams/cam0/alive" in alive, 3.0)
        finally:
            cam.stop()
            for sub in (*subs, tok_sub):
                sub.undeclare()
    depth, enc, _ = decode_image(got["depth"][-1], "cam0")
    assert enc == "16UC1" and abs(int(depth[5, 5]) - 2000) < 30 and depth[0, 0] == 0
    assert decode_image(got["color"][-1], "cam0")[0].shape == (48, 64, 3)
    assert decode_camera_info(got["info"][-1], "cam0") == INTR


def test_server_survives_a_request_flood():
    with session_pair() as (s, ps, rs):
        cam = CameraServer(rs, s.keys, ToyCamera("cam0", fps=0), preview_hz=0).start()
        try:
            assert wait_until(lambda: request_views(ps, s.keys, ["cam0"], 1, 0.5)["cam0"].view is not None, 10.0)
            threads = [threading.Thread(target=request_views, args=(ps, s.keys, ["cam0"], 2, 5.0)) for _ in range(10)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(10)
            assert cam.views_served >= 11
        finally:
            cam.stop()


def test_live_loop_on_simulated_cameras_over_zenoh_and_replay_remaps(tmp_path):
    """The real-world path on the wire: 8 simulated cameras served beside the sim robot, the planner asks
    them for averaged views, fuses with the calib file, plans, sends; vbm-replay re-maps from the views."""
    from typer.testing import CliRunner

    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.execution.run_cli import app
    from vbm.execution.zconfig import loopback_settings, open_session
    from vbm.logs.replay import replay
    from vbm.sim.rig.cameras import serve_rig
    from vbm.sim.rig.render import RigConfig, rig_poses
    from vbm.sim.robot.server import SimRobotServer

    rig = RigConfig(width=320, height=240)
    calib = tmp_path / "calib.yaml"
    save_calib(calib, {c: CameraCalib(rig.intrinsics, T) for c, T in rig_poses(rig).items()}, source="truth")
    cfg = tmp_path / "run.yaml"
    cfg.write_text(f"cameras:\n  n_frames: 4\n  view_timeout_s: 20\n  calib: {calib}\n")
    s = loopback_settings()
    rs = open_session(s, "robot")
    robot = SimRobotServer(rs, s.keys).start()
    cams = serve_rig(rs, s.keys, robot, 8, rig, preview_hz=0)
    t_start = time.time_ns()
    try:
        out, rec = tmp_path / "r.json", tmp_path / "r.mcap"
        args = ["--config", str(cfg), "--robot", "external", "--world", "sim", "--endpoint", s.endpoint]
        args += ["--map", "cameras", "--planner", "nbs-map", "--episodes", "2", "--seed", "3"]
        res = CliRunner().invoke(app, [*args, "--json", str(out), "--record", str(rec)])
        assert res.exit_code == 0, res.output
        data = json.loads(out.read_text())
        assert data["success_rate"] == 1.0, [e.get("reason") for e in data["episodes"]]
        assert data["latency_s"]["query"]["n"] == 2 and data["map_source"].startswith("cameras (8 over zenoh")
    finally:
        for c in cams:
            c.stop()
        robot.stop()
        rs.close()
    rep = replay(rec)
    assert rep["maps_remade"] == 2 and rep["maps_matched"] == 2 and rep["matched"] == 2, rep["results"]
    from mcap.reader import make_reader

    with open(rec, "rb") as f:  # one clock: every log time is wall clock (camera stamps are the sim's own)
        msgs = [(c.topic, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    times = [m.log_time for _, m in msgs]
    assert min(times) >= t_start and max(times) <= time.time_ns() and len(times) > 100
    static = [m for topic, m in msgs if topic == "/tf_static"]
    # 8 cameras that do not move (once each, not per episode), the ortho frame, and the detail crop's frame once
    # per episode (it moves with the object)
    assert len(static) == 9 + 2
    assert not any(topic == "/tf" and b"cam_" in m.data for topic, m in msgs)


def test_cameras_offline_give_no_map_decisions_and_the_loop_goes_on(tmp_path):
    """A calib file naming cameras that are not online: each decision ends as no_map, named; no crash."""
    from typer.testing import CliRunner

    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.execution.run_cli import app
    from vbm.execution.zconfig import loopback_settings, open_session
    from vbm.sim.robot.server import SimRobotServer

    calib = tmp_path / "calib.yaml"
    save_calib(calib, {"ghost0": CameraCalib(INTR, np.eye(4)), "ghost1": CameraCalib(INTR, np.eye(4))})
    cfg = tmp_path / "run.yaml"
    cfg.write_text("cameras:\n  view_timeout_s: 0.5\n  view_retries: 1\n")
    s = loopback_settings()
    rs = open_session(s, "robot")
    robot = SimRobotServer(rs, s.keys).start()
    try:
        out = tmp_path / "r.json"
        args = ["--config", str(cfg), "--robot", "external", "--world", "sim", "--endpoint", s.endpoint]
        args += ["--map", "cameras", "--calib", str(calib), "--planner", "nbs-map", "--episodes", "2"]
        res = CliRunner().invoke(app, [*args, "--json", str(out)])
        assert res.exit_code == 0, res.output
        eps = json.loads(out.read_text())["episodes"]
        assert [e["outcome"] for e in eps] == ["no_map", "no_map"]
        assert "ghost0: no camera_info" in eps[0]["reason"] and "ghost1" in eps[0]["reason"]
        bad = CliRunner().invoke(app, [*args[:-2], "--episodes", "1", "--calib", str(tmp_path / "none.yaml")])
        assert bad.exit_code == 2 and "none.yaml" in bad.output and "Traceback" not in bad.output
    finally:
        robot.stop()
        rs.close()


def test_a_camera_that_offers_only_ros2_topics_is_averaged_on_the_planner_side():
    """An official ROS 2 driver behind zenoh-bridge-ros2dds: CDR images on NAME/color/image_raw,
    NAME/depth/image_raw (16UC1 mm, registered to colour) and NAME/color/camera_info; no token, no queryable."""
    with session_pair() as (s, ps, rs):
        stop = threading.Event()

        def ros_driver():
            k = 0
            while not stop.wait(1 / 30):
                k += 1
                stamp, fid = k * 33_333_333, "cam5_color_optical_frame"
                depth = np.full(INTR.shape, 1800, np.uint16)
                depth[1, 1] = 0
                rs.put(s.keys.cam_topic("cam5", "info"), encode_camera_info(INTR, stamp, fid))
                rs.put(
                    s.keys.cam_topic("cam5", "color"),
                    encode_image(np.full((*INTR.shape, 3), 7, np.uint8), "rgb8", stamp, fid),
                )
                rs.put(s.keys.cam_topic("cam5", "depth"), encode_image(depth, "16UC1", stamp, fid))

        th = threading.Thread(target=ros_driver, daemon=True)
        th.start()
        try:
            got = request_views(ps, s.keys, ["cam5"], n=10, timeout=5.0)["cam5"]
        finally:
            stop.set()
            th.join(2)
    assert got.view is not None, got.error
    v = got.view
    assert v.n_frames == 10 and v.intrinsics == INTR and v.depth[1, 1] == 0 and abs(float(v.depth[5, 5]) - 1.8) < 1e-6
    assert v.rgb[3, 3].tolist() == [7, 7, 7]


def test_capture_benchmark_command_runs_and_writes_json(tmp_path):
    """python -m vbm.sim.bench.cameras on a tiny setting: the table and the JSON with both modes."""
    from typer.testing import CliRunner

    from vbm.sim.bench.cameras import app

    out = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["--cameras", "2", "--frames", "3", "--repeats", "1", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["cameras"] == 2 and len(d["parallel_s"]) == 1 and d["speedup"] > 0 and "parallel is" in res.output
    assert d["sequential_median_s"] >= 2 * 3 / 30  # two cameras one after another cannot beat their frame rate
