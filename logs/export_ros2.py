"""A recording in the ROS 2 profile: ``vbm-replay FILE --export-ros2 OUT`` writes a rosbag2 (MCAP storage,
``ros2msg`` schemas, ``cdr`` messages) that rosbags' ``AnyReader`` and ``ros2 bag play`` open.

What is converted (topic names kept; log times kept, header stamps from the recorded messages):

==============================================  ============================================
recorded (foxglove protobuf / JSON)             ROS 2
==============================================  ============================================
``foxglove.RawImage`` (ortho maps, cameras)     ``sensor_msgs/msg/Image``
``foxglove.CameraCalibration``                  ``sensor_msgs/msg/CameraInfo``
``foxglove.PoseInFrame`` (robot, goal, choice)  ``geometry_msgs/msg/PoseStamped``
``foxglove.FrameTransform`` (``/tf``, static)   ``tf2_msgs/msg/TFMessage``
JSON channels (config, decisions, statuses)     ``std_msgs/msg/String`` (the JSON text)
==============================================  ============================================

Other channels (``/ortho/grid``, pose arrays, logs) have no plain ROS 2 twin here and are counted as
skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vbm.common.camera import Intrinsics
from vbm.common.rosmsg import (
    CAMERA_INFO,
    IMAGE,
    POSE_STAMPED,
    TF_MESSAGE,
    encode_camera_info,
    encode_image,
    encode_pose_stamped,
    encode_tf,
    typestore,
)

_DTYPES = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "mono8": (np.uint8, 1), "32FC1": (np.float32, 1)}
_DTYPES |= {"16UC1": (np.uint16, 1), "mono16": (np.uint16, 1)}


def _stamp(ts) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _convert(schema: str, msg) -> tuple[str, bytes] | None:
    """A decoded foxglove message -> (ROS 2 type, CDR bytes), or None when it has no twin here."""
    if schema == "foxglove.RawImage":
        dtype, ch = _DTYPES[msg.encoding]
        a = np.frombuffer(msg.data, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
        a = a.reshape((msg.height, msg.width, ch) if ch > 1 else (msg.height, msg.width))
        enc = "mono8" if msg.encoding == "mono8" else msg.encoding
        return IMAGE, encode_image(a, enc, _stamp(msg.timestamp), msg.frame_id)
    if schema == "foxglove.CameraCalibration":
        k = list(msg.K)
        intr = Intrinsics(int(msg.width), int(msg.height), k[0], k[4], k[2], k[5])
        return CAMERA_INFO, encode_camera_info(intr, _stamp(msg.timestamp), msg.frame_id)
    if schema == "foxglove.PoseInFrame":
        q = msg.pose.orientation
        yaw = float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))
        pose = (msg.pose.position.x, msg.pose.position.y, yaw)
        return POSE_STAMPED, encode_pose_stamped(pose, _stamp(msg.timestamp), msg.frame_id)
    if schema == "foxglove.FrameTransform":
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        r, t = msg.rotation, msg.translation
        T[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
        T[:3, 3] = (t.x, t.y, t.z)
        return TF_MESSAGE, encode_tf(msg.parent_frame_id, msg.child_frame_id, T, _stamp(msg.timestamp))
    return None


def export_ros2(src: Path | str, out: Path | str) -> dict:
    """Write ``src`` (a vbm-run recording) as a rosbag2 directory ``out`` (see module doc).

    Returns:
        {"messages": written, "skipped": {topic: count}, "topics": {topic: ROS 2 type}}.
    Raises:
        ValueError: ``out`` exists, or ``src`` is not a readable MCAP file.
    """
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from rosbags.rosbag2 import StoragePlugin, Writer

    out = Path(out)
    if out.exists():
        raise ValueError(f"--export-ros2: {out} exists; give a new directory")
    try:  # fail with one line before any work when the folder cannot be made (e.g. under /proc)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.mkdir()
        out.rmdir()
    except OSError as exc:
        raise ValueError(f"--export-ros2: cannot create the folder {out}: {exc.strerror or exc}") from None
    ts = typestore()
    string = ts.types["std_msgs/msg/String"]
    conns: dict[str, object] = {}
    topics: dict[str, str] = {}
    skipped: dict[str, int] = {}
    n = 0
    protobuf = DecoderFactory()
    decoders: dict[int, object] = {}
    try:
        with open(src, "rb") as f, Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
                if channel.message_encoding == "json":
                    kind = "std_msgs/msg/String"
                    data = bytes(ts.serialize_cdr(string(data=message.data.decode()), kind))
                elif channel.message_encoding == "protobuf" and schema is not None:
                    if schema.id not in decoders:
                        decoders[schema.id] = protobuf.decoder_for("protobuf", schema)
                    got = _convert(schema.name, decoders[schema.id](message.data))
                    if got is None:
                        skipped[channel.topic] = skipped.get(channel.topic, 0) + 1
                        continue
                    kind, data = got
                else:
                    skipped[channel.topic] = skipped.get(channel.topic, 0) + 1
                    continue
                if channel.topic not in conns:
                    conns[channel.topic] = w.add_connection(channel.topic, kind, typestore=ts)
                    topics[channel.topic] = kind
                w.write(conns[channel.topic], message.log_time, data)
                n += 1
    except OSError as exc:  # the bag cannot be written (disk full, permissions)
        import shutil

        shutil.rmtree(out, ignore_errors=True)  # no half-written bag
        raise ValueError(f"--export-ros2: cannot write {out}: {exc.strerror or exc}") from None
    except Exception as exc:  # noqa: BLE001 - McapError, a CRC or decompression error, bad message data ...
        import shutil

        shutil.rmtree(out, ignore_errors=True)  # no half-written bag
        what = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        raise ValueError(
            f"--export-ros2: {src} cannot be read to the end ({what}); "
            "vbm-replay FILE --repair OUT first keeps every readable record"
        ) from None
    return {"messages": n, "skipped": skipped, "topics": topics}
