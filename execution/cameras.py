"""``cameras``: the live loop's map source over the cameras on the network (``vbm-run --map cameras --calib C``).

Per decision: ask every camera of the calib file for one averaged view of ``n_frames`` frames, all at once
(:func:`vbm.execution.camlink.request_views`, the averaging runs next to each camera), fuse the views that
came back with the calib file's extrinsics and project them (:func:`vbm.mapping.pipeline.build_map`). A
camera that does not answer in ``view_timeout_s``, answers with an error or sends a malformed view is left
out with a warning that names it; with none left the source retries ``view_retries`` times, then raises
:class:`~vbm.mapping.source.MapSourceError` (the loop records that decision as ``no_map`` and goes on).

The views are handed to the recorder (``MapFrame.frames``), and :func:`remap` re-makes the map from them
offline (the ``cameras`` map replayer of ``vbm-replay``).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from vbm.calib.calibfile import load_calib
from vbm.execution.camlink import request_views
from vbm.mapping.average import AveragedView
from vbm.mapping.camera import Intrinsics
from vbm.mapping.pipeline import MappingError, build_map
from vbm.mapping.source import MapFrame, MapSourceError
from vbm.mapping.workspace import DEFAULT_WORKSPACE, Workspace

log = logging.getLogger(__name__)


class CamerasSource:
    """See module doc. Needs :meth:`attach` (the planner's zenoh session and the run settings) before use."""

    name = "cameras"

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE):
        self.ws = ws
        self.label = "cameras (averaged views over zenoh, fused with the calib file's extrinsics)"
        self.session = self.keys = self.calib = None
        self.warnings: list[str] = []

    def attach(self, session, keys, run) -> None:
        """Bind to the loop's zenoh session; read the calib file named by ``run.calib``."""
        if run.calib is None:
            raise ValueError("map source 'cameras' needs a calib file: --calib CALIB.yaml (or run: {calib: ...})")
        self.calib = load_calib(run.calib)
        if not self.calib:
            raise ValueError(f"calib file {run.calib} names no camera")
        for cid in self.calib:
            keys.check_camera(cid)
        self.session, self.keys, self.run = session, keys, run
        self.label = f"cameras ({len(self.calib)} over zenoh, {run.n_frames} frames/view, calib {run.calib})"

    def capture(self) -> MapFrame:
        if self.session is None:
            raise MapSourceError("map source 'cameras' is not attached to a zenoh session")
        run = self.run
        t0 = time.perf_counter()
        for attempt in range(run.view_retries + 1):
            replies = request_views(self.session, self.keys, list(self.calib), run.n_frames, run.view_timeout_s)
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
            res = build_map(views, extr, self.ws)
        except MappingError as exc:
            raise MapSourceError(str(exc)) from None
        self.warnings += res.warnings
        frames = [
            {
                "camera": v.camera_id,
                "rgb": v.rgb,
                "depth": v.depth,
                "K": v.intrinsics.K,
                "T_world_camera": np.asarray(extr[v.camera_id], dtype=np.float64),
                "stamp_ns": int(v.stamp * 1e9),
            }
            for v in views
            if v.camera_id in res.info.get("cameras_used", [])
        ]
        timings = {"query": t_query - t0, "fuse": res.time_s["fuse"], "project": res.time_s["project"]}
        return MapFrame(res.ortho, timings, self.label, frames=frames, t_last_input=t_query)

    def close(self) -> None:
        pass


def remap(frames: list[dict], ws: Workspace):
    """The ortho map re-made from recorded views (``{"camera", "rgb", "depth", "K", "T_world_camera"}``)."""
    views, extr = [], {}
    for f in frames:
        K = np.asarray(f["K"], dtype=np.float64)
        h, w = np.asarray(f["depth"]).shape
        intr = Intrinsics(int(w), int(h), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        depth = np.asarray(f["depth"], dtype=np.float32)
        count = (depth > 0).astype(np.int32)
        views.append(AveragedView(f["camera"], intr, depth, np.asarray(f["rgb"]), count, np.zeros_like(depth), 1))
        extr[f["camera"]] = np.asarray(f["T_world_camera"], dtype=np.float64)
    return build_map(views, extr, ws).ortho
