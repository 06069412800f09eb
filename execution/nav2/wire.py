"""NavigateToPose as zenoh-bridge-ros2dds carries it: CDR of the nav2_msgs / action_msgs types, no ROS install.

The bridge exposes a ROS 2 action server ``<ns>/<action>`` to zenoh as (keys: :class:`vbm.common.keys.ActionKeys`):

=====================================  ==========  ==============================================================
zenoh key                              kind        payload (CDR, little-endian, 4-byte encapsulation header)
=====================================  ==========  ==============================================================
``<ns>/<action>/_action/send_goal``    queryable   ``NavigateToPose_SendGoal_Request`` -> ``..._SendGoal_Response``
``<ns>/<action>/_action/cancel_goal``  queryable   ``action_msgs/srv/CancelGoal_Request`` -> ``..._Response``
``<ns>/<action>/_action/get_result``   queryable   ``NavigateToPose_GetResult_Request`` -> ``..._GetResult_Response``
``<ns>/<action>/_action/feedback``     publisher   ``NavigateToPose_FeedbackMessage``
``<ns>/<action>/_action/status``       publisher   ``action_msgs/msg/GoalStatusArray``
=====================================  ==========  ==============================================================

A query's payload is the request type's CDR as it is, and a reply the response type's: the bridge itself adds
and strips the DDS request header (client GUID + sequence number; see the bridge's ``route_action_*`` /
``route_service_*`` and its ``test_zenoh_client_ros_action`` test, version 1.10). ``get_result`` answers when
the goal ends (the bridge's ``queries_timeout.actions.get_result`` is 300 s by default), and at once with
status UNKNOWN for a goal id the server does not hold (rclcpp_action's behaviour).

The types are generated here from the ``.action`` / ``.srv`` definitions of Nav2 (``nav2_msgs/action/
NavigateToPose.action``) and action_msgs, the way rosidl splits an action into messages. Humble and Jazzy differ
in the result only: Humble's is ``std_msgs/Empty result``, Jazzy's ``uint16 error_code`` + ``string error_msg``.
Every decode raises :class:`Nav2WireError` with one line.
"""

from __future__ import annotations

import math
import uuid as uuidlib
from dataclasses import dataclass
from functools import lru_cache

DISTROS = ("humble", "jazzy")
PKG = "nav2_msgs/action/NavigateToPose"

# action_msgs/msg/GoalStatus
STATUS_UNKNOWN, STATUS_ACCEPTED, STATUS_EXECUTING, STATUS_CANCELING = 0, 1, 2, 3
STATUS_SUCCEEDED, STATUS_CANCELED, STATUS_ABORTED = 4, 5, 6
STATUS_NAMES = {
    0: "unknown",
    1: "accepted",
    2: "executing",
    3: "canceling",
    4: "succeeded",
    5: "canceled",
    6: "aborted",
}
# action_msgs/srv/CancelGoal return codes
CANCEL_OK, CANCEL_REJECTED, CANCEL_UNKNOWN_GOAL, CANCEL_TERMINATED = 0, 1, 2, 3

_GOAL = "geometry_msgs/msg/PoseStamped pose\nstring behavior_tree\n"
_RESULT = {
    "humble": "std_msgs/msg/Empty result\n",
    "jazzy": "uint16 NONE=0\nuint16 error_code\nstring error_msg\n",
}
_FEEDBACK = (
    "geometry_msgs/msg/PoseStamped current_pose\nbuiltin_interfaces/msg/Duration navigation_time\n"
    "builtin_interfaces/msg/Duration estimated_time_remaining\nint16 number_of_recoveries\nfloat32 distance_remaining\n"
)
_DERIVED = {
    f"{PKG}_Goal": _GOAL,
    f"{PKG}_Feedback": _FEEDBACK,
    f"{PKG}_SendGoal_Request": f"unique_identifier_msgs/msg/UUID goal_id\n{PKG}_Goal goal\n",
    f"{PKG}_SendGoal_Response": "bool accepted\nbuiltin_interfaces/msg/Time stamp\n",
    f"{PKG}_GetResult_Request": "unique_identifier_msgs/msg/UUID goal_id\n",
    f"{PKG}_GetResult_Response": f"int8 status\n{PKG}_Result result\n",
    f"{PKG}_FeedbackMessage": f"unique_identifier_msgs/msg/UUID goal_id\n{PKG}_Feedback feedback\n",
    "action_msgs/srv/CancelGoal_Request": "action_msgs/msg/GoalInfo goal_info\n",
    "action_msgs/srv/CancelGoal_Response": (
        "int8 ERROR_NONE=0\nint8 ERROR_REJECTED=1\nint8 ERROR_UNKNOWN_GOAL_ID=2\nint8 ERROR_GOAL_TERMINATED=3\n"
        "int8 return_code\naction_msgs/msg/GoalInfo[] goals_canceling\n"
    ),
}
MAX_BYTES = 64 * 1024  # every message here is a few hundred bytes (a behaviour tree's name included)


