"""The config tree: every parameter of the stack, one section per stage (pydantic; defaults live here).

```yaml
zenoh:      ZenohSettings    the zenoh session (endpoint, mode, namespace, robot name, TLS options)
robot:      RobotSettings    the robot description (robot.description), the robot process's side: planner lost,
                             map frame, the Nav2 adapter (robot.nav2)
workspace:  Workspace        the mapped area and its grid (vbm.common.workspace)
cameras:    CamerasSettings  the cameras map source: calib file, frames per view, timeouts, topic layouts, sync
mapping:                     the camera path (vbm.mapping)
  average:  AverageParams    per-view averaging of N frames
  undistort: bool           undo lens distortion on each view (default true)
  fusion:   FusionParams     TSDF fusion
  project:  ProjectParams    orthographic projection and clutter removal
calib:                       calibration (vbm.calib)
  init:     InitSettings     the initial guess: ChArUco board, a recording's views
  icp:      ICPParams        one camera at a time ICP
  posegraph: PoseGraphParams the joint pose graph
  objects:  ObjectsSettings  calibration objects
policy:     PolicySettings   the planner's checks and inference threads (vbm.policy.plan.Policy)
run:        RunSettings      the live loop: planner, map source, timeouts, retries
record:     RecordSettings   MCAP recordings
scene:      {...}            the world driver's room (the simulator: vbm.sim.world.config.SceneConfig)
sim:        {...}            the simulated robot (vbm.sim.world.episodes.SimSettings)
```
Every stage takes its own section. :func:`load_config` is the one place a file meets a command's flags
(``overrides``: dotted keys, e.g. ``{"run.planner": "vbm"}``); :func:`dump_config` prints the tree as YAML
(``--dump-config`` of every command), and a recording stores it. Unknown keys and bad values are one-line
:class:`ConfigError` messages that name the key (``run.ack_timeout_s``).
"""

from __future__ import annotations

import copy
import ipaddress
import json
import math
import re
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from vbm.common.keys import CAMERA_LAYOUTS, CameraTopics, KeyError_, Keys, camera_layout, check_chunk, check_key
from vbm.common.robot_description import DEFAULT_ROBOT, RobotDescriptionError, load_description
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
Role = Literal["planner", "robot", "camera", "client"]
TLS_FILE_KEYS = ("_certificate", "_private_key")


class Section(BaseModel):
    """A config section: immutable, unknown keys refused; an infinite value (``run.robot_wait_s: .inf``) dumps as
    such and reads back."""

    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")


# ------------------------------------------------------------------------------------------------ zenoh

ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
ENDPOINT_FORM = "PROTO/HOST:PORT, e.g. tcp/192.168.1.10:7447, tcp/[::1]:7447"


def _hostname_ok(host: str) -> bool:
    """A host name: dot-separated labels of 1-63 letters, digits, '_' and inner '-' (253 characters in all)."""
    if not host or len(host) > 253:
        return False
    for label in host.removesuffix(".").split("."):
        if not 0 < len(label) <= 63 or label[0] == "-" or label[-1] == "-":
            return False
        if not all(c.isascii() and (c.isalnum() or c in "-_") for c in label):
            return False
    return True


def endpoint_problem(endpoint: str, listen: bool = False) -> str | None:
    """What is wrong with a zenoh endpoint (``PROTO/ADDRESS[?METADATA][#CONFIG]``), or None when zenoh can take it.

    ``tcp``, ``udp``, ``tls``, ``quic`` and ``ws`` need ``HOST:PORT``: HOST an IPv4 address, an IPv6 address in
    brackets or a host name; PORT 1-65535 (0 too where ``listen``: any free port). ``unixsock-stream`` needs a path.
    Checked here, before zenoh sees it, so a typo is one line naming the problem (zenoh's own message is a Rust
    parser error with its source path in it, and a bad ``connect`` endpoint is only retried, never reported).
    """
    if not isinstance(endpoint, str):
        return f"{endpoint!r} is not a string"
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        return f"{endpoint!r} has no protocol"
    if proto not in ENDPOINT_PROTOCOLS:
        return f"{endpoint!r}: unknown protocol {proto!r} (one of {', '.join(ENDPOINT_PROTOCOLS)})"
    address = rest.partition("#")[0].partition("?")[0]
    if not address:
        return f"{endpoint!r} has no address"
    if proto == "unixsock-stream":
        return None
    if address.startswith("["):  # [IPv6]:PORT
        close = address.find("]")
        if close < 0:
            return f"{endpoint!r}: no ']' after the IPv6 address"
        host, after = address[: close + 1], address[close + 1 :]
        if after and not after.startswith(":"):
            return f"{endpoint!r}: {after!r} after ']' (the port follows as :PORT)"
        port = after[1:]
    elif address.count(":") > 1:
        return f"{endpoint!r}: an IPv6 address goes in brackets, before the port"
    else:
        host, colon, port = address.rpartition(":")
        if not colon:
            host, port = address, ""
    if not port:
        return f"{endpoint!r} has no port"
    if not (port.isascii() and port.isdigit()):
        return f"{endpoint!r}: port {port!r} is not a number"
    low = 0 if listen else 1
    if not low <= int(port) <= 65535:
        return f"{endpoint!r}: port {int(port)} is out of range {low}-65535"
    if not host:
        return f"{endpoint!r} has no host before the port"
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{endpoint!r}: {host[1:-1]!r} is not an IPv6 address"
        return None
    if host.replace(".", "").isdigit():
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"{endpoint!r}: {host!r} is not an IPv4 address"
        return None
    if not _hostname_ok(host):
        return f"{endpoint!r}: {host!r} is not an IP address or a host name"
    return None


