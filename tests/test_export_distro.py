"""vbm-replay --export-ros2 DIR --distro humble|jazzy: the bag each distro's rosbag2 writes, read back with rosbags.

The metadata layouts checked here are rosbag2's own (github.com/ros2/rosbag2):
humble: rosbag2_storage/include/rosbag2_storage/bag_metadata.hpp ``int version = 5``, metadata_io.cpp decodes
``offered_qos_profiles`` with ``as<std::string>()``, rosbag2_transport/src/rosbag2_transport/qos.cpp reads the
enums with ``as<int>()``; jazzy: ``int version = 9``, yaml.hpp decodes a list for version >= 9 and a string for
4..8, qos.cpp detects integer or named enums. :func:`humble_reads` and :func:`jazzy_reads` are those decoders,
line for line, over the parsed YAML.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from vbm.logs.export_ros2 import METADATA_VERSION, distro_typestore
from vbm.logs.replay_cli import app

T0 = 1_700_000_000_000_000_000
D_RECORDED = [-0.05, 0.06, 0.001, -0.002, 0.0]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A small recording of this stack: a camera frame (with distortion), poses, tf, JSON, one broken image."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from vbm.logs.recorder import McapRecorder

    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    K = np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]])
    depth = np.full((48, 64), 1.25, np.float32)
    rgb = np.arange(48 * 64 * 3, dtype=np.uint32).astype(np.uint8).reshape(48, 64, 3)
    T = np.eye(4)
    T[:3, 3] = (0.5, -1.0, 2.6)
    with McapRecorder(path, {"run": {"planner": "vbm"}}) as rec:
        rec.camera_frame({"camera": "cam0", "rgb": rgb, "depth": depth, "K": K, "T_world_camera": T}, T0)
        cal = CameraCalibration(frame_id="cam1_color_optical_frame", width=64, height=48, distortion_model="plumb_bob")
        cal.timestamp.seconds, cal.timestamp.nanos = 1_700_000_000, 5
        cal.D.extend(D_RECORDED)
        cal.K.extend(K.reshape(-1).tolist())
        rec.proto("/cams/cam1/calibration", cal, T0)
        rec.pose("/robot/pose", (1.0, 2.0, 0.5), T0 + 1)
        rec.base_transform((1.0, 2.0, 0.5), T0 + 1)
        rec.json("/vbm/decision", {"episode": 0, "chosen": [1.0, 2.0, 0.5]}, T0 + 2)
        broken = RawImage(frame_id="cam0", width=64, height=48, encoding="rgb8", step=192, data=b"\x00" * 10)
        rec.proto("/cams/cam0/color", broken, T0 + 3)  # data shorter than height x step: skipped, counted
    return path


def _export(recording: Path, out: Path, *args: str):
    res = CliRunner().invoke(app, [str(recording), "--export-ros2", str(out), *args])
    return res


def _info(out: Path) -> dict:
    return yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


# ----------------------------------------------------------------- rosbag2's metadata decoders, per distro
def _int(v) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"bad conversion to int: {v!r}")
    return v


def _str(v) -> str:
    """yaml-cpp's ``as<std::string>()``: any scalar; a list or a map is a bad conversion."""
    if isinstance(v, (list, dict)):
        raise TypeError(f"bad conversion to std::string: {type(v).__name__}")
    return "" if v is None else str(v)


def _qos_humble(text: str) -> list[dict]:
    """rosbag2_transport (humble) ``convert<Rosbag2QoS>::decode``: the enums with ``as<int>()``."""
    out = []
    for q in yaml.safe_load(text) or []:
        for key in ("history", "reliability", "durability", "liveliness", "depth"):
            _int(q[key])
        for key in ("deadline", "lifespan", "liveliness_lease_duration"):
            _int(q[key]["sec"]), _int(q[key]["nsec"])
        assert isinstance(q["avoid_ros_namespace_conventions"], bool)
        out.append(q)
    return out


