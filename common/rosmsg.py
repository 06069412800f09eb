"""ROS 2 messages in CDR without a ROS install (rosbags' typestore): camera frames (``sensor_msgs/msg/Image``,
``sensor_msgs/msg/CameraInfo``), base poses (``geometry_msgs/msg/PoseStamped``) and transforms
(``tf2_msgs/msg/TFMessage``).

These are the types and the byte layout (CDR with its 4-byte encapsulation header) that
zenoh-bridge-ros2dds forwards between ROS 2 topics and zenoh keys, so our camera drivers and the official
ROS 2 camera drivers (bridged) look the same to the stack. Serialised with rosbags' typestore; no ROS
install.

Encodings: colour ``rgb8`` (``bgr8`` is accepted and flipped), depth ``16UC1`` (millimetres, 0 invalid) or
``32FC1`` (metres, 0 or NaN invalid), per-pixel counts ``mono16``. Every decode checks what a sender could
get wrong: the encoding, ``step`` against ``width``, the data length, a size limit (:data:`MAX_IMAGE_BYTES`),
and that ``header.frame_id`` names the camera the key says it comes from (``NAME`` or ``NAME_...``, as
the ROS 2 drivers' ``NAME_color_optical_frame``). Errors are :class:`WireError` with one line that names the
camera. CameraInfo carries the lens distortion both ways (``distortion_model`` and ``d``: ``plumb_bob``,
``rational_polynomial``, ``equidistant``; read as OpenCV reads a coefficient vector, see
:func:`decode_camera_info`).

Goals: zenoh-bridge-ros2dds forwards a zenoh key to a ROS 2 topic with the CDR bytes as they are: the goal
published as a PoseStamped on ``goal_pose`` (the key of the ROS 2 topic ``/goal_pose``) reaches Nav2. Poses
are in the world frame (``map`` by default), z = 0, orientation a yaw quaternion.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from vbm.common.camera import DISTORTION_MODELS, Intrinsics
from vbm.common.workspace import WORLD_FRAME

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
MAX_IMAGE_BYTES = 32 * 1024 * 1024  # a 4K 32FC1 depth image is 33 MB; the cameras here give 640 x 480
ENCODINGS = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "16UC1": (np.uint16, 1), "32FC1": (np.float32, 1)}
ENCODINGS["mono16"] = (np.uint16, 1)
ENCODINGS["mono8"] = (np.uint8, 1)


class WireError(ValueError):
    """A camera message is malformed or does not belong to the camera of its key."""


@lru_cache(maxsize=1)
def typestore():
    """rosbags' typestore of ROS 2 Humble's message types (one per process)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _header(stamp_ns: int, frame_id: str):
    T = typestore().types
    stamp = T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def encode_image(img: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> bytes:
    """(H, W[, C]) array -> CDR ``sensor_msgs/Image`` bytes (little-endian).

    Args:
        img: rgb8: (H, W, 3) uint8; 16UC1 / mono16: (H, W) uint16; 32FC1: (H, W) float32.
        stamp_ns: the device's (or simulator's) time of the frame, ns.
        frame_id: the camera's optical frame (starts with the camera name).
    """
    if encoding not in ENCODINGS:
        raise WireError(f"{frame_id}: unknown image encoding {encoding!r} (use one of {sorted(ENCODINGS)})")
    dtype, ch = ENCODINGS[encoding]
    a = np.ascontiguousarray(img, dtype=dtype)
    if a.ndim != (3 if ch > 1 else 2) or (ch > 1 and a.shape[2] != ch):
        raise WireError(f"{frame_id}: a {encoding} image must be (H, W{', 3' if ch > 1 else ''}), got {a.shape}")
    h, w = a.shape[:2]
    msg = typestore().types[IMAGE](
        header=_header(stamp_ns, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * ch * a.itemsize,
        data=a.reshape(-1).view(np.uint8),
    )
    return bytes(typestore().serialize_cdr(msg, IMAGE))


def _check_frame(frame_id: str, camera: str | None) -> None:
    if camera is not None and frame_id != camera and not frame_id.startswith(camera + "_"):
        raise WireError(f"{camera}: message says it is from {frame_id!r}, not from camera {camera!r}")


def decode_image(
    data: bytes, camera: str | None = None, max_bytes: int = MAX_IMAGE_BYTES
) -> tuple[np.ndarray, str, int]:
    """CDR ``sensor_msgs/Image`` bytes -> (array, encoding, stamp_ns).

    Returns arrays as :func:`encode_image` takes them (``bgr8`` is returned as rgb8 order).

    Raises:
        WireError: malformed, too large, an unknown encoding, or (``camera`` given) from another camera.
    """
    who = camera or "camera"
    if len(data) > max_bytes + 1024:  # checked before parsing: a huge message is never copied
        raise WireError(f"{who}: image message of {len(data) / 1e6:.1f} MB exceeds the {max_bytes / 1e6:.0f} MB limit")
    try:
        msg = typestore().deserialize_cdr(bytes(data), IMAGE)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several types on bad bytes
        raise WireError(f"{who}: not a CDR sensor_msgs/Image ({exc.__class__.__name__})") from None
    _check_frame(msg.header.frame_id, camera)
    if msg.encoding not in ENCODINGS:
        raise WireError(f"{who}: unsupported image encoding {msg.encoding!r} (use one of {sorted(ENCODINGS)})")
    dtype, ch = ENCODINGS[msg.encoding]
    h, w = int(msg.height), int(msg.width)
    row = w * ch * np.dtype(dtype).itemsize
    if h <= 0 or w <= 0 or h * row > max_bytes:
        raise WireError(f"{who}: image size {w} x {h} ({msg.encoding}) is empty or over the limit")
    if int(msg.step) != row or len(msg.data) != h * row:
        raise WireError(
            f"{who}: {msg.encoding} image {w} x {h} needs step {row} and {h * row} bytes, "
            f"got step {msg.step} and {len(msg.data)} bytes"
        )
    order = ">" if msg.is_bigendian else "<"
    a = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), dtype=np.dtype(dtype).newbyteorder(order))
    a = a.astype(dtype, copy=False).reshape((h, w, ch) if ch > 1 else (h, w))
    if msg.encoding == "bgr8":
        a = a[..., ::-1]
    stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
    return np.ascontiguousarray(a), msg.encoding, stamp


