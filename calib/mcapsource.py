"""Camera views from an MCAP recording (``logs.recorder`` format) for ``vbm-calibrate --source mcap``.

Every camera's recorded RGB-D frames (``/cams/<name>/{color,depth,calibration}``) of **one** episode (the
first by default: frames of different rooms, or of the robot at different poses, must not be averaged
together) are averaged per camera (:mod:`vbm.mapping.average`); the intrinsics come from the recorded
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
    path: Path | str, n_frames: int = 50, episode: int | None = None
) -> tuple[list[AveragedView], dict[str, np.ndarray], list[str]]:
    """-> averaged views of one episode (``None``: the first with frames), recorded T_world_camera per camera
    (where recorded), warnings.

    Raises:
        ValueError: the file cannot be read, holds no camera frames, or not for that episode (one line).
    """

    try:
        rec = read_recording(path)
    except ReplayError as exc:
        raise ValueError(f"--source mcap: {exc}") from None
    msgs = []
    if rec.stopped:
        msgs.append(f"{path}: recording ends early ({rec.stopped}); using the frames before that")
    with_frames = sorted(ep for ep, fs in rec.frames.items() if fs)
    if not with_frames:
        raise ValueError(f"--source mcap: {path} holds no camera frames (/cams/<name>/color, depth)")
    if episode is None:
        episode = with_frames[0]
        if len(with_frames) > 1:
            msgs.append(f"{path}: {len(with_frames)} episodes with frames; using episode {episode} (--episode K)")
    elif episode not in rec.frames or not rec.frames[episode]:
        raise ValueError(f"--source mcap: {path} has no camera frames for episode {episode} (have {with_frames})")
    by_cam: dict[str, list[dict]] = {}
    for f in rec.frames[episode]:
        by_cam.setdefault(f["camera"], []).append(f)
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
