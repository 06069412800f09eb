"""ROS 2 interop without a ROS install: goals as CDR ``geometry_msgs/msg/PoseStamped`` (rosbags' typestore).

zenoh-bridge-ros2dds forwards a zenoh key to a ROS 2 topic with the CDR bytes as they are (encapsulation
header included): publishing these bytes on ``goal_pose`` (the key of the ROS 2 topic ``/goal_pose``, see
:mod:`execution.keys`) hands the goal to Nav2. The pose is in the ``map`` frame by default (Nav2's global
frame; it is this stack's world frame), z = 0, orientation a yaw quaternion.
"""

from __future__ import annotations

import math
from functools import lru_cache

from vbm.mapping.workspace import WORLD_FRAME

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


@lru_cache(maxsize=1)
def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def encode_pose_stamped(pose, stamp_ns: int, frame_id: str = WORLD_FRAME) -> bytes:
    """(x, y, yaw) world pose -> CDR bytes of a PoseStamped (little-endian, with encapsulation header)."""
    ts = _typestore()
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
    msg = _typestore().deserialize_cdr(bytes(data), POSE_STAMPED)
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
