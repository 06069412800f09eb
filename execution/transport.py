"""The two ends of the planner <-> robot link over zenoh (key layout: :mod:`execution.keys`).

* :class:`PlannerLink` publishes goals (and, if asked, a ROS 2 ``PoseStamped`` copy of each accepted one),
  listens to the robot's status, pose and liveliness token, waits for the ack of a goal with a timeout and
  retries, then for its end;
  it can also serve plans on the ``<ns>/planner/plan`` queryable. It believes only statuses of goals it
  sent, in a legal order (:meth:`StatusBoard.post`): a forged ``succeeded`` for a goal it never sent, or
  one before the ack, is logged and ignored.
* :class:`RobotLink` subscribes to goals, publishes status and pose, declares the liveliness token and,
  for a simulated robot, the ``sim/reset`` queryable.

Zenoh calls the callbacks on its own threads: they only decode and hand over (queue / condition
variable); all waiting is done by the caller with timeouts, so nothing here can hang.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from vbm.common.keys import Keys
from vbm.execution.messages import (
    ACKS,
    ENCODING,
    FINAL,
    Goal,
    RobotPose,
    Status,
    dumps,
    encode_cancel,
    loads,
)

log = logging.getLogger(__name__)


class RobotOffline(RuntimeError):
    """The robot's liveliness token went away."""


@dataclass
class _Received:
    status: Status
    t: float  # time.perf_counter() at reception


class BadLog:
    """Messages that cannot be believed, counted per key; each is logged with its key, one line, at most
    ``per_window`` per key per ``window_s`` (a flood is counted, and its rest said once the window ends)."""

    def __init__(self, name: str = "", per_window: int = 20, window_s: float = 10.0) -> None:
        self.name = f"{name}: " if name else ""
        self.per_window, self.window_s = per_window, window_s
        self.total = 0
        self.by_key: dict[str, int] = {}
        self.last: dict[str, tuple[float, str]] = {}  # key -> (perf_counter time, why)
        self._window: dict[str, tuple[float, int, int]] = {}  # key -> (start, logged, suppressed)
        self._lock = threading.Lock()

    def __call__(self, key: str, exc: Exception | str) -> None:
        if isinstance(exc, str):
            why = exc
        elif isinstance(exc, ValueError):
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        else:
            why = f"{type(exc).__name__}: {exc}"
        now = time.perf_counter()
        with self._lock:
            self.total += 1
            n = self.by_key[key] = self.by_key.get(key, 0) + 1
            self.last[key] = (now, why)
            start, logged, quiet = self._window.get(key, (now, 0, 0))
            if now - start >= self.window_s:
                if quiet:
                    log.warning("%s%d more bad messages on %s were not logged", self.name, quiet, key)
                start, logged, quiet = now, 0, 0
            say = logged < self.per_window
            self._window[key] = (start, logged + say, quiet + (not say))
        if say:
            log.warning("%sbad message on %s (%d so far): %s", self.name, key, n, why[:300])


