"""The zenoh key layout: every key expression the stack uses is built here and nowhere else.

=================================  ==========================  =============================================
key expression                     direction                   payload (see :mod:`execution.messages`)
=================================  ==========================  =============================================
``<ns>/<robot>/goal``              planner -> robot            :class:`~execution.messages.Goal` (JSON)
``<ns>/<robot>/status``            robot -> planner            :class:`~execution.messages.Status` (JSON)
``<ns>/<robot>/pose``              robot -> planner            :class:`~execution.messages.RobotPose` (JSON)
``<ns>/<robot>/cancel``            planner -> robot            ``{"type": "cancel", "goal_id": ...}`` (JSON)
``<ns>/<robot>/alive``             robot (liveliness token)    none: present while the robot is online
``<ns>/<robot>/sim/reset``         queryable on a sim robot    scene (JSON) -> the robot's pose (JSON)
``<ns>/planner/alive``             planner (liveliness token)  none: present while the planner runs
``<ns>/planner/plan``              queryable on the planner    plan request (JSON) -> plan (JSON)
``<ns>/planner/trigger``           anyone -> ``vbm-run``       any payload: make the next decision
``<ns>/planner/target``            anyone -> ``vbm-run``       the object to grasp: JSON or CDR ``PoseStamped``
``<camera>/color/image_raw``       camera -> viewers           CDR ``sensor_msgs/Image`` rgb8 (preview)
``<camera>/depth/image_raw``       camera -> viewers           CDR ``sensor_msgs/Image`` 32FC1 / 16UC1
``<camera>/color/camera_info``     camera -> viewers           CDR ``sensor_msgs/CameraInfo``
``<ns>/cams/<camera>/view``        queryable on a camera       ``?n=50`` -> averaged view (:mod:`execution.camlink`)
``<ns>/cams/<camera>/alive``       camera (liveliness token)   none: present while the camera runs
``goal_pose`` (``ros_goal_key``)   planner -> ROS 2            CDR ``geometry_msgs/msg/PoseStamped`` (off by default)
``[<rns>/]<action>/_action/...``   Nav2 (bridged) <-> adapter  NavigateToPose: :class:`ActionKeys`
``[<rns>/]amcl_pose``, ``tf``      Nav2 (bridged) -> adapter   CDR ``PoseWithCovarianceStamped``, ``TFMessage``
=================================  ==========================  =============================================

``<ns>`` is the namespace (default ``vbm``), ``<robot>`` the robot name (default ``sim``). The camera
preview keys have no namespace either: they are the keys zenoh-bridge-ros2dds gives the ROS 2 camera
drivers' topics, so a bridged ``realsense2_camera`` looks like one of ours.
The ROS 2 key has no namespace: zenoh-bridge-ros2dds maps the ROS 2 topic ``/goal_pose`` to the zenoh
key ``goal_pose`` (leading slash stripped; a bridge started with ``namespace: /bot1`` maps
``/bot1/goal_pose`` to the same key), which is what Nav2's ``bt_navigator`` listens to.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from vbm.common.workspace import WORLD_FRAME

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")
_KEY = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")


class KeyError_(ValueError):  # noqa: N801 - not the builtin KeyError
    """A robot, camera or namespace name is not a valid single zenoh key chunk."""


def check_chunk(name: str, what: str) -> str:
    """Return ``name`` if it is one key chunk (letters, digits, ``_ . -``), else raise :class:`KeyError_`."""
    if not isinstance(name, str) or not _CHUNK.match(name):
        raise KeyError_(f"{what} {name!r} must be one zenoh key chunk: letters, digits, '_', '.', '-' only")
    return name


def check_key(key: str, what: str) -> str:
    """Return ``key`` if it is a plain key expression (chunks joined by ``/``, no wildcards)."""
    if not isinstance(key, str) or not _KEY.match(key):
        raise KeyError_(f"{what} {key!r} must be chunks of letters, digits, '_', '.', '-' joined by '/'")
    return key


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot (and the shared planner / camera keys) in a namespace."""

    robot: str = "sim"
    namespace: str = "vbm"
    ros_goal_key: str = "goal_pose"
    world_frame: str = WORLD_FRAME  # one name for the world frame: goals, poses, the ROS 2 goal, recordings

    def __post_init__(self) -> None:
        check_chunk(self.robot, "robot name")
        check_key(self.namespace, "namespace")
        check_key(self.ros_goal_key, "ros_goal_key")

    @property
    def goal(self) -> str:
        return f"{self.namespace}/{self.robot}/goal"

    @property
    def status(self) -> str:
        return f"{self.namespace}/{self.robot}/status"

    @property
    def pose(self) -> str:
        return f"{self.namespace}/{self.robot}/pose"

    @property
    def cancel(self) -> str:
        return f"{self.namespace}/{self.robot}/cancel"

    @property
    def alive(self) -> str:
        return f"{self.namespace}/{self.robot}/alive"

    @property
    def planner_alive(self) -> str:
        """The planner's liveliness token: a robot whose planner is gone stops its goal."""
        return f"{self.namespace}/planner/alive"

    @property
    def sim_reset(self) -> str:
        return f"{self.namespace}/{self.robot}/sim/reset"

    @property
    def plan(self) -> str:
        return f"{self.namespace}/planner/plan"

    @property
    def trigger(self) -> str:
        return f"{self.namespace}/planner/trigger"

    @property
    def target(self) -> str:
        """The object the next decisions are for (:mod:`vbm.execution.target`); without one, the green cube."""
        return f"{self.namespace}/planner/target"

    def check_camera(self, name: str) -> str:
        """A camera name (one key chunk, e.g. ``cam0``), checked."""
        return check_chunk(name, "camera name")

    def cam_topic(self, name: str, topic: str) -> str:
        """Preview key of a camera, as zenoh-bridge-ros2dds names the ROS 2 topic ``/NAME/...``:
        ``color`` -> ``NAME/color/image_raw``, ``depth`` -> ``NAME/depth/image_raw``,
        ``info`` -> ``NAME/color/camera_info``."""
        suffix = {"color": "color/image_raw", "depth": "depth/image_raw", "info": "color/camera_info"}
        if topic not in suffix:
            raise KeyError_(f"camera topic must be one of {sorted(suffix)}, got {topic!r}")
        return f"{self.check_camera(name)}/{suffix[topic]}"

    def cam_view(self, name: str) -> str:
        """Queryable of a camera's averaged view."""
        return f"{self.namespace}/cams/{self.check_camera(name)}/view"

    def cam_alive(self, name: str) -> str:
        """Liveliness token of a camera process."""
        return f"{self.namespace}/cams/{self.check_camera(name)}/alive"

    @property
    def all_cams_alive(self) -> str:
        return f"{self.namespace}/cams/*/alive"


