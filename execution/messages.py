"""Messages between the planner and the robot: UTF-8 JSON objects, zenoh encoding ``application/json``.

Goal (planner -> robot, ``<ns>/<robot>/goal``)::

    {"type": "goal", "v": 1, "id": "e3-c0-9f2c41d7", "stamp_ns": 1712..., "frame_id": "map",
     "x": 1.23, "y": -0.45, "yaw": 1.5708, "episode": 3, "deadline_ns": 1712...,
     "target": {"x": -0.54, "y": -0.27, "z": 0.6375, "size": 0.075}}

``target`` (optional; absent or null: not said): the object to grasp from the goal, in the goal's frame: its
centre (x, y, z; z = the centre's height above the floor, m) and edge length ``size`` (m), as
:class:`vbm.policy.planner.Target` defines it; decoded strictly (exactly those four fields, finite numbers,
size > 0). Goals without it (older planners) still decode.

``deadline_ns`` (optional): the planner waits for the ack until then; a robot that gets to the goal later
rejects it as ``stale`` (clocks of planner and robot must agree to well under a second: NTP on a LAN).
Messages over 64 kB and ids over 128 characters are rejected; ``yaw`` is normalised to (-pi, pi] on decode
(exactly: :func:`vbm.common.geometry.wrap_angle` with ``include_pi``).

Status (robot -> planner, ``<ns>/<robot>/status``): ``state`` is one of :data:`STATES`; ``accepted`` and
``rejected`` are the ack of a goal, ``succeeded`` and ``failed`` its end; ``reason`` says why a goal was
rejected or failed (one of :data:`REASONS` followed by ``: details``)::

    {"type": "status", "v": 1, "goal_id": "e3-c0-9f2c41d7", "state": "failed", "reason": "ik_failed: ...",
     "stamp_ns": 1712..., "detail": {"path_length_m": 2.1}}

Pose (robot -> planner, ``<ns>/<robot>/pose``): the base pose in the world frame::

    {"type": "pose", "v": 1, "x": 0.1, "y": 0.2, "yaw": 0.3, "stamp_ns": 1712..., "frame_id": "map",
     "odom": {"x": 0.0, "y": 0.1, "yaw": 0.3}}

``odom`` (optional): the base in the robot's odometry frame (REP 105), from a robot that has one.

World frame: metres, z up, yaw counter-clockwise from +x (see ``common/workspace.py``). ``stamp_ns`` is
nanoseconds since the Unix epoch. Decoding is strict: :class:`MessageError` names what is wrong.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field

from vbm.common.geometry import wrap_angle
from vbm.common.workspace import WORLD_FRAME
from vbm.policy.planner import Target

VERSION = 1
ENCODING = "application/json"

ACCEPTED, REJECTED = "accepted", "rejected"
NAVIGATING, GRASPING = "navigating", "grasping"
SUCCEEDED, FAILED = "succeeded", "failed"
STATES = (ACCEPTED, REJECTED, NAVIGATING, GRASPING, SUCCEEDED, FAILED)
ACKS = frozenset({ACCEPTED, REJECTED})
FINAL = frozenset({REJECTED, SUCCEEDED, FAILED})

REASONS = {
    "malformed": "the goal message could not be decoded",
    "not_finite": "a coordinate is NaN or infinite",
    "outside_workspace": "the base footprint at the goal leaves the workspace",
    "in_collision": "the base footprint at the goal overlaps an obstacle",
    "busy": "the robot is executing another goal",
    "no_scene": "the simulated robot has no scene loaded",
    "no_path": "no collision-free path to the goal",
    "ik_failed": "no IK solution for the grasp from the goal",
    "grasp_collision": "the arm or base collides while grasping",
    "cancelled": "the planner cancelled the goal, a newer goal preempted it, or the robot shut down",
    "stale": "the goal's deadline passed before the robot got to it (the planner has given up on it)",
    "conflict": "the goal id was used before for another pose",
}


class MessageError(ValueError):
    """A message could not be decoded or holds invalid values; the text says what."""


def now_ns() -> int:
    return time.time_ns()


MAX_MESSAGE_BYTES = 64 * 1024  # a goal, status or pose is a few hundred bytes
MAX_ID_CHARS = 128


def _load(data: bytes | str, kind: str) -> dict:
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"{kind}: message of {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"{kind}: not JSON ({exc.__class__.__name__}: {exc})") from None
    except (RecursionError, ValueError) as exc:  # 100k-deep nesting; an integer of thousands of digits
        raise MessageError(f"{kind}: unreadable JSON ({exc.__class__.__name__})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"{kind}: expected a JSON object, got {type(obj).__name__}")
    if obj.get("type") != kind:
        raise MessageError(f"{kind}: field 'type' must be {kind!r}, got {obj.get('type')!r}")
    if obj.get("v", VERSION) != VERSION:
        raise MessageError(f"{kind}: unsupported version {obj.get('v')!r} (this build speaks {VERSION})")
    return obj


def _num(obj: dict, name: str, kind: str) -> float:
    v = obj.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError(f"{kind}: field {name!r} must be a number, got {str(v)[:40]!r}")
    try:
        return float(v)
    except OverflowError:
        raise MessageError(f"{kind}: field {name!r} is an integer too large for a float") from None


def _stamp(obj: dict, kind: str) -> int:
    """The message's ``stamp_ns`` (0 when absent): an integer of nanoseconds in [0, 2^63)."""
    v = obj.get("stamp_ns", 0)
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**63:
        raise MessageError(f"{kind}: field 'stamp_ns' must be an integer in [0, 2^63), got {str(v)[:40]!r}")
    return v