class Nav2WireError(ValueError):
    """A NavigateToPose / action_msgs payload that cannot be decoded or holds impossible values."""


@lru_cache(maxsize=2)
def typestore(distro: str = "humble"):
    """rosbags' typestore of ``distro`` with the NavigateToPose action's types registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if distro not in DISTROS:
        raise Nav2WireError(f"distro must be one of {DISTROS}, got {distro!r}")
    ts = get_typestore(Stores.ROS2_HUMBLE if distro == "humble" else Stores.ROS2_JAZZY)
    types = {}
    for name, text in {f"{PKG}_Result": _RESULT[distro], **_DERIVED}.items():
        got = get_types_from_msg(text, name)  # rosbags files "pkg/srv/X" as "pkg/srv/msg/X": keep the ROS name
        types.update({name if k.replace("/msg/", "/") == name.replace("/msg/", "/") else k: v for k, v in got.items()})
    ts.register(types)
    return ts


def _ser(msg, name: str, distro: str = "humble") -> bytes:
    return bytes(typestore(distro).serialize_cdr(msg, name))


def _de(data: bytes, name: str, distro: str = "humble"):
    if len(data) > MAX_BYTES:
        raise Nav2WireError(f"{name.rsplit('/', 1)[-1]}: {len(data)} bytes exceeds the {MAX_BYTES}-byte limit")
    if len(data) < 4 or data[:2] not in (b"\x00\x01", b"\x00\x00"):
        raise Nav2WireError(f"{name.rsplit('/', 1)[-1]}: not CDR (no encapsulation header)")
    try:
        return typestore(distro).deserialize_cdr(bytes(data), name)
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds on truncated / garbage bytes
        raise Nav2WireError(f"{name.rsplit('/', 1)[-1]}: cannot decode ({type(exc).__name__}: {exc})") from None


def _T(name: str, distro: str = "humble"):  # noqa: N802 - a type
    return typestore(distro).types[name]


def _time(ns: int, distro: str = "humble"):
    return _T("builtin_interfaces/msg/Time", distro)(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _duration(s: float):
    s = max(0.0, float(s))
    return _T("builtin_interfaces/msg/Duration")(sec=int(s), nanosec=int((s - int(s)) * 1e9))


def _uuid(u: bytes, distro: str = "humble"):
    import numpy as np

    if len(u) != 16:
        raise Nav2WireError(f"a goal id is 16 bytes, got {len(u)}")
    return _T("unique_identifier_msgs/msg/UUID", distro)(uuid=np.frombuffer(bytes(u), dtype=np.uint8).copy())


def _uuid_bytes(msg) -> bytes:
    return bytes(bytearray(int(v) for v in msg.uuid))


def new_uuid() -> bytes:
    """A random goal id (16 bytes, UUID version 4, as rclcpp_action's client makes them)."""
    return uuidlib.uuid4().bytes


def pose_stamped(pose, stamp_ns: int, frame_id: str, distro: str = "humble"):
    """(x, y, yaw) -> a ``geometry_msgs/PoseStamped`` object (z = 0, yaw quaternion)."""
    T = typestore(distro).types
    x, y, yaw = (float(v) for v in pose)
    return T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=_time(stamp_ns, distro), frame_id=frame_id),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        ),
    )


def planar(pose_msg, what: str) -> tuple[float, float, float]:
    """A ``geometry_msgs/Pose`` -> (x, y, yaw), checked finite with a unit quaternion."""
    p, q = pose_msg.position, pose_msg.orientation
    vals = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    if not all(math.isfinite(v) for v in vals):
        raise Nav2WireError(f"{what}: the pose is not finite")
    n = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if abs(n - 1.0) > 1e-3:
        raise Nav2WireError(f"{what}: the orientation is not a unit quaternion (norm {n:.4f})")
    yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
    return (float(p.x), float(p.y), yaw)