@dataclass(frozen=True)
class ActionKeys:
    """Keys of a ROS 2 action and the robot's ROS topics as zenoh-bridge-ros2dds names them (``vbm-nav2``).

    The bridge maps the ROS name ``/<name>`` to the key ``<name>`` (leading slash stripped) and prefixes every key
    with its own ``namespace`` setting (``namespace: /bot1`` -> ``bot1/...``), which is ``ros_namespace`` here
    (empty: none). An action ``A`` has the queryables ``A/_action/send_goal``, ``cancel_goal``, ``get_result``
    and the publications ``A/_action/feedback``, ``A/_action/status`` (see :mod:`vbm.execution.nav2.wire`)."""

    action: str = "navigate_to_pose"
    ros_namespace: str = ""

    def __post_init__(self) -> None:
        check_key(self.action, "action name")
        if self.ros_namespace:
            check_key(self.ros_namespace, "ROS namespace")

    def topic(self, name: str) -> str:
        """The key of the ROS topic (or service) ``name`` (no leading slash)."""
        check_key(name, "ROS topic")
        return f"{self.ros_namespace}/{name}" if self.ros_namespace else name

    def _action(self, part: str) -> str:
        return self.topic(f"{self.action}/_action/{part}")

    @property
    def send_goal(self) -> str:
        return self._action("send_goal")

    @property
    def cancel_goal(self) -> str:
        return self._action("cancel_goal")

    @property
    def get_result(self) -> str:
        return self._action("get_result")

    @property
    def feedback(self) -> str:
        return self._action("feedback")

    @property
    def status(self) -> str:
        return self._action("status")

    @property
    def amcl_pose(self) -> str:
        return self.topic("amcl_pose")

    @property
    def tf(self) -> str:
        return self.topic("tf")

    @property
    def tf_static(self) -> str:
        return self.topic("tf_static")