class ZenohSettings(Section):
    """Zenoh session settings shared by the planner, the robot and camera drivers (see module doc)."""

    mode: Literal["peer", "client"] = "peer"
    endpoint: str = Field(DEFAULT_ENDPOINT, description="the planner listens here; robots and cameras connect")
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    namespace: str = "vbm"
    robot: str = "sim"
    ros_goal_key: str = "goal_pose"
    publish_ros_goal: bool = Field(
        False,
        description="also publish each accepted goal once as a ROS 2 PoseStamped on ros_goal_key (a picture for "
        "RViz / Foxglove; a Nav2 robot is driven by vbm-nav2, which can cancel)",
    )
    world_frame: str = Field("map", description="the world frame's name in goals, poses, the ROS 2 goal and MCAP")
    publish_tf: bool = Field(
        True,
        description="vbm-run publishes tf / tf_static (CDR, the keys the bridge maps to /tf, /tf_static): the rig, "
        "the robot without odometry, the goal (execution/tf_live.py)",
    )
    tf_cameras: bool = Field(
        True, description="publish_tf: also world -> <camera>_color_optical_frame (off when the drivers publish TF)"
    )
    tf_period_s: float = Field(0.1, gt=0.0, description="publish_tf: tf this often (tf_static every 1 s)")
    options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("endpoint", "listen", "connect")
    @classmethod
    def _endpoints(cls, v, info):
        """One line naming the problem (:func:`endpoint_problem`); ``endpoint`` names its flag too."""
        for e in (v,) if isinstance(v, str) else v:
            problem = endpoint_problem(e, listen=info.field_name == "listen")
            if problem:
                flag = "--endpoint or zenoh.endpoint: " if info.field_name == "endpoint" else ""
                raise ValueError(f"{problem} ({flag}{ENDPOINT_FORM})")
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
        """A copy on ``endpoint`` (checked as the field is; the other fields and which were set stay).

        Raises:
            ConfigError: a bad endpoint (one line, as from the tree).
        """
        problem = endpoint_problem(endpoint)
        if problem:
            raise ConfigError(f"invalid zenoh.endpoint: {problem} (--endpoint or zenoh.endpoint: {ENDPOINT_FORM})")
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


# ----------------------------------------------------------------------------------------------- robot


class Nav2Settings(Section):
    """``vbm-nav2``: a Nav2 robot behind zenoh-bridge-ros2dds (:mod:`vbm.execution.nav2.adapter`)."""

    action: str = Field("navigate_to_pose", description="the NavigateToPose action's ROS name (no leading slash)")
    ros_namespace: str = Field("", description="the bridge's namespace setting, without slashes ('' : none)")
    distro: Literal["humble", "jazzy"] = Field("humble", description="ROS 2 distro of the robot (result type)")
    pose: Literal["amcl_pose", "tf"] = Field(
        "amcl_pose", description="the robot's pose: the amcl_pose topic, or TF map -> (odom ->) base_link"
    )
    odom_frame: str = Field("odom", description="REP 105 odometry frame (pose: tf)")
    base_frame: str = Field("base_link", description="REP 105 base frame (pose: tf)")
    behavior_tree: str = Field("", description="behaviour tree file for the goals ('': the navigator's default)")
    send_timeout_s: float = Field(2.0, gt=0.0, description="wait for the answer to send_goal / cancel_goal")
    result_timeout_s: float = Field(
        600.0,
        gt=0.0,
        description="wait for a goal's get_result (the bridge's own "
        "queries_timeout.actions.get_result must be at least this)",
    )
    probe_s: float = Field(1.0, gt=0.0, description="ask the action server this often whether it is there")
    probe_misses: int = Field(2, ge=1, description="unanswered probes in a row: the robot is offline")
    feedback_period_s: float = Field(0.5, gt=0.0, description="forward Nav2's feedback as 'navigating' this often")
    pose_period_s: float = Field(0.2, gt=0.0, description="publish the robot's pose on our key this often")

    @field_validator("action", "ros_namespace")
    @classmethod
    def _keys(cls, v: str, info) -> str:
        v = v.strip("/")  # ROS names are written with slashes (/bot1, /navigate_to_pose); the bridge's keys have none
        if not v and info.field_name == "action":
            raise ValueError("the NavigateToPose action needs a name (navigate_to_pose)")
        return check_key(v, "ROS name") if v else v

    @field_validator("odom_frame", "base_frame")
    @classmethod
    def _frames(cls, v: str) -> str:
        return check_chunk(v, "frame name")


class RobotSettings(Section):
    """What a robot process (the simulated one, an adapter) does on its side of the link, and where the robot's
    map frame sits in the rig's world frame (REP 105: the robot localises in ``map``; the rig's cameras are
    calibrated in the world frame; the two are related by ``map_from_world``)."""

    description: str = Field(
        DEFAULT_ROBOT,
        description="the robot description: a shipped name (robots/NAME.yaml: husky_panda, ...) or a YAML path "
        "(relative to the config file); every module reads its footprint, arm, IRMs and top view",
    )
    map_frame: str = Field("map", description="the robot's map frame (REP 105): goals and poses leave in it")
    map_from_world: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="the world frame's origin in the robot's map frame: x, y (m), yaw (rad); identity in the simulator",
    )
    nav2: Nav2Settings = Nav2Settings()

    @field_validator("map_frame")
    @classmethod
    def _map_frame(cls, v: str) -> str:
        return check_chunk(v, "map frame name")

    @field_validator("description")
    @classmethod
    def _description(cls, v: str) -> str:
        try:
            load_description(v)
        except RobotDescriptionError as exc:
            raise ValueError(str(exc)) from None
        return v

    @field_validator("map_from_world")
    @classmethod
    def _finite(cls, v):
        if not all(math.isfinite(x) for x in v):
            raise ValueError("map_from_world must be 3 finite numbers: x, y, yaw")
        return v

    on_planner_lost: Literal["stop", "finish"] = Field(
        "stop",
        description="when the planner's liveliness token goes away: stop the running goal (it fails "
        "planner_lost) and drop the queued ones, or finish the running goal",
    )


# --------------------------------------------------------------------------------------------- cameras


