"""How far a calibrated camera may put what it sees: one number per camera, from the calibration's stated 1-sigma.

The calib file states, per camera, the 1-sigma of its pose (``quality``: translation in cm along the worst
direction, rotation in degrees about the world axes through the camera; or, for a start pose, ``start_sigma``),
and after ``vbm-calibrate --align-robot`` the 1-sigma of the rig's common offset (``alignment.sigma``: x, y, z and
the yaw about the alignment's ``pivot``). A point the camera sees at range ``r`` is then off by about

    sigma_point = sqrt(sigma_t^2 + (r * sigma_r)^2)                                   (m; sigma_r in radians)

with ``r`` the camera's distance to the workspace centre on the floor (where the table and the base poses are).
After an alignment the camera's error is its error relative to the rest of the rig (``relative_sigma_*``, in the
formula above) and the alignment's, which moves the whole rig at once: its translation, and its yaw about the
pivot at the centre's distance ``d`` from the pivot (not the camera's range):

    sigma_point = sqrt(sigma_t,rel^2 + (r * sigma_r,rel)^2 + sigma_t,align^2 + (d * sigma_yaw,align)^2)

The map uses these numbers twice (:func:`vbm.mapping.pipeline.build_map`): a camera votes on free space as loosely
as it is uncertain, and the map states its worst camera's number (``OrthoMap.sigma_m``), which the planner's
footprint clearance follows (:func:`vbm.policy.plan.clearance_for`).
"""

from __future__ import annotations

import math

import numpy as np

from vbm.calib.calibfile import CameraCalib


def _max(d: dict | None) -> float | None:
    """The largest of a dict's numbers (a sigma block's axes), None for an empty or missing block."""
    vals = [float(v) for v in (d or {}).values() if isinstance(v, (int, float))]
    return max(vals) if vals else None


def pose_sigma(quality: dict | None = None, start: dict | None = None, relative: bool = False):
    """(translation m, rotation rad) 1-sigma of one camera's pose, worst direction, or None if nothing is stated.

    ``quality``: the camera's ``quality`` block (the pose graph's); ``start``: its ``start_sigma``
    ({translation_cm, rotation_deg}: a start pose's, used when there is no quality block); ``relative``: the
    quality's error relative to the rest of the rig (``relative_sigma_*``; None where the block has none)."""
    if quality:
        if relative:
            t = _max(quality.get("relative_sigma_translation_cm"))
            r = _max(quality.get("relative_sigma_rotation_deg"))
        else:
            t, r = quality.get("sigma_translation_max_cm"), _max(quality.get("sigma_rotation_deg"))
    elif start and not relative:
        t, r = start.get("translation_cm"), start.get("rotation_deg")
    else:
        t = r = None
    if t is None or r is None:
        return None
    return float(t) / 100.0, math.radians(float(r))


def alignment_sigma_m(alignment: dict | None, target=(0.0, 0.0, 0.0)) -> float | None:
    """1-sigma (m) of where the rig's alignment (the calib file's ``alignment`` block) puts a point at ``target``
    (world, m): its worst translation axis and its yaw's at the target's distance from the ``pivot`` (x, y m;
    the world origin where the block has none); None where it states no sigma."""
    sig = (alignment or {}).get("sigma")
    if not sig:
        return None
    t = (_max({k: v for k, v in sig.items() if k.endswith("_cm")}) or 0.0) / 100.0
    pivot = (alignment or {}).get("pivot") or (0.0, 0.0)
    d = math.hypot(float(target[0]) - float(pivot[0]), float(target[1]) - float(pivot[1]))
    return math.hypot(t, d * math.radians(float(sig.get("yaw_deg", 0.0))))


def point_sigma_m(T_world_camera: np.ndarray, sigma: tuple[float, float], target=(0.0, 0.0, 0.0)) -> float:
    """The module doc's ``sigma_point`` (m) of a camera at ``T_world_camera`` (4 x 4, world frame) with pose
    1-sigma ``sigma`` = (translation m, rotation rad), at its range to ``target`` (world, m: the workspace centre
    on the floor)."""
    r = float(np.linalg.norm(np.asarray(T_world_camera, dtype=np.float64)[:3, 3] - np.asarray(target, dtype=float)))
    return math.hypot(sigma[0], r * sigma[1])


def camera_sigma_m(
    T_world_camera: np.ndarray,
    quality: dict | None = None,
    start: dict | None = None,
    alignment: dict | None = None,
    target=(0.0, 0.0, 0.0),
) -> float | None:
    """The module doc's ``sigma_point`` (m) of one camera: with an ``alignment`` that states its sigma and a
    ``quality`` block with ``relative_sigma_*``, the relative error and the alignment's; else the pose's absolute
    error (:func:`pose_sigma`); None where nothing is stated."""
    a = alignment_sigma_m(alignment, target)
    rel = pose_sigma(quality, relative=True) if a is not None else None
    if rel is not None:
        return math.hypot(point_sigma_m(T_world_camera, rel, target), a)
    s = pose_sigma(quality, start)
    return None if s is None else point_sigma_m(T_world_camera, s, target)


def calib_sigmas(
    cams: dict[str, CameraCalib], alignment: dict | None = None, target=(0.0, 0.0, 0.0)
) -> dict[str, float]:
    """{camera: sigma_point m} of a calib file's cameras (:func:`vbm.calib.calibfile.load_calib`, and its
    :func:`~vbm.calib.calibfile.load_alignment`); cameras that state nothing are left out."""
    out = {}
    for cid, cam in cams.items():
        q, st = cam.extra.get("quality"), cam.extra.get("start_sigma")
        s = camera_sigma_m(cam.T_world_camera, q, st, alignment, target)
        if s is not None:
            out[cid] = s
    return out


def rig_sigmas(
    extrinsics: dict[str, np.ndarray],
    qualities: dict[str, dict] | None = None,
    start: tuple[float, float] | None = None,
    alignment: dict | None = None,
    target=(0.0, 0.0, 0.0),
) -> dict[str, float]:
    """{camera: sigma_point m} of a calibration held in memory: each camera's quality block (``qualities``, the
    pose graph's ``quality["cameras"]``), else the start's stated (translation m, rotation deg) ``start`` (a
    mocap start: ``calib.init.prior_sigma``), with the ``alignment`` block where the rig was aligned."""
    out = {}
    st = None if start is None else {"translation_cm": start[0] * 100.0, "rotation_deg": start[1]}
    for cid, T in extrinsics.items():
        q = (qualities or {}).get(cid)
        s = camera_sigma_m(T, q, None if q else st, alignment, target)
        if s is not None:
            out[cid] = s
    return out
