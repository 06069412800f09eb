"""How far a calibrated camera may put what it sees: one number per camera, from the calibration's stated 1-sigma.

The calib file states, per camera, the 1-sigma of its pose (``quality``: translation in cm along the worst
direction, rotation in degrees about the world axes through the camera; or, for a start pose, ``start_sigma``),
and after ``vbm-calibrate --align-robot`` the 1-sigma of the rig's common offset (``alignment.sigma``). A point
the camera sees at range ``r`` is then off by about

    sigma_point = sqrt(sigma_t^2 + (r * sigma_r)^2)      (m; sigma_r in radians)

with ``r`` the camera's distance to the workspace centre on the floor (where the table and the base poses are).
After an alignment the camera's error is its error relative to the rest of the rig (``relative_sigma_*``)
combined with the alignment's (the rig's common offset is what the alignment fixed). The map uses these numbers
twice (:func:`vbm.mapping.pipeline.build_map`): a camera votes on free space as loosely as it is uncertain, and
the map states its worst camera's number (``OrthoMap.sigma_m``), which the planner's footprint clearance
follows (:func:`vbm.policy.plan.clearance_for`).
"""

from __future__ import annotations

import math

import numpy as np

from vbm.calib.calibfile import CameraCalib


def _max(d: dict | None) -> float | None:
    """The largest of a dict's numbers (a sigma block's axes), None for an empty or missing block."""
    vals = [float(v) for v in (d or {}).values() if isinstance(v, (int, float))]
    return max(vals) if vals else None


def pose_sigma(
    quality: dict | None = None, start: dict | None = None, alignment: dict | None = None
) -> tuple[float, float] | None:
    """(translation m, rotation rad) 1-sigma of one camera's pose, worst direction, or None if nothing is stated.

    ``quality``: the camera's ``quality`` block (the pose graph's); ``start``: its ``start_sigma``
    ({translation_cm, rotation_deg}: a start pose's, used when there is no quality block); ``alignment``: the calib
    file's ``alignment`` block (with a quality block that has ``relative_sigma_*``: the relative error combined
    with the alignment's, else the absolute quality as stated)."""
    t = r = None
    if quality:
        t, r = quality.get("sigma_translation_max_cm"), _max(quality.get("sigma_rotation_deg"))
        rel_t, rel_r = (
            _max(quality.get("relative_sigma_translation_cm")),
            _max(quality.get("relative_sigma_rotation_deg")),
        )
        sig = (alignment or {}).get("sigma")
        if sig and rel_t is not None and rel_r is not None:
            a_t = _max({k: v for k, v in sig.items() if k.endswith("_cm")}) or 0.0
            t, r = math.hypot(rel_t, a_t), math.hypot(rel_r, float(sig.get("yaw_deg", 0.0)))
    elif start:
        t, r = start.get("translation_cm"), start.get("rotation_deg")
    if t is None or r is None:
        return None
    return float(t) / 100.0, math.radians(float(r))


def point_sigma_m(T_world_camera: np.ndarray, sigma: tuple[float, float], target=(0.0, 0.0, 0.0)) -> float:
    """The module doc's ``sigma_point`` (m) of a camera at ``T_world_camera`` (4 x 4, world frame) with pose
    1-sigma ``sigma`` = (translation m, rotation rad), at its range to ``target`` (world, m: the workspace centre
    on the floor)."""
    r = float(np.linalg.norm(np.asarray(T_world_camera, dtype=np.float64)[:3, 3] - np.asarray(target, dtype=float)))
    return math.hypot(sigma[0], r * sigma[1])


def calib_sigmas(
    cams: dict[str, CameraCalib], alignment: dict | None = None, target=(0.0, 0.0, 0.0)
) -> dict[str, float]:
    """{camera: sigma_point m} of a calib file's cameras (:func:`vbm.calib.calibfile.load_calib`, and its
    :func:`~vbm.calib.calibfile.load_alignment`); cameras that state nothing are left out."""
    out = {}
    for cid, cam in cams.items():
        s = pose_sigma(cam.extra.get("quality"), cam.extra.get("start_sigma"), alignment)
        if s is not None:
            out[cid] = point_sigma_m(cam.T_world_camera, s, target)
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
        s = pose_sigma(q, None if q else st, alignment)
        if s is not None:
            out[cid] = point_sigma_m(T, s, target)
    return out