def encode_camera_info(intr: Intrinsics, stamp_ns: int, frame_id: str) -> bytes:
    """Intrinsics -> CDR ``sensor_msgs/CameraInfo``: ``k`` and ``p`` from K (no rectification: ``r`` = I), and
    ``distortion_model`` / ``d`` from the intrinsics (``plumb_bob`` with 5 zeros for an undistorted camera)."""
    T = typestore().types
    K = intr.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = T[CAMERA_INFO](
        header=_header(stamp_ns, frame_id),
        height=intr.height,
        width=intr.width,
        distortion_model=intr.distortion_model,
        d=intr.D,
        k=K.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    return bytes(typestore().serialize_cdr(msg, CAMERA_INFO))


def _distortion(model: str, d: np.ndarray, who: str) -> tuple[str, tuple[float, ...]]:
    """CameraInfo's ``distortion_model`` and ``d`` -> (model, coefficients) of :class:`Intrinsics`.

    Read as OpenCV reads a coefficient vector, so that what the official drivers publish is taken: an empty ``d``,
    or an all-zero one under no model (``""``, ``none``: an uncalibrated camera), is no distortion;
    ``plumb_bob`` and ``rational_polynomial`` take 4, 5, 8, 12 or 14 coefficients (k1 k2 t1 t2 [k3 [k4 k5 k6
    [s1..s4 [tx ty]]]]; the missing ones are 0), and a ``plumb_bob`` with k4..k6 in use (orbbec_camera fills 8) is
    ``rational_polynomial``; ``equidistant`` takes exactly 4.

    Raises:
        WireError: an unknown model with coefficients, a length the model cannot have, thin-prism or tilt
            coefficients that are not 0 (not modelled), or non-finite coefficients (one line).
    """
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if d.size and not np.isfinite(d).all():
        raise WireError(f"{who}: camera_info distortion coefficients d {d.tolist()} are not finite")
    if model not in DISTORTION_MODELS:
        if not d.any():
            return "plumb_bob", ()
        raise WireError(
            f"{who}: camera_info distortion model {model!r} is not one of {', '.join(DISTORTION_MODELS)} "
            f"(d = {d.tolist()})"
        )
    if d.size == 0:
        return model, ()
    if model == "equidistant":
        if d.size != 4:
            raise WireError(
                f"{who}: camera_info equidistant needs 4 distortion coefficients, d has {d.size}: {d.tolist()}"
            )
        return model, tuple(float(v) for v in d)
    if d.size not in (4, 5, 8, 12, 14):
        raise WireError(
            f"{who}: camera_info {model} takes 4, 5, 8, 12 or 14 distortion coefficients (OpenCV's), d has "
            f"{d.size}: {d.tolist()}"
        )
    if d[8:].any():
        raise WireError(
            f"{who}: camera_info thin-prism / tilt coefficients (d[8:] = {d[8:].tolist()}) are not modelled"
        )
    full = np.zeros(8)
    full[: min(d.size, 8)] = d[:8]
    if model == "plumb_bob" and not full[5:].any():
        return model, tuple(float(v) for v in full[:5])
    return "rational_polynomial", tuple(float(v) for v in full)


def decode_camera_info(data: bytes, camera: str | None = None) -> Intrinsics:
    """CDR ``sensor_msgs/CameraInfo`` bytes -> :class:`Intrinsics`: K from ``k``, the lens distortion from
    ``distortion_model`` and ``d`` (``plumb_bob`` 5, ``rational_polynomial`` 8, ``equidistant`` 4 coefficients).

    Raises:
        WireError: malformed, another camera's, not a pinhole matrix, or a distortion it cannot take (one line).
    """
    who = camera or "camera"
    try:
        msg = typestore().deserialize_cdr(bytes(data), CAMERA_INFO)
    except Exception as exc:  # noqa: BLE001
        raise WireError(f"{who}: not a CDR sensor_msgs/CameraInfo ({exc.__class__.__name__})") from None
    _check_frame(msg.header.frame_id, camera)
    k = np.asarray(msg.k, dtype=np.float64)
    if k.shape != (9,) or not np.isfinite(k).all() or k[1] != 0 or k[3] != 0 or tuple(k[6:]) != (0.0, 0.0, 1.0):
        raise WireError(f"{who}: camera_info K {k.tolist()} is not a pinhole matrix")
    model, d = _distortion(str(msg.distortion_model), msg.d, who)
    try:
        return Intrinsics(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]), model, d)
    except ValueError as exc:
        raise WireError(f"{who}: {exc}") from None


