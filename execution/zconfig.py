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
      publish_ros_goal: false         # true: each accepted goal, once, as CDR PoseStamped there
      options: {}                     # other zenoh config paths -> values, e.g. {"transport/unicast/lowlatency": true}

Key layout: :mod:`vbm.common.keys`. The settings are the tree's ``zenoh`` section
(:class:`vbm.common.config.ZenohSettings`); this module opens sessions with them.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import sys

from vbm.common.config import Role, ZenohSettings

log = logging.getLogger(__name__)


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
        cfg = settings.zenoh_config(role)
    except zenoh.ZError as exc:
        raise SessionError(f"zenoh refuses {_refused(settings, role)}: {zenoh_reason(exc)}") from None
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        listen, connect = settings.endpoints(role)
        where = [f"listen on {', '.join(listen)}"] if listen else []
        where += [f"connect to {', '.join(connect)}"] if connect else []
        raise SessionError(
            f"cannot open zenoh session ({role}: {'; '.join(where)}; set by --endpoint or the zenoh section): "
            f"{zenoh_reason(exc)}"
        ) from None


def _refused(settings: ZenohSettings, role: Role) -> str:
    """Which setting zenoh's config refused: the first ``zenoh.options`` entry it refuses alone, else the
    endpoints (reached only when the endpoints skipped :func:`vbm.common.config.endpoint_problem`)."""
    import zenoh

    for path, value in settings.options.items():
        try:
            zenoh.Config().insert_json5(path, json.dumps(value))
        except zenoh.ZError:
            return f"zenoh.options[{path!r}] = {json.dumps(value)}"
    listen, connect = settings.endpoints(role)
    return f"the endpoints (listen {listen}, connect {connect}; --endpoint or the zenoh section)"


def zenoh_reason(exc: BaseException) -> str:
    """zenoh's error text as one plain line: the message inside a ``Json5Err(Message { msg: "..." ...})`` wrapper,
    without the Rust source locations (``at /root/.cargo/.../lib.rs:62``) zenoh appends."""
    text = str(exc).strip()
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text) or re.match(r'Str\("((?:[^"\\]|\\.)*)"\)', text)
    if m:  # the message inside zenoh's Json5Err(Message { msg: "..." }) or Str("...")
        text = re.sub(r"\\(.)", r"\1", m.group(1))  # Rust's Debug escapes: \" and \\
    text = re.sub(r"\s*\bat \S+\.rs(?::\d+)*\.?", "", text)  # "at /root/.cargo/.../lib.rs:62."
    text = " ".join(text.split()).rstrip(". ")
    return text or exc.__class__.__name__


def client_mode(settings: ZenohSettings) -> ZenohSettings:
    """``settings`` in zenoh's client mode unless the file chose a mode: a process that talks to another spoke
    of the planner's star (the Nav2 adapter and the bridged robot, both connected to the planner) needs the
    planner to route for it, which a peer does for its clients, not for other peers."""
    if "mode" in settings.model_fields_set:
        return settings
    # like a peer, it waits for the planner to come up (a client gives up at once by default) and reconnects
    wait = {"connect/timeout_ms": -1, "connect/exit_on_failure": False} | dict(settings.options)
    return settings.model_copy(update={"mode": "client", "options": wait})


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host`` (for tests and the embedded demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_settings(port: int | None = None, **kw) -> ZenohSettings:
    """Settings on a free (or the given) loopback port, multicast scouting off."""
    return ZenohSettings(endpoint=f"tcp/127.0.0.1:{port or free_port()}", **kw)
