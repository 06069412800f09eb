"""Camera views from an MCAP recording (``logs.recorder`` format) for ``vbm-calibrate --source mcap``.

Every camera's recorded RGB-D frames (``/cams/<name>/{color,depth,calibration}``) of **one** episode (the
first by default: frames of different rooms, or of the robot at different poses, must not be averaged
together) are averaged per camera (:mod:`vbm.mapping.average`); the intrinsics come from the recorded
``K``, image size and lens distortion (``distortion_model``, ``D``: undone with the other views' by
:func:`vbm.mapping.pipeline.usable_views`), the initial extrinsics from the last recorded ``T_world_camera`` of
each camera (``/vbm/cams/<name>``) unless a mocap file is given.

Inputs that cannot give a trustworthy view are left out with a warning naming the camera and why
(:func:`screen_frames`): fewer than ``MIN_FRAMES`` raw frames (a recorded averaged view counts as the frames it
averaged, its ``n_frames``), or frames that disagree with each other (the scene moved while recording, or
frames of two scenes under one episode). A camera the recording has elsewhere but not in this episode, or
that the initial poses name but the recording lacks, is named as missing; so is every camera left out.

A recording that ends early (a cut file, a killed recorder) inside the episode's camera frames may have lost
the cameras recorded after the cut: nothing in the file names them, so the caller is told (``cut``) and the
initial poses' cameras (``expected``) are the only way to name them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vbm.common.camera import CameraError, Intrinsics, RGBDFrame
from vbm.logs.replay import ReplayError, read_recording
from vbm.mapping.average import AveragedView, ViewAverager

MIN_FRAMES = 5  # raw frames a view needs (the averaging's noise and outlier rejection need several)
DISAGREE_M = 0.03  # a pixel disagrees when it is this far (or DISAGREE_REL of its depth) from the median
DISAGREE_REL = 0.03
DISAGREE_FRACTION = 0.02  # a frame disagrees when more than this share of its valid pixels does


def frames_disagree(depths: list[np.ndarray], step: int = 4) -> tuple[int, float]:
    """How many of one camera's depth frames disagree with the per-pixel median of all of them.

    Args:
        depths: N >= 2 (H, W) float32 depth images (m, 0 = no reading) of one camera.
        step: pixel subsampling of the test.
    Returns:
        (frames whose share of disagreeing valid pixels exceeds ``DISAGREE_FRACTION``, the largest share).
    """
    z = np.stack([np.asarray(d, dtype=np.float32)[::step, ::step] for d in depths]).reshape(len(depths), -1)
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan)
    ok = np.sum(np.isfinite(z), axis=0) >= max(2, (len(depths) + 1) // 2)
    z = z[:, ok]
    if z.shape[1] == 0:
        return 0, 0.0
    med = np.nanmedian(z, axis=0)
    valid = np.isfinite(z)
    diff = np.abs(np.where(valid, z, med) - med) > np.maximum(DISAGREE_M, DISAGREE_REL * med)
    share = diff.sum(axis=1) / np.maximum(valid.sum(axis=1), 1)
    return int((share > DISAGREE_FRACTION).sum()), float(share.max())


def screen_frames(cid: str, frames: list[dict], min_frames: int = MIN_FRAMES) -> str | None:
    """Why the complete frames of camera ``cid`` cannot make a trustworthy view (None: they can)."""
    why = _screen(cid, frames, min_frames)
    return None if why is None else why[1]


def _screen(cid: str, frames: list[dict], min_frames: int) -> tuple[str, str] | None:
    """(short reason, warning) when the frames of ``cid`` cannot make a trustworthy view, else None."""
    raw = sum(int(f.get("n_frames", 1)) for f in frames)
    if raw < min_frames:
        return (
            f"only {raw} frame(s), a view needs {min_frames}",
            f"camera {cid}: only {raw} frame(s) in the recording (a view needs {min_frames}); left out",
        )
    if len(frames) >= 2:
        n_bad, share = frames_disagree([f["depth"] for f in frames])
        if n_bad:
            return (
                "its frames disagree",
                f"camera {cid}: its frames disagree ({n_bad} of {len(frames)} differ from the others on up to "
                f"{share * 100:.0f} % of pixels): the scene moved while recording, or frames of two scenes; "
                "left out",
            )
    return None


def frames_cut(rec, episode: int) -> str | None:
    """Why the camera frames of ``episode`` may be incomplete (the file ends inside them), else None.

    They are complete when the file is whole, or when something recorded after them was read: the episode's plan
    inputs, decision or outcome (the live loop records the frames first), or a later episode.
    """
    if rec.stopped is None:
        return None
    after = {*rec.started, *rec.frames, *rec.inputs, *rec.decisions, *rec.outcomes}
    if episode in rec.inputs or episode in rec.decisions or episode in rec.outcomes or any(e > episode for e in after):
        return None
    return f"the recording ends inside episode {episode}'s camera frames"


def views_from_recording(
    path: Path | str,
    n_frames: int = 50,
    episode: int | None = None,
    expected: list[str] | None = None,
    min_frames: int = MIN_FRAMES,
    missing: list[str] | dict[str, str] | None = None,
    cut: list[str] | None = None,
) -> tuple[list[AveragedView], dict[str, np.ndarray], list[str]]:
    """-> averaged views of one episode (``None``: the first with frames), recorded T_world_camera per camera
    (where recorded), warnings.

    Args:
        expected: cameras that should be there (the initial poses' ids); each one the episode lacks is named.
        min_frames: raw frames a view needs (at most ``n_frames``).
        missing: if given, every camera of ``expected`` or of the recording (frames or calibration records, any
            episode) that gets no view: its id is appended (a list) or set to a short reason (a dict).
        cut: if given, why the episode's camera frames may be incomplete is appended (the file ends inside them:
            cameras recorded after the cut are lost, and nothing in the file names them).
    Raises:
        ValueError: the file cannot be read, holds no camera frames, or not for that episode (one line).
    """

    rec, msgs = _read(path)
    episode = _pick_episode(rec, path, episode, msgs)
    by_cam: dict[str, list[dict]] = {}
    for f in rec.frames[episode]:
        by_cam.setdefault(f["camera"], []).append(f)
    truncated = frames_cut(rec, episode)
    if truncated is not None:
        msgs.append(f"{path}: {truncated}: any camera recorded after the cut is lost, and the file does not name it")
        if cut is not None:
            cut.append(truncated)

    def left_out(cid: str, why: str) -> None:
        if isinstance(missing, dict):
            missing[cid] = why
        elif missing is not None:
            missing.append(cid)

    _absent(rec, by_cam, expected, episode, truncated, msgs, left_out)
    views, poses = [], {}
    for cid, frames in sorted(by_cam.items()):
        torn = truncated is not None and rec.frames[episode][-1]["camera"] == cid
        view = _camera_view(cid, frames, n_frames, min_frames, torn, msgs, poses, left_out)
        if view is not None:
            views.append(view)
    return views, poses, msgs


def _read(path: Path | str):
    """The recording and the first warnings (one line if it cannot be read)."""
    try:
        rec = read_recording(path)
    except ReplayError as exc:
        raise ValueError(f"--source mcap: {exc}") from None
    msgs = []
    if rec.stopped:
        msgs.append(f"{path}: recording ends early ({rec.stopped}); using the frames before that")
    return rec, msgs


def _pick_episode(rec, path, episode: int | None, msgs: list[str]) -> int:
    """The episode whose frames to use (None: the first with frames)."""
    with_frames = sorted(ep for ep, fs in rec.frames.items() if fs)
    if not with_frames:
        raise ValueError(f"--source mcap: {path} holds no camera frames (/cams/<name>/color, depth)")
    if episode is None:
        episode = with_frames[0]
        if len(with_frames) > 1:
            msgs.append(f"{path}: {len(with_frames)} episodes with frames; using episode {episode} (--episode K)")
    elif episode not in rec.frames or not rec.frames[episode]:
        raise ValueError(f"--source mcap: {path} has no camera frames for episode {episode} (have {with_frames})")
    return episode


def _absent(rec, by_cam: dict, expected, episode: int, truncated, msgs: list[str], left_out) -> None:
    """Name every camera the recording (any episode) or the initial poses have but this episode lacks."""
    elsewhere = {f["camera"] for fs in rec.frames.values() for f in fs}
    for cid in sorted((elsewhere | set(expected or ())) - set(by_cam)):
        if cid in elsewhere:
            where, short = "the recording has it in other episodes", "in other episodes only"
        elif truncated is not None:
            where, short = "not in the recording: it ends before it", "the recording ends before it"
        else:
            where, short = "not in the recording at all", "not in the recording"
        msgs.append(f"camera {cid}: missing, no frames in episode {episode} ({where}); not calibrated")
        left_out(cid, f"no frames in episode {episode}: {short}")


def _camera_view(cid: str, frames, n_frames: int, min_frames: int, torn: bool, msgs, poses: dict, left_out):
    """One camera's averaged view from its recorded frames (its last recorded pose into ``poses``), or None
    with the reason (``torn``: the file ends inside this camera's frames)."""
    full = [f for f in frames if {"rgb", "depth", "K"} <= set(f)]
    if len(full) < len(frames):
        msgs.append(f"camera {cid}: {len(frames) - len(full)} incomplete frame(s) in the recording skipped")
    for f in frames:
        if "T_world_camera" in f:
            poses[cid] = np.asarray(f["T_world_camera"], dtype=np.float64)
    if not full:
        msgs.append(f"camera {cid}: no complete frame; left out")
        left_out(cid, "no complete frame" + (": the recording ends inside it" if torn else ""))
        return None
    shapes = {np.asarray(f["depth"]).shape[:2] for f in full}
    if len(shapes) > 1:
        msgs.append(f"camera {cid}: frames of different sizes {sorted(shapes)}; left out")
        left_out(cid, "frames of different sizes")
        return None
    why = _screen(cid, full[:n_frames], min(min_frames, n_frames))
    if why:
        msgs.append(why[1])
        left_out(cid, why[0])
        return None
    h, w = np.asarray(full[0]["depth"]).shape[:2]
    try:  # K and the lens distortion as recorded (undone where the views enter calibration: usable_views)
        f0 = full[0]
        intr = Intrinsics.from_matrix(f0["K"], w, h, f0.get("distortion_model"), f0.get("D"))
    except CameraError as exc:
        msgs.append(f"camera {cid}: recorded {exc}; left out")
        left_out(cid, "bad recorded intrinsics")
        return None
    acc = ViewAverager(cid, intr, min(n_frames, len(full)))
    for f in full[:n_frames]:
        try:
            acc.add(RGBDFrame(cid, f.get("stamp_ns", 0) * 1e-9, np.asarray(f["rgb"]), np.asarray(f["depth"])))
        except CameraError as exc:
            msgs.append(f"{exc}; frame skipped")
    return acc.result()
