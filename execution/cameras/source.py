"""``cameras``: the live loop's map source over the cameras on the network (``vbm-run --map cameras --calib C``).

Per decision: ask every camera of the calib file for one averaged view of ``n_frames`` frames, all at once
(:func:`vbm.execution.cameras.link.request_views`, the averaging runs next to each camera), fuse the views that
came back with the calib file's extrinsics and project them (:func:`vbm.mapping.pipeline.build_map`). A
camera that does not answer in ``view_timeout_s``, answers with an error or sends a malformed view is left
out with a warning that names it; with none left the source retries ``view_retries`` times, then raises
:class:`~vbm.mapping.source.MapSourceError` (the loop records that decision as ``no_map`` and goes on). A
camera that missed ``miss_limit`` decisions in a row is unhealthy: it is still asked, but waited for only
``unhealthy_grace_s`` after the others, so one dead camera costs about that per decision, not the timeout;
the first view it gives makes it healthy again.

A camera with no view queryable (an official ROS 2 driver behind zenoh-bridge-ros2dds) is averaged here from its
topics, on the keys of its layout (``cameras.layout``, per camera ``cameras.layouts``: ``realsense2_camera``,
``orbbec_camera`` or templates), colour and depth paired by header stamps within ``cameras.sync_slop_s``.

The views are handed to the recorder (``MapFrame.frames``), and :func:`remap` re-makes the map from them
offline (the ``cameras`` map replayer of ``vbm-replay``). :func:`live_views` is the same capture for
``vbm-calibrate --source cameras`` (kind ``live_views`` of :mod:`vbm.common.registry`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from vbm.calib.calibfile import disagreeing, load_alignment, load_calib
from vbm.calib.uncertainty import calib_sigmas
from vbm.common.camera import Intrinsics
from vbm.common.config import Config, load_config
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.execution.cameras.link import cameras_alive, request_views
from vbm.execution.messages import RobotPose
from vbm.execution.zconfig import SessionError, open_session
from vbm.mapping.average import AveragedView
from vbm.mapping.pipeline import MappingError, build_map_with
from vbm.mapping.source import MapFrame, MapSourceError

log = logging.getLogger(__name__)


class CamerasSource:
    """See module doc. Needs :meth:`attach` (the planner's zenoh session and the run settings) before use."""

    name = "cameras"

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE, config: Config | None = None):
        """``config``: the tree; its ``cameras`` section (calib file, frames per view, timeouts) and ``mapping``
        section (fusion, projection) are read."""
        cfg = config if config is not None else Config()
        self.ws = ws
        self.cameras, self.mapping = cfg.cameras, cfg.mapping
        self.label = "cameras (averaged views over zenoh, fused with the calib file's extrinsics)"
        self.session = self.keys = self.calib = None
        self.sigma: dict[str, float] = {}  # each calibrated camera's stated 1-sigma (m, vbm.calib.uncertainty)
        self.layouts: dict = {}  # camera -> CameraTopics (the keys of its topics)
        self.misses: dict[str, int] = {}  # camera -> decisions missed in a row
        self.warnings: list[str] = []

    def attach(self, session, keys) -> None:
        """Bind to the loop's zenoh session; read the calib file named by ``cameras.calib``."""
        cams = self.cameras
        if cams.calib is None:
            raise ValueError("map source 'cameras' needs a calib file: --calib CALIB.yaml (or cameras: {calib: ...})")
        self.calib = load_calib(cams.calib)
        if not self.calib:
            raise ValueError(f"calib file {cams.calib} names no camera")
        bad = disagreeing({c: cam.extra.get("quality") for c, cam in self.calib.items()})
        for c in bad:
            log.warning("%s: its calibration disagrees with the rest of the rig (calib file); left out of the map", c)
        if bad:
            self.calib = {c: cam for c, cam in self.calib.items() if c not in bad}
            if not self.calib:
                raise ValueError(f"calib file {cams.calib}: every camera disagrees with the rig; recalibrate")
        self.sigma = calib_sigmas(self.calib, load_alignment(cams.calib))  # each camera's stated 1-sigma, m
        for cid in self.calib:
            keys.check_camera(cid)
        self.layouts = {cid: cams.topics(cid) for cid in self.calib}
        self.session, self.keys = session, keys
        drivers = sorted({t.layout for t in self.layouts.values()} - {"vbm"})
        topics = f", topics {'/'.join(drivers)} (sync {cams.sync_slop_s * 1e3:.0f} ms)" if drivers else ""
        out = f", {'/'.join(bad)} left out (disagree with the rig)" if bad else ""
        self.label = (
            f"cameras ({len(self.calib)} over zenoh, {cams.n_frames} frames/view, calib {cams.calib}{topics}{out})"
        )

    def capture(self) -> MapFrame:
        if self.session is None:
            raise MapSourceError("map source 'cameras' is not attached to a zenoh session")
        run = self.cameras
        t0 = time.perf_counter()
        for attempt in range(run.view_retries + 1):
            replies = request_views(
                self.session,
                self.keys,
                list(self.calib),
                run.n_frames,
                run.view_timeout_s,
                unhealthy={c for c, m in self.misses.items() if m >= run.miss_limit},
                grace_s=run.unhealthy_grace_s,
                layouts=self.layouts,
                sync_slop_s=run.sync_slop_s,
            )
            for c, r in replies.items():
                self.misses[c] = 0 if r.view is not None else self.misses.get(c, 0) + 1
            views = [r.view for r in replies.values() if r.view is not None]
            self.warnings = [f"{r.error}; left out" for r in replies.values() if r.error]
            for w in self.warnings:
                log.warning(w)
            if views:
                break
            if attempt < run.view_retries:
                time.sleep(0.5)
        t_query = time.perf_counter()
        if not views:
            raise MapSourceError(f"no camera gave a view ({'; '.join(self.warnings)})")
        extr = {cid: c.T_world_camera for cid, c in self.calib.items()}
        try:
            res = build_map_with(views, extr, self.ws, self.mapping, self.sigma)
        except MappingError as exc:
            raise MapSourceError(str(exc)) from None
        self.warnings += res.warnings
        frames = [
            {
                "camera": v.camera_id,
                "rgb": v.rgb,
                "depth": v.depth,
                "K": v.intrinsics.K,
                "distortion_model": v.intrinsics.distortion_model,
                "D": v.intrinsics.D,  # the views as received: a replay undoes D as build_map did here
                "T_world_camera": np.asarray(extr[v.camera_id], dtype=np.float64),
                **({} if v.camera_id not in self.sigma else {"sigma_m": self.sigma[v.camera_id]}),
                "stamp_ns": int(v.stamp * 1e9),
                "n_frames": int(v.n_frames),
            }
            for v in views
            if v.camera_id in res.info.get("cameras_used", [])
        ]
        timings = {"query": t_query - t0, **{k: res.time_s[k] for k in ("fuse", "project", "detail")}}
        return MapFrame(res.ortho, timings, self.label, frames=frames, t_last_input=t_query)

    def close(self) -> None:
        pass