class CameraLayout(Section):
    """Where one camera's colour, depth (registered to colour) and colour camera info are: the topics of an official
    ROS 2 driver behind zenoh-bridge-ros2dds (a preset), or three templates (ROS topics or zenoh keys with ``{name}``,
    the camera's name; a leading ``/`` is dropped, as the bridge does). In YAML a preset's name alone will do::

        layout: realsense2_camera          # camera/NAME/color/image_raw, .../aligned_depth_to_color/image_raw, ...
        layout: {preset: realsense2_camera, namespace: rig}    # the driver's camera_namespace:=rig
        layout: {color: /rig/{name}/rgb, depth: /rig/{name}/depth_registered, info: /rig/{name}/rgb_info}

    Templates given with a preset replace that preset's topic. The keys: :func:`vbm.common.keys.camera_layout`.
    """

    preset: str | None = Field(
        None,
        description=f"one of {', '.join(CAMERA_LAYOUTS)}, or custom (the three templates); none: vbm, or custom "
        "when templates are given",
    )
    namespace: str | None = Field(
        None,
        description="the driver's namespace above the camera name (realsense2_camera: camera_namespace, default "
        "'camera'; '' for none)",
    )
    color: str | None = Field(None, description="colour image topic template with {name} (rgb8)")
    depth: str | None = Field(None, description="depth image topic template with {name} (16UC1 mm or 32FC1 m)")
    info: str | None = Field(None, description="colour camera_info topic template with {name}")

    @model_validator(mode="before")
    @classmethod
    def _preset_name(cls, v):
        return {"preset": v} if isinstance(v, str) else v

    @field_validator("preset")
    @classmethod
    def _preset(cls, v: str | None) -> str | None:
        if v is not None and v not in (*CAMERA_LAYOUTS, "custom"):
            raise ValueError(
                f"unknown camera layout {v!r}: use one of {', '.join(CAMERA_LAYOUTS)} or custom (color, depth, info "
                "templates with {name})"
            )
        return v

    @model_validator(mode="after")
    def _resolves(self) -> CameraLayout:
        self.topics()
        return self

    def topics(self) -> CameraTopics:
        """The layout's three key templates (:class:`~vbm.common.keys.CameraTopics`).

        Raises:
            ValueError: a custom layout without all three templates, a namespace on a custom layout, or a template
                or namespace that is not a key (one line).
        """
        given = {t: getattr(self, t) for t in ("color", "depth", "info") if getattr(self, t) is not None}
        preset = self.preset or ("custom" if given else "vbm")
        try:
            if preset == "custom":
                missing = [t for t in ("color", "depth", "info") if t not in given]
                if missing:
                    raise ValueError(f"a custom camera layout needs the {', '.join(missing)} template(s) too")
                if self.namespace is not None:
                    raise ValueError("a custom camera layout takes no namespace: put it in the templates")
                return CameraTopics(**given, layout="custom")
            base = camera_layout(preset, self.namespace)
            if not given:
                return base
            topics = {t: given.get(t, getattr(base, t)) for t in ("color", "depth", "info")}
            return CameraTopics(**topics, layout=f"{preset} (modified)")
        except KeyError_ as exc:
            raise ValueError(str(exc)) from None


class CamerasSettings(Section):
    """The ``cameras`` map source (:mod:`vbm.execution.cameras.source`): averaged views over zenoh; for a camera
    with no view queryable (an official ROS 2 driver), its topics (``layout``, ``layouts``) are averaged on the
    planner's side, colour and depth paired by their header stamps within ``sync_slop_s``."""

    calib: Path | None = Field(None, description="calib file of the cameras (map source 'cameras')")
    n_frames: int = Field(50, ge=1, le=600, description="frames averaged per camera view (map source 'cameras')")
    view_timeout_s: float = Field(10.0, gt=0.0, description="wait for the cameras' views (map source 'cameras')")
    view_retries: int = Field(2, ge=0, description="retries when no camera gave a view (map source 'cameras')")
    miss_limit: int = Field(2, ge=1, description="a camera that missed this many decisions in a row is unhealthy")
    unhealthy_grace_s: float = Field(
        0.5, ge=0.0, description="an unhealthy camera is waited for this long after the others (then left out)"
    )
    layout: CameraLayout = Field(
        CameraLayout(), description="every camera's topics: vbm, realsense2_camera, orbbec_camera or templates"
    )
    layouts: dict[str, CameraLayout] = Field(
        default_factory=dict, description="per camera name: its own layout (cameras not named here use layout)"
    )
    sync_slop_s: float = Field(
        0.02,
        gt=0.0,
        le=1.0,
        description="colour and depth frames (topics path) pair when their header stamps are this close, s",
    )

    @field_validator("layouts")
    @classmethod
    def _layout_names(cls, v: dict) -> dict:
        for name in v:
            check_chunk(name, "camera name")
        return v

    def topics(self, camera: str) -> CameraTopics:
        """The key templates of ``camera``'s topics: its entry in ``layouts``, else ``layout``."""
        return self.layouts.get(camera, self.layout).topics()


# --------------------------------------------------------------------------------------------- mapping


class AverageParams(Section):
    """Per-view averaging of N depth frames (:mod:`vbm.mapping.average`): robust clipped mean per pixel."""

    min_valid: int = 10
    k_sigma: float = 2.5
    min_band: float = 0.002
    wide_abs: float = 0.03
    wide_rel: float = 0.015
    max_depth: float = 20.0
    n_colour: int = 5

    def effective_min_valid(self, n_frames: int) -> int:
        """``min_valid`` capped at 40 % of the frames actually received (at least 1)."""
        return max(1, min(self.min_valid, math.ceil(0.4 * n_frames)))


class FusionParams(Section):
    """TSDF fusion settings.

    The voxel grid is aligned with the workspace grid: every ortho cell centre is a voxel column
    (``voxel_size = pixel / columns_per_pixel``), so the height of a cell is read on the column at its centre.
    """

    columns_per_pixel: int = 2  # voxel = pixel / this (1, 2 or 4); 2 -> 1.5 cm voxels on the 3 cm grid
    trunc_voxels: float = 3.0  # truncation distance in voxels
    depth_max: float = 8.0  # m; farther depth is ignored
    block_resolution: int = 8
    block_count: int = 8000
    depth_stride: int | None = None  # integrate every n-th pixel; None: width // 320 (640 x 480 -> 320 x 240)
    crop_margin: float = 0.1  # depth pixels whose point falls this far outside the workspace are dropped
    z_min: float = -0.10  # lowest height kept (below: noise / reflections), m


class ProjectParams(Section):
    """Orthographic projection of the fused TSDF (:mod:`vbm.mapping.project`)."""

    floor_tol: float = 0.03  # m
    min_views: float = 1.0  # TSDF weight needed on both voxels of a crossing
    max_step: float = 2.0  # largest TSDF step between neighbouring voxels that is a real crossing (2: any)
    speck_height: float = 0.06  # m
    speck_support: int = 2  # neighbours within speck_height needed to keep a raised surface
    fill_min_neighbours: int = 6
    carve: bool = True  # free-space check against the averaged views
    # the free-space check's tolerance: carve_tol_abs + carve_tol_rel * depth + carve_sem_k * the standard error of
    # the view's averaged depth at that pixel (its std / sqrt(samples)). 3 cm + 1 % (before 2026-12-19) let TSDF
    # voxels just past box edges pass as surface: obstacles grew 4-6 mm (median) on every side (BENCHMARKS.md).
    # 6 mm carved more of that but, with refined extrinsics (about 1 cm off), real edge cells too: 1 cm
    carve_tol_abs: float = 0.01  # m
    carve_tol_rel: float = 0.002  # of the depth
    carve_sem_k: float = 1.0
    # a camera whose calibration states a 1-sigma (calib file quality, mapping.pipeline.build_map's sigma) votes
    # within max(carve_tol_abs, carve_sigma_k * that sigma). Off: 1.0 on the refined rig (about 2 cm stated) let
    # edges grow back and took Table I on 20 camera-map rooms from 60 % to 25 % (BENCHMARKS.md, issue 27)
    carve_sigma_k: float = 0.0
    max_passes: int = 4


