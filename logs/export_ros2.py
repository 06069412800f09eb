r"""A recording in the ROS 2 profile: ``vbm-replay FILE --export-ros2 OUT [--distro humble|jazzy]`` writes a
rosbag2 (MCAP storage, ``ros2msg`` schemas, ``cdr`` messages) laid out as that distro's rosbag2 writes it, so its
``ros2 bag info`` / ``ros2 bag play`` open it, and rosbags' ``AnyReader`` reads it.

Per distro (read from ros2/rosbag2, branches ``humble`` and ``jazzy``):

=========================  ============================================  ===========================================
\                          humble (rosbag2 0.15)                         jazzy (rosbag2 0.26)
=========================  ============================================  ===========================================
metadata.yaml ``version``  5 (``bag_metadata.hpp``: ``version = 5``)     9 (``version = 9``, since rosbag2 #1476)
``offered_qos_profiles``   one YAML *string*, enums as integers          a YAML *list*, enums as names (``reliable``)
                           (``rosbag2_transport/src/.../qos.cpp``)        (``rosbag2_storage/src/.../qos.cpp``)
other keys                 none (no type hashes, custom data, distro)    ``type_description_hash`` (RIHS01),
                                                                         ``custom_data``, ``ros_distro: jazzy``
MCAP ``rosbag2`` metadata  ``{ROS_DISTRO: humble}``                      ``{serialized_metadata: <the YAML>}``
MCAP channel metadata      ``offered_qos_profiles``                      the same and ``topic_type_hash``
message definitions        rosbags' ``Stores.ROS2_HUMBLE`` typestore     ``Stores.ROS2_JAZZY``
=========================  ============================================  ===========================================

Humble's reader takes ``offered_qos_profiles`` as a string (``node[...].as<std::string>()``), so a version 9 bag
(a list there) fails in Humble with "Exception on parsing info file"; Jazzy reads both layouts (it decodes
version >= 4 strings and detects integer or named enums). Hence the default, ``humble``: the one bag every
distro from Humble on opens. ``jazzy`` writes what Jazzy's own recorder writes (type hashes included), which
Humble cannot open.

Offered QoS (what ``ros2 bag play`` offers again): every topic as recorded from a reliable, volatile publisher;
``/tf_static`` transient-local, as tf2's static broadcaster offers it, so late subscribers still get the rig's
frames. Durations are ``RMW_DURATION_INFINITE`` and history ``unknown``, as rosbag2 records discovered publishers.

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

Images are copied byte for byte (the recorder writes little-endian rows); camera calibrations keep their
distortion model and ``D``; poses and transforms keep their full quaternion. Other channels (``/ortho/grid``, pose
arrays, logs) have no plain ROS 2 twin here and are counted as skipped, as are messages that do not decode.
"""

from __future__ import annotations

import shutil
from functools import lru_cache
from pathlib import Path

import numpy as np

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
STRING = "std_msgs/msg/String"

DISTROS = ("humble", "jazzy")
DEFAULT_DISTRO = "humble"  # the layout every distro from Humble on reads (module doc)
# metadata.yaml ``version`` each distro's rosbag2 writes: rosbag2_storage/include/rosbag2_storage/bag_metadata.hpp,
# ``int version = 5`` on branch humble (since "Metadata per file info", #870), 9 on jazzy (#1476)
METADATA_VERSION = {"humble": 5, "jazzy": 9}
LATCHED_TOPICS = ("/tf_static",)  # offered transient-local (tf2_ros' static broadcaster QoS)
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE, as rosbag2 stores it