def remap(frames: list[dict], ws: Workspace, config: Config | None = None):
    """The ortho map re-made from recorded views (``{"camera", "rgb", "depth", "K", "T_world_camera"}``, and the
    lens distortion ``"distortion_model"``, ``"D"`` and the camera's stated 1-sigma ``"sigma_m"`` where recorded)
    with the ``mapping`` section of ``config`` (the recording's tree; None: the defaults): the views are undistorted
    as the live map's were (``mapping.undistort``)."""
    mapping = (config if config is not None else Config()).mapping
    views, extr, sigma = [], {}, {}
    for f in frames:
        h, w = np.asarray(f["depth"]).shape
        intr = Intrinsics.from_matrix(f["K"], w, h, f.get("distortion_model"), f.get("D"))
        depth = np.asarray(f["depth"], dtype=np.float32)
        count = (depth > 0).astype(np.int32)
        views.append(AveragedView(f["camera"], intr, depth, np.asarray(f["rgb"]), count, np.zeros_like(depth), 1))
        extr[f["camera"]] = np.asarray(f["T_world_camera"], dtype=np.float64)
        if f.get("sigma_m") is not None:
            sigma[f["camera"]] = float(f["sigma_m"])
    return build_map_with(views, extr, ws, mapping, sigma or None).ortho


@dataclass
class LiveViews:
    """Averaged views of the cameras on the network (what ``vbm-calibrate --source cameras`` refines)."""

    views: list[AveragedView]
    warnings: list[str]
    time_s: dict[str, float]
    robot_pose: tuple[float, float, float] | None = None  # (x m, y m, yaw rad) the robot reported during the capture


def wait_for_cameras(session, keys, cameras: list[str], wait_s: float) -> set[str]:
    """Poll the cameras' liveliness tokens until all of ``cameras`` are up or ``wait_s`` s have passed
    (camera processes reconnect to a new listener within about a second); -> the ones that are up."""
    deadline = time.perf_counter() + wait_s
    alive: set[str] = set()
    while True:
        alive = cameras_alive(session, keys, timeout=0.5)
        if set(cameras) <= alive or time.perf_counter() >= deadline:
            return alive
        time.sleep(0.2)