class MappingConfig(Section):
    """The camera path: per-view averaging -> (undistortion) -> TSDF fusion -> ortho projection."""

    average: AverageParams = AverageParams()
    undistort: bool = Field(
        True,
        description="undo each camera's lens distortion (CameraInfo's distortion_model and d) on its averaged view "
        "before fusion and calibration (vbm.mapping.undistort); off: distorted views are taken as pinhole",
    )
    fusion: FusionParams = FusionParams()
    project: ProjectParams = ProjectParams()
    outlier_sigma_ratio: float | None = Field(
        3.0,
        gt=1.0,
        description="a camera whose calibration states more than this many times the rig's median 1-sigma is left "
        "out of the map, with a warning (room 1070000: one camera stating 4.5 cm against 0.9-1.2 cm was 2.5 cm and "
        "2.1 deg off, and the map stated its error); null: every calibrated camera is used (recordings from before "
        "2026-12-24's sixth stop re-make their maps so)",
    )
    edge_points: bool = Field(
        True,
        description="the map keeps the averaged views' points by the borders of its raised cells "
        "(vbm.mapping.edges), where the planner puts its fitted boxes' edges (policy.edge_refine): rectangles fitted "
        "to the cells put them 7 mm out at the median and 15 mm at the 90th percentile, the points' edges 2 mm "
        "(camera maps, issue 27); off: none, as before 2026-12-24's ninth stop (recordings from before re-make their "
        "maps so)",
    )
    fine_pixel: float | None = Field(
        None,
        gt=0.0,
        le=0.015,
        description="the cell (m) of a fine layer (vbm.mapping.fine) rasterised from the averaged views' points, on "
        "which the footprint check re-tests the poses the map's own cells turn down; it must divide the "
        "workspace's cell; null (the default): none. At 1 cm (3 % of a room unknown; 5 mm: 29 %, and an unknown "
        "cell blocks) it kept no pose the map's own check turned down on 20 camera-map rooms with the true "
        "extrinsics: the ragged boxes are as tight there; at 2.5 mm the veto on its occupied cells cost 2 of 40 rooms "
        "(the points reach 2-9 mm past the true edges)",
    )


# ----------------------------------------------------------------------------------------------- calib


class BoardSpec(Section):
    """The ChArUco board of the ``charuco`` initial guess (:mod:`vbm.calib.charuco`), lying flat on the floor,
    printed side up. A board file (``vbm-calibrate --board BOARD.yaml``) holds these fields::

        squares: [5, 7]            # squares along the board's x (its image's columns) and y (rows)
        square: 0.15               # m, the side of one chessboard square as printed
        marker: 0.11               # m, the side of one ArUco marker (< square)
        dictionary: DICT_4X4_50    # cv2.aruco's predefined dictionary
        centre: [0.0, 0.0]         # world x, y (m) of the board's centre on the floor
        yaw: 0.0                   # deg: the board's x axis (its image's rows run along it) from world +x, CCW
    """

    squares: tuple[int, int] = (5, 5)
    square: float = Field(0.4, gt=0.0, le=2.0, description="m, a chessboard square's side")
    marker: float = Field(0.3, gt=0.0, description="m, an ArUco marker's side (smaller than square)")
    dictionary: str = "DICT_4X4_50"
    centre: tuple[float, float] = (0.0, 0.0)  # world x, y of the board centre on the floor
    yaw: float = Field(0.0, ge=-360.0, le=360.0, description="deg, the board's x axis from world +x, CCW")
    px_per_square: int = Field(120, ge=20, le=1000, description="pixels per square of the board image")

    @field_validator("squares")
    @classmethod
    def _squares(cls, v):
        if min(v) < 2 or max(v) > 40:
            raise ValueError(f"squares must be 2..40 along each side, got {list(v)}")
        return v

    @field_validator("dictionary")
    @classmethod
    def _dictionary(cls, v: str) -> str:
        if not re.fullmatch(r"DICT_(4X4|5X5|6X6|7X7)_(50|100|250|1000)|DICT_ARUCO_ORIGINAL", v):
            raise ValueError(f"dictionary must be one of cv2.aruco's, e.g. DICT_4X4_50 or DICT_5X5_100, got {v!r}")
        return v

    @model_validator(mode="after")
    def _fits(self):
        if self.marker >= self.square:
            raise ValueError(f"marker ({self.marker} m) must be smaller than square ({self.square} m)")
        need = self.squares[0] * self.squares[1] // 2
        have = 1024 if self.dictionary == "DICT_ARUCO_ORIGINAL" else int(self.dictionary.rsplit("_", 1)[1])
        if need > have:
            raise ValueError(f"a {self.squares[0]} x {self.squares[1]} board needs {need} markers; {self.dictionary}"
                             f" has {have}")  # fmt: skip
        return self

    def board(self):
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square, self.marker, d)

    @property
    def size(self) -> tuple[float, float]:
        return self.squares[0] * self.square, self.squares[1] * self.square

    def T_world_board(self) -> np.ndarray:
        """Board frame (origin at the board image's top-left corner, x right, y down, z into the floor) in the
        world: (4, 4) float64, metres; turned by ``yaw`` about the board's centre."""
        w, h = self.size
        c, s = np.cos(np.radians(self.yaw)), np.sin(np.radians(self.yaw))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = Rz @ np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        T[:3, 3] = np.array([self.centre[0], self.centre[1], 0.0]) + Rz @ np.array([-w / 2, h / 2, 0.0])
        return T


def load_board(path: Path | str) -> BoardSpec:
    """A board file (YAML of :class:`BoardSpec`'s fields) -> the spec.

    Raises:
        ConfigError: missing or unreadable file, not a mapping, or a bad field (one line naming it).
    """
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"--board {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"--board {path}: not YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--board {path}: expected a mapping of board fields (squares, square, marker, ...)")
    return validate(BoardSpec, data, "board")


class PriorSigma(Section):
    """How good each initial guess is: RMS error per axis (m, deg), the pose graph's prior and the largest move."""

    mocap: tuple[float, float] = (0.05, 3.0)  # a mocap system (or a tape measure: 0.01, 1)
    charuco: tuple[float, float] = (0.005, 0.1)  # a ChArUco board's measured error


class InitSettings(Section):
    """The initial guess of the extrinsics and the inputs it needs."""

    board: BoardSpec = BoardSpec()
    min_frames: int = Field(5, ge=1, description="raw frames a recorded camera's view needs (--source mcap)")
    prior_sigma: PriorSigma = PriorSigma()
    # a board corner's least error (px): a camera's board start is known to what its corners say, its
    # reprojection RMS, at least this (fitted on the simulated rig's training rooms, 2026-12-23)
    px_sigma: float = Field(0.05, gt=0.0, le=10.0, description="px, the least error of a ChArUco corner coordinate")