@lru_cache(maxsize=2)
def distro_typestore(distro: str):
    """rosbags' typestore of ``distro``'s message definitions (``Stores.ROS2_HUMBLE`` / ``Stores.ROS2_JAZZY``)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore({"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}[check_distro(distro)])


def check_distro(distro: str) -> str:
    """``distro`` if this export knows its rosbag2 layout; else ValueError (one line naming ``--distro``)."""
    if distro not in DISTROS:
        raise ValueError(f"--distro must be one of {', '.join(DISTROS)} (the ROS 2 that reads the bag), got {distro!r}")
    return distro


def offered_qos(topic: str, distro: str) -> list[dict]:
    """The offered QoS profiles stored for ``topic``: one reliable publisher, volatile (``/tf_static``:
    transient-local), in ``distro``'s encoding: rmw enum values (humble, metadata version 5) or their names
    (jazzy, version 9; ``rmw_qos_*_policy_to_str``). History ``unknown`` / depth 0 and infinite durations are what
    rosbag2 stores for a discovered publisher; ``ros2 bag play`` resets history to keep-last on playback."""
    latched = topic in LATCHED_TOPICS
    if check_distro(distro) == "humble":  # rmw_qos_*_policy_t: HISTORY_UNKNOWN 3, RELIABLE 1, TRANSIENT_LOCAL 1,
        history, reliability, durability, liveliness = 3, 1, (1 if latched else 2), 1  # VOLATILE 2, AUTOMATIC 1
    else:
        history, reliability, liveliness = "unknown", "reliable", "automatic"
        durability = "transient_local" if latched else "volatile"
    return [
        {
            "history": history,
            "depth": 0,
            "reliability": reliability,
            "durability": durability,
            "deadline": dict(_INFINITE),
            "lifespan": dict(_INFINITE),
            "liveliness": liveliness,
            "liveliness_lease_duration": dict(_INFINITE),
            "avoid_ros_namespace_conventions": False,
        }
    ]


def _yaml(obj) -> str:
    import yaml

    return yaml.safe_dump(obj, sort_keys=False, default_flow_style=False, width=1_000_000)


def _header(stamp, frame_id: str, T):
    """A ``std_msgs/Header`` from a foxglove ``timestamp`` (seconds, nanos) with the typestore's types ``T``."""
    time = T["builtin_interfaces/msg/Time"](sec=int(stamp.seconds), nanosec=int(stamp.nanos))
    return T["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def _convert(schema: str, msg, ts) -> tuple[str, bytes] | None:
    """A decoded foxglove message -> (ROS 2 type, CDR bytes) with typestore ``ts``, or None when it has no twin.

    Raises:
        ValueError: a message that is malformed for its type (e.g. image data shorter than height x step).
    """
    T = ts.types
    if schema == "foxglove.RawImage":
        h, w, data = int(msg.height), int(msg.width), np.frombuffer(msg.data, dtype=np.uint8)
        step = int(msg.step) or (len(data) // h if h else 0)
        if h <= 0 or w <= 0 or step <= 0 or len(data) != h * step:
            raise ValueError(f"image {w} x {h}, step {msg.step}, with {len(data)} bytes")
        out = T[IMAGE](
            header=_header(msg.timestamp, msg.frame_id, T),
            height=h,
            width=w,
            encoding=msg.encoding,
            is_bigendian=0,
            step=step,
            data=data,
        )
        return IMAGE, bytes(ts.serialize_cdr(out, IMAGE))
    if schema == "foxglove.CameraCalibration":
        K = np.asarray(msg.K, dtype=np.float64)
        if K.shape != (9,):
            raise ValueError(f"camera calibration K has {K.size} values, not 9")
        R = np.asarray(msg.R, dtype=np.float64) if len(msg.R) else np.eye(3).reshape(-1)
        P = np.asarray(msg.P, dtype=np.float64) if len(msg.P) else np.hstack([K.reshape(3, 3), np.zeros((3, 1))])
        if R.size != 9 or P.size != 12:
            raise ValueError(f"camera calibration R / P have {R.size} / {P.size} values, not 9 / 12")
        model = msg.distortion_model or "plumb_bob"
        D = np.asarray(msg.D, dtype=np.float64)
        if not D.size:  # no distortion recorded: the model's zero coefficients
            D = np.zeros({"rational_polynomial": 8, "equidistant": 4}.get(model, 5))
        out = T[CAMERA_INFO](
            header=_header(msg.timestamp, msg.frame_id, T),
            height=int(msg.height),
            width=int(msg.width),
            distortion_model=model,
            d=D,
            k=K,
            r=R.reshape(-1),
            p=P.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        return CAMERA_INFO, bytes(ts.serialize_cdr(out, CAMERA_INFO))
    if schema == "foxglove.PoseInFrame":
        p, q = msg.pose.position, msg.pose.orientation
        out = T[POSE_STAMPED](
            header=_header(msg.timestamp, msg.frame_id, T),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(p.x), y=float(p.y), z=float(p.z)),
                orientation=T["geometry_msgs/msg/Quaternion"](x=float(q.x), y=float(q.y), z=float(q.z), w=float(q.w)),
            ),
        )
        return POSE_STAMPED, bytes(ts.serialize_cdr(out, POSE_STAMPED))
    if schema == "foxglove.FrameTransform":
        t, r = msg.translation, msg.rotation
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=_header(msg.timestamp, msg.parent_frame_id, T),
            child_frame_id=msg.child_frame_id,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(t.x), y=float(t.y), z=float(t.z)),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(r.x), y=float(r.y), z=float(r.z), w=float(r.w)),
            ),
        )
        return TF_MESSAGE, bytes(ts.serialize_cdr(T[TF_MESSAGE](transforms=[tf]), TF_MESSAGE))
    return None