def humble_reads(info: dict) -> list[dict]:
    """rosbag2_storage (humble) metadata_io.cpp ``convert<BagMetadata>::decode``, then the player's QoS parse."""
    version = _int(info["version"])
    _str(info["storage_identifier"])
    _int(info["duration"]["nanoseconds"]), _int(info["starting_time"]["nanoseconds_since_epoch"])
    _int(info["message_count"])
    profiles = []
    for t in info["topics_with_message_count"]:
        m = t["topic_metadata"]
        _str(m["name"]), _str(m["type"]), _str(m["serialization_format"])
        if version >= 4:
            profiles.append(_qos_humble(_str(m["offered_qos_profiles"])))
        _int(t["message_count"])
    [_str(p) for p in info["relative_file_paths"]]
    if version >= 3:
        _str(info["compression_format"]), _str(info["compression_mode"])
    if version >= 5:
        for f in info["files"]:
            _str(f["path"]), _int(f["message_count"]), _int(f["duration"]["nanoseconds"])
    return profiles


def jazzy_reads(info: dict) -> list[dict]:
    """rosbag2_storage (jazzy) yaml.hpp ``convert<BagMetadata>::decode`` with qos.cpp's enum auto-detection."""
    version = _int(info["version"])
    profiles = []
    for t in info["topics_with_message_count"]:
        m = t["topic_metadata"]
        if version >= 9:
            qos = m["offered_qos_profiles"]
            if not isinstance(qos, list):
                raise TypeError("offered_qos_profiles is not a sequence")
        elif version >= 4:
            qos = yaml.safe_load(_str(m["offered_qos_profiles"])) or []
        for q in qos:  # integers (<= 8) or the rmw names (9)
            assert isinstance(q["history"], (int, str)) and isinstance(q["reliability"], type(q["history"]))
        profiles.append(qos)
        if version >= 7:
            _str(m["type_description_hash"])
    if version >= 6:
        assert info["custom_data"] is None or isinstance(info["custom_data"], dict)
    if version >= 8:
        _str(info["ros_distro"])
    return profiles


# ------------------------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_each_distro_gets_its_rosbag2_layout_and_definitions(recording, tmp_path, distro):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    out = tmp_path / f"bag_{distro}"
    res = _export(recording, out, "--distro", distro)
    assert res.exit_code == 0, res.output
    version = METADATA_VERSION[distro]
    assert f"rosbag2 metadata version {version} for ROS 2 {distro}" in res.output and "(1 skipped)" in res.output
    assert sorted(p.name for p in out.iterdir()) == sorted(["metadata.yaml", f"{out.name}_0.mcap"])
    info = _info(out)
    assert info["version"] == version and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == [f"{out.name}_0.mcap"] and info["files"][0]["message_count"] == 10
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    ts = distro_typestore(distro)
    tf_static = topics["/tf_static"]["topic_metadata"]["offered_qos_profiles"]
    if distro == "humble":  # exactly the keys Humble's rosbag2 writes; QoS one string, enums as integers
        assert version == 5 and not {"custom_data", "ros_distro"} & set(info)
        assert all(set(t["topic_metadata"]) == {"name", "type", "serialization_format", "offered_qos_profiles"}
                   for t in topics.values())  # fmt: skip
        assert isinstance(tf_static, str) and yaml.safe_load(tf_static)[0]["durability"] == 1  # transient local
        assert humble_reads(info)[0][0]["reliability"] == 1
    else:
        assert version == 9 and info["ros_distro"] == "jazzy" and info["custom_data"] is None
        assert tf_static[0]["durability"] == "transient_local" and tf_static[0]["history"] == "unknown"
        for t in topics.values():
            m = t["topic_metadata"]
            assert m["type_description_hash"] == ts.hash_rihs01(m["type"]) and m["type_description_hash"]
    assert jazzy_reads(info)  # Jazzy reads both layouts

    with open(out / f"{out.name}_0.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        for s in summary.schemas.values():  # the distro's own message definitions
            assert s.encoding == "ros2msg" and s.data.decode() == ts.generate_msgdef(s.name, ros_version=2)[0]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for c in summary.channels.values():
            assert c.message_encoding == "cdr"
            keys = {"offered_qos_profiles"} | ({"topic_type_hash"} if distro == "jazzy" else set())
            assert set(c.metadata) == keys
    if distro == "humble":
        assert meta == {"rosbag2": {"ROS_DISTRO": "humble"}}
    else:
        assert yaml.safe_load(meta["rosbag2"]["serialized_metadata"]) == info

    got: dict[str, list] = {}
    with AnyReader([out], default_typestore=ts) as reader:
        for conn in reader.connections:
            assert conn.msgdef.data == ts.generate_msgdef(conn.msgtype, ros_version=2)[0]
        for conn, t, raw in reader.messages():
            got.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype), conn.msgtype))
    assert {k: v[0][2] for k, v in got.items()} == {
        "/vbm/config": "std_msgs/msg/String",
        "/cams/cam0/color": "sensor_msgs/msg/Image",
        "/cams/cam0/depth": "sensor_msgs/msg/Image",
        "/cams/cam0/calibration": "sensor_msgs/msg/CameraInfo",
        "/cams/cam1/calibration": "sensor_msgs/msg/CameraInfo",
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/vbm/cams/cam0": "std_msgs/msg/String",
        "/robot/pose": "geometry_msgs/msg/PoseStamped",
        "/tf": "tf2_msgs/msg/TFMessage",
        "/vbm/decision": "std_msgs/msg/String",
    }
    depth = got["/cams/cam0/depth"][0][1]
    assert depth.encoding == "32FC1" and (depth.width, depth.height, depth.step) == (64, 48, 256)
    assert np.all(np.frombuffer(depth.data.tobytes(), "<f4") == np.float32(1.25))
    assert depth.header.stamp.sec == T0 // 10**9 and depth.header.frame_id.startswith("cam0")
    color = got["/cams/cam0/color"]
    assert len(color) == 1 and color[0][1].data.tobytes()[:6] == bytes([0, 1, 2, 3, 4, 5])  # the broken one left out
    info1 = got["/cams/cam1/calibration"][0][1]
    assert info1.distortion_model == "plumb_bob" and list(info1.d) == D_RECORDED  # D kept
    assert list(info1.p) == [500.0, 0, 31.5, 0, 0, 500.0, 23.5, 0, 0, 0, 1, 0] and list(info1.r)[::4] == [1, 1, 1]
    pose = got["/robot/pose"][0][1].pose
    assert (pose.position.x, pose.position.y) == (1.0, 2.0) and pose.orientation.z == pytest.approx(np.sin(0.25))
    cam_tf = got["/tf_static"][0][1].transforms[0]
    assert (cam_tf.header.frame_id, cam_tf.transform.translation.z) == ("map", 2.6)
    assert "chosen" in got["/vbm/decision"][0][1].data