class ICPParams(Section):
    """One-camera-at-a-time ICP refinement (:func:`vbm.calib.icp.refine_extrinsics`)."""

    method: str = "open3d"  # "kiss" | "open3d"
    rounds: int = 20
    # correspondence distance per round (last value repeats), m: coarse to fine, slowly
    max_corr: tuple[float, ...] = (
        0.5,
        0.45,
        0.4,
        0.35,
        0.3,
        0.25,
        0.2,
        0.17,
        0.14,
        0.12,
        0.1,
        0.08,
        0.07,
        0.06,
        0.05,
        0.04,
        0.03,
    )
    voxel: float = 0.03  # down-sampling of every camera's cloud, m
    edge_jump: float = 0.03  # drop pixels next to depth jumps larger than this (+1 % of depth), m; 0 = keep
    stride: int = 2  # back-project every n-th pixel
    crop_margin: float = 0.3  # keep points within the workspace box + this margin (initial poses), m
    max_iterations: int = 60
    # robust kernel scale, at least this (m): a kernel as tight as the last correspondence distance
    # ignores the centimetre misfits on box walls that fix x/y/yaw, and the floor alone cannot
    kernel_min: float = 0.05
    min_fitness: float = 0.5  # fraction of the points above the floor with a neighbour within 10 cm
    max_step: tuple[float, float] = (0.25, 8.0)  # largest accepted correction per round: m, deg
    floor_band: float = 0.06  # points below this (after refinement) fit the floor plane, m
    level_each: bool = True  # level every camera on its own floor points before ICP
    coarse: bool = False  # global x/y/yaw search on height images before ICP (experimental: off)
    coarse_cell: float = 0.04  # m
    coarse_yaw_deg: float = 5.0
    coarse_yaw_step_deg: float = 0.5
    coarse_shift: float = 0.2  # m
    floor_start_band: float = 0.3  # first floor selection (initial poses): points below this height, m
    fix_gauge: bool = True
    update: str = "gauss-seidel"  # or "jacobi": every camera against the previous round's poses
    # re-register each camera from its levelled start once the others converged (off: no gain measured)
    restart: bool = False
    restart_corr: tuple[float, ...] = (0.3, 0.15, 0.08, 0.04, 0.03)
    polish_rounds: int = 2


class PoseGraphParams(Section):
    """The joint pose graph (:func:`vbm.calib.posegraph.refine_posegraph`)."""

    # clouds (voxel, stride, crop, edge_jump), floor bands and the robust kernel's floor: as in ICPParams
    icp: ICPParams = ICPParams()
    init_rounds: int = 6  # coarse start: rounds of refine_extrinsics (0: start from the levelled initial poses)
    init_corr: tuple[float, ...] = (0.5, 0.3, 0.2, 0.12, 0.08, 0.05)
    init_voxel: float = 0.06  # coarse start on clouds this sparse (m): 40 % faster, same result on seeds 0-4
    prior_sigma: tuple[float, float] = (0.05, 3.0)  # start uncertainty, RMS error: m, deg (mocap)
    floor_sigma: tuple[float, float] = (0.003, 0.1)  # floor prior: height m, roll/pitch deg
    use_floor: bool = True
    pair_corr: tuple[float, ...] = (0.1, 0.06, 0.03)  # first pairwise ICP (after the coarse start), m
    refine_corr: tuple[float, ...] = (0.03,)  # pairwise ICP again after each optimisation, m
    outer: int = 2  # optimisations (each after a pass of pairwise ICP)
    first_partners: int = 2  # first pass: each camera with the cameras it overlaps most (this many)
    first_radius: float = 0.2  # m: overlap at the start poses (their errors: decimetres far out)
    # later passes also: pairs that see this fraction of each other's structure (not-level surfaces)
    min_structure: float = 0.3
    max_iterations: int = 20  # ICP iterations per correspondence distance
    info_distance: float = 0.03  # correspondences for the information matrix, m
    level_snap_deg: float = 10.0  # information: normals this close to vertical count as vertical
    normal_agree_deg: float = 20.0  # information: correspondences whose normals differ more are not counted
    normal_radius: float = 0.12  # m, and at most normal_nn neighbours: the pairs' normals
    normal_nn: int = 50
    min_planarity: float = 0.05  # points whose neighbourhood is a line (see icp.estimate_normals) are left out
    information: str = "point-to-plane"  # or "open3d" (point-to-point, get_information_matrix_from_point_clouds)
    # correlation factor, fitted on training seeds (python -m vbm.sim.bench.calib --seeds 0:5 --fit): the
    # pairs' information is that of independent points divided by this; cov_corr (None: the same) is the
    # factor of the pairs' noise for the stated covariance, if the graph is weighted with another one
    info_corr: float = 150.0
    cov_corr: float | None = None
    degenerate_points: float = 2.0  # a pair's direction pinned by fewer points than this is left free
    degenerate_length: float = 1.0  # m per rad: rotations and translations on one scale for that test
    min_pair_points: int = 300  # correspondences a pair needs to become an edge
    min_pair_fitness: float = 0.2  # fraction of the source's points with a correspondence
    # a camera with fewer of its points on the other cameras' (its final fitness) that also misses agreement_ratio
    # times as often as the rig's median camera disagrees with the rig: its pose may be centimetres off, and it
    # is left out of the map and the alignment (30 calibrations of the simulated rig, 240 cameras: the two 4.95
    # and 3.28 cm off at 0.887 and 0.950, 6.2 and 5.5 times the median's misses; the rest 0.966-0.999, <= 3.8)
    min_agreement: float = Field(0.96, ge=0.0, le=1.0)
    agreement_ratio: float = Field(4.5, ge=1.0)
    min_object_points: int = 200  # correspondences on the calibration objects a camera needs for an object edge
    # how well the objects' poses are known (m, deg; RMS per axis): one error shared by every camera
    object_sigma: tuple[float, float] = (0.005, 0.1)
    # each camera's own error in registering onto the objects beyond what its points say (the boxes' real
    # shape, depth bias at their edges; m, deg per axis), added to the object edge's covariance
    object_edge_floor: tuple[float, float] = (0.003, 0.15)
    max_pair_step: tuple[float, float] = (0.25, 8.0)  # pair correction beyond this from the start: dropped
    line_process_chi2: float = 50.0  # robust kernel scale (Mahalanobis^2 of an edge; larger ones are cut)
    edge_prune_threshold: float = 0.25
    min_points: int = 50  # a camera with fewer points in the workspace is left out
    warn_sigma: tuple[float, float] = (0.03, 1.0)  # 1-sigma above this (m, deg): "weakly constrained"
    # 1-sigma relative to the rig above this times the prior's (per axis): "unconstrained by this scene"
    unconstrained: float = 0.5