def _stamp_ns(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


# ---------------------------------------------------------------------------------------------- client side
def encode_send_goal(goal_id: bytes, pose, frame_id: str, stamp_ns: int, behavior_tree: str = "") -> bytes:
    """The ``send_goal`` request: goal ``goal_id`` (16 bytes) to (x, y, yaw) in ``frame_id``."""
    goal = _T(f"{PKG}_Goal")(pose=pose_stamped(pose, stamp_ns, frame_id), behavior_tree=behavior_tree)
    return _ser(_T(f"{PKG}_SendGoal_Request")(goal_id=_uuid(goal_id), goal=goal), f"{PKG}_SendGoal_Request")


def decode_send_goal_response(data: bytes) -> tuple[bool, int]:
    """-> (accepted, the server's stamp in ns)."""
    msg = _de(data, f"{PKG}_SendGoal_Response")
    return bool(msg.accepted), _stamp_ns(msg.stamp)


def encode_get_result(goal_id: bytes) -> bytes:
    return _ser(_T(f"{PKG}_GetResult_Request")(goal_id=_uuid(goal_id)), f"{PKG}_GetResult_Request")


@dataclass(frozen=True)
class Result:
    """A goal's end as ``get_result`` says it: ``status`` (:data:`STATUS_NAMES`), Jazzy's error code and text."""

    status: int
    error_code: int = 0
    error_msg: str = ""

    @property
    def name(self) -> str:
        return STATUS_NAMES.get(self.status, f"status {self.status}")


def decode_get_result(data: bytes, distro: str = "humble") -> Result:
    msg = _de(data, f"{PKG}_GetResult_Response", distro)
    if int(msg.status) not in STATUS_NAMES:
        raise Nav2WireError(f"GetResult_Response: status {int(msg.status)} is not an action_msgs/GoalStatus value")
    code = int(getattr(msg.result, "error_code", 0))
    return Result(int(msg.status), code, str(getattr(msg.result, "error_msg", "")))


def encode_cancel(goal_id: bytes, stamp_ns: int = 0) -> bytes:
    """Cancel goal ``goal_id`` (an all-zero id with stamp 0 would cancel every goal: never sent here)."""
    if goal_id == bytes(16):
        raise Nav2WireError("refusing to send the all-zero goal id: it cancels every goal of the server")
    info = _T("action_msgs/msg/GoalInfo")(goal_id=_uuid(goal_id), stamp=_time(stamp_ns))
    return _ser(_T("action_msgs/srv/CancelGoal_Request")(goal_info=info), "action_msgs/srv/CancelGoal_Request")


def decode_cancel_response(data: bytes) -> tuple[int, list[bytes]]:
    """-> (return code, ids of the goals now canceling)."""
    msg = _de(data, "action_msgs/srv/CancelGoal_Response")
    return int(msg.return_code), [_uuid_bytes(g.goal_id) for g in msg.goals_canceling]


@dataclass(frozen=True)
class Feedback:
    """NavigateToPose feedback of one goal (what the adapter forwards as ``navigating``)."""

    goal_id: bytes
    pose: tuple[float, float, float]  # current pose in ``frame_id``
    frame_id: str
    distance_remaining_m: float
    eta_s: float
    navigation_time_s: float
    recoveries: int


def decode_feedback(data: bytes) -> Feedback:
    msg = _de(data, f"{PKG}_FeedbackMessage")
    fb = msg.feedback
    d = float(fb.distance_remaining)
    if not math.isfinite(d) or d < 0:
        raise Nav2WireError(f"FeedbackMessage: distance_remaining must be finite and >= 0, got {d}")
    eta = fb.estimated_time_remaining.sec + fb.estimated_time_remaining.nanosec * 1e-9
    nav = fb.navigation_time.sec + fb.navigation_time.nanosec * 1e-9
    pose = planar(fb.current_pose.pose, "FeedbackMessage")
    return Feedback(
        _uuid_bytes(msg.goal_id), pose, fb.current_pose.header.frame_id, d, eta, nav, int(fb.number_of_recoveries)
    )


def decode_status_array(data: bytes) -> list[tuple[bytes, int]]:
    """``GoalStatusArray`` -> [(goal id, status)]."""
    msg = _de(data, "action_msgs/msg/GoalStatusArray")
    out = []
    for st in msg.status_list:
        if int(st.status) not in STATUS_NAMES:
            raise Nav2WireError(f"GoalStatusArray: status {int(st.status)} is not an action_msgs/GoalStatus value")
        out.append((_uuid_bytes(st.goal_info.goal_id), int(st.status)))
    return out


def decode_pose_cov(data: bytes) -> tuple[tuple[float, float, float], str, int]:
    """``geometry_msgs/PoseWithCovarianceStamped`` (amcl_pose) -> ((x, y, yaw), frame_id, stamp ns)."""
    msg = _de(data, "geometry_msgs/msg/PoseWithCovarianceStamped")
    return planar(msg.pose.pose, "amcl_pose"), msg.header.frame_id, _stamp_ns(msg.header.stamp)


def decode_tf(data: bytes) -> list[tuple[str, str, tuple[float, float, float]]]:
    """``tf2_msgs/TFMessage`` -> [(parent, child, planar transform (x, y, yaw))] (z and roll / pitch dropped:
    map, odom and base_link are planar frames)."""
    msg = _de(data, "tf2_msgs/msg/TFMessage")
    out = []
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        P = _T("geometry_msgs/msg/Pose")(position=_T("geometry_msgs/msg/Point")(x=tr.x, y=tr.y, z=tr.z), orientation=q)
        out.append((t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/"), planar(P, "tf")))
    return out


# ---------------------------------------------------------------------------------------------- server side
@dataclass(frozen=True)
class GoalRequest:
    goal_id: bytes
    pose: tuple[float, float, float]
    frame_id: str
    stamp_ns: int
    behavior_tree: str


def decode_send_goal(data: bytes) -> GoalRequest:
    msg = _de(data, f"{PKG}_SendGoal_Request")
    ps = msg.goal.pose
    return GoalRequest(
        _uuid_bytes(msg.goal_id),
        planar(ps.pose, "SendGoal_Request"),
        ps.header.frame_id,
        _stamp_ns(ps.header.stamp),
        msg.goal.behavior_tree,
    )


def encode_send_goal_response(accepted: bool, stamp_ns: int) -> bytes:
    return _ser(
        _T(f"{PKG}_SendGoal_Response")(accepted=bool(accepted), stamp=_time(stamp_ns)), f"{PKG}_SendGoal_Response"
    )


def decode_get_result_request(data: bytes) -> bytes:
    return _uuid_bytes(_de(data, f"{PKG}_GetResult_Request").goal_id)


def encode_get_result_response(result: Result, distro: str = "humble") -> bytes:
    T = typestore(distro).types
    if distro == "humble":
        res = T[f"{PKG}_Result"](result=T["std_msgs/msg/Empty"](structure_needs_at_least_one_member=0))
    else:
        res = T[f"{PKG}_Result"](error_code=int(result.error_code), error_msg=result.error_msg)
    return _ser(
        T[f"{PKG}_GetResult_Response"](status=int(result.status), result=res), f"{PKG}_GetResult_Response", distro
    )


def decode_cancel_request(data: bytes) -> bytes:
    return _uuid_bytes(_de(data, "action_msgs/srv/CancelGoal_Request").goal_info.goal_id)


def encode_cancel_response(code: int, goal_ids: list[bytes], stamp_ns: int) -> bytes:
    infos = [_T("action_msgs/msg/GoalInfo")(goal_id=_uuid(g), stamp=_time(stamp_ns)) for g in goal_ids]
    msg = _T("action_msgs/srv/CancelGoal_Response")(return_code=int(code), goals_canceling=infos)
    return _ser(msg, "action_msgs/srv/CancelGoal_Response")


def encode_feedback(
    goal_id: bytes, pose, frame_id: str, stamp_ns: int, distance_m: float, eta_s: float, nav_s: float
) -> bytes:
    fb = _T(f"{PKG}_Feedback")(
        current_pose=pose_stamped(pose, stamp_ns, frame_id),
        navigation_time=_duration(nav_s),
        estimated_time_remaining=_duration(eta_s),
        number_of_recoveries=0,
        distance_remaining=float(distance_m),
    )
    return _ser(_T(f"{PKG}_FeedbackMessage")(goal_id=_uuid(goal_id), feedback=fb), f"{PKG}_FeedbackMessage")


def encode_status_array(goals: list[tuple[bytes, int, int]]) -> bytes:
    """[(goal id, accept stamp ns, status)] -> ``GoalStatusArray``."""
    T = typestore().types
    lst = [
        T["action_msgs/msg/GoalStatus"](
            goal_info=T["action_msgs/msg/GoalInfo"](goal_id=_uuid(g), stamp=_time(ns)), status=int(s)
        )
        for g, ns, s in goals
    ]
    return _ser(T["action_msgs/msg/GoalStatusArray"](status_list=lst), "action_msgs/msg/GoalStatusArray")


def encode_pose_cov(pose, frame_id: str, stamp_ns: int) -> bytes:
    """(x, y, yaw) -> ``PoseWithCovarianceStamped`` (amcl_pose; a small diagonal covariance)."""
    import numpy as np

    T = typestore().types
    ps = pose_stamped(pose, stamp_ns, frame_id)
    cov = np.zeros(36, dtype=np.float64)
    cov[[0, 7, 35]] = (0.0025, 0.0025, 0.0012)
    msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=ps.header, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=ps.pose, covariance=cov)
    )
    return _ser(msg, "geometry_msgs/msg/PoseWithCovarianceStamped")
