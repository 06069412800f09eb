"""MCAP recording of everything the live loop sees and decides, with the foxglove well-known schemas.

Channels (protobuf, ``foxglove.*`` schemas, open in Foxglove; frames: the world frame (``map`` unless
configured), ``base_link``, ``odom``, ``ortho``, ``<camera>_color_optical_frame``; the tree of
:mod:`vbm.common.frames`):

======================================  =========================  ===========================================
topic                                   schema                     what
======================================  =========================  ===========================================
``/ortho/rgb``                          foxglove.RawImage rgb8     the ortho colour image (row 0 = +y edge)
``/ortho/height``                       foxglove.RawImage 32FC1    heights in metres (exact float32)
``/ortho/known``                        foxglove.RawImage mono8    255 where observed
``/ortho/grid``                         foxglove.Grid              the height map in 3D (world frame)
``/ortho/detail/rgb|height|known``      foxglove.RawImage          the map's detail crop around the object, if any
``/ortho/fine/state``                   foxglove.RawImage mono8    the map's fine layer, if any (0 free, 255, 128)
``/ortho/edge_points``                  foxglove.PointCloud        the map's edge points, if any (world frame, x y z)
``/plan/candidates``                    foxglove.PosesInFrame      ranked candidates (best first)
``/plan/chosen``                        foxglove.PoseInFrame       the first candidate
``/robot/goal``                         foxglove.PoseInFrame       each goal sent
``/robot/pose``                         foxglove.PoseInFrame       the robot's pose
``/tf``                                 foxglove.FrameTransform    world -> base_link, or map -> odom -> base_link
``/tf_static``                          foxglove.FrameTransform    world -> cameras, world -> ortho, map -> world
``/robot/log``, ``/vbm/log``            foxglove.Log               robot statuses; episode outcomes
``/cams/<name>/color``, ``.../depth``   foxglove.RawImage          camera frames (rgb8, 32FC1 metres)
``/cams/<name>/calibration``            foxglove.CameraCalibration intrinsics (``<name>_color_optical_frame``)
======================================  =========================  ===========================================

JSON channels (``json`` encoding, jsonschema): ``/vbm/cams/<name>`` (exact camera pose per frame),
``/vbm/config`` (config and versions, also as MCAP metadata
records ``config`` and ``versions``), ``/vbm/episode`` (episode start: seed, scene), ``/vbm/plan_inputs``
(what the planner consumed besides the images: robot pose, scene, the given target or null, planner),
``/vbm/decision`` (the plan, exact, with the object it is for; or, when the planner raised, ``error``: its
outcome code and ``reason``), ``/vbm/goal``, ``/vbm/status``, ``/vbm/outcome``.

Chunked (256 KiB) and zstd-compressed. Every episode ends with a flush (the open chunk is written out and
the file flushed), so a crash loses at most the episode in progress: the file without its summary still
reads sequentially (``vbm-replay`` says where it stopped).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from vbm.common.frames import BASE_FRAME, DETAIL_FRAME, FINE_FRAME, ODOM_FRAME, ORTHO_FRAME, camera_frame
from vbm.common.geometry import se2_compose, se2_invert, se2_matrix
from vbm.common.workspace import WORLD_FRAME

JSON_SCHEMA = json.dumps({"type": "object"}).encode()


def versions() -> dict[str, str]:
    """Versions of the stack and the libraries whose behaviour the recording depends on."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "machine": platform.machine()}
    for pkg in ("vbm-stack", "numpy", "scipy", "pybullet", "eclipse-zenoh", "mcap", "foxglove-schemas-protobuf"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "absent"
    return out


def _scene_dict(scene) -> dict | None:
    """A world's scene as JSON: a plain dict, or an object with ``to_dict()`` (the simulator's SceneState)."""
    return scene.to_dict() if hasattr(scene, "to_dict") else scene


def _ts(t_ns: int, msg_ts) -> None:
    msg_ts.seconds = int(t_ns // 1_000_000_000)
    msg_ts.nanos = int(t_ns % 1_000_000_000)


def _yaw_quat(q, yaw: float) -> None:
    q.x, q.y, q.z, q.w = 0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))


