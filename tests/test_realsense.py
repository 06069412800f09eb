"""The RealSense driver through the real library: a recording written with librealsense's own software device
and recorder, played through ``vbm-camera realsense --file`` and read over zenoh as a ROS 2 camera."""

import subprocess
import sys
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

W, H, FX = 64, 48, 50.0
DEPTH_MM, COLOUR = 1500, (10, 200, 30)


def write_recording(path, frames: int = 12, colour_format=None):
    """A librealsense recording (rosbag2 .db3) of a depth + colour software device: a wall at 1.5 m (one
    invalid pixel), uniform colour, depth units 1 mm, depth and colour already registered."""
    colour_format = colour_format or rs.format.rgb8
    dev = rs.software_device()
    sensors, profiles = [], []
    for uid, (name, kind, fmt, bpp) in enumerate(
        (("Depth", rs.stream.depth, rs.format.z16, 2), ("Color", rs.stream.color, colour_format, 3))
    ):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, FX, FX, W / 2, H / 2
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.fmt, vs.bpp, vs.uid, vs.index = kind, fmt, bpp, uid, 0
        vs.width, vs.height, vs.fps, vs.intrinsics = W, H, 30, intr
        sensor = dev.add_sensor(name)
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
        sensors.append(sensor)
    sensors[0].add_read_only_option(rs.option.depth_units, 0.001)
    ex = rs.extrinsics()
    ex.rotation, ex.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
    profiles[0].register_extrinsics_to(profiles[1], ex)
    dev.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), dev)
    sync = rs.syncer()
    for s, p in zip(sensors, profiles, strict=True):
        s.open(p)
        s.start(sync)
    depth = np.full((H, W), DEPTH_MM, np.uint16)
    depth[0, 0] = 0
    colour = np.full((H, W, 3), COLOUR if colour_format == rs.format.rgb8 else COLOUR[::-1], np.uint8)
    keep = []  # the pixel buffers must outlive on_video_frame
    for i in range(frames):
        for s, p, px, bpp in ((sensors[0], profiles[0], depth, 2), (sensors[1], profiles[1], colour, 3)):
            f = rs.software_video_frame()
            keep.append(px.tobytes())
            f.pixels, f.bpp, f.stride = keep[-1], bpp, W * bpp
            f.timestamp, f.frame_number, f.domain, f.profile = i * 33.3, i, rs.timestamp_domain.hardware_clock, p
            if bpp == 2:
                f.depth_units = 0.001
            s.on_video_frame(f)
        time.sleep(0.01)
    for s in sensors:
        s.stop()
        s.close()
    del recorder  # flushes and closes the file
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("rs") / "cam0.db3")


def test_driver_reads_a_recording_through_the_real_pipeline(recording, tmp_path):
    from vbm.execution.cameras.realsense import RealSenseCamera

    cam = RealSenseCamera("cam0", file=recording, realtime=False)
    try:
        assert (cam.intrinsics.width, cam.intrinsics.height, cam.intrinsics.fx, cam.intrinsics.cx) == (W, H, FX, W / 2)
        got = list(cam.frames(5))
    finally:
        cam.close()
    assert len(got) == 5
    f = got[-1]
    assert f.depth.dtype == np.float32 and f.depth.shape == (H, W) and f.depth[0, 0] == 0
    assert abs(float(f.depth[10, 10]) - 1.5) < 1e-5 and f.rgb[10, 10].tolist() == list(COLOUR)
    bgr = write_recording(tmp_path / "bgr.db3", 4, rs.format.bgr8)
    cam = RealSenseCamera("cam0", file=bgr, realtime=False)
    try:
        assert next(iter(cam.frames(1))).rgb[3, 3].tolist() == list(COLOUR)  # bgr8 devices come out as rgb
    finally:
        cam.close()


def test_bad_driver_input_is_a_clear_error(tmp_path):
    from typer.testing import CliRunner

    from vbm.common.camera import CameraError
    from vbm.execution.cameras.cli import app
    from vbm.execution.cameras.realsense import RealSenseCamera

    with pytest.raises(CameraError, match="no RealSense recording"):
        RealSenseCamera("cam0", file=tmp_path / "missing.db3")
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"not a recording")
    with pytest.raises(CameraError, match="cannot open recording"):
        RealSenseCamera("cam0", file=junk)
    res = CliRunner().invoke(app, ["realsense", "--camera", "cam0", "--file", str(junk)])
    assert res.exit_code == 2 and "cannot open recording" in res.output
    res = CliRunner().invoke(app, ["kinect", "--camera", "cam0"])
    assert res.exit_code == 2 and "camera driver 'kinect' is not available" in res.output
    res = CliRunner().invoke(app, ["realsense", "--camera", "cam/0", "--file", str(junk)])
    assert res.exit_code == 2 and "camera name" in res.output


def test_vbm_camera_process_serves_the_recording_as_a_ros2_camera(recording):
    """vbm-camera realsense --file as its own process; what arrives over zenoh is decoded with rosbags."""
    from vbm.common.rosmsg import decode_camera_info, decode_image
    from vbm.execution.cameras.link import request_views
    from vbm.execution.zconfig import loopback_settings, open_session
    from vbm.sim.bench.loopback import wait_until

    s = loopback_settings()
    with open_session(s, "planner") as ps:
        preview = []
        sub = ps.declare_subscriber(
            s.keys.cam_topic("cam0", "depth"), lambda smp: preview.append(smp.payload.to_bytes())
        )
        cmd = [
            sys.executable,
            "-m",
            "vbm.execution.cameras.cli",
            "realsense",
            "--camera",
            "cam0",
            "--file",
            str(recording),
        ]
        proc = subprocess.Popen(
            [*cmd, "--endpoint", s.endpoint, "--preview-hz", "5", "--depth-encoding", "16UC1"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            got = None
            deadline = time.perf_counter() + 60
            while time.perf_counter() < deadline:
                got = request_views(ps, s.keys, ["cam0"], n=20, timeout=5.0)["cam0"]
                if got.view is not None:
                    break
                time.sleep(0.2)
            assert got.view is not None, got.error
            # the first view after the process starts keeps fewer samples (16 of 20, measured); the second on
            v = request_views(ps, s.keys, ["cam0"], n=20, timeout=5.0)["cam0"].view
            assert v.intrinsics.width == W and v.intrinsics.fx == FX
            assert v.depth[0, 0] == 0 and abs(float(np.median(v.depth)) - 1.5) < 1e-5
            assert v.n_frames == 20 and int(v.count[10, 10]) == 20 and v.rgb[10, 10].tolist() == list(COLOUR)
            assert wait_until(lambda: preview, 10.0)
            d, enc, _ = decode_image(preview[-1], "cam0")
            assert enc == "16UC1" and int(d[10, 10]) == DEPTH_MM and int(d[0, 0]) == 0
            info = list(ps.get(s.keys.cam_view("cam0") + "?n=1", timeout=5.0))
            parts = {r.ok.attachment.to_bytes().decode(): r.ok.payload.to_bytes() for r in info if r.ok}
            assert decode_camera_info(parts["camera_info"], "cam0").fy == FX
        finally:
            sub.undeclare()
            proc.terminate()
            proc.wait(10)
            err = proc.stderr.read().decode()
            proc.stderr.close()
    assert "camera cam0 (realsense, 64 x 48) online" in err and "Traceback" not in err
