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
(or a driver's layout)             ROS 2 driver -> planner     the same three, on :class:`CameraTopics` keys
``<ns>/cams/<camera>/view``        queryable on a camera       ``?n=50`` -> averaged view (:mod:`execution.camlink`)
``<ns>/cams/<camera>/alive``       camera (liveliness token)   none: present while the camera runs
``goal_pose`` (``ros_goal_key``)   planner -> ROS 2            CDR ``geometry_msgs/msg/PoseStamped`` (off by default)
``[<rns>/]<action>/_action/...``   Nav2 (bridged) <-> adapter  NavigateToPose: :class:`ActionKeys`
``[<rns>/]amcl_pose``, ``tf``      Nav2 (bridged) -> adapter   CDR ``PoseWithCovarianceStamped``, ``TFMessage``
=================================  ==========================  =============================================

``<ns>`` is the namespace (default ``vbm``), ``<robot>`` the robot name (default ``sim``). The camera
preview keys have no namespace either: they are the keys zenoh-bridge-ros2dds gives the ROS 2 camera
drivers' topics. The official drivers publish under their own names (:data:`CAMERA_LAYOUTS`, picked per camera by
the config tree's ``cameras.layout`` / ``cameras.layouts``): ``realsense2_camera`` with ``camera_name:=cam0``
publishes ``/camera/cam0/color/image_raw``, ``/camera/cam0/color/camera_info`` and the depth registered to colour on
``/camera/cam0/aligned_depth_to_color/image_raw`` (keys ``camera/cam0/...``); ``orbbec_camera`` with
``camera_name:=cam0 depth_registration:=true`` publishes ``/cam0/color/image_raw``, ``/cam0/color/camera_info``
and ``/cam0/depth/image_raw`` (our own layout).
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


CAMERA_TOPICS = ("color", "depth", "info")  # the three topics a camera's view is made from
CAMERA_LAYOUTS = ("vbm", "realsense2_camera", "orbbec_camera")  # the presets of :func:`camera_layout`


def topic_template(template: str, what: str) -> str:
    """A camera topic template, checked and in key form: a ROS 2 topic or zenoh key with ``{name}`` (the camera's
    name) in it, e.g. ``/camera/{name}/color/image_raw``. A leading ``/`` is dropped, as zenoh-bridge-ros2dds maps
    the ROS topic ``/a/b`` to the key ``a/b``.

    Raises:
        KeyError_: no ``{name}``, another ``{...}`` field, or not a key once the name is filled in.
    """
    if not isinstance(template, str) or "{name}" not in template:
        raise KeyError_(f"{what} {template!r} must contain {{name}} (the camera's name), e.g. '/camera/{{name}}/...'")
    key = template.removeprefix("/")
    filled = key.replace("{name}", "cam0")
    if "{" in filled or "}" in filled:
        raise KeyError_(f"{what} {template!r}: only the field {{name}} may be used")
    try:
        check_key(filled, what)
    except KeyError_:
        raise KeyError_(f"{what} {template!r} must be chunks of letters, digits, '_', '.', '-' joined by '/'") from None
    return key


@dataclass(frozen=True)
class CameraTopics:
    """Where one camera's frames are on zenoh: three key templates with ``{name}`` (the camera's name).

    * ``color``: ``sensor_msgs/Image`` rgb8 (bgr8 accepted), (H, W, 3);
    * ``depth``: ``sensor_msgs/Image`` 16UC1 (mm) or 32FC1 (m), registered to colour: the same (H, W) and the
      colour camera's optical frame (``NAME_color_optical_frame``);
    * ``info``: the colour camera's ``sensor_msgs/CameraInfo``.

    ``layout`` names where the templates come from (a preset of :data:`CAMERA_LAYOUTS`, or ``custom``). The
    default is our own camera processes' preview keys (``NAME/color/image_raw`` ...).
    """

    color: str = "{name}/color/image_raw"
    depth: str = "{name}/depth/image_raw"
    info: str = "{name}/color/camera_info"
    layout: str = "vbm"

    def __post_init__(self) -> None:
        for topic in CAMERA_TOPICS:
            object.__setattr__(self, topic, topic_template(getattr(self, topic), f"camera {topic} topic"))

    def key(self, name: str, topic: str) -> str:
        """The key of camera ``name``'s ``topic`` (``color``, ``depth`` or ``info``)."""
        if topic not in CAMERA_TOPICS:
            raise KeyError_(f"camera topic must be one of {list(CAMERA_TOPICS)}, got {topic!r}")
        return getattr(self, topic).replace("{name}", check_chunk(name, "camera name"))


def camera_layout(preset: str, namespace: str | None = None) -> CameraTopics:
    """The topics an official ROS 2 camera driver publishes today, as zenoh-bridge-ros2dds gives them as keys.

    * ``realsense2_camera`` (realsense-ros 4.x, ``rs_launch.py camera_namespace:=NS camera_name:=NAME
      align_depth.enable:=true``): ``NS/NAME/color/image_raw``, ``NS/NAME/aligned_depth_to_color/image_raw``
      (16UC1 mm), ``NS/NAME/color/camera_info``; ``namespace`` is the driver's ``camera_namespace`` (default
      ``camera``, ``""`` for none);
    * ``orbbec_camera`` (OrbbecSDK_ROS2, ``gemini2L.launch.py camera_name:=NAME depth_registration:=true``; the
      launch files push ``camera_name`` as the namespace): ``NAME/color/image_raw``, ``NAME/depth/image_raw``
      (16UC1 mm, registered to colour), ``NAME/color/camera_info``; ``namespace``: a namespace above it (default
      none);
    * ``vbm``: our own camera processes' preview keys (the same keys as ``orbbec_camera``; no namespace).

    Raises:
        KeyError_: an unknown preset, or a namespace that is not a key (or one given to ``vbm``).
    """
    if preset not in CAMERA_LAYOUTS:
        raise KeyError_(f"unknown camera layout {preset!r}: use one of {', '.join(CAMERA_LAYOUTS)} or custom templates")
    if preset == "vbm" and namespace:
        raise KeyError_("camera layout 'vbm' takes no namespace (our camera processes publish NAME/...)")
    ns = ("camera" if preset == "realsense2_camera" else "") if namespace is None else namespace.strip("/")
    if ns:
        check_key(ns, f"{preset} namespace")
    pre = f"{ns}/{{name}}" if ns else "{name}"
    depth = "aligned_depth_to_color/image_raw" if preset == "realsense2_camera" else "depth/image_raw"
    return CameraTopics(f"{pre}/color/image_raw", f"{pre}/{depth}", f"{pre}/color/camera_info", preset)


DEFAULT_CAMERA_TOPICS = CameraTopics()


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

    def cam_topic(self, name: str, topic: str, layout: CameraTopics | None = None) -> str:
        """Key of a camera's topic, as zenoh-bridge-ros2dds names the ROS 2 topic (leading ``/`` dropped). With
        the default layout (our camera processes' preview): ``color`` -> ``NAME/color/image_raw``, ``depth`` ->
        ``NAME/depth/image_raw``, ``info`` -> ``NAME/color/camera_info``; ``layout``: a driver's
        (:func:`camera_layout`) or custom templates."""
        return (layout or DEFAULT_CAMERA_TOPICS).key(name, topic)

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