class ObjectsSettings(Section):
    """Calibration objects (boxes of known size and pose, :mod:`vbm.calib.objects`)."""

    file: Path | None = Field(None, description="YAML of the objects (None: none; vbm-calibrate --calib-objects)")


class AlignSettings(Section):
    """The rig's offset against the robot's frame from the robot the cameras see (``vbm-calibrate --align-robot``,
    :mod:`vbm.calib.align`)."""

    margin_m: float = Field(0.05, ge=0, le=0.5, description="points within the robot's self box grown by this, m")
    stride: int = Field(2, ge=1, le=16, description="every stride-th depth pixel in u and v is back-projected")
    floor_tol: float = Field(0.04, gt=0, description="top-view samples and points above this count as the robot, m")
    min_seen: float = Field(
        0.4, gt=0, le=1, description="refuse a pose where fewer of the robot's top-view cells (2 cm) have points"
    )
    inlier_m: float = Field(0.02, gt=0, description="a point this close to the model's surface is an inlier, m")
    loss_scale_m: float = Field(0.01, gt=0, description="the fit's soft-l1 scale, m")
    gate_m: tuple[float, ...] = Field(
        (0.06, 0.025), min_length=1, description="points farther from the model are left out, m: one fit per gate"
    )
    min_inliers: float = Field(0.6, gt=0, le=1, description="refuse a fit with fewer of the robot's points inliers")
    max_rms_m: float = Field(0.012, gt=0, description="refuse a fit whose inliers' RMS is larger, m")
    max_sigma: tuple[float, float] = Field(
        (0.006, 0.3), description="refuse a fit whose 1-sigma (largest translation axis m, yaw deg) is larger"
    )
    max_offset: tuple[float, float] = Field(
        (0.12, 4.0), description="refuse an offset beyond this (m, deg): a wrong pose, not a start's error"
    )
    # the model's own error beyond what the cameras' spread shows (its mesh against what depth cameras measure at
    # its edges), added to the 1-sigma in quadrature; measured with true extrinsics on training seeds 0-2 of the
    # simulated rig: 0.1-0.2 cm in x, y, 0.06-0.09 cm in z, 0.02-0.16 deg in yaw
    model_sigma: tuple[float, float] = Field(
        (0.0015, 0.1), description="the model's own error per axis (m, deg), in the stated 1-sigma"
    )


class CalibConfig(Section):
    """Calibration: the method, the initial guess, and each method's parameters."""

    method: Literal["posegraph", "open3d", "kiss"] = "posegraph"
    init: InitSettings = InitSettings()
    icp: ICPParams = ICPParams()
    posegraph: PoseGraphParams = PoseGraphParams()
    objects: ObjectsSettings = ObjectsSettings()
    align: AlignSettings = AlignSettings()


# ---------------------------------------------------------------------------------------------- policy


