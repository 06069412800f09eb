"""The simulated robot behind the zenoh link: validates goals, drives (teleports), grasps with IK in pybullet.

Per goal, in order (statuses on ``<ns>/<robot>/status``):

1. decode (``rejected``, ``malformed: ...`` if it cannot be read, whatever it holds; the goal id is kept
   when readable; yaw comes normalised to (-pi, pi]);
2. a goal id seen before gets its earlier statuses again (the planner's retries are idempotent), unless it
   comes with another pose (``rejected``, ``conflict``); a new goal while one runs, or with
   ``max_waiting`` goals queued, is answered at once with ``rejected``, ``busy`` (a flood stays bounded),
   unless it says ``preempt``: then the running goal ends ``failed``, ``cancelled`` and the new one runs;
   a cancel request on ``<ns>/<robot>/cancel`` ends the running goal the same way, or drops a queued one;
3. validate against the loaded scene: finite, footprint inside the workspace, footprint clear of every
   box (``rejected`` with ``not_finite`` / ``outside_workspace`` / ``in_collision`` / ``no_scene``);
4. ``accepted`` (the ack), then ``navigating``: shortest collision-free path on the scene's costmap from the
   current pose (``failed``, ``no_path`` if none), the base is teleported there (``drive_speed_m_s`` > 0:
   it takes path / speed seconds, interruptible), the new pose is published;
5. ``grasping``: :meth:`vbm.sim.world.bullet.SimWorld.check_pose` (top-down grasp IK + all contacts) ->
   ``succeeded`` or ``failed`` (``ik_failed`` / ``grasp_collision``), with the path length, IK errors and
   contacts in ``detail``.

The scene comes over the ``<ns>/<robot>/sim/reset`` queryable (``{"scene": SceneState.to_dict()}``), which
replies with the start pose. One worker thread does all of it, in arrival order; zenoh callbacks only
enqueue. Start in-process with :class:`SimRobotServer` or as a process with ``vbm-robot --sim``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time

import numpy as np

from vbm.common.geometry import wrap_angle
from vbm.common.keys import Keys
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.execution.messages import (
    ACCEPTED,
    FAILED,
    GRASPING,
    NAVIGATING,
    REJECTED,
    SUCCEEDED,
    Goal,
    MessageError,
    RobotPose,
    Status,
    decode_cancel,
    dumps,
    loads,
)
from vbm.execution.transport import RobotLink
from vbm.execution.validate import check_basic
from vbm.policy.robot import footprint_collides
from vbm.sim.world.bullet import SimWorld
from vbm.sim.world.navigation import nav_graph
from vbm.sim.world.scene import SceneState

MAX_REMEMBERED = 4096  # goals whose statuses the robot keeps for retries (cleared on reset)
log = logging.getLogger(__name__)


def check_on_scene(pose, scene: SceneState, ws: Workspace) -> str | None:
    """Footprint of ``pose`` inside the workspace and clear of every box of ``scene``."""
    basic = check_basic(pose, ws)
    if basic:
        return basic
    p = np.array([float(v) for v in pose])
    if bool(footprint_collides(p, scene.box_rects)):
        return f"in_collision: footprint at ({p[0]:.3f}, {p[1]:.3f}, {wrap_angle(p[2]):.3f}) overlaps a box"
    return None


class SimRobotServer:
    """The simulated robot (see module doc). ``start()`` it, ``stop()`` it (or use ``with``)."""

    def __init__(
        self,
        session,
        keys: Keys,
        ws: Workspace = DEFAULT_WORKSPACE,
        drive_speed_m_s: float = 0.0,
        pose_period_s: float = 0.5,
        max_waiting: int = 16,
        on_planner_lost: str = "stop",
    ):
        """``on_planner_lost``: ``stop`` (the running goal fails ``planner_lost``, queued goals are dropped) or
        ``finish`` (the running goal goes on) when the planner's liveliness token goes away (the tree's
        ``robot.on_planner_lost``)."""
        if on_planner_lost not in ("stop", "finish"):
            raise ValueError(f"on_planner_lost must be stop or finish, got {on_planner_lost!r}")
        self.keys = keys
        self.ws = ws
        self.drive_speed = drive_speed_m_s
        self.pose_period = pose_period_s
        self.world = SimWorld()
        # the pybullet world is shared with the simulated cameras (vbm.sim.rig.cameras): one user at a time;
        # ``version`` counts changes of what they would see (a new scene, the robot moved)
        self.world_lock = threading.RLock()
        self.version = 0
        self.scene = None
        self.graph = None
        self.pose: tuple[float, float, float] | None = None
        self._seen: dict[str, list[Status]] = {}
        self._poses: dict[str, tuple[float, float, float]] = {}
        self._q: queue.Queue = queue.Queue()
        self.max_waiting = max_waiting
        self.running: str | None = None  # the id of the goal being executed
        self._interrupt = threading.Event()  # ends the running goal's drive (cancel, preempt, stop)
        self._why = ""
        self._cancelled: set[str] = set()  # queued goals cancelled before they started (a subset of _queued)
        self._queued: dict[str, int] = {}  # ids of the goals in the queue -> how many copies (retries)
        self._qlock = threading.Lock()  # _queued is written on zenoh's thread and the worker's
        self.on_planner_lost = on_planner_lost
        self.planner_alive: bool | None = None  # None: never seen
        self._generation = 0  # goals queued before the planner was lost (an older generation) are dropped
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim-robot-{keys.robot}", daemon=True)
        self.handled = 0
        self.grasp = True  # False: navigation only (a goal ends at the base pose, as Nav2's does)
        self.link = self._make_link(session, keys)

    def _make_link(self, session, keys: Keys):
        """The robot's side of our key layout (a Nav2 front replaces it: :mod:`vbm.sim.robot.nav2`)."""
        return RobotLink(
            session,
            keys,
            on_goal=self._on_goal,
            on_cancel=self._on_cancel,
            on_reset=lambda query: self._q.put(("reset", query)),
            on_planner=self._on_planner,
        )

    # ------------------------------------------------------------------------------ lifecycle
    def start(self) -> SimRobotServer:
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker, withdraw the liveliness token, close the pybullet world."""
        self._stop.set()
        self._interrupt.set()
        self._q.put(("stop", None))
        if self._thread.is_alive():
            self._thread.join(timeout)
        self.link.close()
        if not self._thread.is_alive():
            self.world.close()

    def crash(self) -> None:
        """Vanish without a word (as a killed process does): the token goes, no further status is sent."""
        self.link.close()
        self._stop.set()
        self._q.put(("stop", None))

    def __enter__(self) -> SimRobotServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------------------ worker
    def _run(self) -> None:
        last_pose = 0.0
        while not self._stop.is_set():
            try:
                kind, item = self._q.get(timeout=self.pose_period)
            except queue.Empty:
                kind, item = "tick", None
            try:
                if kind == "goal":
                    self._goal(*item)
                    self.handled += 1
                elif kind == "reset":
                    self._reset(item)
            except Exception:  # noqa: BLE001 - the robot must stay up; the planner times out on that goal
                log.exception("sim robot: error while handling %s", kind)
            if self.pose is not None and time.perf_counter() - last_pose >= self.pose_period:
                self._publish_pose()
                last_pose = time.perf_counter()

    def _on_planner(self, alive: bool) -> None:
        """On zenoh's thread: the planner's liveliness token came (True) or went (False). Gone, with
        ``on_planner_lost == "stop"``: the running goal stops where it is and fails ``planner_lost``; the goals
        queued so far are dropped (answered ``rejected``, ``planner_lost``)."""
        was, self.planner_alive = self.planner_alive, alive
        if alive or not was or self.on_planner_lost != "stop":
            return
        self._generation += 1
        if self.running is not None:
            log.warning("sim robot: the planner is gone: stopping goal %s", self.running)
            self._why = "planner_lost: the planner's liveliness token went away"
            self._interrupt.set()

    def _on_cancel(self, payload: bytes) -> None:
        """On zenoh's thread: stop the running goal if it is the one, else drop it when it is dequeued."""
        try:
            gid = decode_cancel(payload)
        except MessageError as exc:
            log.warning("sim robot: bad cancel request: %s", exc)
            return
        if gid == self.running:
            self._why = "cancelled: by the planner while driving"
            self._interrupt.set()
        elif gid in self._queued and gid not in self._seen:
            self._cancelled.add(gid)
        # a cancel for a goal this robot does not hold is ignored: it must not reject a later goal of that id

    def _on_goal(self, payload: bytes) -> None:
        """On zenoh's thread: queue the goal, or answer ``busy`` at once (a goal runs, or too many wait);
        a goal with ``preempt`` ends the running one (``failed``, ``cancelled``) and is queued."""
        waiting = self._q.qsize()
        if self.running is not None and waiting < self.max_waiting and b'"preempt":true' in payload.replace(b" ", b""):
            try:
                goal = Goal.decode(payload, self.keys.world_frame)
            except Exception:  # noqa: BLE001 - the worker answers it as malformed
                goal = None
            if goal is not None and goal.preempt and goal.id != self.running:
                self._why = f"cancelled: preempted by goal {goal.id}"
                self._interrupt.set()
                self._enqueue(payload)
                return
        if self.running is not None or waiting >= self.max_waiting:
            gid = Goal.peek_id(payload)
            if gid is not None and (gid == self.running or gid in self._seen):
                self._enqueue(payload)  # a retry: answered from what it said before
                return
            if waiting >= self.max_waiting or self.running is not None:
                why = f"executing goal {self.running}" if self.running else f"{waiting} goals waiting"
                self.link.publish_status(Status(gid, REJECTED, f"busy: {why}"))
                return
        self._enqueue(payload)

    def _enqueue(self, payload: bytes) -> None:
        """Queue a goal for the worker, with the planner generation it came in and its id noted."""
        gid = Goal.peek_id(payload)
        if gid is not None:
            with self._qlock:
                self._queued[gid] = self._queued.get(gid, 0) + 1
        self._q.put(("goal", (payload, self._generation)))

    def _dequeued(self, payload: bytes) -> None:
        gid = Goal.peek_id(payload)
        with self._qlock:
            n = self._queued.get(gid, 0) - 1
            if n > 0:
                self._queued[gid] = n
            else:
                self._queued.pop(gid, None)

    def _publish_pose(self) -> None:
        if self.pose is not None:
            self.link.publish_pose(RobotPose(*self.pose, frame_id=self.keys.world_frame))

    def _say(self, st: Status) -> None:
        if st.is_final and st.goal_id == self.running:
            self.running = None  # before the planner hears it: its next goal must not find us busy
        if st.goal_id is not None:
            if st.goal_id not in self._seen and len(self._seen) >= MAX_REMEMBERED:
                old = next(iter(self._seen))  # the oldest goal: its retries now count as new goals
                self._seen.pop(old)
                self._poses.pop(old, None)
            self._seen.setdefault(st.goal_id, []).append(st)
        self.link.publish_status(st)

    def _reset(self, query) -> None:
        try:
            req = loads(query.payload.to_bytes() if query.payload else b"", "sim reset")
            scene = SceneState.from_dict(req["scene"])
        except (MessageError, KeyError, TypeError, ValueError) as exc:
            query.reply_err(dumps({"error": f"bad reset request: {exc}"}))
            query.drop()
            return
        self.load(scene)
        query.reply(self.keys.sim_reset, dumps({"ok": True, "pose": list(self.pose), "seed": scene.seed}))
        query.drop()
        self._publish_pose()

    def load(self, scene: SceneState) -> None:
        """Put ``scene`` into the world (the robot at its start pose); what a reset request does."""
        with self.world_lock:
            self.world.load(scene)
            self.version += 1
        self.scene = scene
        self.graph = nav_graph(scene, self.ws)
        self.pose = tuple(float(v) for v in scene.robot)
        self._seen.clear()
        self._poses.clear()
        self._cancelled.clear()

    def _goal(self, payload: bytes, generation: int | None = None) -> None:
        self._dequeued(payload)
        if generation is not None and generation != self._generation:
            self._say(Status(Goal.peek_id(payload), REJECTED, "planner_lost: queued when the planner went away"))
            return
        try:
            goal = Goal.decode(payload, self.keys.world_frame)
        except MessageError as exc:
            self._say(Status(Goal.peek_id(payload), REJECTED, f"malformed: {exc}"))
            return
        except Exception as exc:  # noqa: BLE001 - every message on the goal key gets a status
            self._say(Status(Goal.peek_id(payload), REJECTED, f"malformed: {type(exc).__name__}"))
            return
        if goal.id in self._seen:
            known = self._poses.get(goal.id)
            if known is not None and max(abs(a - b) for a, b in zip(known, goal.pose, strict=True)) > 1e-9:
                # statuses go on the robot's key, not the sender's: say it once, without replaying the old ones
                self.link.publish_status(
                    Status(goal.id, REJECTED, f"conflict: goal id {goal.id!r} was used for pose {known}")
                )
                return
            for st in self._seen[goal.id]:  # a retry of a goal we know: say again what we said
                self.link.publish_status(st)
            return
        self._poses[goal.id] = goal.pose
        if goal.id in self._cancelled:
            self._cancelled.discard(goal.id)
            self._say(Status(goal.id, REJECTED, "cancelled: by the planner before it started"))
            return
        if goal.deadline_ns is not None and time.time_ns() > goal.deadline_ns:
            late = (time.time_ns() - goal.deadline_ns) / 1e6
            self._say(Status(goal.id, REJECTED, f"stale: deadline passed {late:.0f} ms before the robot got to it"))
            return
        if self.scene is None:
            self._say(Status(goal.id, REJECTED, "no_scene: reset the simulated robot with a scene first"))
            return
        reason = check_on_scene(goal.pose, self.scene, self.ws)
        if reason:
            self._say(Status(goal.id, REJECTED, reason))
            return
        self.running = goal.id
        self._interrupt.clear()
        try:
            self._say(Status(goal.id, ACCEPTED))
            # let the ack out before the pybullet work below holds the GIL (a planner in this process would
            # otherwise get it only at the next GIL switch, 5 ms later)
            time.sleep(0.002)
            self._execute(goal)
        finally:
            self.running = None

    def _execute(self, goal: Goal) -> None:
        ws = self.ws
        here = tuple(int(i) for i in ws.world_to_pix(np.array(self.pose[:2])))
        there = tuple(int(i) for i in ws.world_to_pix(np.array(goal.pose[:2])))
        length = float(self.graph.dijkstra(here)[there]) if ws.inside(np.array(there)) else math.inf
        self._say(Status(goal.id, NAVIGATING, detail={"path_length_m": length}))
        if not math.isfinite(length):
            self._say(Status(goal.id, FAILED, "no_path: the goal cell is not reachable on the costmap"))
            return
        if self.drive_speed > 0 and self._interrupt.wait(length / self.drive_speed):
            if self._stop.is_set():
                return  # stopped while driving: no final status (the planner times out / sees us go)
            self._interrupt.clear()
            self._say(Status(goal.id, FAILED, self._why or "cancelled"))  # it stopped where it was
            return
        self.pose = tuple(float(v) for v in goal.pose)
        self._publish_pose()
        if not self.grasp:
            self._say(Status(goal.id, SUCCEEDED, detail={"path_length_m": length}))
            return
        self._say(Status(goal.id, GRASPING, detail={"path_length_m": length}))
        with self.world_lock:
            res = self.world.check_pose(goal.pose)
            self.version += 1
        detail = {
            "path_length_m": length,
            "ik_ok": res["ik_ok"],
            "collision_free": res["collision_free"],
            "pos_err_m": res["pos_err_m"],
            "orn_err_rad": res["orn_err_rad"],
            "hits": res["hits"],
        }
        if res["ok"]:
            self._say(Status(goal.id, SUCCEEDED, detail=detail))
        elif not res["ik_ok"]:
            self._say(Status(goal.id, FAILED, f"ik_failed: position error {res['pos_err_m']:.3f} m", detail=detail))
        else:
            self._say(Status(goal.id, FAILED, f"grasp_collision: contacts {res['hits']}", detail=detail))