class StatusBoard:
    """Thread-safe store of the robot's statuses (per goal id), latest pose and liveliness."""

    def __init__(self, expect_all: bool = False) -> None:
        self._cv = threading.Condition()
        self._by_goal: dict[str | None, list[_Received]] = defaultdict(list)
        self.pose: RobotPose | None = None
        self.pose_t = 0.0
        self.alive: bool | None = None  # None: never heard of
        self.alive_changes = 0
        self._bad = BadLog(per_window=1, window_s=1.0)  # at most one line per key per second
        self.ignored = 0  # statuses not believed (see post)
        self.expect_all = expect_all
        self._expected: set[str] = set()
        self._warned: set[str] = set()

    def expect(self, goal_id: str) -> None:
        """Register a goal this planner sends: only its statuses are believed (:meth:`post`)."""
        with self._cv:
            self._expected.add(goal_id)

    def post(self, st: Status) -> bool:
        """Store a status if it is believable; -> whether it was stored.

        Believed: statuses of a goal this planner sent (:meth:`expect`; ``expect_all`` boards take every
        goal), in a legal order: the ack (accepted / rejected) first, nothing after a final state except
        repeats of what was said (the robot re-sends on retries), ``rejected`` only as the ack. Others
        are counted in ``ignored`` and logged once per goal.
        """
        with self._cv:
            if st.goal_id is None:
                self._by_goal[None].append(_Received(st, time.perf_counter()))
                self._cv.notify_all()
                return True
            why = None
            if not self.expect_all and st.goal_id not in self._expected:
                why = "a goal this planner did not send"
            else:
                said = [r.status.state for r in self._by_goal.get(st.goal_id, [])]
                if st.state in said:
                    return False  # a repeat (the robot answers retries with what it said): nothing new
                if not said and st.state not in ACKS:
                    why = f"{st.state!r} before the goal's ack"
                elif said and (st.state in ACKS or said[-1] in FINAL):
                    why = f"{st.state!r} after {said[-1]!r}"
            if why is not None:
                self.ignored += 1
                if st.goal_id not in self._warned and len(self._warned) < 20:  # a flood must not flood the log
                    self._warned.add(st.goal_id)
                    log.warning(
                        "ignored a status for goal %.40r: %s (%d ignored so far)", st.goal_id, why, self.ignored
                    )
                return False
            self._by_goal[st.goal_id].append(_Received(st, time.perf_counter()))
            self._cv.notify_all()
            return True

    def bad(self, key: str, exc: Exception) -> None:
        """A message on ``key`` that cannot be believed: counted, and logged at most once per key per second."""
        self._bad(key, exc)

    @property
    def bad_messages(self) -> int:
        return self._bad.total

    @property
    def bad_by_key(self) -> dict[str, int]:
        return self._bad.by_key

    @property
    def last_bad(self) -> dict[str, tuple[float, str]]:
        """key -> (perf_counter time, why) of its last bad message."""
        return self._bad.last

    def set_pose(self, p: RobotPose) -> None:
        with self._cv:
            self.pose, self.pose_t = p, time.perf_counter()
            self._cv.notify_all()

    def set_alive(self, alive: bool) -> None:
        with self._cv:
            if alive != self.alive:
                self.alive_changes += 1
            self.alive = alive
            self._cv.notify_all()

    def history(self, goal_id: str | None) -> list[tuple[Status, float]]:
        with self._cv:
            return [(r.status, r.t) for r in self._by_goal.get(goal_id, [])]

    def wait(self, goal_id: str | None, states: Iterable[str], timeout: float, fail_offline: bool = True):
        """The first status of ``goal_id`` in ``states`` with its reception time, or None after ``timeout``.

        Raises:
            RobotOffline: if ``fail_offline`` and the robot's token is (or goes) away while waiting.
        """
        states = frozenset(states)
        deadline = time.perf_counter() + max(0.0, timeout)
        with self._cv:
            while True:
                for r in self._by_goal.get(goal_id, []):
                    if r.status.state in states:
                        return r.status, r.t
                if fail_offline and self.alive is False:
                    raise RobotOffline("robot liveliness token is gone")
                left = deadline - time.perf_counter()
                if left <= 0:
                    return None
                self._cv.wait(left)

    def wait_alive(self, timeout: float) -> bool:
        deadline = time.perf_counter() + timeout
        with self._cv:
            while not self.alive:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def wait_pose(self, after: float, timeout: float) -> RobotPose | None:
        """The latest pose received after ``after`` (perf_counter time), waiting up to ``timeout``."""
        deadline = time.perf_counter() + timeout
        with self._cv:
            while self.pose is None or self.pose_t < after:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return None
                self._cv.wait(left)
            return self.pose


@dataclass
class AckResult:
    """Outcome of :meth:`PlannerLink.send_goal`."""

    status: Status | None  # accepted / rejected, None if no ack came
    tries: int
    ack_s: float | None  # from the (last) publication to the ack
    reason: str = ""  # why there is no ack

    @property
    def accepted(self) -> bool:
        return self.status is not None and self.status.state == "accepted"


@dataclass
class ResultWait:
    status: Status | None  # the final status, None on timeout / robot gone
    wait_s: float
    reason: str = ""
    progress: list[Status] = field(default_factory=list)


