"""Where the planner's target comes from: ``vbm-run --target x,y,z[,size]`` or the zenoh key
``<ns>/planner/target`` (:attr:`vbm.common.keys.Keys.target`); without either, the planner finds the green cube
by colour.

The target (:class:`vbm.policy.planner.Target`) is the object to grasp, in the world frame: its centre x, y, z
(m; z = the centre's height above the floor) and its edge length ``size`` (m). Payloads on the key::

    {"type": "target", "x": -0.54, "y": -0.27, "z": 0.6375, "size": 0.075, "frame_id": "map"}

(JSON; ``v`` (1), ``size`` (0.075 m) and ``frame_id`` (the world frame) are optional; no other fields) or a
CDR ``geometry_msgs/msg/PoseStamped`` (its position is the centre, its orientation is not used, the size is the
default), as a ROS 2 node publishes it through zenoh-bridge-ros2dds. The frame must be the world frame
(``zenoh.world_frame``). The latest target received is used by every decision that starts after it, until
another arrives; ``--target`` is the one used before any arrives. A malformed payload is counted and logged at
most once per key per second; no exception leaves the zenoh callback.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time

from vbm.common.rosmsg import decode_pose_stamped
from vbm.common.workspace import WORLD_FRAME
from vbm.execution.messages import MAX_MESSAGE_BYTES, VERSION, MessageError
from vbm.policy.planner import DEFAULT_TARGET_SIZE, Target

log = logging.getLogger(__name__)

JSON_FIELDS = frozenset({"type", "v", "x", "y", "z", "size", "frame_id"})


def parse_target(text: str) -> Target:
    """``"x,y,z"`` or ``"x,y,z,size"`` (m, world frame; z: the object's centre) -> :class:`Target`.

    Raises:
        ValueError: one line naming the problem.
    """
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) not in (3, 4):
        raise ValueError(f"--target must be x,y,z or x,y,z,size (metres, world frame), got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"--target must be numbers x,y,z[,size] (metres, world frame), got {text!r}") from None
    try:
        return Target(*vals)
    except ValueError as exc:
        raise ValueError(f"--target {text!r}: {exc}") from None


def _json_target(data: bytes, frame: str) -> Target:
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, RecursionError, ValueError) as exc:
        raise MessageError(f"target: not JSON ({exc.__class__.__name__})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"target: expected a JSON object, got {type(obj).__name__}")
    if obj.get("type") != "target":
        raise MessageError(f"target: field 'type' must be 'target', got {str(obj.get('type'))[:40]!r}")
    if obj.get("v", VERSION) != VERSION:
        raise MessageError(f"target: unsupported version {str(obj.get('v'))[:40]!r} (this build speaks {VERSION})")
    extra = set(obj) - JSON_FIELDS
    if extra:
        raise MessageError(f"target: unknown fields {sorted(extra)[:5]} (known: {sorted(JSON_FIELDS)})")
    got = obj.get("frame_id", frame)
    if got != frame:
        raise MessageError(f"target: frame_id must be {frame!r} (the world frame), got {str(got)[:40]!r}")
    vals = {k: obj.get(k) for k in ("x", "y", "z")}
    vals["size"] = obj.get("size", DEFAULT_TARGET_SIZE)
    try:
        return Target(**vals)
    except (ValueError, OverflowError) as exc:
        raise MessageError(str(exc).splitlines()[0][:200]) from None


def _cdr_target(data: bytes, frame: str) -> Target:
    try:
        d = decode_pose_stamped(data)
    except Exception as exc:  # noqa: BLE001 - any failure of the CDR reader is a malformed message
        raise MessageError(f"target: neither JSON nor a CDR PoseStamped ({exc.__class__.__name__})") from None
    if d["frame_id"] != frame:
        raise MessageError(f"target: PoseStamped frame_id must be {frame!r} (the world frame), got {d['frame_id']!r}")
    if not all(math.isfinite(d[k]) for k in ("x", "y", "z")):
        raise MessageError("target: PoseStamped position must be finite")
    return Target(d["x"], d["y"], d["z"])


def decode_target(data: bytes | str, frame: str = WORLD_FRAME) -> Target:
    """A payload of ``<ns>/planner/target`` (see module doc) -> :class:`Target`; ``frame``: the world frame's name.

    Raises:
        MessageError: malformed, another frame, or values out of range (the text says which).
    """
    if isinstance(data, str):
        data = data.encode()
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"target: message of {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    if not data:
        raise MessageError("target: empty payload")
    if data.lstrip()[:1] == b"{":
        return _json_target(data, frame)
    return _cdr_target(data, frame)


def encode_target(target: Target, frame: str = WORLD_FRAME) -> bytes:
    """The JSON payload of a target (what :func:`decode_target` reads)."""
    return json.dumps({"type": "target", "v": VERSION, **target.to_dict(), "frame_id": frame}).encode()


class TargetBoard:
    """The latest target (thread-safe), and the count of malformed payloads (as
    :meth:`vbm.execution.transport.StatusBoard.bad`: per key, the last reason, logged once per key per second).

    ``initial``: the target until one is received (``--target``; None: the colour detector)."""

    def __init__(self, initial: Target | None = None, frame: str = WORLD_FRAME) -> None:
        self._lock = threading.Lock()
        self._target = initial
        self.frame = frame
        self.received = 0
        self.bad_messages = 0
        self.bad_by_key: dict[str, int] = {}
        self.last_bad: dict[str, tuple[float, str]] = {}  # key -> (perf_counter time, why)
        self._logged: dict[str, float] = {}

    def latest(self) -> Target | None:
        """The target the next decision uses (None: the planner finds the object by colour)."""
        with self._lock:
            return self._target

    def set(self, target: Target | None) -> None:
        with self._lock:
            self._target = target

    def take(self, key: str, payload: bytes) -> bool:
        """Decode a payload received on ``key`` and keep it as the latest target; a malformed one is counted
        (:meth:`bad`). Never raises; -> whether it was taken."""
        try:
            target = decode_target(payload, self.frame)
        except Exception as exc:  # noqa: BLE001 - nothing may leave a zenoh callback
            self.bad(key, exc)
            return False
        with self._lock:
            self._target = target
            self.received += 1
        log.info("target on %s: (%.3f, %.3f, %.3f), size %.3f m", key, target.x, target.y, target.z, target.size)
        return True

    def bad(self, key: str, exc: Exception) -> None:
        """A payload on ``key`` that is not a target: counted, and logged at most once per key per second."""
        why = str(exc).splitlines()[0] if isinstance(exc, MessageError) else f"{type(exc).__name__}: {exc}"
        now = time.perf_counter()
        with self._lock:
            self.bad_messages += 1
            self.bad_by_key[key] = self.bad_by_key.get(key, 0) + 1
            self.last_bad[key] = (now, why)
            quiet = now - self._logged.get(key, -1e9) < 1.0
            if not quiet:
                self._logged[key] = now
            n = self.bad_by_key[key]
        if not quiet:
            log.warning("bad message on %s (%d so far): %s", key, n, why)


class TargetListener(TargetBoard):
    """A :class:`TargetBoard` fed by a zenoh subscriber on ``keys.target`` (``close()`` undeclares it)."""

    def __init__(self, session, keys, initial: Target | None = None) -> None:
        super().__init__(initial, keys.world_frame)
        self.key = keys.target
        self._sub = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            payload = sample.payload.to_bytes()
        except Exception as exc:  # noqa: BLE001 - nothing may leave a zenoh callback
            self.bad(self.key, exc)
            return
        self.take(self.key, payload)

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - a closed session has undeclared it already
                pass
