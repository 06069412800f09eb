"""Live TF from the planner: the rig, the robot and the goal on ``tf`` / ``tf_static`` while ``vbm-run`` runs.

CDR ``tf2_msgs/msg/TFMessage`` on the keys zenoh-bridge-ros2dds maps to the ROS 2 topics ``/tf`` and
``/tf_static`` (``[<robot.nav2.ros_namespace>/]tf``, :class:`vbm.common.keys.ActionKeys`), so that RViz or Foxglove
on the robot's ROS 2 side shows them (the bridge's allow list must let ``/tf`` and ``/tf_static`` subscribers
through: ``vbm-certs init`` writes it so). Frames: the tree of :mod:`vbm.common.frames`.

* ``tf_static``, every second (a plain zenoh put is not latched: late subscribers get it within a second):
  ``map -> world`` (``robot.map_from_world``, when the two frames have different names) and, with
  ``zenoh.tf_cameras``, ``world -> <camera>_color_optical_frame`` for every camera of the last map (its
  calibrated ``T_world_camera``).
* ``tf``, every ``zenoh.tf_period_s``: ``world -> vbm_goal`` (the last goal sent), and ``world -> base_link``
  from the robot's latest pose when that pose carries no odometry; a robot with odometry (``vbm-nav2``) has its
  own ``map -> odom -> base_link`` on ``/tf``, which the planner does not repeat.

Publishing runs on its own thread; a failure is logged once per 10 s and never reaches the loop.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from vbm.common.frames import BASE_FRAME, GOAL_FRAME, camera_frame
from vbm.common.geometry import se2_matrix
from vbm.common.keys import ActionKeys
from vbm.common.rosmsg import encode_tf_many

log = logging.getLogger(__name__)
STATIC_PERIOD_S = 1.0


class LiveTF:
    """See module doc. ``pose_fn()`` -> the robot's latest :class:`vbm.execution.messages.RobotPose` or None."""

    def __init__(
        self,
        session,
        keys: ActionKeys,
        world_frame: str,
        map_frame: str,
        map_from_world=(0.0, 0.0, 0.0),
        pose_fn=None,
        period_s: float = 0.1,
        cameras: bool = True,
    ):
        self.world_frame, self.cameras = world_frame, cameras
        self.pose_fn = pose_fn or (lambda: None)
        self.period_s = float(period_s)
        self._static: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)
        if map_frame != world_frame:
            self._static[world_frame] = (map_frame, se2_matrix(map_from_world))
        self._goal: np.ndarray | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pub_static = session.declare_publisher(keys.tf_static)
        self._pub = session.declare_publisher(keys.tf)
        self.published = 0
        self._last_error = 0.0
        self._thread = threading.Thread(target=self._run, name="vbm-live-tf", daemon=True)

    def start(self) -> LiveTF:
        self._thread.start()
        return self

    # ----------------------------------------------------------------------------------- loop events
    def cameras_of(self, frame) -> None:
        """The cameras of a captured map (:class:`vbm.mapping.source.MapFrame`: its ``frames``, each with the
        camera's name and ``T_world_camera`` where calibrated)."""
        if not self.cameras:
            return
        try:
            cams = {
                camera_frame(f["camera"]): np.asarray(f["T_world_camera"], dtype=np.float64).reshape(4, 4)
                for f in getattr(frame, "frames", None) or ()
                if "T_world_camera" in f
            }
        except (KeyError, TypeError, ValueError) as exc:  # a frame without a usable name or pose: not drawn
            log.warning("live tf: cameras not drawn (%s: %s)", type(exc).__name__, str(exc)[:120])
            return
        with self._lock:
            self._static.update({c: (self.world_frame, T) for c, T in cams.items()})

    def goal(self, goal) -> None:
        """A goal was sent: ``vbm_goal`` is its base pose (world frame) until the next one."""
        with self._lock:
            self._goal = se2_matrix(goal.pose)
        self._publish_dynamic()

    # ----------------------------------------------------------------------------------- publishing
    def _run(self) -> None:
        next_static = 0.0
        while not self._stop.wait(self.period_s):
            now = time.monotonic()
            if now >= next_static:
                next_static = now + STATIC_PERIOD_S
                with self._lock:
                    static = [(p, c, T) for c, (p, T) in self._static.items()]
                self._put(self._pub_static, static)
            self._publish_dynamic()

    def _publish_dynamic(self) -> None:
        out = []
        with self._lock:
            if self._goal is not None:
                out.append((self.world_frame, GOAL_FRAME, self._goal))
        try:
            pose = self.pose_fn()
        except Exception:  # noqa: BLE001 - a pose board that is closing
            pose = None
        if pose is not None and pose.odom is None:
            out.append((self.world_frame, BASE_FRAME, se2_matrix(pose.pose)))
        self._put(self._pub, out)

    def _put(self, pub, transforms: list) -> None:
        if not transforms or self._stop.is_set():
            return
        try:
            pub.put(encode_tf_many(transforms, time.time_ns()))
            self.published += 1
        except Exception as exc:  # noqa: BLE001 - never into the loop; a closed session ends it anyway
            if time.monotonic() - self._last_error > 10.0:
                self._last_error = time.monotonic()
                log.warning("live tf: publication failed (%s: %s)", type(exc).__name__, str(exc)[:120])

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for pub in (self._pub, self._pub_static):
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass
