"""One entry point for refining a rig's extrinsics, whichever method: ``refine(views, start, method)``.

``posegraph`` (the default; :mod:`vbm.calib.posegraph`) registers overlapping pairs and solves one pose graph
with the start poses and the floor as priors, and states every camera's 1-sigma. ``open3d`` / ``kiss``
(:mod:`vbm.calib.icp`) align one camera at a time to the others; they stay for comparison.

Before refinement, :func:`screen_views` leaves out views that cannot take part (no start pose, too little
depth); after it, :func:`check_moves` refuses a result that moved a camera implausibly far from its start
(more than ``MAX_MOVE_SIGMA`` times the start's stated uncertainty): such a move comes from a wrong
registration, not from a start that was that far off.
"""

from __future__ import annotations

import numpy as np

from vbm.calib.icp import RefineResult, refine_extrinsics
from vbm.calib.objects import CalibBox, model_points
from vbm.calib.posegraph import CalibrationError, prior_sigma_axes, refine_posegraph
from vbm.common.config import CalibConfig, ICPParams, InitSettings, PoseGraphParams
from vbm.common.workspace import Workspace

METHODS = ("posegraph", "open3d", "kiss")
DEFAULT_METHOD = CalibConfig().method
MIN_VALID_FRACTION = 0.005  # a view with less valid depth than this is left out (named warning)
# how good a start is (metres, degrees; RMS per camera): mocap as simulated / a ChArUco board's measured error
PRIOR_SIGMA = InitSettings().prior_sigma.model_dump()
MAX_MOVE_SIGMA = 3.0


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")


def screen_views(views, start: dict, msgs: list[str]) -> list:
    """The views that can take part: with an initial pose and enough valid depth (a named warning in
    ``msgs`` for each other one).

    Raises:
        CalibrationError: fewer than two are left (one camera cannot be calibrated against anything).
    """
    keep = []
    for v in views:
        if v.camera_id not in start:
            msgs.append(f"no initial pose for camera {v.camera_id}; left out")
            continue
        frac = float((v.depth > 0).mean())
        if frac < MIN_VALID_FRACTION:
            msgs.append(
                f"camera {v.camera_id}: only {int((v.depth > 0).sum())} valid depth pixels ({frac * 100:.2f} % < "
                f"{MIN_VALID_FRACTION * 100:.1f} %); left out"
            )
            continue
        keep.append(v)
    if len(keep) < 2:
        names = ", ".join(v.camera_id for v in keep) or "none"
        raise CalibrationError(
            "calibration needs at least two cameras with overlapping depth views and initial poses; got "
            f"{len(keep)} ({names})"
        )
    return keep


def pose_move(T0: np.ndarray, T1: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) between two 4 x 4 poses of one camera (world frame)."""
    dt = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    c = (np.trace(T1[:3, :3] @ T0[:3, :3].T) - 1) / 2
    return dt, float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check_moves(
    ext: dict[str, np.ndarray],
    start: dict[str, np.ndarray],
    prior_sigma: tuple[float, float],
    priors: dict[str, np.ndarray] | None = None,
) -> None:
    """Refuse extrinsics that moved any camera beyond ``MAX_MOVE_SIGMA`` x ``prior_sigma`` from its start.

    ``prior_sigma`` (m, deg): the start's stated error per camera; the bound is on the move's norm. A camera of
    ``priors`` (its own start information, 6 x 6) is bounded by its own: its largest 1-sigma times sqrt(3).

    Raises:
        CalibrationError: naming each such camera and its move.
    """
    bad = []
    for c, T in sorted(ext.items()):
        if c not in start:
            continue
        sig = prior_sigma
        if priors and c in priors:
            sig = tuple(v * np.sqrt(3) for v in prior_sigma_axes(priors[c]))
        dt, dr = pose_move(start[c], T)
        if dt > MAX_MOVE_SIGMA * sig[0] or dr > MAX_MOVE_SIGMA * sig[1]:
            own = f" (its board start: {sig[0] * 100:.2g} cm / {sig[1]:.2g} deg)" if sig is not prior_sigma else ""
            bad.append(f"{c} moved {dt * 100:.1f} cm / {dr:.1f} deg{own}")
    if bad:
        raise CalibrationError(
            "no trustworthy calibration: " + ", ".join(bad) + f" from the start, beyond {MAX_MOVE_SIGMA:g} times "
            f"the start's stated error ({prior_sigma[0] * 100:g} cm / {prior_sigma[1]:g} deg, --prior-sigma); "
            "the registration locked onto the wrong structure (check that the frames show one static scene)"
        )


def refine(
    views,
    start: dict,
    method: str = DEFAULT_METHOD,
    rounds: int | None = None,
    prior_sigma: tuple[float, float] = PRIOR_SIGMA["mocap"],
    ws: Workspace | None = None,
    objects: list[CalibBox] | None = None,
    progress: bool = False,
    icp: ICPParams | None = None,
    posegraph: PoseGraphParams | None = None,
    priors: dict[str, np.ndarray] | None = None,
) -> RefineResult:
    """``views`` (AveragedView list) refined from ``start`` ({camera: 4 x 4 T_world_camera, m}) by ``method``
    -> RefineResult.

    ``rounds``: ICP rounds (open3d, kiss) or the pose graph's coarse-start rounds (posegraph); None: those of
    the parameters. ``objects``: known calibration objects (:mod:`vbm.calib.objects`; posegraph only).
    ``progress``: bars on stderr (posegraph). ``icp`` / ``posegraph``: the parameters to start from (the config
    tree's ``calib.icp`` / ``calib.posegraph``; None: the defaults); ``method``, ``rounds`` and ``prior_sigma``
    are set on top of them. ``priors``: a camera's own start information (6 x 6, its frame, open3d's order: a
    board's PnP, :func:`vbm.calib.charuco.pnp_information`; posegraph only); the others' is ``prior_sigma``.

    Raises:
        CalibrationError: fewer than two usable cameras, no overlapping pair, fewer than two refined, or a
            camera moved implausibly far (:func:`check_moves`).
    """
    check_method(method)
    if objects and method != "posegraph":
        raise ValueError(f"--calib-objects needs --method posegraph (got {method})")
    if method == "posegraph":
        sigma = tuple(float(x) for x in prior_sigma)
        update = {"prior_sigma": sigma, **({} if rounds is None else {"init_rounds": rounds})}
        p = (posegraph or PoseGraphParams()).model_copy(update=update)
        model = model_points(objects) if objects else None
        res = refine_posegraph(views, start, ws, params=p, objects=model, progress=progress, priors=priors)
    else:
        update = {"method": method, **({} if rounds is None else {"rounds": rounds})}
        params = (icp or ICPParams()).model_copy(update=update)
        res = refine_extrinsics(views, start, ws, params=params)
        refined = [c for c, r in res.cameras.items() if r.converged and np.isfinite(r.residual_m)]
        if len(refined) < 2:
            raise CalibrationError(
                f"{method} ICP refined {len(refined)} camera(s) ({', '.join(refined) or 'none'}): no trustworthy "
                "calibration; " + ("; ".join(res.warnings) or "check the initial poses")
            )
    check_moves(res.extrinsics, start, prior_sigma, priors if method == "posegraph" else None)
    return res