class McapRecorder:
    """Write an MCAP file (see module doc). Thread-safe; ``close()`` writes the summary and footer."""

    def __init__(
        self,
        path: Path | str,
        config: dict,
        chunk_size: int = 256 * 1024,
        world_frame: str = WORLD_FRAME,
        map_frame: str | None = None,
        map_from_world=(0.0, 0.0, 0.0),
    ):
        """``world_frame``: the rig's frame (cameras, ortho, goals); ``map_frame`` (default: the world frame) and
        ``map_from_world`` (x, y, yaw): the robot's map frame and where the world's origin lies in it (REP 105;
        written on ``/tf_static`` when the two frames differ)."""
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        # data-section CRC: damage outside the CRC-checked chunks (metadata, indexes) shows on replay too
        self._w = Writer(self._f, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._w.start(profile="", library="vbm-stack logs.recorder")
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._static: dict[tuple[str, str], np.ndarray] = {}  # what /tf_static holds
        self.world_frame = world_frame
        self.robot_map_frame = map_frame or world_frame
        self.map_from_world = tuple(float(v) for v in map_from_world)
        self._closed = False
        self.messages = 0
        vers = versions()
        self._w.add_metadata("config", {"json": json.dumps(config, default=str)})
        self._w.add_metadata("versions", vers)
        self.json("/vbm/config", {"config": config, "versions": vers})
        if self.robot_map_frame != self.world_frame:
            self.static_transform(
                self.robot_map_frame, self.world_frame, se2_matrix(self.map_from_world), time.time_ns()
            )
        self.flush()

    # ------------------------------------------------------------------------------ low level
    def _channel(self, topic: str, kind: str, cls=None) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if kind == "json":
            sid = self._schemas.get("json")
            if sid is None:
                sid = self._schemas["json"] = self._w.register_schema("vbm.Json", "jsonschema", JSON_SCHEMA)
            cid = self._w.register_channel(topic, "json", sid)
        else:
            from mcap_protobuf.schema import register_schema

            name = cls.DESCRIPTOR.full_name
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = register_schema(self._w, cls)
            cid = self._w.register_channel(topic, "protobuf", sid)
        self._channels[topic] = cid
        return cid

    def _add(self, cid: int, data: bytes, t_ns: int | None) -> None:
        """One clock for the file: the log time is the wall-clock time of recording; a device's or the
        simulator's own stamp (``t_ns``) is the publish time and sits in the message's header."""
        now = time.time_ns()
        self._w.add_message(cid, log_time=now, data=data, publish_time=now if t_ns is None else int(t_ns))
        self.messages += 1

    def proto(self, topic: str, msg, t_ns: int | None = None) -> None:
        with self._lock:
            if not self._closed:
                self._add(self._channel(topic, "proto", type(msg)), msg.SerializeToString(), t_ns)

    def json(self, topic: str, obj: dict, t_ns: int | None = None) -> None:
        with self._lock:
            if not self._closed:
                data = json.dumps(obj, separators=(",", ":"), default=float).encode()
                self._add(self._channel(topic, "json"), data, t_ns)

    def flush(self) -> None:
        """Write the open chunk out and flush the file (what a crash after this point keeps)."""
        with self._lock:
            if not self._closed:
                self._w.flush()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._w.finish()
            finally:
                self._f.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------ foxglove builders
    def image(self, topic: str, img: np.ndarray, encoding: str, frame_id: str, t_ns: int) -> None:
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        img = np.ascontiguousarray(img)
        msg = RawImage(frame_id=frame_id, width=int(img.shape[1]), height=int(img.shape[0]), encoding=encoding)
        _ts(t_ns, msg.timestamp)
        msg.step = int(img.strides[0])
        msg.data = img.astype(img.dtype.newbyteorder("<"), copy=False).tobytes()
        self.proto(topic, msg, t_ns)

    def points(self, topic: str, pts: np.ndarray, frame_id: str, t_ns: int) -> None:
        """(N, 3) points (m) as a foxglove.PointCloud of float32 x, y, z in ``frame_id`` (exact float32)."""
        from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
        from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

        pts = np.ascontiguousarray(pts, dtype="<f4").reshape(-1, 3)
        msg = PointCloud(frame_id=frame_id, point_stride=12)
        _ts(t_ns, msg.timestamp)
        msg.pose.orientation.w = 1.0
        for i, name in enumerate("xyz"):
            msg.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
        msg.data = pts.tobytes()
        self.proto(topic, msg, t_ns)

    def pose(self, topic: str, pose, t_ns: int, frame_id: str | None = None) -> None:
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        msg = PoseInFrame(frame_id=frame_id or self.world_frame)
        _ts(t_ns, msg.timestamp)
        msg.pose.position.x, msg.pose.position.y = float(pose[0]), float(pose[1])
        _yaw_quat(msg.pose.orientation, float(pose[2]))
        self.proto(topic, msg, t_ns)

    def poses(self, topic: str, poses, t_ns: int, frame_id: str | None = None) -> None:
        from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

        msg = PosesInFrame(frame_id=frame_id or self.world_frame)
        _ts(t_ns, msg.timestamp)
        for p in poses:
            q = msg.poses.add()
            q.position.x, q.position.y = float(p[0]), float(p[1])
            _yaw_quat(q.orientation, float(p[2]))
        self.proto(topic, msg, t_ns)

    def transform(self, parent: str, child: str, T: np.ndarray, t_ns: int, topic: str = "/tf") -> None:
        """4x4 ``T_parent_child`` on ``/tf`` (or ``/tf_static`` for frames that do not move)."""
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from scipy.spatial.transform import Rotation

        T = np.asarray(T, dtype=np.float64)
        msg = FrameTransform(parent_frame_id=parent, child_frame_id=child)
        _ts(t_ns, msg.timestamp)
        msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T[:3, 3])
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
        msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = float(qx), float(qy), float(qz), float(qw)
        self.proto(topic, msg, t_ns)

    def static_transform(self, parent: str, child: str, T: np.ndarray, t_ns: int) -> None:
        """``T_parent_child`` on ``/tf_static``, written again only when it changes (cameras, the ortho frame)."""
        T = np.asarray(T, dtype=np.float64)
        key = (parent, child)
        if key in self._static and np.array_equal(self._static[key], T):
            return
        self._static[key] = T.copy()
        self.transform(parent, child, T, t_ns, topic="/tf_static")

    def base_transform(self, pose, t_ns: int, odom=None) -> None:
        """The robot's base on ``/tf``: ``pose`` (x, y, yaw in the world frame). Without ``odom``: world ->
        base_link. With ``odom`` (the base in the robot's odometry frame): REP 105's map -> odom -> base_link,
        map -> odom being ``map_from_world`` composed with the pose and the inverse odometry."""
        if odom is None:
            self.transform(self.world_frame, BASE_FRAME, se2_matrix(pose), t_ns)
            return
        map_odom = se2_compose(se2_compose(self.map_from_world, pose), se2_invert(odom))
        self.transform(self.robot_map_frame, ODOM_FRAME, se2_matrix(map_odom), t_ns)
        self.transform(ODOM_FRAME, BASE_FRAME, se2_matrix(odom), t_ns)

    def grid(self, om, t_ns: int) -> None:
        from foxglove_schemas_protobuf.Grid_pb2 import Grid
        from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField

        ws = om.workspace
        h = np.ascontiguousarray(om.height[::-1], dtype="<f4")  # grid row 0 at y_min
        msg = Grid(frame_id=self.world_frame, column_count=ws.width, row_stride=4 * ws.width, cell_stride=4)
        _ts(t_ns, msg.timestamp)
        msg.pose.position.x, msg.pose.position.y = ws.x_min, ws.y_min
        msg.pose.orientation.w = 1.0
        msg.cell_size.x = msg.cell_size.y = ws.pixel
        msg.fields.append(PackedElementField(name="height", offset=0, type=PackedElementField.FLOAT32))
        msg.data = h.tobytes()
        self.proto("/ortho/grid", msg, t_ns)

    def camera_frame(self, frame: dict, t_ns: int) -> None:
        """One RGB-D frame: ``{"camera", "rgb" (H,W,3 uint8), "depth" (H,W float32 m), "K" (3x3),
        "T_world_camera" (4x4)}``, optionally ``"n_frames"``: the raw frames an averaged view holds, and the lens
        distortion of the images: ``"distortion_model"`` (ROS: plumb_bob, rational_polynomial, equidistant) and
        ``"D"`` (its coefficients), written to the CameraCalibration's ``distortion_model`` and ``D`` (default
        plumb_bob, 5 zeros: an undistorted image)."""
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

        name = frame["camera"]
        cam = camera_frame(name)
        stamp = int(frame.get("stamp_ns", t_ns))
        self.image(f"/cams/{name}/color", frame["rgb"], "rgb8", cam, stamp)
        self.image(f"/cams/{name}/depth", np.asarray(frame["depth"], dtype=np.float32), "32FC1", cam, stamp)
        K = np.asarray(frame["K"], dtype=np.float64)
        h, w = np.asarray(frame["depth"]).shape[:2]
        model = str(frame.get("distortion_model") or "plumb_bob")
        D = np.asarray(frame["D"], dtype=np.float64).reshape(-1) if frame.get("D") is not None else np.zeros(5)
        cal = CameraCalibration(frame_id=cam, width=int(w), height=int(h), distortion_model=model)
        _ts(stamp, cal.timestamp)
        cal.D.extend(D.tolist())
        cal.K.extend(K.reshape(-1).tolist())
        cal.R.extend(np.eye(3).reshape(-1).tolist())
        P = np.zeros((3, 4))
        P[:, :3] = K
        cal.P.extend(P.reshape(-1).tolist())
        self.proto(f"/cams/{name}/calibration", cal, stamp)
        extra = {}
        if "T_world_camera" in frame:
            T = np.asarray(frame["T_world_camera"], dtype=np.float64)
            self.static_transform(self.world_frame, cam, T, stamp)
            # exact copy for replay (the quaternion of /tf does not round-trip bit for bit)
            extra["T_world_camera"] = T.tolist()
        if frame.get("sigma_m") is not None:  # the camera's stated 1-sigma (m): the map's tolerances follow it
            extra["sigma_m"] = float(frame["sigma_m"])
        if "n_frames" in frame:  # the frame is the average of this many raw frames
            extra["n_frames"] = int(frame["n_frames"])
        if extra:
            self.json(f"/vbm/cams/{name}", {"stamp_ns": stamp, **extra}, stamp)

    # ------------------------------------------------------------------------------ loop events
    def episode_start(self, episode: int, seed: int | None, scene) -> None:
        self.json(
            "/vbm/episode",
            {"episode": episode, "seed": seed, "scene": _scene_dict(scene)},
        )

    def image_frame(self, ws, frame_id: str, t_ns: int) -> None:
        """The frame of an image of workspace ``ws``: origin at its top-left cell corner, x along columns (+x),
        y along rows (-y), z down, so the image lies on the room seen from above."""
        T = np.array([[1, 0, 0, ws.x_min], [0, -1, 0, ws.y_max], [0, 0, -1, ws.z_max], [0, 0, 0, 1]], np.float64)
        self.static_transform(self.world_frame, frame_id, T, t_ns)

    def ortho_images(self, om, prefix: str, frame_id: str, t_ns: int) -> None:
        """``{prefix}/rgb``, ``/height`` (exact float32), ``/known`` of an ortho map, in its image frame
        (:meth:`image_frame`)."""
        self.image_frame(om.workspace, frame_id, t_ns)
        self.image(f"{prefix}/rgb", om.rgb, "rgb8", frame_id, t_ns)
        self.image(f"{prefix}/height", om.height.astype(np.float32), "32FC1", frame_id, t_ns)
        self.image(f"{prefix}/known", om.known.astype(np.uint8) * 255, "mono8", frame_id, t_ns)

    def map_frame(self, episode: int, frame, t_ns: int) -> None:
        om = frame.ortho
        for f in frame.frames:
            self.camera_frame(f, t_ns)
        self.ortho_images(om, "/ortho", ORTHO_FRAME, t_ns)
        if om.detail is not None:
            self.ortho_images(om.detail, "/ortho/detail", DETAIL_FRAME, t_ns)
        if om.fine is not None:
            self.image_frame(om.fine.workspace, FINE_FRAME, t_ns)
            self.image("/ortho/fine/state", om.fine.state, "mono8", FINE_FRAME, t_ns)
        if om.edge_points is not None:
            self.points("/ortho/edge_points", om.edge_points, self.world_frame, t_ns)
        self.grid(om, t_ns)

    def _plan_inputs(
        self, episode: int, inputs, planner, n: int, ortho_t_ns: int, source: str, source_name: str | None, t: int
    ) -> None:
        target = getattr(inputs, "target", None)
        self.json(
            "/vbm/plan_inputs",
            {
                "episode": episode,
                "ortho_stamp_ns": ortho_t_ns,
                "map_source": source,
                "map_source_name": source_name,
                "workspace": inputs.ortho.workspace.model_dump(),
                "detail_workspace": None if inputs.ortho.detail is None else inputs.ortho.detail.workspace.model_dump(),
                "fine_workspace": None if inputs.ortho.fine is None else inputs.ortho.fine.workspace.model_dump(),
                "sigma_m": inputs.ortho.sigma_m,
                "edge_points": inputs.ortho.edge_points is not None,
                "robot_pose": [float(v) for v in inputs.robot_pose],
                "scene": _scene_dict(inputs.scene),
                "target": None if target is None else target.to_dict(),
                "planner": planner.name,
                "planner_label": planner.label,
                "n_candidates": n,
            },
            t,
        )

    def plan(
        self, episode: int, inputs, plan, planner, n: int, ortho_t_ns: int, source: str, source_name: str | None = None
    ) -> None:
        t = time.time_ns()
        self._plan_inputs(episode, inputs, planner, n, ortho_t_ns, source, source_name, t)
        self.json("/vbm/decision", {"episode": episode, **plan.decision(), "time_s": plan.time_s}, t)
        self.poses("/plan/candidates", plan.poses, t)
        if plan.chosen is not None:
            self.pose("/plan/chosen", plan.chosen, t)

    def plan_failed(
        self, episode: int, inputs, exc, planner, n: int, ortho_t_ns: int, source: str, source_name: str | None = None
    ) -> None:
        """A planning call that raised (:class:`vbm.policy.planner.PlanningError`): its inputs, and a decision
        ``{"error": code, "reason": first line}`` that ``vbm-replay`` checks the planner raises again."""
        t = time.time_ns()
        self._plan_inputs(episode, inputs, planner, n, ortho_t_ns, source, source_name, t)
        code = getattr(exc, "code", "no_plan")
        self.json("/vbm/decision", {"episode": episode, "error": code, "reason": str(exc).splitlines()[0]}, t)

    def goal(self, goal) -> None:
        t = time.time_ns()
        self.json("/vbm/goal", json.loads(goal.encode()), t)
        self.pose("/robot/goal", goal.pose, t)

    def status(self, st, t_ns: int | None = None) -> None:
        from foxglove_schemas_protobuf.Log_pb2 import Log

        t = st.stamp_ns if t_ns is None else t_ns
        self.json("/vbm/status", json.loads(st.encode()), t)
        level = {"rejected": Log.WARNING, "failed": Log.ERROR}.get(st.state, Log.INFO)
        msg = Log(
            level=level, name="robot", message=f"{st.goal_id}: {st.state}" + (f" ({st.reason})" if st.reason else "")
        )
        _ts(t, msg.timestamp)
        self.proto("/robot/log", msg, t)

    def log(self, text: str, level: str = "info", t_ns: int | None = None) -> None:
        """A line in Foxglove's Log panel (``/vbm/log``)."""
        from foxglove_schemas_protobuf.Log_pb2 import Log

        t = time.time_ns() if t_ns is None else t_ns
        lv = {"info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR}.get(level, Log.INFO)
        msg = Log(level=lv, name="vbm-run", message=text)
        _ts(t, msg.timestamp)
        self.proto("/vbm/log", msg, t)

    def robot_pose(self, pose, t_ns: int | None = None, odom=None) -> None:
        """The robot's pose (x, y, yaw, world frame) on ``/robot/pose`` and ``/tf`` (see :meth:`base_transform`)."""
        t = time.time_ns() if t_ns is None else t_ns
        self.pose("/robot/pose", pose, t)
        self.base_transform(pose, t, odom)

    def outcome(self, record: dict) -> None:
        self.json("/vbm/outcome", record)
        ok = record.get("success")
        self.log(
            f"episode {record.get('episode')} (seed {record.get('seed')}): {record.get('outcome')}"
            + (f" ({record.get('reason')})" if record.get("reason") else ""),
            "info" if ok else "warning",
        )
        self.flush()