class PolicySettings(Section):
    """The planner's own checks of stage 1's poses on the map, and inference (:class:`vbm.policy.plan.Policy`)."""

    torch_threads: int | None = Field(
        1, ge=1, description="intra-op threads for inference, torch's and each ONNX Runtime session's (None: theirs)"
    )
    runtime: Literal["auto", "onnx", "torch"] = Field(
        "auto",
        description="what runs stage 1 and the GNN: onnx (the models' ONNX exports on ONNX Runtime, else an error), "
        "torch (the checkpoints), auto (onnx where the exports and ONNX Runtime are there, else torch with a warning)",
    )
    stage1_model: str | None = Field(
        "auto",
        description="the stage-1 model: a checkpoint path, or the name of one shipped in policy/models "
        "(stage1_equivariant: trained on the default distribution; stage1_families: it fine-tuned on the bench's "
        "scene families too; stage1_fast: stage1_families cut to half its fields and fine-tuned, its nets a quarter "
        "of the work; stage1_faster: stage1_fast cut to half again, widths 1,1,2,4); its ONNX export beside it runs "
        "where it is there. auto: the robot description's model, else stage1_faster (stage1_fast from 2026-12-24's "
        "fifth stop, stage1_families before it: a recording of auto from then replays with it; a recording names the "
        "model auto ran since); null: the robot description's model, else stage1_equivariant (the "
        "default before 2026-12-24, which recordings made before then replay with)",
    )
    stage1_window: bool = Field(
        True,
        description="with the reach check to make, stage 1's head runs only where the arm can reach the object "
        "from (its IRM's radius, plus the widening): the same checked map, in less time (an ONNX export whose "
        "head takes any size); off: on the whole map",
    )
    allow_other_robot: bool = Field(
        False,
        description="plan with models trained for another robot description than robot.description (every "
        "decision is marked 'model trained for robot X'); off: such a model is refused",
    )
    check_footprint: bool = Field(True, description="keep only poses whose base footprint is clear on the map")
    check_reach: bool = Field(True, description="keep only poses from which the arm reaches the object on the map")
    stamp_self: bool = Field(True, description="draw the robot into the map at its pose, as the training maps show it")
    widen_cells: int = Field(2, ge=0, le=10, description="stage 1's poses widened by this many cells before the checks")
    clearance: float | None = Field(
        None, ge=0.0, le=0.5, description="m the footprint check grows the base by (None: by the map)"
    )
    sensor_clearance: float = Field(
        0.015, ge=0.0, le=0.5, description="that growth on a map from sensors that states no calibration error, m"
    )
    clearance_sigmas: float = Field(
        0.5,
        ge=0.0,
        le=5.0,
        description="on a map that states its calibration's 1-sigma (the calib file's quality), the growth is this "
        "many of it instead of sensor_clearance (0.25 gained 4 of 99 camera-map rooms but let a pose 4.8 mm into a "
        "box on a rig stating 2.1 cm)",
    )
    ragged_clearance_sigmas: float | None = Field(
        0.25,
        ge=0.0,
        le=5.0,
        description="on a map whose boxes are fitted ragged (it states a 1-sigma of at most ragged_max_sigma), the "
        "growth is this many of its 1-sigma instead of clearance_sigmas: the ragged fit already puts the boxes' edges "
        "past the true ones (median +5.7 mm a side with the true extrinsics); None: clearance_sigmas (recordings "
        "from before 2026-12-24's sixth stop replay so)",
    )
    clearance_floor: float = Field(
        0.0005,
        ge=0.0,
        le=0.05,
        description="the least growth of the footprint on any map from sensors, m, whatever the calibration states: "
        "the fitted boxes' own error (camera maps with the true extrinsics, which state 0: a pose chose 2-5 mm into a "
        "table, room 1240029, that half a millimetre moves off; 3 other sets of 40 rooms: 80.0, 95.0, 85.0 % against "
        "80.0, 97.5, 85.0 %; no effect on a rig stating 2 mm or more); 0: none, as before 2026-12-24's eighth stop "
        "(recordings from before replay so)",
    )
    region_threshold: float = Field(
        0.1, gt=0.0, le=1.0, description="with the reach check made, widened stage-1 poses down to this are checked"
    )
    ragged_edges: bool = Field(
        True,
        description="on a map from sensors, a box's rectangle may also cover free cells within one cell of its "
        "border (its edges come out ragged by a cell); off: boxes must match the map's cells exactly",
    )
    ragged_bleed: float = Field(
        0.005,
        ge=0.0,
        le=0.03,
        description="with ragged boxes, each rectangle is taken this much smaller on every side, m: the fused map "
        "raises a cell whose centre lies up to half a voxel (0.75 cm with 1.5 cm voxels) beyond a box's edge (on "
        "camera maps with the true extrinsics 21-86 cells a room, all one cell out); 0: as fitted",
    )
    ragged_corners: bool = Field(
        True,
        description="with ragged_edges, a free cell beside a box's outermost row of cells is taken for the raggedness "
        "(a box turned a few degrees, fitted square: its corner reaches past that row), not for its edge: the edge "
        "goes out to the free cells beyond (camera maps, 7 sets of 40 rooms: executes 100 % on the ragged ones, a "
        "footprint had gone 17 mm into such a corner); off: the edge on that row, as before 2026-12-24's seventh "
        "stop (recordings from before replay so)",
    )
    edge_refine: bool = Field(
        True,
        description="with ragged_edges, on a map with edge points (mapping.edge_points, vbm.mapping.edges), each "
        "fitted box's sides go where the views' points of its top end (vbm.policy.boxes.refine_edges), not taken in "
        "by ragged_bleed; off: where the map's cells put them, as before 2026-12-24's ninth stop (recordings from "
        "before replay so)",
    )
    edge_yaw_faces: bool = Field(
        True,
        description="with edge_refine, each fitted box is first turned onto its top's points (its sides' edges in "
        "10 cm bins, a line through them; turns of 0.1-1.5 deg; a box too small for the bins by its top's smallest "
        "extents; a box whose yaw the points cannot give, or would turn further, stays as fitted): the cells leave a "
        "box's yaw 0.5 deg off at the median, 3 deg at worst, 7 mm at a 1.6 m table's corner; and a side whose top "
        "thins out before the fitted edge (one fitted 1-4 cm out) is placed from the points of its face; off: as "
        "before 2026-12-25's first stop (recordings from before replay so)",
    )
    object_top_sigmas: float = Field(
        2.0,
        ge=0.0,
        description="the green object's top on the detail crop: its cells no more than this many robust sigmas of "
        "their heights below their median (3 mm to 2 cm; vbm.policy.nbs_map._top_cells): on a camera map the side "
        "faces' cells within 2 cm under the top pulled its centroid 1.7 mm along x and y (2.9 mm off at the median "
        "with true extrinsics, 1.2 with 2 sigmas); 0: within 2 cm of its highest, as before 2026-12-25's second stop "
        "(recordings from before replay so)",
    )
    ragged_max_sigma: float = Field(
        0.01,
        ge=0.0,
        le=0.5,
        description="ragged_edges only on a map whose stated calibration 1-sigma is at most this, m: beyond it the "
        "raggedness is the calibration's, and the cells are checked one by one",
    )
    fine_check: bool = Field(
        True,
        description="on a map with a fine layer (vbm.mapping.fine: 2.5 mm occupancy), the poses the footprint check "
        "turns down on the map's 3 cm cells are tested again on it, grown by 1.5 fine cells and the clearance",
    )
    shadow_cells: int = Field(
        3,
        ge=0,
        le=3,
        description="unknown map cells this many cells around the robot's box are the floor its body hides from the "
        "cameras, not obstacles (camera maps, 40 rooms from 1060000: 72.5 % aligned with 0, 82.5 % with 1, 85.0 % "
        "with 3; the goal check before sending uses this default, vbm.policy.robot.SHADOW_CELLS, so no more than "
        "it); 0: unknown cells there block, as before 2026-12-24's sixth stop (recordings from before replay with 0)",
    )
    fine_veto: bool = Field(
        True,
        description="on a map with a fine layer, the poses the footprint check keeps on the map's 3 cm cells are "
        "turned down where the footprint itself (not grown) covers a blocked fine cell centre: a box edge the 3 cm "
        "cells put up to 3/4 of a cell short (poses near the robot's own box are left to the 3 cm cells)",
    )
    costmap_fine: bool = Field(
        True,
        description="on a map with a fine layer, the map-made costmap (the GNN's and the hybrid's path costs) counts "
        "every cell an occupied fine cell lies in, not only those whose centre is covered: the conservative raster "
        "of navigation costmaps (exact maps, 6 families from 1120000: 6-8 obstacles 88.9 -> 96.3 %, a gap open "
        "at the cells' centres had let the costmap drive through it); off: centres only, as before 2026-12-24's "
        "seventh stop (recordings from before replay so)",
    )
    costmap_boxes: bool = Field(
        True,
        description="on a map from sensors (ragged boxes), the map-made costmap also blocks every cell a fitted box "
        "reaches into (the footprint check's rectangles, then fitted to every box of the map, not only those by the "
        "object): a camera map's cells are raised by what is seen within a voxel of their centre, so a box reaching "
        "a few millimetres into a cell left free a cell the truth's occupancy blocks, and a gap the robot cannot "
        "pass looked open (room 1210021: 672 cells 10 cm or more cheaper than the truth, 0 with the boxes, 17 "
        "rooms); off: as before 2026-12-25's second stop (recordings from before replay so)",
    )
    check_cheaper: bool = Field(
        True,
        description="the poses stage 1 left out that are cheaper on the map-made costmap than its region's cheapest "
        "get the same checks, and those that pass join the region: the cheapest pose the checks keep is always a "
        "candidate; off: stage 1's region alone, as before 2026-12-24's seventh stop (recordings from before replay "
        "so)",
    )
    costmap_process: bool = Field(
        True,
        description="the map-made costmap's distance transform and Dijkstra run in a child process of their own "
        "(vbm.policy.path_worker; the same numbers): scipy holds the GIL through them, which stalled stage 1 on the "
        "planner's other thread; off, or until the child is up, or after it fails: on the planner's second thread",
    )
    map_fallback: bool = Field(
        True,
        description="where no pose of stage 1's region passes the planner's checks (stage 1 proposes none there), "
        "the checks run on every pose the arm reaches the object from and the cheapest on the map-made costmap is "
        "chosen (the decision says so); off: no pose, as before 2026-12-24's seventh stop (recordings from before "
        "replay so)",
    )