def reset_sim_robot(
    session, keys: Keys, scene, timeout: float = 5.0, retry_s: float = 0.0, offline=None
) -> tuple[float, float, float]:
    """Load ``scene`` (a SceneState) into the simulated robot; returns its start pose.

    Args:
        timeout: wait for one answer, s.
        retry_s: ask again for this long when no answer came (the robot's queryable takes a moment to reach
            a session that has just connected).
        offline: ``offline()`` True ends the retries at once (e.g. the robot's liveliness token went away).
    Raises:
        TimeoutError: no sim robot answered.
        RuntimeError: the robot refused the scene.
        KeyError, ValueError, TypeError: the reply holds no pose, or not 3 finite numbers.
    """
    from vbm.execution.transport import query_json

    deadline = time.perf_counter() + retry_s
    while True:
        try:
            reply = query_json(session, keys.sim_reset, {"scene": scene.to_dict()}, timeout)
            pose = reply["pose"]
            if not isinstance(pose, list) or len(pose) != 3:
                raise ValueError(f"'pose' must be a list of 3 numbers, got {pose!r:.80}")
            pose = tuple(float(v) for v in pose)
            if not all(math.isfinite(v) for v in pose):
                raise ValueError(f"'pose' must be finite, got {pose}")
            return pose
        except TimeoutError:
            if time.perf_counter() > deadline or (offline is not None and offline()):
                raise
            time.sleep(0.05)
