"""Camera views from an MCAP recording (``logs.recorder`` format) for ``vbm-calibrate --source mcap``.

Every camera's recorded RGB-D frames (``/cams/<name>/{color,depth,calibration}``; all episodes, in
recorded order) are averaged per camera (:mod:`mapping.average`); the intrinsics come from the recorded
``K`` and image size, the initial extrinsics from the last recorded ``T_world_camera`` of each camera
(``/vbm/cams/<name>``) unless a mocap file is given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vbm.logs.replay import ReplayError, read_recording
from vbm.mapping.average import AveragedView, ViewAverager
from vbm.mapping.camera import CameraError, Intrinsics, RGBDFrame


def views_from_recording(
    path: Path | str, n_frames: int = 50
) -> tuple[list[AveragedView], dict[str, np.ndarray], list[str]]:
    """-> averaged views, recorded T_world_camera per camera (where recorded), warnings.

    Raises:
        ValueError: the file cannot be read or holds no camera frames (one line, names the file).
    """

    try:
        rec = read_recording(path)
    except ReplayError as exc:
        raise ValueError(f"--source mcap: {exc}") from None
    msgs = []
    if rec.stopped:
        msgs.append(f"{path}: recording ends early ({rec.stopped}); using the frames before that")
    by_cam: dict[str, list[dict]] = {}
    for ep in sorted(rec.frames):
        for f in rec.frames[ep]:
            by_cam.setdefault(f["camera"], []).append(f)
    if not by_cam:
        raise ValueError(f"--source mcap: {path} holds no camera frames (/cams/<name>/color, depth)")
    views, poses = [], {}
    for cid, frames in sorted(by_cam.items()):
        full = [f for f in frames if {"rgb", "depth", "K"} <= set(f)]
        if len(full) < len(frames):
            msgs.append(f"camera {cid}: {len(frames) - len(full)} incomplete frame(s) in the recording skipped")
        for f in frames:
            if "T_world_camera" in f:
                poses[cid] = np.asarray(f["T_world_camera"], dtype=np.float64)
        if not full:
            msgs.append(f"camera {cid}: no complete frame; left out")
            continue
        K = np.asarray(full[0]["K"], dtype=np.float64)
        h, w = np.asarray(full[0]["depth"]).shape[:2]
        intr = Intrinsics(int(w), int(h), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        acc = ViewAverager(cid, intr, min(n_frames, len(full)))
        for f in full[:n_frames]:
            try:
                acc.add(RGBDFrame(cid, f.get("stamp_ns", 0) * 1e-9, np.asarray(f["rgb"]), np.asarray(f["depth"])))
            except CameraError as exc:
                msgs.append(f"{exc}; frame skipped")
        views.append(acc.result())
    return views, poses, msgs