def _dump(obj: dict) -> bytes:
    # NaN / inf are written as JSON's non-standard tokens so that a bad goal reaches the validator
    return json.dumps(obj, separators=(",", ":")).encode()


@dataclass(frozen=True)
class Goal:
    """A base pose goal in the world frame."""

    id: str
    x: float
    y: float
    yaw: float
    stamp_ns: int = field(default_factory=now_ns)
    frame_id: str = WORLD_FRAME
    episode: int | None = None
    deadline_ns: int | None = None  # the planner waits for an ack until then (Unix ns); later: reject as stale
    preempt: bool = False  # replace the goal the robot is executing (else: rejected as busy)
    target: Target | None = None  # the object to grasp from the goal (same frame), or None: not said

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.yaw)

    def encode(self) -> bytes:
        obj = {"type": "goal", "v": VERSION, **asdict(self)}
        if self.target is None:
            del obj["target"]  # a goal without a target is the message older robots know
        return _dump(obj)

    @staticmethod
    def decode(data: bytes | str, frame: str = WORLD_FRAME) -> Goal:
        """Parse and check a goal; ``frame``: the world frame's name it must be in."""
        obj = _load(data, "goal")
        gid = obj.get("id")
        if not isinstance(gid, str) or not gid or len(gid) > MAX_ID_CHARS:
            raise MessageError(f"goal: field 'id' must be a non-empty string of at most {MAX_ID_CHARS} characters")
        got = obj.get("frame_id", frame)
        if got != frame:
            raise MessageError(f"goal: frame_id must be {frame!r} (the world frame), got {got!r}")
        ep = obj.get("episode")
        if ep is not None and (isinstance(ep, bool) or not isinstance(ep, int)):
            raise MessageError(f"goal: field 'episode' must be an integer or null, got {ep!r}")
        stamp = _stamp(obj, "goal")
        deadline = obj.get("deadline_ns")
        if deadline is not None and (isinstance(deadline, bool) or not isinstance(deadline, int)):
            raise MessageError(f"goal: field 'deadline_ns' must be an integer or null, got {deadline!r}")
        preempt = obj.get("preempt", False)
        if not isinstance(preempt, bool):
            raise MessageError(f"goal: field 'preempt' must be true or false, got {str(preempt)[:40]!r}")
        target = _target(obj.get("target"), "goal")
        return Goal(
            target=target,
            preempt=preempt,
            id=gid,
            x=_num(obj, "x", "goal"),
            y=_num(obj, "y", "goal"),
            yaw=float(wrap_angle(_num(obj, "yaw", "goal"), include_pi=True)),  # exact, to (-pi, pi]
            stamp_ns=stamp,
            frame_id=got,
            episode=ep,
            deadline_ns=deadline,
        )

    @staticmethod
    def peek_id(data: bytes | str) -> str | None:
        """The goal id of a message that fails to decode, if one can be read (to address the rejection)."""
        if len(data) > MAX_MESSAGE_BYTES:
            return None
        try:
            obj = json.loads(data)
            gid = obj.get("id") if isinstance(obj, dict) else None
            return gid if isinstance(gid, str) and 0 < len(gid) <= MAX_ID_CHARS else None
        except (UnicodeDecodeError, json.JSONDecodeError, AttributeError, RecursionError, ValueError):
            return None