def _check_out(out: Path) -> None:
    """Fail with one line before any work when ``out`` exists or cannot be made (under /proc, below a file)."""
    if out.exists() or out.is_symlink():
        raise ValueError(f"--export-ros2: {out} exists; give a new directory")
    above = out.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if above.exists() and not above.is_dir():
        raise ValueError(f"--export-ros2: cannot create the folder {out}: {above} is not a folder")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.mkdir()
        out.rmdir()
    except OSError as exc:
        raise ValueError(f"--export-ros2: cannot create the folder {out}: {exc.strerror or exc}") from None


def bag_metadata(distro: str, file_name: str, topics: list[dict], t0: int | None, t1: int | None) -> dict:
    """``rosbag2_bagfile_information`` as ``distro``'s rosbag2 writes it (the keys in its order: yaml.hpp /
    metadata_io.cpp ``convert<BagMetadata>::encode``).

    Args:
        topics: ``[{"name", "type", "qos" (list of dicts), "hash" (RIHS01), "count"}]`` in the order of the bag.
        t0, t1: the first and last log time, ns since the epoch (None: no message).
    """
    version = METADATA_VERSION[check_distro(distro)]
    start, duration = (0, 0) if t0 is None else (int(t0), int(t1) - int(t0))
    count = sum(t["count"] for t in topics)

    def topic(t: dict) -> dict:
        meta = {"name": t["name"], "type": t["type"], "serialization_format": "cdr"}
        meta["offered_qos_profiles"] = t["qos"] if version >= 9 else _yaml(t["qos"]).strip()
        if version >= 7:
            meta["type_description_hash"] = t["hash"]
        return {"topic_metadata": meta, "message_count": t["count"]}

    info = {
        "version": version,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [topic(t) for t in topics],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [
            {
                "path": file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }
        ],
    }
    if version >= 6:
        info["custom_data"] = None  # yaml-cpp writes an empty map as ~
    if version >= 8:
        info["ros_distro"] = distro
    return info


class Ros2BagWriter:
    """A rosbag2 directory being written in ``distro``'s layout (module doc): ``out/<name of out>_0.mcap`` (as
    ``ros2 bag record -s mcap`` names it) and, on :meth:`close`, ``out/metadata.yaml``.

    Messages are CDR bytes of types in ``distro``'s typestore; one type per topic.
    """

    def __init__(self, out: Path, distro: str = DEFAULT_DISTRO):
        from mcap.writer import CompressionType, Writer

        self.distro = check_distro(distro)
        self.ts = distro_typestore(distro)
        self.out = Path(out)
        self.name = f"{self.out.name}_0.mcap"
        self.topics: dict[str, dict] = {}  # topic -> {"name", "type", "qos", "hash", "count", "channel"}
        self._schemas: dict[str, int] = {}
        self._t0 = self._t1 = None
        self.out.mkdir(parents=True)
        self._f = open(self.out / self.name, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library=f"vbm-replay --export-ros2 (rosbag2 {distro} layout)")
        if distro == "humble":  # rosbag2_storage_mcap (humble) writes it when it opens the file
            self._w.add_metadata("rosbag2", {"ROS_DISTRO": distro})

    def _topic(self, topic: str, kind: str) -> dict:
        if kind not in self._schemas:
            msgdef, _ = self.ts.generate_msgdef(kind, ros_version=2)
            self._schemas[kind] = self._w.register_schema(kind, "ros2msg", msgdef.encode())
        qos = offered_qos(topic, self.distro)
        t = {"name": topic, "type": kind, "qos": qos, "hash": self.ts.hash_rihs01(kind), "count": 0}
        meta = {"offered_qos_profiles": _yaml(qos)}
        if self.distro == "jazzy":
            meta["topic_type_hash"] = t["hash"]
        t["channel"] = self._w.register_channel(topic, "cdr", self._schemas[kind], meta)
        self.topics[topic] = t
        return t

    def write(self, topic: str, kind: str, data: bytes, log_time_ns: int) -> bool:
        """Add one message; False (nothing written) when ``topic`` already carries another type."""
        t = self.topics.get(topic) or self._topic(topic, kind)
        if t["type"] != kind:
            return False
        stamp = int(log_time_ns)
        self._w.add_message(t["channel"], log_time=stamp, data=data, publish_time=stamp, sequence=0)
        t["count"] += 1
        self._t0 = stamp if self._t0 is None else min(self._t0, stamp)
        self._t1 = stamp if self._t1 is None else max(self._t1, stamp)
        return True

    def close(self) -> dict:
        """Finish the MCAP file and write metadata.yaml; returns its ``rosbag2_bagfile_information``."""
        info = bag_metadata(self.distro, self.name, list(self.topics.values()), self._t0, self._t1)
        try:
            if self.distro == "jazzy":  # rosbag2_storage_mcap (jazzy) writes it on close (update_metadata)
                self._w.add_metadata("rosbag2", {"serialized_metadata": _yaml(info)})
            self._w.finish()
        finally:
            self._f.close()
        tmp = self.out / "metadata.yaml.tmp"
        tmp.write_text(_yaml({"rosbag2_bagfile_information": info}))
        tmp.replace(self.out / "metadata.yaml")
        return info

    def abort(self) -> None:
        """Close and remove the directory (no half-written bag)."""
        self._f.close()
        shutil.rmtree(self.out, ignore_errors=True)