def live_views(
    cameras: list[str],
    n_frames: int = 50,
    config=None,
    endpoint: str | None = None,
    timeout_s: float = 10.0,
    wait_s: float = 5.0,
    progress: bool = True,
    robot_pose: bool = False,
) -> LiveViews:
    """One averaged view of ``n_frames`` from every camera in ``cameras``, all in parallel, over zenoh.

    ``robot_pose``: also keep the last pose the robot published meanwhile (``LiveViews.robot_pose``, for
    ``--align-robot``; none, or a malformed one, is a warning).

    This process takes the planner's place on the network (it listens on the configured endpoint; camera
    processes connect to it), waits up to ``wait_s`` for every camera's liveliness token, then asks them all
    at once (:func:`vbm.execution.cameras.link.request_views`). A camera that does not answer within
    ``timeout_s``, or sends a malformed view, is left out with a warning naming it.

    A camera whose layout is a ROS 2 driver's (``cameras.layout`` / ``cameras.layouts`` of the config) has no
    token: it is not waited for, and is averaged here from its topics (colour and depth paired by header stamps
    within ``cameras.sync_slop_s``).

    Args:
        config: YAML with ``zenoh`` and ``cameras`` sections (``vbm-run --config``), or the tree itself; None: the
            defaults.
        endpoint: overrides the config's endpoint.
    Raises:
        ValueError: bad config, a camera name that is not a key chunk, the session cannot be opened, or no
            camera gave a view (the message names every camera and why).
    """
    from tqdm import tqdm

    cfg = config if isinstance(config, Config) else load_config(config)
    zs = cfg.zenoh.with_endpoint(endpoint) if endpoint else cfg.zenoh
    for cid in cameras:
        zs.keys.check_camera(cid)
    layouts = {cid: cfg.cameras.topics(cid) for cid in cameras}
    ours = [c for c in cameras if layouts[c].layout == "vbm"]  # our camera processes: a token, a view queryable
    try:
        session = open_session(zs, "planner")
    except SessionError as exc:
        raise ValueError(str(exc)) from None
    warnings: list[str] = []
    poses: list = []
    t0 = time.perf_counter()
    try:
        if robot_pose:
            session.declare_subscriber(zs.keys.pose, _pose_listener(poses, zs.keys.world_frame, warnings))
        alive = wait_for_cameras(session, zs.keys, ours, wait_s) if ours else set()
        t1 = time.perf_counter()
        absent = [c for c in ours if c not in alive]
        if absent:
            warnings.append(
                f"camera(s) {', '.join(absent)} have no liveliness token on {zs.endpoint} after {wait_s:.0f} s; "
                "trying their ROS 2 topics"
            )
        with tqdm(total=len(cameras), desc=f"capture {n_frames} frames/view", unit="cam", disable=not progress) as bar:
            replies = request_views(
                session,
                zs.keys,
                list(cameras),
                n_frames,
                timeout_s,
                on_reply=lambda r: bar.update(1),
                layouts=layouts,
                sync_slop_s=cfg.cameras.sync_slop_s,
            )
        if robot_pose:
            _wait_for(poses, wait_s)
        t2 = time.perf_counter()
    finally:
        session.close()
    views = [r.view for r in replies.values() if r.view is not None]
    warnings += [f"{r.error}; left out" for r in replies.values() if r.error]
    if not views:
        raise ValueError(f"no camera gave a view: {'; '.join(warnings)}")
    pose = _heard(poses, zs, warnings) if robot_pose else None
    return LiveViews(views, warnings, {"wait_cameras": t1 - t0, "capture": t2 - t1}, pose)


def _heard(poses: list, zs, warnings: list[str]):
    """The last robot pose heard (x, y, yaw), or None with a warning naming the key and the endpoint."""
    if not poses:
        warnings.append(f"no robot pose on {zs.keys.pose} during the capture (is the robot up on {zs.endpoint}?)")
    return poses[-1] if poses else None


def _wait_for(poses: list, wait_s: float) -> None:
    """Wait up to ``wait_s`` for a first robot pose (the robot publishes one every ``run.pose_period_s``)."""
    deadline = time.perf_counter() + wait_s
    while not poses and time.perf_counter() < deadline:
        time.sleep(0.05)


def _pose_listener(poses: list, world_frame: str, warnings: list[str]):
    """A zenoh callback keeping every robot pose received (x, y, yaw) in ``poses``; a bad message is one warning
    (no exception escapes the callback)."""

    def on_pose(sample) -> None:
        try:
            poses.append(RobotPose.decode(sample.payload.to_bytes(), world_frame).pose)
        except Exception as exc:  # noqa: BLE001 - no exception escapes a zenoh callback
            if not any(w.startswith("bad robot pose") for w in warnings):
                warnings.append(f"bad robot pose message skipped: {str(exc).splitlines()[0]}")

    return on_pose