# ------------------------------------------------------------------------------------------ run, record


class RunSettings(Section):
    """How the live loop talks to the robot and which stages it uses."""

    map_source: str = Field("sim-ortho", description="where the ortho map comes from (vbm.common.registry)")
    planner: str = Field("vbm", description="base pose planner (vbm.common.registry); the better one on Table I")
    n_candidates: int = Field(20, ge=1, le=1000, description="ranked candidates kept per plan")
    max_attempts: int = Field(3, ge=1, description="candidates tried per decision (next one on reject/failure)")
    ack_timeout_s: float = Field(0.5, gt=0.0, description="wait for the robot's ack of one goal publication")
    ack_retries: int = Field(2, ge=0, description="re-publications of a goal without ack")
    result_timeout_s: float = Field(30.0, gt=0.0, description="wait for the end of a goal after its ack")
    robot_timeout_s: float = Field(10.0, gt=0.0, description="wait for the robot to come online")
    pose_timeout_s: float = Field(5.0, gt=0.0, description="wait for the robot's pose on <ns>/<robot>/pose")
    robot_wait_s: float = Field(
        30.0,
        ge=0.0,
        description="a robot that went away: wait this long for it to come back, then go on (0: end the run; "
        "vbm-run --forever: no end)",
    )


class RecordSettings(Section):
    """MCAP recordings (:mod:`vbm.logs.recorder`)."""

    chunk_size: int = Field(256 * 1024, ge=4096, description="MCAP chunk size, bytes (zstd per chunk)")


# ----------------------------------------------------------------------------------------------- tree


class Config(Section):
    """The whole tree (module doc). ``scene`` and ``sim`` belong to the world driver, which validates them."""

    zenoh: ZenohSettings = ZenohSettings()
    robot: RobotSettings = RobotSettings()
    workspace: Workspace = DEFAULT_WORKSPACE
    cameras: CamerasSettings = CamerasSettings()
    mapping: MappingConfig = MappingConfig()
    calib: CalibConfig = CalibConfig()
    policy: PolicySettings = PolicySettings()
    run: RunSettings = RunSettings()
    record: RecordSettings = RecordSettings()
    scene: dict[str, Any] = Field(default_factory=dict, description="the world driver's room settings")
    sim: dict[str, Any] = Field(default_factory=dict, description="the simulated robot's settings")

    @model_validator(mode="after")
    def _frames(self):
        if tuple(self.robot.map_from_world) != (0.0, 0.0, 0.0) and self.zenoh.world_frame == self.robot.map_frame:
            raise ValueError(
                f"robot.map_from_world is not the identity, so the rig's world frame and the robot's map are two "
                f"frames: give them two names (zenoh.world_frame: rig; robot.map_frame: {self.robot.map_frame})"
            )
        return self


class ConfigError(ValueError):
    """A configuration value is invalid; the message is one line and names the field."""


def validate(cls: type[BaseModel], values: dict | None = None, where: str = "") -> BaseModel:
    """Build a config section, turning pydantic's multi-line report into a one-line :class:`ConfigError`
    naming the key (``where``: the section's dotted path in the tree, e.g. ``run``)."""
    try:
        return cls(**(values or {}))
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err.get("loc", ()))
        msg = err.get("msg", "invalid value").removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            msg = "unknown key"
        key = ".".join(k for k in (where, field) if k)
        raise ConfigError(f"invalid {key or cls.__name__}: {msg}") from None


def merge(values: dict, overrides: dict[str, Any] | None) -> dict:
    """``values`` (a nested mapping) with dotted-key ``overrides`` set (None values are skipped: a flag not given).

    ``merge({"run": {"planner": "a"}}, {"run.planner": "b", "zenoh.endpoint": None}) == {"run": {"planner": "b"}}``
    """
    out = copy.deepcopy(values) if values else {}
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        *path, last = key.split(".")
        node = out
        for k in path:
            if not isinstance(node.get(k, {}), dict):
                raise ConfigError(f"invalid {key}: {k} is not a section")
            node = node.setdefault(k, {})
        node[last] = value
    return out


def load_config(path: Path | str | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """The tree from a YAML file (None: all defaults) with a command's flags on top.

    Args:
        path: YAML of any sections of :class:`Config` (certificate and key files in ``zenoh.options`` are
            relative to the file, as ``vbm-certs`` writes them).
        overrides: dotted keys -> values (``{"run.planner": "vbm"}``); None values are ignored.
    Raises:
        ConfigError: the file cannot be read, or a key is unknown or a value bad (one line naming the key).
    """
    values = {} if path is None else read_yaml_mapping(path, "config sections (vbm-run --dump-config shows them)")
    z = values.get("zenoh")
    if path is not None and isinstance(z, dict) and isinstance(z.get("options"), dict):
        base = Path(path).resolve().parent
        z["options"] = {
            k: str(base / v) if k.endswith(TLS_FILE_KEYS) and isinstance(v, str) and not Path(v).is_absolute() else v
            for k, v in z["options"].items()
        }
    r = values.get("robot")
    if path is not None and isinstance(r, dict) and isinstance(r.get("description"), str):
        desc = Path(r["description"])
        if desc.suffix in (".yaml", ".yml") and not desc.is_absolute():  # a path beside the file, not a name
            r["description"] = str(Path(path).resolve().parent / desc)
    return validate(Config, merge(values, overrides))


def config_dict(cfg: BaseModel) -> dict:
    """The tree as plain JSON types (what a recording stores and :func:`dump_config` prints)."""
    return cfg.model_dump(mode="json")


def dump_config(cfg: BaseModel) -> str:
    """The tree as YAML: fed back through ``--config`` it gives the same tree."""
    import yaml

    return yaml.safe_dump(config_dict(cfg), sort_keys=False, default_flow_style=None, width=110)


def read_yaml_mapping(path, what: str) -> dict:
    r"""Read a YAML file that must hold a mapping; errors are one-line :class:`ConfigError`\ s.

    Args:
        what: what the mapping should hold, for the message (e.g. "SceneConfig fields").
    """
    from pathlib import Path

    import yaml

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    if path.is_dir():
        raise ConfigError(f"config file {path} is a folder, not a YAML file")
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"config file {path} must hold a mapping of {what}")
    return values