class PlannerLink:
    """Planner side of the link (see module doc). Close it (or use ``with``) before closing the session."""

    def __init__(self, session, keys: Keys, publish_ros_goal: bool = False):
        """``publish_ros_goal``: also publish each goal the robot accepted, once, as a ROS 2 ``PoseStamped`` on
        ``keys.ros_goal_key`` (``goal_pose``; for RViz / Foxglove: a topic cannot carry the goal's cancel, so a
        Nav2 robot is driven by ``vbm-nav2``, which can)."""
        import zenoh

        self.keys = keys
        self.session = session
        self.board = StatusBoard()
        block = zenoh.CongestionControl.BLOCK  # control messages are never dropped on a full queue
        self._goal_pub = session.declare_publisher(
            keys.goal, encoding=zenoh.Encoding(ENCODING), congestion_control=block
        )
        self._ros_pub = (
            session.declare_publisher(keys.ros_goal_key, encoding=zenoh.Encoding.APPLICATION_CDR)
            if publish_ros_goal
            else None
        )
        self._subs = [
            session.declare_subscriber(keys.status, self._on_status),
            session.declare_subscriber(keys.pose, self._on_pose),
            session.liveliness().declare_subscriber(keys.alive, self._on_alive, history=True),
        ]
        self._queryables: list = []
        self.sent = 0
        self.ros_copies = 0
        # held while this planner runs: a robot whose planner is gone stops its goal (RobotLink's on_planner)
        self._token = session.liveliness().declare_token(keys.planner_alive)

    # ----------------------------------------------------------------------------- callbacks
    def _on_status(self, sample) -> None:
        try:
            self.board.post(Status.decode(sample.payload.to_bytes()))
        except Exception as exc:  # noqa: BLE001 - no exception escapes a zenoh callback
            self.board.bad(self.keys.status, exc)

    def _on_pose(self, sample) -> None:
        try:
            self.board.set_pose(RobotPose.decode(sample.payload.to_bytes(), self.keys.world_frame))
        except Exception as exc:  # noqa: BLE001 - no exception escapes a zenoh callback
            self.board.bad(self.keys.pose, exc)

    def _on_alive(self, sample) -> None:
        import zenoh

        self.board.set_alive(sample.kind == zenoh.SampleKind.PUT)

    # ----------------------------------------------------------------------------- robot
    def wait_robot(self, timeout: float) -> bool:
        """True once the robot's liveliness token is seen (within ``timeout`` s)."""
        return self.board.wait_alive(timeout)

    def publish_goal(self, goal: Goal) -> float:
        """Publish ``goal``; returns the ``perf_counter`` time of the goal's put."""
        data = goal.encode()
        self.board.expect(goal.id)
        t0 = time.perf_counter()
        self._goal_pub.put(data)
        self.sent += 1
        return t0

    def _ros_copy(self, goal: Goal) -> None:
        """The ROS 2 ``PoseStamped`` copy of a goal the robot accepted, once (``zenoh.publish_ros_goal``)."""
        if self._ros_pub is None or not all(math.isfinite(v) for v in goal.pose):
            return
        from vbm.common.rosmsg import encode_pose_stamped

        self._ros_pub.put(encode_pose_stamped(goal.pose, goal.stamp_ns, goal.frame_id))
        self.ros_copies += 1

    def cancel(self, goal_id: str) -> None:
        """Ask the robot to stop goal ``goal_id`` (it ends ``failed``, ``cancelled``) or drop it if queued."""
        self.session.put(self.keys.cancel, encode_cancel(goal_id))

    def publish_raw_goal(self, payload: bytes) -> None:
        """Publish bytes as they are on the goal key (tests: malformed goals); their id, if readable, counts
        as sent by this planner."""
        gid = Goal.peek_id(payload)
        if gid is not None:
            self.board.expect(gid)
        self._goal_pub.put(payload)

    def send_goal(self, goal: Goal, ack_timeout: float = 0.5, retries: int = 2) -> AckResult:
        """Publish ``goal`` and wait for its ack (accepted / rejected); re-publish up to ``retries`` times.

        The robot treats a repeated goal id as the same goal (it re-sends its ack), so retries are safe.
        """
        tries = 0
        for _ in range(1 + max(0, retries)):
            tries += 1
            t0 = self.publish_goal(goal)
            try:
                got = self.board.wait(goal.id, ACKS, ack_timeout)
            except RobotOffline as exc:
                return AckResult(None, tries, None, f"robot_offline: {exc}")
            if got is not None:
                st, t = got
                if st.state == "accepted":
                    self._ros_copy(goal)
                return AckResult(st, tries, max(0.0, t - t0))
        return AckResult(None, tries, None, f"ack_timeout: no ack in {tries} x {ack_timeout:.2f} s")

    def wait_result(self, goal_id: str, timeout: float) -> ResultWait:
        """Wait for the final status (succeeded / failed / rejected) of ``goal_id``."""
        t0 = time.perf_counter()
        try:
            got = self.board.wait(goal_id, FINAL, timeout)
            reason = "" if got else f"result_timeout: no final status in {timeout:.1f} s"
        except RobotOffline as exc:
            got, reason = None, f"robot_offline: {exc} while executing {goal_id}"
        progress = [s for s, _ in self.board.history(goal_id)]
        return ResultWait(got[0] if got else None, time.perf_counter() - t0, reason, progress)

    # ----------------------------------------------------------------------------- plan service
    def serve_plans(self, handler: Callable[[dict], dict]) -> None:
        """Declare the ``<ns>/planner/plan`` queryable: request JSON -> ``handler`` -> reply JSON."""

        def on_query(query) -> None:
            try:
                req = loads(query.payload.to_bytes(), "plan request") if query.payload else {}
                query.reply(self.keys.plan, dumps(handler(req)))
            except Exception as exc:  # noqa: BLE001 - any failure becomes an error reply, never a crash
                query.reply_err(dumps({"error": f"{exc.__class__.__name__}: {exc}"}))

        self._queryables.append(self.session.declare_queryable(self.keys.plan, on_query))

    def on_trigger(self, callback: Callable[[bytes], None]) -> None:
        """Subscribe to ``<ns>/planner/trigger``: ``callback(payload)`` on a zenoh thread for every put."""
        self._subs.append(self.session.declare_subscriber(self.keys.trigger, lambda s: callback(s.payload.to_bytes())))

    def close(self) -> None:
        for ent in [self._token, *self._queryables, *self._subs, self._goal_pub, self._ros_pub]:
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - session may already be closed
                    pass
        self._queryables, self._subs, self._token = [], [], None

    def __enter__(self) -> PlannerLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def query_json(session, key: str, request: dict, timeout: float = 2.0) -> dict:
    """Send ``request`` to the queryable at ``key`` and return its first reply (JSON).

    Raises:
        TimeoutError: no reply within ``timeout``.
        RuntimeError: the queryable replied with an error.
    """
    for reply in session.get(key, payload=dumps(request), timeout=timeout):
        if reply.ok is not None:
            return loads(reply.ok.payload.to_bytes(), f"reply from {key}")
        err = reply.err.payload.to_bytes().decode(errors="replace")
        if err.strip().lower() == "timeout":  # zenoh's own reply when the query times out
            break
        raise RuntimeError(f"{key} replied with an error: {err}")
    raise TimeoutError(f"no reply from {key} within {timeout:.1f} s")


