"""The simulated robot behind a Nav2 front: ``vbm-robot --sim --nav2`` (a sim-backed Nav2 stand-in).

It is :class:`vbm.sim.robot.server.SimRobotServer` (the same scenes, footprint checks, paths on the costmap and
drive) with the NavigateToPose action of :mod:`vbm.execution.nav2.server` in place of our key layout, and
``amcl_pose`` / ``tf`` in place of our pose key, all in the CDR that zenoh-bridge-ros2dds carries: what a ROS 2
robot running Nav2 shows the network. ``vbm-nav2`` then makes it a robot of our key layout again, so the live
loop runs through the adapter against a robot that moves in the simulated room. Navigation only: a goal ends
at the base pose (no grasp), as Nav2's does. The ``sim/reset`` queryable stays (the test bench's episodes).

Mapping of the simulated robot's statuses to the action: a goal is accepted when its footprint is clear on the
scene (a running goal is preempted, as bt_navigator does), ``navigating`` is feedback (the path's length as
distance remaining), ``succeeded`` ends it SUCCEEDED, ``failed`` ABORTED (CANCELED after a cancel request).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from vbm.common.frames import BASE_FRAME, ODOM_FRAME
from vbm.common.geometry import se2_compose, se2_invert, se2_matrix
from vbm.common.keys import ActionKeys, Keys
from vbm.common.rosmsg import encode_tf
from vbm.execution.messages import ACCEPTED, FAILED, NAVIGATING, REJECTED, SUCCEEDED, Goal, Status, encode_cancel
from vbm.execution.nav2 import wire
from vbm.execution.nav2.server import ActionServer
from vbm.sim.robot.server import SimRobotServer, check_on_scene

log = logging.getLogger(__name__)


class _Front:
    """What :class:`SimRobotServer` calls its link: statuses go to the action, poses out as amcl_pose and tf."""

    def __init__(self, robot: SimNav2Server, session, keys: Keys, akeys: ActionKeys, distro: str):
        import zenoh

        self.robot, self.keys = robot, keys
        cdr = zenoh.Encoding.APPLICATION_CDR
        self.reset_q = session.declare_queryable(keys.sim_reset, lambda q: robot._q.put(("reset", q)))
        self.amcl = session.declare_publisher(akeys.amcl_pose, encoding=cdr)
        self.tf = session.declare_publisher(akeys.tf, encoding=cdr)
        self.action = ActionServer(session, akeys, robot._nav2_goal, robot._nav2_cancel, distro)

    def publish_status(self, st: Status) -> None:
        self.robot._nav2_status(st)

    def publish_pose(self, p) -> None:
        r = self.robot
        pose = se2_compose(r.map_from_world, p.pose)
        now = time.time_ns()
        self.amcl.put(wire.encode_pose_cov(pose, r.map_frame, now))
        self.tf.put(encode_tf(r.map_frame, ODOM_FRAME, np.eye(4), now))
        self.tf.put(encode_tf(ODOM_FRAME, BASE_FRAME, se2_matrix(pose), now))

    def close(self) -> None:
        self.action.close()
        for ent in (self.reset_q, self.amcl, self.tf):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass


class SimNav2Server(SimRobotServer):
    """See module doc. Start / stop as :class:`SimRobotServer`."""

    def __init__(
        self,
        session,
        keys: Keys,
        akeys: ActionKeys = ActionKeys(),
        distro: str = "humble",
        map_frame: str = "map",
        map_from_world=(0.0, 0.0, 0.0),
        **kw,
    ):
        self.akeys, self.distro, self.map_frame = akeys, distro, map_frame
        self.map_from_world = tuple(float(v) for v in map_from_world)
        self._uuid_of: dict[str, bytes] = {}  # our goal id (the UUID's hex) -> the action's goal id
        self._cancel_asked: set[str] = set()
        super().__init__(session, keys, **kw)
        self.grasp = False

    def _make_link(self, session, keys: Keys):
        return _Front(self, session, keys, self.akeys, self.distro)

    # ------------------------------------------------------------------------------- the action's side
    def _nav2_goal(self, req: wire.GoalRequest) -> bool:
        """On zenoh's thread: accept a goal whose footprint is clear on the scene; it preempts a running one."""
        if req.frame_id != self.map_frame or self.scene is None:
            return False
        pose = se2_compose(se2_invert(self.map_from_world), req.pose)
        if check_on_scene(pose, self.scene, self.ws):
            return False
        gid = req.goal_id.hex()
        self._uuid_of[gid] = req.goal_id
        preempt = self.running is not None
        self._enqueue(Goal(gid, *pose, frame_id=self.keys.world_frame, preempt=preempt).encode())
        if preempt:
            self._why = f"cancelled: preempted by goal {gid}"
            self._interrupt.set()
        return True

    def _nav2_cancel(self, goal_id: bytes) -> bool:
        gid = goal_id.hex()
        if gid != self.running and gid not in self._queued:
            return False
        self._cancel_asked.add(gid)
        self._on_cancel(encode_cancel(gid))
        return True

    def _nav2_status(self, st: Status) -> None:
        """The simulated robot's status of a goal -> the action's feedback / end."""
        uuid = self._uuid_of.get(st.goal_id or "")
        if uuid is None:
            return
        srv = self.link.action
        if st.state == ACCEPTED:
            srv.set_status(uuid, wire.STATUS_EXECUTING)
        elif st.state == NAVIGATING:
            length = float(st.detail.get("path_length_m", 0.0))
            length = length if math.isfinite(length) else 0.0
            speed = self.drive_speed
            srv.feedback(
                uuid,
                se2_compose(self.map_from_world, self.pose),
                self.map_frame,
                length,
                length / speed if speed > 0 else 0.0,
                0.0,
            )
        elif st.state == SUCCEEDED:
            srv.finish(uuid, wire.STATUS_SUCCEEDED)
        elif st.state in (FAILED, REJECTED):
            cancelled = st.goal_id in self._cancel_asked or st.reason_code == "cancelled"
            status = wire.STATUS_CANCELED if cancelled else wire.STATUS_ABORTED
            srv.finish(uuid, status, 0 if cancelled else 9000, st.reason[:200])
