"""Cameras as the official ROS 2 drivers publish them (issue 26, items 1-2): topic layouts per camera in the config
tree (realsense2_camera, orbbec_camera, free-form templates) and colour-depth pairing by header stamps.

The publishers here put CDR messages on exactly the keys zenoh-bridge-ros2dds gives each driver's topics (written
out literally, not built with the code under test), with each driver's CameraInfo (plumb_bob with 5 coefficients
for realsense2_camera, 8 for orbbec_camera) and encodings (16UC1 mm; 32FC1 m for a converted stream).
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from vbm.common.camera import Intrinsics
from vbm.common.config import CamerasSettings, Config, ConfigError, ZenohSettings, dump_config, load_config
from vbm.common.keys import CameraTopics, KeyError_, Keys, camera_layout
from vbm.common.rosmsg import CAMERA_INFO, decode_image, encode_image, typestore
from vbm.execution.cameras.link import StampSync, request_views
from vbm.execution.zconfig import free_port, loopback_settings, open_session

INTR = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
MS = 1_000_000
EPOCH = 1_760_000_000 * 1_000_000_000  # a host clock's stamps (ns)
PERIOD = 33_333_333  # 30 fps
RS_D = [-0.0551, 0.0652, 0.00031, -0.00022, -0.0207]  # Brown-Conrady, as a D435's colour stream reports it
OB_D = [-0.048, 0.061, 0.0002, -0.0001, -0.019, 0.0, 0.0, 0.0]  # k1 k2 p1 p2 k3 k4 k5 k6, as orbbec_camera fills D
FLOOR_T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 2.0], [0, 0, 0, 1]])  # 2 m above the centre, down


# ----------------------------------------------------------------------------------------------- drivers
def driver_camera_info(intr: Intrinsics, d: list[float], stamp: int, frame_id: str) -> bytes:
    """A CameraInfo as realsense2_camera / orbbec_camera fill it: plumb_bob, their D, K, R = I, P = [K | 0]."""
    T = typestore().types
    K = intr.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = T[CAMERA_INFO](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000),
            frame_id=frame_id,
        ),
        height=intr.height,
        width=intr.width,
        distortion_model="plumb_bob",
        d=np.asarray(d, np.float64),
        k=K.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=not any(d)),
    )
    return bytes(typestore().serialize_cdr(msg, CAMERA_INFO))


def scene(intr: Intrinsics = INTR) -> tuple[np.ndarray, np.ndarray]:
    """(depth m (H, W) float32: the floor at 2 m with a 0.5 m box in the middle, 0 at one pixel; rgb (H, W, 3))."""
    d = np.full(intr.shape, 2.0, np.float32)
    d[20:28, 28:36] = 1.5
    d[1, 1] = 0.0
    rgb = np.zeros((*intr.shape, 3), np.uint8)
    rgb[..., 0], rgb[..., 1] = 30, 160
    return d, rgb


class Driver:
    """One bridged ROS 2 camera driver: puts colour, depth and camera info on literal keys.

    Args:
        keys: {"color", "depth", "info"} -> the zenoh key (the ROS topic without its leading '/').
        depth_encoding: 16UC1 (mm) or 32FC1 (m, NaN where invalid).
        depth_offset_ns: the depth stream's stamp minus the colour stream's (free-running sensors; another clock).
        skip_depth: every k-th depth frame is not published (0: none).
        extra: more (key, encoder(k, stamp) -> bytes) to put each frame (e.g. the unaligned depth).
    """

    def __init__(self, session, name, keys, d_coeffs, depth_encoding="16UC1", depth_offset_ns=4 * MS, skip_depth=0):
        self.s, self.name, self.keys, self.d = session, name, keys, d_coeffs
        self.enc, self.offset, self.skip = depth_encoding, depth_offset_ns, skip_depth
        self.extra: list = []
        self.rng = np.random.default_rng(7)
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        depth_m, rgb = scene()
        fid = f"{self.name}_color_optical_frame"  # both drivers: depth registered to colour is in colour's frame
        if self.enc == "16UC1":
            depth = np.round(depth_m * 1000).astype(np.uint16)
        else:
            depth = np.where(depth_m > 0, depth_m, np.float32(np.nan)).astype(np.float32)
        k = 0
        while not self._stop.wait(0.004):  # faster than the stamps: the test does not wait for 30 fps
            k += 1
            t_c = EPOCH + k * PERIOD
            t_d = t_c + self.offset + int(self.rng.integers(-MS, MS))
            self.s.put(self.keys["info"], driver_camera_info(INTR, self.d, t_c, fid))
            self.s.put(self.keys["color"], encode_image(rgb, "rgb8", t_c, fid))
            if not (self.skip and k % self.skip == 0):
                self.s.put(self.keys["depth"], encode_image(depth, self.enc, t_d, fid))
            for key, enc in self.extra:
                self.s.put(key, enc(k, t_d))

    def __enter__(self) -> Driver:
        self._th.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._th.join(2.0)


def realsense_keys(name: str, ns: str = "camera") -> dict[str, str]:
    """realsense2_camera (rs_launch.py camera_namespace:=NS camera_name:=NAME align_depth.enable:=true)."""
    return {
        "color": f"{ns}/{name}/color/image_raw",
        "depth": f"{ns}/{name}/aligned_depth_to_color/image_raw",
        "info": f"{ns}/{name}/color/camera_info",
    }


def orbbec_keys(name: str) -> dict[str, str]:
    """orbbec_camera (gemini2L.launch.py camera_name:=NAME depth_registration:=true)."""
    return {
        "color": f"{name}/color/image_raw",
        "depth": f"{name}/depth/image_raw",
        "info": f"{name}/color/camera_info",
    }


@contextlib.contextmanager
def planner_and_driver_sessions():
    """(settings, planner session, driver session) on a free loopback port; both closed after."""
    s = loopback_settings()
    ps = open_session(s, "planner")
    ds = open_session(s, "robot")
    try:
        yield s, ps, ds
    finally:
        ds.close()
        ps.close()


def check_view(v, frames: int) -> None:
    depth, _ = scene()
    assert v.n_frames == frames and v.intrinsics.pinhole() == INTR  # the lens as published travels with the view
    assert v.depth[1, 1] == 0.0 and abs(float(v.depth[5, 5]) - 2.0) < 1e-6 and abs(float(v.depth[24, 30]) - 1.5) < 1e-6
    assert v.rgb[3, 3].tolist() == [30, 160, 0]


# ----------------------------------------------------------------------------------------------- config
def test_presets_are_the_keys_of_the_drivers_topics():
    rs = CamerasSettings(layout="realsense2_camera")
    assert {t: Keys().cam_topic("cam0", t, rs.topics("cam0")) for t in ("color", "depth", "info")} == realsense_keys(
        "cam0"
    )
    ob = CamerasSettings(layout="orbbec_camera")
    assert {t: ob.topics("cam7").key("cam7", t) for t in ("color", "depth", "info")} == orbbec_keys("cam7")
    ns = CamerasSettings(layout={"preset": "realsense2_camera", "namespace": "/rig/front"}).topics("cam2")
    assert ns.key("cam2", "depth") == "rig/front/cam2/aligned_depth_to_color/image_raw"
    assert camera_layout("realsense2_camera", "").key("cam2", "color") == "cam2/color/image_raw"
    default = CamerasSettings().topics("cam0")  # our own camera processes (and the keys used before layouts)
    assert default.layout == "vbm" and default.key("cam0", "depth") == "cam0/depth/image_raw"
    assert Keys().cam_topic("cam0", "info") == "cam0/color/camera_info"


def test_free_form_and_per_camera_layouts_and_dump_round_trip(tmp_path):
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        "cameras:\n"
        "  layout: realsense2_camera\n"
        "  sync_slop_s: 0.01\n"
        "  layouts:\n"
        "    cam6: orbbec_camera\n"
        "    cam7: {color: '/rig/{name}/rgb/image', depth: '/rig/{name}/depth_registered/image', "
        "info: '/rig/{name}/rgb/camera_info'}\n"
        "    cam5: {preset: orbbec_camera, depth: '/{name}/depth_registered/image_raw'}\n"
    )
    c = load_config(cfg).cameras
    assert c.sync_slop_s == 0.01
    assert c.topics("cam0").key("cam0", "depth") == "camera/cam0/aligned_depth_to_color/image_raw"
    assert c.topics("cam6").key("cam6", "depth") == "cam6/depth/image_raw"
    t7 = c.topics("cam7")  # ROS topic names as the user wrote them; keys without the leading '/'
    assert t7.layout == "custom" and t7.key("cam7", "info") == "rig/cam7/rgb/camera_info"
    t5 = c.topics("cam5")
    assert (
        t5.key("cam5", "depth") == "cam5/depth_registered/image_raw"
        and t5.key("cam5", "info") == orbbec_keys("cam5")["info"]
    )
    back = tmp_path / "dumped.yaml"
    back.write_text(dump_config(load_config(cfg)))
    assert load_config(back).cameras == c


@pytest.mark.parametrize(
    "value, words",
    [
        ({"layout": "realsense"}, ["cameras.layout.preset", "unknown camera layout 'realsense'", "realsense2_camera"]),
        ({"layout": {"color": "/x/{name}/c"}}, ["cameras.layout", "needs the depth, info template"]),
        (
            {"layout": {"color": "/x/c", "depth": "{name}/d", "info": "{name}/i"}},
            ["cameras.layout", "'/x/c' must contain {name}"],
        ),
        (
            {"layout": {"color": "{name}/{id}", "depth": "{name}/d", "info": "{name}/i"}},
            ["only the field {name}"],
        ),
        ({"layout": {"color": "{name}//c", "depth": "{name}/d", "info": "{name}/i"}}, ["'{name}//c' must be chunks"]),
        ({"layout": {"preset": "vbm", "namespace": "rig"}}, ["'vbm' takes no namespace"]),
        ({"layout": {"preset": "custom", "namespace": "r"}}, ["needs the color, depth, info"]),
        ({"layout": {"preset": "realsense2_camera", "namespace": "a b"}}, ["namespace 'a b' must be chunks"]),
        ({"layout": {"prest": "vbm"}}, ["cameras.layout.prest: unknown key"]),
        ({"layouts": {"cam 1": "vbm"}}, ["cameras.layouts", "camera name 'cam 1'"]),
        ({"layouts": {"cam1": "orbec_camera"}}, ["cameras.layouts.cam1.preset", "unknown camera layout"]),
        ({"sync_slop_s": 0}, ["cameras.sync_slop_s", "greater than 0"]),
    ],
)
def test_bad_layouts_are_one_line_errors(value, words):
    with pytest.raises(ConfigError) as err:
        load_config(overrides={f"cameras.{k}": v for k, v in value.items()})
    msg = str(err.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_topic_templates_are_checked_in_keys():
    with pytest.raises(KeyError_, match="must contain"):
        CameraTopics(color="camera/color/image_raw")
    with pytest.raises(KeyError_, match="camera topic must be one of"):
        Keys().cam_topic("cam0", "points")
    with pytest.raises(KeyError_, match="camera name"):
        camera_layout("orbbec_camera").key("cam/0", "color")


# ----------------------------------------------------------------------------------------------- sync
def pairs_of(sync: StampSync, events) -> list[tuple]:
    out = []
    for stream, stamp, item in events:
        out += [(c, d) for c, d, _, _ in sync.add(stream, stamp, item)]
    return out


def test_stamp_sync_pairs_mutual_nearest_within_the_slop_and_counts_the_rest():
    events = []
    for k in range(12):
        events.append(("color", k * PERIOD, f"c{k}"))
        if k % 4 != 3:  # every 4th depth frame lost
            events.append(("depth", k * PERIOD + 5 * MS, f"d{k}"))
    sync = StampSync(0.02)
    got = pairs_of(sync, events)
    assert got == [(f"c{k}", f"d{k}") for k in range(11) if k % 4 != 3]  # c11 waits: its depth may come yet
    st = sync.stats
    assert st.paired == 9 and st.dropped == {"color": 2, "depth": 0} and abs(st.nearest_s - 0.005) < 1e-9
    # the pairs do not depend on how the streams interleave on arrival (zenoh callbacks race)
    rng = np.random.default_rng(3)
    for _ in range(5):
        col = [e for e in events if e[0] == "color"]
        dep = [e for e in events if e[0] == "depth"]
        mixed = []
        while col or dep:
            src = col if (col and (not dep or rng.random() < 0.5)) else dep
            mixed.append(src.pop(0))
        assert pairs_of(StampSync(0.02), mixed) == got


def test_stamp_sync_prefers_the_nearer_frame_and_drops_what_has_no_partner():
    s = StampSync(0.02)  # colour at 0 and 33 ms, depth at 17 ms: depth pairs with the nearer colour (33 ms)
    assert pairs_of(s, [("color", 0, "c0"), ("depth", 17 * MS, "d0"), ("color", 33 * MS, "c1")]) == []
    assert pairs_of(s, [("depth", 50 * MS, "d1")]) == [("c1", "d0")] and s.stats.dropped["color"] == 1
    far = StampSync(0.02)  # depth stamped by another clock: nothing pairs; all counted
    assert (
        pairs_of(
            far, [(st, k * PERIOD + (10**12 if st == "depth" else 0), k) for k in range(5) for st in ("color", "depth")]
        )
        == []
    )
    assert far.stats.paired == 0 and far.stats.dropped["color"] == 5 and far.stats.received == {"color": 5, "depth": 5}
    back = StampSync(0.02)  # a driver restarts (stamps go back): the queues are dropped, pairing goes on
    pairs_of(back, [("color", 100 * PERIOD, "old"), ("color", 101 * PERIOD, "old2")])
    assert pairs_of(back, [("color", PERIOD, "c"), ("depth", PERIOD, "d")]) == [("c", "d")]
    assert back.stats.resets == 1 and back.stats.dropped["color"] == 2
    dup = StampSync(0.02)
    assert pairs_of(dup, [("depth", 0, "d"), ("depth", 0, "again"), ("color", 0, "c")]) == [("c", "d")]
    assert dup.stats.dropped["depth"] == 1


# ----------------------------------------------------------------------------------------------- on zenoh
def test_realsense2_camera_topics_give_a_view_from_the_aligned_depth():
    """Colour, aligned depth (16UC1 mm, 4 ms after colour) and the colour camera_info on camera/cam0/...; the
    unaligned depth/image_rect_raw (another size) is there too and is not read."""
    layout = CamerasSettings(layout="realsense2_camera").topics("cam0")
    with planner_and_driver_sessions() as (s, ps, ds):
        drv = Driver(ds, "cam0", realsense_keys("cam0"), RS_D)
        raw = np.full((36, 48), 2000, np.uint16)
        drv.extra.append(
            ("camera/cam0/depth/image_rect_raw", lambda k, t: encode_image(raw, "16UC1", t, "cam0_depth_optical_frame"))
        )
        with drv:
            got = request_views(ps, s.keys, ["cam0"], n=10, timeout=5.0, layouts={"cam0": layout})["cam0"]
    assert got.view is not None, got.error
    check_view(got.view, 10)
    assert got.sync.paired >= 10 and got.sync.nearest_s < 0.006 and not got.view.warnings


def test_orbbec_and_custom_32fc1_layouts_through_live_views(tmp_path):
    """vbm-calibrate --source cameras (live_views) reads the layouts from --config: an orbbec_camera camera
    (16UC1 mm) and a custom one in metres (32FC1, NaN invalid), one capture; neither has a token, so nothing is
    waited for."""
    from vbm.execution.cameras.source import live_views

    s = loopback_settings()
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        f"zenoh: {{endpoint: '{s.endpoint}'}}\n"
        "cameras:\n"
        "  layouts:\n"
        "    cam1: orbbec_camera\n"
        "    cam2: {color: '/rig/{name}/color/image_raw', depth: '/rig/{name}/depth_m/image', "
        "info: '/rig/{name}/color/camera_info'}\n"
    )
    custom = {
        "color": "rig/cam2/color/image_raw",
        "depth": "rig/cam2/depth_m/image",
        "info": "rig/cam2/color/camera_info",
    }
    ds = open_session(s, "robot")  # connects (and retries) until live_views listens
    try:
        with Driver(ds, "cam1", orbbec_keys("cam1"), OB_D), Driver(ds, "cam2", custom, [], "32FC1", -3 * MS):
            got = live_views(["cam1", "cam2"], 8, config=cfg, timeout_s=5.0, wait_s=5.0, progress=False)
    finally:
        ds.close()
    assert sorted(v.camera_id for v in got.views) == ["cam1", "cam2"], got.warnings
    for v in got.views:
        check_view(v, 8)
    assert got.time_s["wait_cameras"] < 0.5 and not any("liveliness" in w for w in got.warnings)


def test_cameras_map_source_reads_the_layouts_and_builds_the_map(tmp_path):
    """--map cameras: the calib file's camera, served by realsense2_camera in namespace rig, gives the map."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.execution.cameras.source import CamerasSource

    calib = tmp_path / "calib.yaml"
    save_calib(calib, {"cam0": CameraCalib(INTR, FLOOR_T)})
    cfg = Config(
        cameras={
            "calib": calib,
            "n_frames": 6,
            "view_timeout_s": 5.0,
            "layout": {"preset": "realsense2_camera", "namespace": "rig"},
        }
    )
    src = CamerasSource(config=cfg)
    with planner_and_driver_sessions() as (s, ps, ds):
        src.attach(ps, s.keys)
        assert "realsense2_camera" in src.label and "sync 20 ms" in src.label
        with Driver(ds, "cam0", realsense_keys("cam0", "rig"), RS_D):
            frame = src.capture()
    assert [f["camera"] for f in frame.frames] == ["cam0"] and frame.frames[0]["n_frames"] == 6
    h = frame.ortho.height[frame.ortho.known]
    assert h.size > 0 and abs(float(np.nanmax(h)) - 0.5) < 0.05  # the box's top, seen through the topics


def test_a_camera_whose_pairs_never_match_is_named_and_the_others_are_used(tmp_path):
    """cam3 stamps depth with another clock (1000 s off): no pair within the slop. The map source leaves it out
    with a warning naming it and the reason; cam0 still gives the map."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.execution.cameras.source import CamerasSource

    calib = tmp_path / "calib.yaml"
    save_calib(calib, {"cam0": CameraCalib(INTR, FLOOR_T), "cam3": CameraCalib(INTR, FLOOR_T)})
    cfg = Config(cameras={"calib": calib, "n_frames": 5, "view_timeout_s": 1.5, "layout": "realsense2_camera"})
    src = CamerasSource(config=cfg)
    with planner_and_driver_sessions() as (s, ps, ds):
        src.attach(ps, s.keys)
        good = Driver(ds, "cam0", realsense_keys("cam0"), RS_D)
        bad = Driver(ds, "cam3", realsense_keys("cam3"), RS_D, depth_offset_ns=1000 * 10**9)
        with good, bad:
            frame = src.capture()
    assert [f["camera"] for f in frame.frames] == ["cam0"]
    (w,) = [w for w in src.warnings if "cam3" in w]
    assert w.startswith("cam3: colour and depth never paired") and "cameras.sync_slop_s = 20 ms" in w, w
    assert re.search(r"the nearest 9\d\d\.\d s apart", w) and "left out" in w and "no view queryable" not in w


def test_a_camera_whose_calibration_disagrees_with_the_rig_is_left_out(tmp_path):
    """The calib file marks cam3 as disagreeing with the rest of the rig (the pose graph's min_agreement): the map
    source leaves it out and says so; a file where every camera disagrees is refused."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.execution.cameras.source import CamerasSource

    bad = {"quality": {"agrees": False, "agreement": 0.887, "sigma_translation_max_cm": 1.5}}
    calib = tmp_path / "calib.yaml"
    save_calib(calib, {"cam0": CameraCalib(INTR, FLOOR_T), "cam3": CameraCalib(INTR, FLOOR_T, extra=bad)})
    src = CamerasSource(config=Config(cameras={"calib": calib, "layout": "realsense2_camera"}))
    with planner_and_driver_sessions() as (s, ps, ds):
        src.attach(ps, s.keys)
        assert list(src.calib) == ["cam0"] and "cam3 left out (disagree with the rig)" in src.label
        save_calib(calib, {"cam3": CameraCalib(INTR, FLOOR_T, extra=bad)})
        with pytest.raises(ValueError, match="every camera disagrees"):
            CamerasSource(config=Config(cameras={"calib": calib})).attach(ps, s.keys)


def test_unpaired_frames_are_counted_and_warned_and_unaligned_depth_is_refused():
    layout = camera_layout("orbbec_camera")
    with planner_and_driver_sessions() as (s, ps, ds):
        with Driver(ds, "cam4", orbbec_keys("cam4"), OB_D, skip_depth=3):  # a third of the depth frames lost
            got = request_views(ps, s.keys, ["cam4"], n=8, timeout=5.0, layouts={"cam4": layout})["cam4"]
        assert got.view is not None, got.error
        assert got.sync.dropped["color"] >= 3 and got.sync.dropped["depth"] == 0
        assert any("colour and 0 depth frames had no partner" in w for w in got.view.warnings), got.view.warnings
        unaligned = CameraTopics(
            "camera/{name}/color/image_raw", "camera/{name}/depth/image_rect_raw", "camera/{name}/color/camera_info"
        )
        drv = Driver(ds, "cam5", realsense_keys("cam5"), RS_D)
        raw = np.full((36, 48), 2000, np.uint16)
        drv.extra.append(
            ("camera/cam5/depth/image_rect_raw", lambda k, t: encode_image(raw, "16UC1", t, "cam5_depth_optical_frame"))
        )
        with drv:
            bad = request_views(ps, s.keys, ["cam5"], n=4, timeout=3.0, layouts={"cam5": unaligned})["cam5"]
        assert bad.view is None and "depth must be registered to colour" in bad.error and "align_depth" in bad.error
        assert bad.sync is not None and bad.sync.paired >= 1
        # a layout that is not the driver's: the silent keys are named
        wrong = request_views(ps, s.keys, ["cam6"], n=2, timeout=0.5, layouts={"cam6": layout})["cam6"]
    assert wrong.error.startswith("cam6: no camera_info, colour, depth on cam6/color/camera_info, ")
    assert "(layout orbbec_camera)" in wrong.error


def test_a_camera_server_can_publish_its_preview_in_a_drivers_layout():
    """CameraServer(topics=...): the preview on realsense2_camera's keys (a stand-in for the driver)."""
    from vbm.common.camera import RGBDFrame
    from vbm.execution.cameras.link import CameraServer

    class Still:
        id, intrinsics = "cam0", INTR

        def frames(self, n):
            depth, rgb = scene()
            for k in range(n):
                yield RGBDFrame("cam0", 1.0 + k / 30, rgb, depth)

        def close(self):
            pass

    got: dict[str, list] = {t: [] for t in ("color", "depth", "info")}
    with planner_and_driver_sessions() as (s, ps, ds):
        for t, key in realsense_keys("cam0").items():
            ps.declare_subscriber(key, lambda smp, t=t: got[t].append(smp.payload.to_bytes()))
        layout = camera_layout("realsense2_camera")
        with CameraServer(ds, s.keys, Still(), preview_hz=50.0, depth_encoding="16UC1", topics=layout):
            deadline = time.perf_counter() + 5.0
            while not all(got.values()) and time.perf_counter() < deadline:
                time.sleep(0.02)
    assert all(got.values()), {t: len(v) for t, v in got.items()}
    depth, enc, _ = decode_image(got["depth"][0], "cam0")
    assert enc == "16UC1" and depth[5, 5] == 2000


def test_simulated_cameras_stand_in_for_the_realsense_driver(tmp_path):
    """``vbm-robot --sim --cameras N --layout realsense2_camera``: every frame on the driver's topics (16UC1 depth,
    the lens in CameraInfo), no view queryable, no token; ``--map cameras`` with that layout averages them."""
    from vbm.execution.cameras.link import cameras_alive
    from vbm.execution.cameras.source import live_views
    from vbm.sim.rig.cameras import serve_rig
    from vbm.sim.rig.render import RigConfig
    from vbm.sim.robot.server import SimRobotServer
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg_file = tmp_path / "rig.yaml"
    cfg_file.write_text(f"zenoh: {{endpoint: '{ep}'}}\ncameras: {{layout: realsense2_camera}}\n")
    zs = ZenohSettings(endpoint=ep)
    started: dict = {}

    def robot():  # after the planner side listens
        rs = open_session(zs.model_copy(update={"mode": "client"}), "robot")
        server = SimRobotServer(rs, zs.keys)
        server.load(sample_scene(SceneConfig(), 3))
        started.update(rs=rs, server=server.start())
        rig = RigConfig(width=160, height=120, k1=-0.05, k2=0.06)
        layout = camera_layout("realsense2_camera")
        started["cams"] = serve_rig(rs, zs.keys, server, 2, rig, driver=True, topics=layout, depth_encoding="16UC1")

    timer = threading.Timer(0.5, robot)
    timer.start()
    try:
        got = live_views(["cam0", "cam1"], 10, config=cfg_file, timeout_s=20, progress=False)
        assert [(v.camera_id, v.n_frames) for v in got.views] == [("cam0", 10), ("cam1", 10)], got.warnings
        assert all(v.intrinsics.d[:2] == (-0.05, 0.06) for v in got.views)  # the lens, from CameraInfo
        ps = open_session(zs, "planner")  # listening again: the cameras reconnect
        seen: list = []
        sub = ps.declare_subscriber("camera/cam0/aligned_depth_to_color/image_raw", seen.append)
        try:
            deadline = time.monotonic() + 10
            while not seen and time.monotonic() < deadline:
                time.sleep(0.05)
            assert seen, "the driver stand-in streams its depth on the realsense2_camera key"
            assert cameras_alive(ps, zs.keys, 0.5) == set()  # a driver holds no token
            assert [r for r in ps.get(f"{zs.keys.cam_view('cam0')}?n=2", timeout=1.0) if r.ok is not None] == []
        finally:
            sub.undeclare()
            ps.close()
    finally:
        timer.join()
        for c in started.get("cams", []):
            c.stop()
        if "server" in started:
            started["server"].stop()
            started["rs"].close()


def test_live_views_hear_the_robots_pose_for_align_robot(tmp_path):
    """``vbm-calibrate --source cameras --align-robot`` without ``--robot-pose``: the pose the robot publishes
    during the capture comes back with the views; a malformed one is skipped with a warning; none is a warning."""
    from vbm.calib.cli import _live_robot_pose
    from vbm.execution.cameras.source import live_views
    from vbm.execution.messages import RobotPose

    s = loopback_settings()
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(f"zenoh: {{endpoint: '{s.endpoint}'}}\ncameras:\n  layouts:\n    cam1: orbbec_camera\n")
    stop = threading.Event()

    def robot(session, payloads):
        while not stop.is_set():
            for p in payloads:
                session.put(s.keys.pose, p)
            time.sleep(0.05)

    good = RobotPose(0.4, -1.1, 0.5, frame_id=s.keys.world_frame).encode()
    runs = {}
    for name, payloads in (("good", [b"not a pose", good]), ("none", [])):
        ds = open_session(s, "robot")
        t = threading.Thread(target=robot, args=(ds, payloads), daemon=True)
        stop.clear()
        t.start()
        try:
            with Driver(ds, "cam1", orbbec_keys("cam1"), OB_D):
                runs[name] = live_views(["cam1"], 4, config=cfg, timeout_s=5.0, wait_s=1.0, progress=False,
                                        robot_pose=True)  # fmt: skip
        finally:
            stop.set()
            t.join()
            ds.close()
    got = runs["good"]
    assert got.robot_pose == pytest.approx((0.4, -1.1, 0.5)) and len(got.views) == 1
    assert sum("bad robot pose message skipped" in w for w in got.warnings) == 1
    assert runs["none"].robot_pose is None and any("no robot pose on" in w for w in runs["none"].warnings)

    @dataclass
    class Job:
        align: bool = True
        robot_poses: tuple = ()

    msgs = []
    job = _live_robot_pose(got, Job(), msgs)
    assert job.robot_poses == (got.robot_pose,) and "the robot reports x 0.400 y -1.100 m" in msgs[0]
    with pytest.raises(ValueError, match="no robot pose on .* give its pose: --robot-pose"):
        _live_robot_pose(runs["none"], Job(), msgs)