def request_plan(session, keys: Keys, request: dict | None = None, timeout: float = 5.0) -> dict:
    """Ask the planner for a plan (``{"robot_pose": [x, y, yaw]}`` optional); returns the plan JSON."""
    return query_json(session, keys.plan, request or {}, timeout)


class RobotLink:
    """Robot side of the link. ``on_goal(payload_bytes)`` and ``on_reset(query)`` run on zenoh threads."""

    def __init__(
        self,
        session,
        keys: Keys,
        on_goal: Callable[[bytes], None],
        on_reset: Callable[[object], None] | None = None,
        on_cancel: Callable[[bytes], None] | None = None,
        on_planner: Callable[[bool], None] | None = None,
        online: bool = True,
    ):
        """``on_planner(alive)``: called on zenoh's thread when the planner's liveliness token appears (True) or
        goes away (False: the planner process ended, was killed or lost its link); exceptions are logged.
        ``online``: declare the robot's liveliness token now (an adapter declares it with :meth:`set_online`
        once the robot behind it answers, and withdraws it when the robot stops answering)."""
        import zenoh

        self.keys = keys
        self.session = session
        enc = zenoh.Encoding(ENCODING)
        self._status_pub = session.declare_publisher(
            keys.status, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._pose_pub = session.declare_publisher(keys.pose, encoding=enc)
        self._goal_sub = session.declare_subscriber(keys.goal, lambda s: on_goal(s.payload.to_bytes()))
        self._reset_q = session.declare_queryable(keys.sim_reset, on_reset) if on_reset else None
        self._cancel_sub = (
            session.declare_subscriber(keys.cancel, lambda s: on_cancel(s.payload.to_bytes())) if on_cancel else None
        )
        self._planner_sub = None
        if on_planner is not None:

            def planner_changed(sample) -> None:
                try:
                    on_planner(sample.kind == zenoh.SampleKind.PUT)
                except Exception:  # noqa: BLE001 - no exception escapes a zenoh callback
                    log.exception("robot link: the planner-liveliness handler failed")

            self._planner_sub = session.liveliness().declare_subscriber(
                keys.planner_alive, planner_changed, history=True
            )
        self._closed = False
        self._lock = threading.Lock()
        self._token = None
        if online:  # declared last: once the planner sees the token, the subscribers above are known too
            self.set_online(True)

    def set_online(self, online: bool) -> None:
        """Declare (True) or withdraw (False) the robot's liveliness token ``<ns>/<robot>/alive``."""
        with self._lock:
            if self._closed or online == (self._token is not None):
                return
            if online:
                self._token = self.session.liveliness().declare_token(self.keys.alive)
            else:
                token, self._token = self._token, None
                try:
                    token.undeclare()
                except Exception:  # noqa: BLE001 - the session may be closing
                    pass

    @property
    def online(self) -> bool:
        return self._token is not None

    def publish_status(self, st: Status) -> None:
        with self._lock:
            if not self._closed:
                self._status_pub.put(st.encode())

    def publish_pose(self, p: RobotPose) -> None:
        with self._lock:
            if not self._closed:
                self._pose_pub.put(p.encode())

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        ents = (self._token, self._planner_sub, self._goal_sub, self._reset_q, self._cancel_sub)
        self._token = None
        for ent in (*ents, self._status_pub, self._pose_pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001
                    pass

    def __enter__(self) -> RobotLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