# ---------------------------------------------------------------------------------- poses, transforms
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def encode_pose_stamped(pose, stamp_ns: int, frame_id: str = WORLD_FRAME) -> bytes:
    """(x, y, yaw) world pose -> CDR bytes of a PoseStamped (little-endian, with encapsulation header)."""
    ts = typestore()
    T = ts.types
    x, y, yaw = (float(v) for v in pose)
    msg = T[POSE_STAMPED](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](
                sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
            ),
            frame_id=frame_id,
        ),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        ),
    )
    return bytes(ts.serialize_cdr(msg, POSE_STAMPED))


def decode_pose_stamped(data: bytes) -> dict:
    """CDR PoseStamped bytes -> {"x", "y", "z", "yaw", "qx", "qy", "qz", "qw", "stamp_ns", "frame_id"}."""
    msg = typestore().deserialize_cdr(bytes(data), POSE_STAMPED)
    p, q = msg.pose.position, msg.pose.orientation
    yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
    return {
        "x": p.x,
        "y": p.y,
        "z": p.z,
        "yaw": yaw,
        "qx": q.x,
        "qy": q.y,
        "qz": q.z,
        "qw": q.w,
        "stamp_ns": msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
        "frame_id": msg.header.frame_id,
    }


TF_MESSAGE = "tf2_msgs/msg/TFMessage"


def encode_tf(parent: str, child: str, T: np.ndarray, stamp_ns: int) -> bytes:
    """One 4 x 4 ``T_parent_child`` -> CDR ``tf2_msgs/TFMessage`` (a single TransformStamped)."""
    return encode_tf_many([(parent, child, T)], stamp_ns)


def encode_tf_many(transforms: list, stamp_ns: int) -> bytes:
    """``[(parent, child, T_parent_child (4, 4) float, m)]`` -> one CDR ``tf2_msgs/TFMessage``, every
    TransformStamped stamped ``stamp_ns`` (ns since the epoch)."""
    from scipy.spatial.transform import Rotation

    ts = typestore()
    Ty = ts.types
    out = []
    for parent, child, T in transforms:
        T = np.asarray(T, dtype=np.float64)
        qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
        out.append(
            Ty["geometry_msgs/msg/TransformStamped"](
                header=_header(stamp_ns, parent),
                child_frame_id=child,
                transform=Ty["geometry_msgs/msg/Transform"](
                    translation=Ty["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                    rotation=Ty["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )
    return bytes(ts.serialize_cdr(Ty[TF_MESSAGE](transforms=out), TF_MESSAGE))
