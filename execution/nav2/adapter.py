"""The robot of our key layout for a ROS 2 robot running Nav2 behind zenoh-bridge-ros2dds (``vbm-nav2``).

Towards the planner it is a robot like the simulated one (:class:`vbm.execution.transport.RobotLink`: goals,
statuses, poses, cancel, the liveliness token); towards the robot it is a NavigateToPose action client on the
keys the bridge gives the action (:mod:`vbm.execution.nav2.wire`). Navigation only: a goal ends when Nav2's
navigation ends (no grasp is tried; a grasp hook is not built).

Per goal, one at a time, on one worker thread (zenoh's callbacks only decode and hand over):

1. decode (``rejected``, ``malformed``); a goal id seen before gets its earlier statuses again (the planner's
   retries); a goal past its deadline is ``rejected``, ``stale``; a goal while one runs is ``rejected``,
   ``busy`` unless it says ``preempt`` (the running one is cancelled first);
2. the pose goes from the rig's world frame to the robot's map frame (``robot.map_from_world``) and out as
   ``send_goal`` with a fresh UUID, frame ``robot.map_frame``: the answer gives ``accepted`` or ``rejected``
   (``nav2_rejected``; no answer in ``send_timeout_s``: ``nav2_no_answer``);
3. ``get_result`` is asked at once and held until the goal ends; meanwhile Nav2's feedback for this goal is
   forwarded as ``navigating`` (distance remaining, ETA) every ``feedback_period_s``;
4. the result gives ``succeeded``, or ``failed`` with ``nav_aborted`` (with Jazzy's error code and text),
   ``cancelled`` (ours, the planner gone, or Nav2's own), ``nav2_lost`` (no result: the server went away).

Our cancel request and a planner whose liveliness token goes away (``robot.on_planner_lost: stop``) become a
``cancel_goal`` of the running goal. The liveliness token is held while the action server answers: every
``probe_s`` a ``get_result`` for a random id (which rclcpp_action answers at once with status UNKNOWN);
``probe_misses`` in a row without an answer withdraw it. The robot's pose comes from ``amcl_pose`` or from TF
(``map -> odom -> base_link``, or ``map -> base_link``), goes into the world frame and out on our pose key every
``pose_period_s``, with the base in the odometry frame (``odom -> base_link`` from TF, where the robot publishes
it) so that the planner records ``map -> odom -> base_link``. Every message that cannot be believed (a reply,
feedback, status, pose or TF that does not decode) is counted and logged with its key
(:class:`vbm.execution.transport.BadLog`); nothing escapes a callback.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field

from vbm.common.config import Nav2Settings
from vbm.common.geometry import se2_compose, se2_invert
from vbm.common.keys import ActionKeys, Keys
from vbm.execution.messages import (
    ACCEPTED,
    FAILED,
    NAVIGATING,
    REJECTED,
    SUCCEEDED,
    Goal,
    MessageError,
    RobotPose,
    Status,
    decode_cancel,
)
from vbm.execution.nav2 import wire
from vbm.execution.transport import BadLog, RobotLink

log = logging.getLogger(__name__)
MAX_REMEMBERED = 4096
FRESH_POSE_S = 0.5  # after a goal's end, wait this long for a pose from after it
AT_GOAL_M = 0.05  # ... unless the last pose is this close to the goal


@dataclass
class _Running:
    goal: Goal
    uuid: bytes
    target: tuple = (0.0, 0.0, 0.0)  # the goal in the map frame
    accepted: bool = False
    why_cancel: str = ""
    last_feedback: float = 0.0
    travelled_m: float = 0.0
    last_pose: tuple | None = None
    done: threading.Event = field(default_factory=threading.Event)


class Nav2Adapter:
    """See module doc. ``start()`` it, ``stop()`` it."""

    def __init__(
        self,
        session,
        keys: Keys,
        settings: Nav2Settings = Nav2Settings(),
        map_frame: str = "map",
        map_from_world=(0.0, 0.0, 0.0),
        on_planner_lost: str = "stop",
    ):
        import zenoh

        self.keys, self.s, self.session = keys, settings, session
        self.ak = ActionKeys(settings.action, settings.ros_namespace)
        self.map_frame = map_frame
        self.map_from_world = tuple(float(v) for v in map_from_world)
        self.world_from_map = se2_invert(self.map_from_world)
        self.on_planner_lost = on_planner_lost
        self.bad = BadLog("vbm-nav2")
        self.pose_map: tuple[float, float, float] | None = None  # the robot in the map frame
        self._pose_t = 0.0  # perf_counter time of the last pose from Nav2
        self._tf: dict[tuple[str, str], tuple[float, float, float]] = {}
        self.running: _Running | None = None
        self.server_online = False
        self.handled = 0
        self._seen: dict[str, list[Status]] = {}
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.link = RobotLink(
            session, keys, on_goal=self._on_goal, on_cancel=self._on_cancel, on_planner=self._on_planner, online=False
        )
        self._subs = [
            session.declare_subscriber(self.ak.feedback, self._guard(self.ak.feedback, self._on_feedback)),
            session.declare_subscriber(self.ak.status, self._guard(self.ak.status, self._on_status)),
        ]
        if settings.pose == "amcl_pose":
            self._subs.append(
                session.declare_subscriber(self.ak.amcl_pose, self._guard(self.ak.amcl_pose, self._on_amcl))
            )
        for key in (self.ak.tf, self.ak.tf_static):  # the pose (pose: tf) and odom -> base_link (both)
            self._subs.append(session.declare_subscriber(key, self._guard(key, self._on_tf)))
        m, o, b = map_frame, settings.odom_frame, settings.base_frame
        self._tf_pairs = {(m, b), (m, o), (o, b)}  # the only transforms kept (a robot's tf holds many more)
        self._zenoh = zenoh
        self._threads = [
            threading.Thread(target=self._work, name="vbm-nav2-goals", daemon=True),
            threading.Thread(target=self._probe, name="vbm-nav2-probe", daemon=True),
            threading.Thread(target=self._publish_poses, name="vbm-nav2-pose", daemon=True),
        ]

    # ------------------------------------------------------------------------------- lifecycle
    def start(self) -> Nav2Adapter:
        for t in self._threads:
            t.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Cancel a running goal, withdraw the token, close everything."""
        self._stop.set()
        run = self.running
        if run is not None and run.accepted:
            self._cancel_nav2(run, "cancelled: the adapter shut down")
        self._q.put(None)
        for t in self._threads:
            if t.is_alive():
                t.join(timeout)
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.link.close()

    # ------------------------------------------------------------------------------- zenoh callbacks
    def _guard(self, key: str, fn):
        def cb(sample) -> None:
            try:
                fn(sample.payload.to_bytes())
            except Exception as exc:  # noqa: BLE001 - no exception escapes a zenoh callback
                self.bad(key, exc)

        return cb

    def _on_goal(self, payload: bytes) -> None:
        try:
            run = self.running
            if run is not None and b'"preempt":true' in payload.replace(b" ", b""):
                goal = Goal.decode(payload, self.keys.world_frame)
                if goal.preempt and goal.id != run.goal.id and run.accepted:
                    self._cancel_nav2(run, f"cancelled: preempted by goal {goal.id}")
            elif run is not None:
                gid = Goal.peek_id(payload)
                if gid is not None and gid != run.goal.id and gid not in self._seen:
                    self._say(Status(gid, REJECTED, f"busy: executing goal {run.goal.id}"))
                    return
            self._q.put(payload)
        except Exception as exc:  # noqa: BLE001
            self.bad(self.keys.goal, exc)
            self._q.put(payload)  # the worker answers it (malformed)

    def _on_cancel(self, payload: bytes) -> None:
        try:
            gid = decode_cancel(payload)
        except MessageError as exc:
            self.bad(self.keys.cancel, exc)
            return
        run = self.running
        if run is not None and run.goal.id == gid:
            if run.accepted:
                self._cancel_nav2(run, "cancelled: by the planner")
            else:
                run.why_cancel = "cancelled: by the planner before Nav2 accepted it"

    def _on_planner(self, alive: bool) -> None:
        run = self.running
        if not alive and self.on_planner_lost == "stop" and run is not None:
            log.warning("vbm-nav2: the planner is gone: cancelling goal %s", run.goal.id)
            if run.accepted:
                self._cancel_nav2(run, "planner_lost: the planner's liveliness token went away")
            else:
                run.why_cancel = "planner_lost: the planner's liveliness token went away"

    def _on_feedback(self, data: bytes) -> None:
        fb = wire.decode_feedback(data)
        run = self.running
        if run is None or fb.goal_id != run.uuid or not run.accepted:
            return  # another client's goal, or one that ended
        now = time.perf_counter()
        if now - run.last_feedback < self.s.feedback_period_s:
            return
        run.last_feedback = now
        detail = {
            "distance_remaining_m": round(fb.distance_remaining_m, 4),
            "eta_s": round(fb.eta_s, 3),
            "navigation_time_s": round(fb.navigation_time_s, 3),
            "recoveries": fb.recoveries,
        }
        self._say(Status(run.goal.id, NAVIGATING, detail=detail))

    def _on_status(self, data: bytes) -> None:
        wire.decode_status_array(data)  # checked (a malformed array is logged); the result is get_result's

    def _on_amcl(self, data: bytes) -> None:
        pose, frame, _ = wire.decode_pose_cov(data)
        if frame.lstrip("/") != self.map_frame:
            raise wire.Nav2WireError(f"amcl_pose: frame_id must be {self.map_frame!r}, got {frame[:40]!r}")
        self._set_pose(pose)

    def _on_tf(self, data: bytes) -> None:
        s = self.s
        for parent, child, t in wire.decode_tf(data):
            if (parent, child) in self._tf_pairs:
                self._tf[(parent, child)] = t
        if s.pose != "tf":
            return
        direct = self._tf.get((self.map_frame, s.base_frame))
        if direct is not None:
            self._set_pose(direct)
            return
        a, b = self._tf.get((self.map_frame, s.odom_frame)), self._tf.get((s.odom_frame, s.base_frame))
        if a is not None and b is not None:
            self._set_pose(se2_compose(a, b))

    def _set_pose(self, pose_map) -> None:
        run = self.running
        if run is not None and run.last_pose is not None:
            run.travelled_m += math.hypot(pose_map[0] - run.last_pose[0], pose_map[1] - run.last_pose[1])
        if run is not None:
            run.last_pose = pose_map
        self.pose_map = tuple(float(v) for v in pose_map)
        self._pose_t = time.perf_counter()

    # ------------------------------------------------------------------------------- statuses, poses
    def _say(self, st: Status) -> None:
        run = self.running
        if st.is_final and run is not None and st.goal_id == run.goal.id:
            self.running = None  # before the planner hears it: its next goal must not find us busy
        if st.goal_id is not None and st.state != NAVIGATING:
            if st.goal_id not in self._seen and len(self._seen) >= MAX_REMEMBERED:
                self._seen.pop(next(iter(self._seen)))
            self._seen.setdefault(st.goal_id, []).append(st)
        self.link.publish_status(st)

    def world_pose(self) -> tuple[float, float, float] | None:
        """The robot's pose in the rig's world frame, or None before Nav2 said where it is."""
        p = self.pose_map
        return None if p is None else se2_compose(self.world_from_map, p)

    def _pose_message(self) -> RobotPose | None:
        """The robot's pose for the planner (world frame), with ``odom -> base_link`` where TF gave it."""
        p = self.world_pose()
        if p is None:
            return None
        odom = self._tf.get((self.s.odom_frame, self.s.base_frame))  # REP 105 odom -> base_link
        return RobotPose(*p, frame_id=self.keys.world_frame, odom=odom)

    def _publish_poses(self) -> None:
        while not self._stop.wait(self.s.pose_period_s):
            msg = self._pose_message()
            if msg is not None and self.server_online:
                try:
                    self.link.publish_pose(msg)
                except Exception:  # noqa: BLE001 - a closing session
                    if not self._stop.is_set():
                        log.exception("vbm-nav2: pose publication failed")

    # ------------------------------------------------------------------------------- the action client
    def _query(self, key: str, payload: bytes, timeout: float):
        """The first ok reply's bytes; None if none came in ``timeout`` (an error reply is logged as bad)."""
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            err = reply.err.payload.to_bytes().decode(errors="replace")
            if err.strip().lower() != "timeout":
                self.bad(key, f"error reply: {err[:200]}")
        return None

    def _probe(self) -> None:
        misses = 0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            ok = False
            try:
                data = self._query(self.ak.get_result, wire.encode_get_result(wire.new_uuid()), self.s.probe_s)
                if data is not None:
                    wire.decode_get_result(data, self.s.distro)
                    ok = True
            except wire.Nav2WireError as exc:
                self.bad(self.ak.get_result, exc)
            except Exception as exc:  # noqa: BLE001 - the session may be closing
                if self._stop.is_set():
                    return
                self.bad(self.ak.get_result, exc)
            misses = 0 if ok else misses + 1
            online = ok or (self.server_online and misses < self.s.probe_misses)
            if online != self.server_online:
                self.server_online = online
                self.link.set_online(online)
                if online:
                    log.warning("vbm-nav2: the Nav2 action server answers on %s: robot online", self.ak.send_goal)
                else:
                    log.warning("vbm-nav2: no answer from %s %d times: robot offline", self.ak.get_result, misses)
            self._stop.wait(max(0.0, self.s.probe_s - (time.perf_counter() - t0)))

    def _cancel_nav2(self, run: _Running, why: str) -> None:
        run.why_cancel = why
        threading.Thread(target=self._send_cancel, args=(run,), name="vbm-nav2-cancel", daemon=True).start()

    def _send_cancel(self, run: _Running) -> None:
        try:
            data = self._query(self.ak.cancel_goal, wire.encode_cancel(run.uuid), self.s.send_timeout_s)
            if data is None:
                log.warning("vbm-nav2: no answer to cancel_goal of %s", run.goal.id)
                return
            code, _ = wire.decode_cancel_response(data)
            if code not in (wire.CANCEL_OK, wire.CANCEL_TERMINATED):
                log.warning("vbm-nav2: Nav2 refused to cancel goal %s (return code %d)", run.goal.id, code)
        except Exception as exc:  # noqa: BLE001
            self.bad(self.ak.cancel_goal, exc)

    # ------------------------------------------------------------------------------- worker
    def _work(self) -> None:
        while not self._stop.is_set():
            payload = self._q.get()
            if payload is None:
                return
            try:
                self._goal(payload)
                self.handled += 1
            except Exception:  # noqa: BLE001 - the adapter stays up; the planner times out on that goal
                log.exception("vbm-nav2: error while handling a goal")
            finally:
                self.running = None

    def _goal(self, payload: bytes) -> None:
        try:
            goal = Goal.decode(payload, self.keys.world_frame)
        except MessageError as exc:
            self._say(Status(Goal.peek_id(payload), REJECTED, f"malformed: {exc}"))
            return
        if goal.id in self._seen:
            for st in self._seen[goal.id]:
                self.link.publish_status(st)
            return
        if goal.deadline_ns is not None and time.time_ns() > goal.deadline_ns:
            late = (time.time_ns() - goal.deadline_ns) / 1e6
            self._say(Status(goal.id, REJECTED, f"stale: deadline passed {late:.0f} ms before the robot got to it"))
            return
        if not all(math.isfinite(v) for v in goal.pose):
            self._say(Status(goal.id, REJECTED, "not_finite: a coordinate is NaN or infinite"))
            return
        target = se2_compose(self.map_from_world, goal.pose)
        run = self.running = _Running(goal, wire.new_uuid(), target, last_pose=self.pose_map)
        req = wire.encode_send_goal(run.uuid, target, self.map_frame, time.time_ns(), self.s.behavior_tree)
        try:
            data = self._query(self.ak.send_goal, req, self.s.send_timeout_s)
            if data is None:
                self._say(Status(goal.id, REJECTED, f"nav2_no_answer: no answer on {self.ak.send_goal}"))
                return
            accepted, _ = wire.decode_send_goal_response(data)
        except wire.Nav2WireError as exc:
            self.bad(self.ak.send_goal, exc)
            self._say(Status(goal.id, REJECTED, f"nav2_bad_reply: {exc}"))
            return
        if not accepted:
            self._say(Status(goal.id, REJECTED, "nav2_rejected: the Nav2 action server rejected the goal"))
            return
        run.accepted = True
        self._say(Status(goal.id, ACCEPTED, detail={"nav2_goal_id": run.uuid.hex(), "map_pose": list(target)}))
        if run.why_cancel:  # cancelled (or the planner went away) while send_goal was in flight
            self._cancel_nav2(run, run.why_cancel)
        self._say(self._result(run))

    def _result(self, run: _Running) -> Status:
        """Wait for the goal's end (get_result) and say it as our final status."""
        gid = run.goal.id
        deadline = time.perf_counter() + self.s.result_timeout_s
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                self._cancel_nav2(run, "cancelled: no result in time")
                return Status(gid, FAILED, f"nav2_lost: no result in {self.s.result_timeout_s:.0f} s")
            try:
                data = self._query(
                    self.ak.get_result, wire.encode_get_result(run.uuid), min(left, max(1.0, 2 * self.s.probe_s))
                )
                if data is not None:
                    res = wire.decode_get_result(data, self.s.distro)
                    if res.status in (wire.STATUS_SUCCEEDED, wire.STATUS_CANCELED, wire.STATUS_ABORTED):
                        return self._final(run, res)
                    if res.status == wire.STATUS_UNKNOWN:
                        return Status(gid, FAILED, "nav2_lost: the action server no longer knows the goal")
            except wire.Nav2WireError as exc:
                self.bad(self.ak.get_result, exc)
            if self._stop.is_set():
                return Status(gid, FAILED, "cancelled: the adapter shut down")
            if not self.server_online:
                return Status(gid, FAILED, "nav2_lost: the action server stopped answering")
            time.sleep(0.05)  # an answer that was not the end (or none): ask again

    def _pose_stale(self, target, t_end: float) -> bool:
        """No pose since ``t_end`` and the last one is not at ``target`` (map frame): one from after the end is
        worth a short wait (amcl publishes on motion; the last may be from before the robot stopped)."""
        p = self.pose_map
        if self._stop.is_set() or self._pose_t >= t_end:
            return False
        return p is None or math.hypot(p[0] - target[0], p[1] - target[1]) > AT_GOAL_M

    def _final(self, run: _Running, res: wire.Result) -> Status:
        t_end = time.perf_counter()
        while self._pose_stale(run.target, t_end) and time.perf_counter() - t_end < FRESH_POSE_S:
            time.sleep(0.01)  # a pose from after the end, so the planner's next decision starts where the robot is
        msg = self._pose_message()
        if msg is not None:
            self.link.publish_pose(msg)
        detail = {"nav2_status": res.name, "path_length_m": round(run.travelled_m, 4)}
        if res.error_code or res.error_msg:
            detail |= {"error_code": res.error_code, "error_msg": res.error_msg[:200]}
        gid = run.goal.id
        if res.status == wire.STATUS_SUCCEEDED:
            return Status(gid, SUCCEEDED, detail=detail)
        if res.status == wire.STATUS_CANCELED:
            return Status(gid, FAILED, run.why_cancel or "cancelled: by Nav2", detail=detail)
        code = f" (error {res.error_code}: {res.error_msg[:80]})" if res.error_code or res.error_msg else ""
        return Status(gid, FAILED, f"nav_aborted: Nav2 aborted the goal{code}", detail=detail)
