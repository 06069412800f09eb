"""One documented zenoh configuration for every process of the stack.

The defaults keep all traffic on 127.0.0.1 (the embedded demo): the planner *listens* on ``endpoint``
(``tcp/127.0.0.1:7447``), robots and camera drivers *connect* to it, multicast scouting is off (nothing is
discovered or announced on the LAN). For a robot on another host, set ``endpoint`` to an address of the
planner's host (e.g. ``tcp/192.0.2.10:7447``) in the YAML given to ``vbm-run --config`` and
``vbm-robot --config``, or add routers to ``connect``.

YAML (the ``zenoh:`` section of a config file; every field optional)::

    zenoh:
      mode: peer                      # peer | client (client needs a router in `connect`)
      endpoint: tcp/127.0.0.1:7447    # the planner listens here; robots / cameras connect here
      listen: []                      # extra endpoints to listen on (any role)
      connect: []                     # extra endpoints to connect to (e.g. a zenoh router)
      multicast_scouting: false       # true: also discover peers by UDP multicast on the LAN
      namespace: vbm                  # first key chunk(s): vbm/<robot>/goal ...
      robot: sim                      # robot name (key chunk)
      ros_goal_key: goal_pose         # zenoh-bridge-ros2dds key of the ROS 2 topic /goal_pose
      publish_ros_goal: true          # also publish each goal as CDR PoseStamped there
      options: {}                     # other zenoh config paths -> values, e.g. {"transport/unicast/lowlatency": true}

Key layout: :mod:`execution.keys`.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
import sys
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from vbm.common.keys import Keys, check_chunk, check_key

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
log = logging.getLogger(__name__)
Role = Literal["planner", "robot", "camera", "client"]


class ZenohSettings(BaseModel):
    """Zenoh session settings shared by the planner, the robot and camera drivers (see module doc)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["peer", "client"] = "peer"
    endpoint: str = Field(DEFAULT_ENDPOINT, description="the planner listens here; robots and cameras connect")
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    namespace: str = "vbm"
    robot: str = "sim"
    ros_goal_key: str = "goal_pose"
    publish_ros_goal: bool = True
    world_frame: str = Field("map", description="the world frame's name in goals, poses, the ROS 2 goal and MCAP")
    options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("endpoint", "listen", "connect")
    @classmethod
    def _endpoints(cls, v):
        for e in (v,) if isinstance(v, str) else v:
            proto, sep, rest = e.partition("/")
            if not sep or proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws") or not rest:
                raise ValueError(f"endpoint {e!r} must look like tcp/127.0.0.1:7447")
        return v

    @field_validator("robot")
    @classmethod
    def _robot(cls, v: str) -> str:
        return check_chunk(v, "robot name")

    @field_validator("world_frame")
    @classmethod
    def _frame(cls, v: str) -> str:
        return check_chunk(v, "world frame name")

    @field_validator("namespace", "ros_goal_key")
    @classmethod
    def _ns(cls, v: str) -> str:
        return check_key(v, "key")

    @property
    def keys(self) -> Keys:
        return Keys(
            robot=self.robot, namespace=self.namespace, ros_goal_key=self.ros_goal_key, world_frame=self.world_frame
        )

    def insecure_warning(self, role: Role) -> str | None:
        """The risk of this session, if the planner's endpoint is off loopback without mutual TLS."""
        proto, _, rest = self.endpoint.partition("/")
        host = rest.rpartition(":")[0].strip("[]")
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = host == "localhost"
        mtls = proto in ("tls", "quic") and bool(self.options.get("transport/link/tls/enable_mtls"))
        if loopback or mtls or role not in ("planner", "robot"):
            return None
        return (
            f"the {role} is on {self.endpoint} without secure mode: anyone who reaches it can command the robot "
            "and forge its statuses (vbm-certs init DIR --endpoint tls/HOST:PORT, then --config DIR/ROLE.yaml)"
        )

    def with_endpoint(self, endpoint: str) -> ZenohSettings:
        return self.model_copy(update={"endpoint": endpoint})

    def endpoints(self, role: Role) -> tuple[list[str], list[str]]:
        """(listen, connect) endpoint lists for a role: the planner listens on ``endpoint``, others connect."""
        listen, connect = list(self.listen), list(self.connect)
        if role == "planner":
            listen.insert(0, self.endpoint)
        else:
            connect.insert(0, self.endpoint)
        return listen, connect

    def zenoh_config(self, role: Role):
        """A ``zenoh.Config`` for ``role`` (imports zenoh)."""
        import zenoh

        listen, connect = self.endpoints(role)
        cfg = zenoh.Config()
        mode = self.mode
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
        # a peer that starts before the planner keeps retrying, quickly at first
        cfg.insert_json5(
            "connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2})
        )
        for path, value in self.options.items():
            cfg.insert_json5(path, json.dumps(value))
        return cfg


class SessionError(RuntimeError):
    """A zenoh session could not be opened (bad config, endpoint in use, ...)."""


def open_session(settings: ZenohSettings, role: Role):
    """Open a zenoh session for ``role``; raise :class:`SessionError` with a one-line reason on failure.

    The caller closes it (``session.close()``, or use it as a context manager).
    """
    import zenoh

    risk = settings.insecure_warning(role)
    if risk:
        log.warning(risk)
        print(f"warning: {risk}", file=sys.stderr)
    try:
        return zenoh.open(settings.zenoh_config(role))
    except zenoh.ZError as exc:
        listen, connect = settings.endpoints(role)
        raise SessionError(
            f"cannot open zenoh session ({role}, listen={listen}, connect={connect}): {str(exc).splitlines()[0]}"
        ) from None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host`` (for tests and the embedded demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_settings(port: int | None = None, **kw) -> ZenohSettings:
    """Settings on a free (or the given) loopback port, multicast scouting off."""
    return ZenohSettings(endpoint=f"tcp/127.0.0.1:{port or free_port()}", **kw)
