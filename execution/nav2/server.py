"""The server side of NavigateToPose on zenoh, as zenoh-bridge-ros2dds presents a ROS 2 Nav2 to the network.

:class:`ActionServer` keeps an action server's books exactly as rclcpp_action does: goals by id with their
status, ``send_goal`` answered accepted / rejected, ``get_result`` held until the goal ends (and answered at
once with status UNKNOWN for an id it does not hold), ``cancel_goal`` answered with the goals now canceling,
``GoalStatusArray`` published on every change, feedback published for running goals. What a goal does is the
executor's business (:meth:`ActionServer.__init__`'s ``on_goal`` / ``on_cancel``): the scripted stand-in
(:mod:`vbm.execution.nav2.standin`) or the simulated robot (``vbm-robot --sim --nav2``).

Zenoh calls the queryables on its own threads; they decode, book-keep under one lock and reply; nothing here
blocks. A request that does not decode gets an error reply (rclcpp would drop it; the bridge reports a
timeout), logged with its key.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from vbm.common.keys import ActionKeys
from vbm.execution.nav2 import wire
from vbm.execution.transport import BadLog

log = logging.getLogger(__name__)
FINAL = (wire.STATUS_SUCCEEDED, wire.STATUS_CANCELED, wire.STATUS_ABORTED)
MAX_GOALS = 1024  # finished goals kept for late get_result calls


@dataclass
class _Goal:
    request: wire.GoalRequest
    accepted_ns: int
    status: int = wire.STATUS_ACCEPTED
    result: wire.Result | None = None
    waiting: list = field(default_factory=list)  # get_result queries held until the goal ends


class ActionServer:
    """A NavigateToPose action server on zenoh keys (see module doc). ``close()`` it."""

    def __init__(
        self,
        session,
        keys: ActionKeys,
        on_goal: Callable[[wire.GoalRequest], bool],
        on_cancel: Callable[[bytes], bool],
        distro: str = "humble",
        on_accepted: Callable[[wire.GoalRequest], None] | None = None,
    ):
        """``on_goal(request) -> accept?`` (quick); ``on_accepted(request)``: start the work (called once the goal
        is booked and its acceptance sent); ``on_cancel(goal_id) -> True`` if the goal will stop (the executor
        then calls :meth:`finish` with ``STATUS_CANCELED``)."""
        import zenoh

        self.keys, self.session, self.distro = keys, session, distro
        self.on_goal, self.on_cancel, self.on_accepted = on_goal, on_cancel, on_accepted
        self.goals: dict[bytes, _Goal] = {}
        self.bad = BadLog("nav2 stand-in")
        self.received: list[wire.GoalRequest] = []  # every goal request that decoded, in order
        self._lock = threading.Lock()
        cdr = zenoh.Encoding.APPLICATION_CDR
        self._status_pub = session.declare_publisher(keys.status, encoding=cdr)
        self._feedback_pub = session.declare_publisher(keys.feedback, encoding=cdr)
        self._qs = [
            session.declare_queryable(keys.send_goal, self._send_goal),
            session.declare_queryable(keys.get_result, self._get_result),
            session.declare_queryable(keys.cancel_goal, self._cancel_goal),
        ]

    # ------------------------------------------------------------------------------- queryables
    def _payload(self, query, key: str, decode):
        try:
            return decode(query.payload.to_bytes() if query.payload else b"")
        except Exception as exc:  # noqa: BLE001 - a bad request gets an error reply, never a crash
            self.bad(key, exc)
            try:
                query.reply_err(str(exc).encode())
            except Exception:  # noqa: BLE001
                pass
            return None

    def _send_goal(self, query) -> None:
        req = self._payload(query, self.keys.send_goal, wire.decode_send_goal)
        if req is None:
            return
        now = time.time_ns()
        try:
            with self._lock:
                self.received.append(req)
                known = req.goal_id in self.goals
            accepted = not known and bool(self.on_goal(req))
            if accepted:
                with self._lock:
                    self.goals[req.goal_id] = _Goal(req, now)
                    self._forget()
            query.reply(self.keys.send_goal, wire.encode_send_goal_response(accepted, now))
            if accepted:
                self._publish_status()
                if self.on_accepted is not None:
                    self.on_accepted(req)
        except Exception:  # noqa: BLE001 - no exception escapes a zenoh callback
            log.exception("nav2 stand-in: send_goal failed")

    def _get_result(self, query) -> None:
        gid = self._payload(query, self.keys.get_result, wire.decode_get_result_request)
        if gid is None:
            return
        try:
            with self._lock:
                g = self.goals.get(gid)
                if g is not None and g.result is None:
                    g.waiting.append(query)  # answered by finish(); zenoh keeps the query open until dropped
                    return
                result = g.result if g is not None else wire.Result(wire.STATUS_UNKNOWN)
            query.reply(self.keys.get_result, wire.encode_get_result_response(result, self.distro))
        except Exception:  # noqa: BLE001
            log.exception("nav2 stand-in: get_result failed")

    def _cancel_goal(self, query) -> None:
        gid = self._payload(query, self.keys.cancel_goal, wire.decode_cancel_request)
        if gid is None:
            return
        try:
            with self._lock:
                g = self.goals.get(gid)
                status = None if g is None else g.status
            if status is None:
                code, ids = wire.CANCEL_UNKNOWN_GOAL, []
            elif status in FINAL:
                code, ids = wire.CANCEL_TERMINATED, []
            elif self.on_cancel(gid):
                self.set_status(gid, wire.STATUS_CANCELING)
                code, ids = wire.CANCEL_OK, [gid]
            else:
                code, ids = wire.CANCEL_REJECTED, []
            query.reply(self.keys.cancel_goal, wire.encode_cancel_response(code, ids, time.time_ns()))
        except Exception:  # noqa: BLE001
            log.exception("nav2 stand-in: cancel_goal failed")

    # ------------------------------------------------------------------------------- executor side
    def set_status(self, goal_id: bytes, status: int) -> None:
        with self._lock:
            g = self.goals.get(goal_id)
            if g is None or g.status in FINAL:
                return
            g.status = status
        self._publish_status()

    def feedback(self, goal_id: bytes, pose, frame_id: str, distance_m: float, eta_s: float, nav_s: float) -> None:
        self._feedback_pub.put(wire.encode_feedback(goal_id, pose, frame_id, time.time_ns(), distance_m, eta_s, nav_s))

    def finish(self, goal_id: bytes, status: int, error_code: int = 0, error_msg: str = "") -> None:
        """The goal ended (``STATUS_SUCCEEDED`` / ``CANCELED`` / ``ABORTED``): held get_result calls are answered."""
        result = wire.Result(status, error_code, error_msg)
        with self._lock:
            g = self.goals.get(goal_id)
            if g is None or g.result is not None:
                return
            g.status, g.result, waiting, g.waiting = status, result, g.waiting, []
        data = wire.encode_get_result_response(result, self.distro)
        for q in waiting:
            try:
                q.reply(self.keys.get_result, data)
                q.drop()
            except Exception:  # noqa: BLE001 - the client may have given up
                pass
        self._publish_status()

    def _publish_status(self) -> None:
        with self._lock:
            items = [(gid, g.accepted_ns, g.status) for gid, g in self.goals.items()]
        self._status_pub.put(wire.encode_status_array(items[-64:]))

    def _forget(self) -> None:
        """Keep at most MAX_GOALS goals (the oldest finished ones go first); under the lock."""
        while len(self.goals) > MAX_GOALS:
            old = next((k for k, g in self.goals.items() if g.result is not None), None)
            if old is None:
                return
            self.goals.pop(old)

    def close(self) -> None:
        for ent in (*self._qs, self._status_pub, self._feedback_pub):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._qs = []