def _target(v, kind: str) -> Target | None:
    """The optional ``target`` object of a message (None: absent or null), strictly."""
    if v is None:
        return None
    try:
        return Target.from_dict(v)
    except ValueError as exc:
        raise MessageError(f"{kind}: field 'target': {str(exc).splitlines()[0][:160]}") from None


@dataclass(frozen=True)
class Status:
    """The robot's state for one goal (``goal_id`` None: about no particular goal, e.g. undecodable)."""

    goal_id: str | None
    state: str
    reason: str = ""
    stamp_ns: int = field(default_factory=now_ns)
    detail: dict = field(default_factory=dict)

    @property
    def is_final(self) -> bool:
        return self.state in FINAL

    @property
    def reason_code(self) -> str:
        return self.reason.split(":", 1)[0].strip()

    def encode(self) -> bytes:
        return _dump({"type": "status", "v": VERSION, **asdict(self)})

    @staticmethod
    def decode(data: bytes | str) -> Status:
        obj = _load(data, "status")
        state = obj.get("state")
        if state not in STATES:
            raise MessageError(f"status: state must be one of {STATES}, got {state!r}")
        gid = obj.get("goal_id")
        if gid is not None and not isinstance(gid, str):
            raise MessageError("status: goal_id must be a string or null")
        detail = obj.get("detail", {})
        if not isinstance(detail, dict):
            raise MessageError("status: detail must be an object")
        reason = obj.get("reason", "")
        if not isinstance(reason, str):
            raise MessageError("status: reason must be a string")
        return Status(gid, state, reason, _stamp(obj, "status"), detail)


@dataclass(frozen=True)
class RobotPose:
    """The robot base pose in the world frame; ``odom`` (optional): the same base in the robot's odometry frame
    (x, y, yaw; REP 105 ``odom -> base_link``), from a robot that has one, so that recordings and live TF hold
    ``map -> odom -> base_link``."""

    x: float
    y: float
    yaw: float
    stamp_ns: int = field(default_factory=now_ns)
    frame_id: str = WORLD_FRAME
    odom: tuple[float, float, float] | None = None

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.yaw)

    def encode(self) -> bytes:
        obj = {"type": "pose", "v": VERSION, **asdict(self)}
        if self.odom is None:
            del obj["odom"]  # the message robots without odometry send
        else:
            obj["odom"] = {"x": self.odom[0], "y": self.odom[1], "yaw": self.odom[2]}
        return _dump(obj)

    @staticmethod
    def decode(data: bytes | str, frame: str | None = None) -> RobotPose:
        """``frame``: the world frame the pose must be in (None: any; its ``frame_id`` is kept)."""
        obj = _load(data, "pose")
        got = obj.get("frame_id", WORLD_FRAME)
        if not isinstance(got, str):
            raise MessageError("pose: frame_id must be a string")
        if frame is not None and got != frame:
            raise MessageError(f"pose: frame_id must be {frame!r} (the world frame), got {got[:40]!r}")
        odom = obj.get("odom")
        if odom is not None:
            if not isinstance(odom, dict) or set(odom) != {"x", "y", "yaw"}:
                raise MessageError("pose: field 'odom' must be an object of exactly x, y, yaw")
            odom = tuple(_num(odom, k, "pose odom") for k in ("x", "y", "yaw"))
        p = RobotPose(
            _num(obj, "x", "pose"), _num(obj, "y", "pose"), _num(obj, "yaw", "pose"), _stamp(obj, "pose"), got, odom
        )
        if not all(math.isfinite(v) for v in (*p.pose, *(odom or ()))):
            raise MessageError("pose: coordinates must be finite")
        return p


def dumps(obj: dict) -> bytes:
    """JSON bytes of a plain dict (plan requests / replies, sim reset), compact and NaN-safe."""
    return json.dumps(obj, separators=(",", ":"), default=float).encode()


def loads(data: bytes | str, what: str) -> dict:
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"{what}: not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"{what}: expected a JSON object")
    return obj


def encode_cancel(goal_id: str) -> bytes:
    """The planner's request to stop (or drop, if queued) goal ``goal_id``."""
    return _dump({"type": "cancel", "v": VERSION, "goal_id": goal_id, "stamp_ns": now_ns()})


def decode_cancel(data: bytes | str) -> str:
    """-> the goal id of a cancel request (:class:`MessageError` if malformed)."""
    obj = _load(data, "cancel")
    gid = obj.get("goal_id")
    if not isinstance(gid, str) or not gid or len(gid) > MAX_ID_CHARS:
        raise MessageError(f"cancel: field 'goal_id' must be a non-empty string of at most {MAX_ID_CHARS} characters")
    return gid