def _messages(src, ts):
    """``(topic, ROS 2 type or None, CDR bytes or None, log time)`` of every message of ``src`` in file order;
    None for a message with no ROS 2 twin or one that does not decode."""
    from google.protobuf.message import DecodeError
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    string = ts.types[STRING]
    protobuf = DecoderFactory()
    decoders: dict[int, object] = {}
    with open(src, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            got = None
            try:
                if channel.message_encoding == "json":
                    got = STRING, bytes(ts.serialize_cdr(string(data=message.data.decode()), STRING))
                elif channel.message_encoding == "protobuf" and schema is not None:
                    if schema.id not in decoders:
                        decoders[schema.id] = protobuf.decoder_for("protobuf", schema)
                    got = _convert(schema.name, decoders[schema.id](message.data), ts)
            except (DecodeError, UnicodeDecodeError, ValueError, TypeError, OverflowError):
                got = None  # a malformed message: skipped and counted, the rest exported
            kind, data = got or (None, None)
            yield channel.topic, kind, data, message.log_time


def export_ros2(src: Path | str, out: Path | str, distro: str = DEFAULT_DISTRO) -> dict:
    """Write ``src`` (a vbm-run recording) as a rosbag2 directory ``out`` in ``distro``'s layout (module doc,
    :class:`Ros2BagWriter`).

    Returns:
        {"messages": written, "skipped": {topic: count}, "topics": {topic: ROS 2 type}, "distro": distro,
        "version": the metadata.yaml version}.
    Raises:
        ValueError: an unknown ``distro``, ``out`` exists or cannot be made, ``src`` is not a readable MCAP
            file, or the bag cannot be written (one line; no half-written bag is left).
    """
    ts = distro_typestore(distro)
    out = Path(out)
    _check_out(out)
    skipped: dict[str, int] = {}
    bag = None
    try:
        bag = Ros2BagWriter(out, distro)
        for topic, kind, data, log_time in _messages(src, ts):
            if kind is None or not bag.write(topic, kind, data, log_time):
                skipped[topic] = skipped.get(topic, 0) + 1
        info = bag.close()
    except BaseException as exc:
        if bag is not None:
            bag.abort()
        shutil.rmtree(out, ignore_errors=True)  # no half-written bag, not even after Ctrl-C
        if not isinstance(exc, Exception):
            raise
        if isinstance(exc, OSError):  # the bag cannot be written (disk full, permissions) or the source read
            where = "" if exc.filename in (None, str(out)) else f" ({exc.filename})"
            raise ValueError(f"--export-ros2: cannot write {out}: {exc.strerror or exc}{where}") from None
        # McapError, a CRC or decompression error, a torn file ...
        what = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        raise ValueError(
            f"--export-ros2: {src} cannot be read to the end ({what}); "
            "vbm-replay FILE --repair OUT first keeps every readable record"
        ) from None
    topics = {t["name"]: t["type"] for t in bag.topics.values()}
    n = sum(t["count"] for t in bag.topics.values())
    return {"messages": n, "skipped": skipped, "topics": topics, "distro": distro, "version": info["version"]}