def test_default_is_humble_and_a_jazzy_bag_is_what_humble_cannot_read(recording, tmp_path):
    """The default bag is Humble's version 5; a version 9 bag fails Humble's decoder (the bug of issue 26)."""
    res = _export(recording, tmp_path / "bag")
    assert res.exit_code == 0 and "version 5 for ROS 2 humble" in res.output
    assert _info(tmp_path / "bag")["version"] == 5
    assert _export(recording, tmp_path / "jz", "--distro", "jazzy").exit_code == 0
    with pytest.raises(TypeError, match="std::string"):
        humble_reads(_info(tmp_path / "jz"))


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--distro", "iron"], "--distro must be one of humble, jazzy"),
        (["--distro", "jazzy", "--check"], "--check applies to a replay"),
    ],
)
def test_bad_distro_is_one_line(recording, tmp_path, args, needle):
    res = _export(recording, tmp_path / "bag", *args)
    assert res.exit_code == 2 and needle in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "bag").exists()
    alone = CliRunner().invoke(app, [str(recording), "--distro", "jazzy"])
    assert alone.exit_code == 2 and "--distro applies to --export-ros2" in alone.output


def test_unwritable_export_folders_are_one_line_errors(recording, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out, needle in [
        (Path("/proc/x"), "cannot create the folder /proc/x"),
        (afile / "bag", f"{afile} is not a folder"),
        (afile, "exists; give a new directory"),
    ]:
        res = _export(recording, out)
        assert res.exit_code == 2 and needle in res.output and len(res.output.strip().splitlines()) == 1, res.output
    # as a user sees it: one line on stderr, no traceback
    cmd = [sys.executable, "-m", "vbm.logs.replay_cli", str(recording), "--export-ros2", "/proc/x"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == "", proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "error: --export-ros2: cannot create the folder /proc/x: No such file or directory"
    ]
