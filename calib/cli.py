"""``vbm-calibrate``: initial extrinsics (mocap file or ChArUco board) refined by ICP -> calib file.

Examples::

    vbm-calibrate --source sim --seed 0 --perturb 0.05,3 --init mocap --out out/calib.yaml \\
        --json out/calib.json --plot out/calib.png
    vbm-calibrate --source sim --init mocap --mocap out/mocap.yaml --out out/calib.yaml
    vbm-calibrate --source sim --init charuco --out out/calib.yaml
    vbm-calibrate --source sim --compare --json out/icp_compare.json     # kiss-icp, open3d, posegraph: same views
    vbm-calibrate --source sim --method posegraph --prior-sigma 0.05,3 --out out/calib.yaml   # joint + error bars
    vbm-calibrate --source cameras --calib-init out/mocap.yaml --out out/calib.yaml   # live cameras (zenoh)
    vbm-calibrate --source cameras --init charuco --board calib/boards/mat_2m_east.yaml --calib-init m.yaml \
        --starts-out s1.yaml   # a board session; the mat moved: --board ..._west.yaml --calib-init s1.yaml -> s2
    vbm-calibrate --source cameras --calib-init s2.yaml --out calib.yaml   # the furnished room, the board's priors
    vbm-calibrate --source mcap run.mcap --episode 0 --out out/calib.yaml             # a recording's frames
    vbm-calibrate --source sim --seed 960000 --align-robot --out out/calib.yaml   # the rig onto the robot's frame
    vbm-calibrate --source cameras --calib-init m.yaml --align-robot --out calib.yaml   # at the pose it reports
    vbm-calibrate --source cameras --calib-init m.yaml --align-robot --robot-pose 0.4,-1.1,30 --out calib.yaml
    vbm-calibrate --config rig.yaml --method open3d --dump-config     # the effective config tree, as YAML

``--source sim`` is the simulated rig. The core does not import the simulator: a rig that ``--source`` can
name is a registered ``calib_source`` (the simulator's: ``sim``). ``--source cameras`` asks the camera
processes on the network (``vbm-camera``, or ``vbm-robot --sim --cameras 8``) for one averaged view each, in
parallel (kind ``live_views``: the transport lives in :mod:`vbm.execution`, above this package).

``--method``: ``open3d`` / ``kiss`` refine one camera at a time against the others (:mod:`vbm.calib.icp`);
``posegraph`` registers overlapping pairs and solves one pose graph with the start poses as priors
(``--prior-sigma``: how good the start is, metres,degrees) and the floor, and states every camera's 1-sigma
per axis (:mod:`vbm.calib.posegraph`; a ``quality`` block per camera in the calib file and the JSON). A
table per camera shows the error against the truth where it is known, the 1-sigma and the inlier RMSE.
Inputs that cannot give a calibration (one camera, no overlapping views) are refused (exit code 2). So is a
calibration that would leave out a camera of the start file (``--calib-init`` / ``--mocap``), of the recording
(``--source mcap``: every camera it holds frames or calibration records of, in any episode) or of the simulated
rig: too few frames, frames that disagree, absent from the episode, no view, cut away by a truncated recording
(a recording cut inside the episode's camera frames, without a start file to name the rig's cameras, is refused
too: what was after the cut is unknown). The one-line error names each camera and why; ``--allow-missing``
calibrates the others (``missing_cameras`` in the JSON still names them). ``--truth FILE`` (``--source cameras``
or ``mcap``): report the error against those known poses.

``--align-robot`` then moves the whole rig (one rigid transform: x, y, yaw, and z from the floor) onto the robot's
frame: the robot's visual geometry, at the pose it reports (``--source cameras``: heard on its pose key during the
capture, or given as ``--robot-pose x,y,yaw``, m, m, deg; the simulated scene's with ``--source sim``), registered
to the cameras' points (:mod:`vbm.calib.align`, ``calib.align``). It
prints the offset, its 1-sigma and the residual, writes them into the calib file's ``alignment`` block, and
refuses (one line) when the robot is not seen or the fit is poor.

Every parameter comes from the config tree (:mod:`vbm.common.config`; ``--config FILE``, ``--dump-config``
prints it); flags given override it: ``--method`` calib.method, ``--frames`` cameras.n_frames, ``--min-frames``
calib.init.min_frames, ``--calib-objects`` calib.objects.file, ``--endpoint`` zenoh.endpoint, ``--prior-sigma``
calib.init.prior_sigma.mocap (or ``.charuco`` with ``--init charuco``). The refinement starts from calib.icp /
calib.posegraph, the ChArUco board is calib.init.board.
"""

from __future__ import annotations

import functools
import logging
import math
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.calib.align import Alignment, Capture, align_rig
from vbm.calib.calibfile import disagreeing, load_calib, start_information
from vbm.calib.charuco import CharucoError, charuco_init, fuse_starts
from vbm.calib.objects import ROBOT_CLEARANCE_M, CalibObjectError, load_objects, objects_near
from vbm.calib.posegraph import CalibrationError, prior_sigma_axes
from vbm.calib.refine import METHODS, check_method, refine, screen_views
from vbm.common import registry
from vbm.common.cli import ConfigOpt, DumpOpt, check_writable, effective_config, friendly, write_json
from vbm.common.config import CalibConfig, Config, load_board
from vbm.common.keys import check_chunk
from vbm.common.robot_description import active_robot
from vbm.mapping.pipeline import MappingError, usable_views

app = typer.Typer(add_completion=False, help=__doc__.split("\n\n")[0])

# A rig that ``--source`` can name besides ``mcap`` is a ``calib_source`` of :mod:`vbm.common.registry`:
# called as ``factory(seed, frames, calib_objects=, progress=)``, it returns the rig's averaged
# views (the simulator's ``SimViews``):
# ``views``, ``time_s`` and ``rig`` (``ids``, ``intrinsics``, ``cameras``, ``true_poses``,
# ``mocap_poses(metres, degrees, seed=)``).


def calib_source(name: str):
    """The factory of the rig ``--source name`` (kind ``calib_source`` of :mod:`vbm.common.registry`).

    Raises:
        ValueError: no such source, or its module cannot be imported here.
    """
    from vbm.common import registry

    if not registry.has("calib_source", name):
        known = ", ".join(sorted({*registry.names("calib_source"), "mcap", "cameras"}))
        raise ValueError(f"--source must be one of {known}, got {name!r}")
    return registry.factory("calib_source", name)


def residual_summary(resid: dict[str, float]) -> dict:
    """Per-camera ICP residuals (m) -> {max, mean, per_camera} (NaN-aware)."""
    vals = list(resid.values())
    return {"max": float(np.nanmax(vals)), "mean": float(np.nanmean(vals)), "per_camera": resid}


def parse_perturb(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--perturb must be 'metres,degrees' like 0.05,3; got {text!r}") from None
    if a < 0 or b < 0:
        raise ValueError("--perturb values must be >= 0")
    return a, b


def parse_prior_sigma(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(
            f"--prior-sigma must be 'metres,degrees' like 0.05,3 (a tape measure: 0.01,1); got {text!r}"
        ) from None
    if a <= 0 or b <= 0:
        raise ValueError("--prior-sigma values must be > 0")
    return a, b


def prior_key(init: str) -> str:
    """The ``calib.init.prior_sigma`` entry of an initial guess (``charuco``; anything else: ``mocap``)."""
    return "charuco" if init == "charuco" else "mocap"


def _cam_order(cid: str) -> list:
    """Sort key: camera ids in natural order (cam2 before cam10)."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", cid) if t]


def left_out(before, after, missing: dict[str, str], start: dict | None = None) -> None:
    """Set ``missing[camera]`` to why each view of ``before`` is not in ``after`` (left out by
    :func:`vbm.mapping.pipeline.usable_views` or :func:`vbm.calib.refine.screen_views`; ``start``: the initial
    poses the latter needed). A reason already there is kept."""
    kept = {v.camera_id for v in after}
    for v in before:
        c = v.camera_id
        if c in kept or c in missing:
            continue
        if start is not None and c not in start:
            missing[c] = "no initial pose"
        elif v.n_frames == 0:
            missing[c] = "no frames"
        elif not (v.depth > 0).any():
            missing[c] = "no valid depth"
        else:
            missing[c] = "too little valid depth"


def missing_text(missing: dict[str, str], unknown: str | None = None) -> str:
    """``missing`` (camera -> why) as one clause, cameras grouped by reason; ``unknown``: why more cameras may be
    lost that nobody can name (a recording cut inside its camera frames)."""
    groups: dict[str, list[str]] = {}
    for c in sorted(missing, key=_cam_order):
        groups.setdefault(missing[c], []).append(c)
    parts = []
    if missing:
        parts.append(
            f"{len(missing)} camera(s) would not be calibrated: "
            + "; ".join(f"{', '.join(cs)} ({why})" for why, cs in groups.items())
        )
    if unknown:
        parts.append(f"{unknown}: any camera recorded after the cut is lost too (--calib-init names the rig's cameras)")
    return "; ".join(parts)


def check_missing(title: str, missing: dict[str, str], kept: int, job: Job, unknown: str | None = None) -> None:
    """Refuse (CalibrationError, one line) a calibration lacking cameras, unless ``job.allow_missing``: then warn."""
    if not missing and not unknown:
        return
    text = f"{title}: {missing_text(missing, unknown)}"
    if not job.allow_missing:
        raise CalibrationError(f"{text}; --allow-missing calibrates the {kept} there are")
    typer.echo(f"warning: {text}; calibrating the {kept} there are (--allow-missing)", err=True)


def load_truth(path: Path | None) -> dict[str, np.ndarray] | None:
    """``--truth``: the known T_world_camera per camera of a calib file (intrinsics optional); None: no file."""

    if path is None:
        return None
    return {c: k.T_world_camera for c, k in load_calib(path, need_intrinsics=False).items()}


@dataclass(frozen=True)
class Job:
    """One ``vbm-calibrate`` run's refinement settings and outputs, passed whole to each source's path.

    ``calib``: the tree's calibration section (method, the board, prior sigmas, ICP and pose-graph parameters);
    ``init``: which initial guess, hence which prior sigma; ``rounds``: ``--rounds`` (None: the parameters').
    """

    calib: CalibConfig = field(default_factory=CalibConfig)
    init: str = "mocap"
    rounds: int | None = None
    objects: list | None = None  # calibration objects (posegraph only)
    out: Path | None = None  # calib file
    json_out: Path | None = None
    plot: Path | None = None
    allow_missing: bool = False  # calibrate what is there when a camera is missing (else refuse)
    undistort: bool = True  # mapping.undistort: undo the lens distortion of the views before ICP / ChArUco
    priors: dict | None = None  # camera -> its own start information (6 x 6: a board's PnP); others: prior_sigma
    align: bool = False  # --align-robot: move the whole rig onto the robot's frame (vbm.calib.align)
    robot_poses: tuple = ()  # --robot-pose: the robot's reported pose(s), (x m, y m, yaw rad)

    @property
    def method(self) -> str:
        return self.calib.method

    @property
    def prior_sigma(self) -> tuple[float, float]:
        return getattr(self.calib.init.prior_sigma, prior_key(self.init))

    def with_method(self, method: str) -> Job:
        """This job by another method (calibration objects kept for the pose graph only)."""
        calib = self.calib.model_copy(update={"method": method})
        return replace(self, calib=calib, objects=self.objects if method == "posegraph" else None)

    def refine(self, views, start: dict):
        c = self.calib
        return refine(
            views, start, c.method, self.rounds, self.prior_sigma, objects=self.objects, progress=True,
            icp=c.icp, posegraph=c.posegraph, priors=self.priors,
        )  # fmt: skip


def camera_table(res, start: dict, truth: dict | None = None) -> list[str]:
    """One line per camera: error against the truth before and after (where known), the stated 1-sigma
    (translation x/y/z cm and the largest rotation axis, posegraph only) and the inlier RMSE (posegraph: of
    its pairs' point-to-plane residuals; ICP: nearest-point RMS against the others) and, posegraph only, its
    agreement with the other cameras (a camera that disagrees is marked: it is left out of the maps)."""
    from vbm.calib.icp import pose_error

    lines = [
        f"{'camera':8s} {'initial error':>16s} {'final error':>16s} {'1-sigma x/y/z cm':>17s} {'1-sig deg':>9s}"
        f" {'inlier RMSE':>11s} {'agrees':>7s}"
    ]
    for c, r in res.cameras.items():
        e0 = e1 = f"{'-':>16s}"
        if truth is not None and c in truth:
            a, b = pose_error(start[c], truth[c])
            e0 = f"{a * 100:6.2f} cm {b:5.2f} d"
            a, b = pose_error(r.T, truth[c])
            e1 = f"{a * 100:6.2f} cm {b:5.2f} d"
        if r.sigma_t_m is not None:
            sig = "/".join(f"{v * 100:.1f}" for v in r.sigma_t_m)
            sr = f"{max(r.sigma_r_deg):9.2f}"
        else:
            sig, sr = "-", f"{'-':>9s}"
        q = r.quality or {}
        rm, ag = q.get("inlier_rmse_mm"), q.get("agreement")
        rmse = f"{rm:8.1f} mm" if rm is not None else f"{r.residual_m * 1000:8.1f} mm"
        agree = f"{'-':>7s}" if ag is None else f"{ag * 100:6.1f}%"
        if q.get("agrees") is False:
            agree += "  DISAGREES with the rig: left out of the maps"
        lines.append(f"{c:8s} {e0} {e1} {sig:>17s} {sr} {rmse} {agree}{'  ' + r.note if r.note else ''}")
    return lines


def calib_cameras(res, intr) -> dict:
    """CameraCalib per camera of a RefineResult (``intr``: one Intrinsics, or a dict of them per camera);
    the pose graph's quality block goes into ``extra`` (the calib file's ``quality`` entry)."""
    from vbm.calib.calibfile import CameraCalib

    out = {}
    for c, r in res.cameras.items():
        k = intr[c] if isinstance(intr, dict) else intr
        extra = {"quality": r.quality} if r.quality else {}
        out[c] = CameraCalib(k, r.T, r.residual_m if np.isfinite(r.residual_m) else None, r.note, extra)
    return out


def calib_file_source(method: str) -> str:
    return "posegraph" if method == "posegraph" else f"icp-{method}"


def rigid_fit(ext: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> np.ndarray:
    """The one rigid transform G that best maps every estimated camera frame onto its true one."""
    src, dst = [], []
    for c in ext:
        if c in truth:
            for v in (np.zeros(3), np.eye(3)[0], np.eye(3)[1], np.eye(3)[2]):
                src.append(ext[c][:3, :3] @ v + ext[c][:3, 3])
                dst.append(truth[c][:3, :3] @ v + truth[c][:3, 3])
    a, b = np.array(src), np.array(dst)
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = cb - R @ ca
    return G


def error_summary(ext: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Errors against the true poses; ``relative_*``: after removing the best common rigid transform
    (what camera-to-camera ICP can observe; the rest is where the rig as a whole sits)."""
    from vbm.calib.icp import pose_error

    per = {c: pose_error(ext[c], truth[c]) for c in ext if c in truth}
    t = np.array([v[0] for v in per.values()])
    r = np.array([v[1] for v in per.values()])
    G = rigid_fit(ext, truth)
    rel = [pose_error(G @ ext[c], truth[c]) for c in per]
    rt, rr = np.array([v[0] for v in rel]), np.array([v[1] for v in rel])
    gt, gr = pose_error(G, np.eye(4))
    return {
        "relative_translation_error_m": {"max": float(rt.max()), "mean": float(rt.mean())},
        "relative_rotation_error_deg": {"max": float(rr.max()), "mean": float(rr.mean())},
        "common_offset": {"translation_m": gt, "rotation_deg": gr},
        "translation_error_m": {"max": float(t.max()), "mean": float(t.mean())},
        "rotation_error_deg": {"max": float(r.max()), "mean": float(r.mean())},
        "per_camera": {c: {"translation_error_m": v[0], "rotation_error_deg": v[1]} for c, v in per.items()},
    }


def parse_robot_pose(text: str) -> tuple[float, float, float]:
    """``--robot-pose x,y,yaw`` (m, m, degrees) -> (x, y, yaw rad)."""
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(
            f"--robot-pose must be 'x,y,yaw' (metres, metres, degrees) like 0.5,-1.2,30; got {text!r}"
        ) from None
    if not all(np.isfinite([x, y, yaw])):
        raise ValueError(f"--robot-pose values must be finite, got {text!r}")
    return x, y, float(np.radians(yaw))


def align_result(res, captures: list[Capture], job: Job, summary: dict, truth: dict | None = None) -> Alignment:
    """``--align-robot``: the rig's offset against the robot's frame from ``captures`` (views with the robot at a
    pose it reported; :func:`vbm.calib.align.align_rig`), applied to every camera of ``res`` (in place); the
    alignment block, and with ``truth`` the error before it (``before_alignment``), go into ``summary``.

    Raises:
        AlignError: the robot not seen, or a poor fit (one line).
    """
    bad = disagreeing({c: r.quality for c, r in res.cameras.items()})
    before = {c: T for c, T in res.extrinsics.items() if c not in bad}  # a camera that disagrees: not its points
    if job.objects:  # a box by the robot: its points fall inside the robot's box and count against the fit
        radius = active_robot().circumscribed_radius + ROBOT_CLEARANCE_M
        near = objects_near(job.objects, [c.pose for c in captures], radius)
        if near:
            typer.echo(
                f"warning: calibration box(es) {', '.join(near)} within {ROBOT_CLEARANCE_M} m of the robot's footprint "
                "at its pose: --align-robot must see the robot alone (move them, or the robot, if it is refused)",
                err=True,
            )
    a = align_rig(captures, before, job.calib.align)
    for r in res.cameras.values():
        r.T = a.G @ r.T
    typer.echo(a.line())
    summary["alignment"] = a.to_dict()
    known = {c: T for c, T in (truth or {}).items() if c in before}
    if known:
        err = error_summary({c: before[c] for c in known}, known)
        summary["before_alignment"] = {k: v for k, v in err.items() if k != "per_camera"}
        typer.echo(
            f"before the alignment: {err['translation_error_m']['max'] * 100:.2f} cm / "
            f"{err['rotation_error_deg']['max']:.3f} deg max (the rig's common offset "
            f"{err['common_offset']['translation_m'] * 100:.2f} cm / {err['common_offset']['rotation_deg']:.3f} deg)"
        )
    return a


def overlay_plot(path: Path, views, before: dict, after: dict, ws, title: str = "") -> None:
    """Top view of every camera's points (one colour per camera), before and after refinement."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vbm.mapping.fusion import backproject

    fig, axes = plt.subplots(1, 2, figsize=(13, 6.5), sharex=True, sharey=True)
    cmap = plt.get_cmap("tab10")
    for ax, ext, name in ((axes[0], before, "before (initial)"), (axes[1], after, "after ICP")):
        for i, v in enumerate(views):
            if v.camera_id not in ext:
                continue
            P, _ = backproject(v.depth, v.intrinsics, ext[v.camera_id], stride=3)
            ok = (P[:, 2] > 0.08) & ws.contains_xy(P[:, :2])  # structures: misalignment shows at their edges
            ax.scatter(P[ok, 0], P[ok, 1], s=0.3, color=cmap(i % 10), alpha=0.5, label=v.camera_id, rasterized=True)
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.set_xlim(ws.x_min, ws.x_max)
        ax.set_ylim(ws.y_min, ws.y_max)
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    axes[1].legend(markerscale=20, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_sim_calibration(
    sim,
    seed: int,
    perturb: tuple[float, float],
    init: str,
    mocap: Path | None,
    job: Job,
):
    """Initial poses + refinement on a simulated rig's views (a ``calib_source`` factory's result).

    Returns:
        (init poses, RefineResult, timings).
    Raises:
        CalibrationError: fewer than two usable cameras, or no trustworthy result.
    """
    from vbm.mapping.pipeline import usable_views

    times: dict[str, float] = {}
    times.update(sim.time_s)
    views, msgs = usable_views(sim.views, job.undistort)
    t0 = time.perf_counter()
    if init == "mocap":
        if mocap is not None:
            cams = load_calib(mocap, known_ids=sim.rig.ids)
            init_poses = {c: k.T_world_camera for c, k in cams.items()}
        else:
            init_poses = sim.rig.mocap_poses(*perturb, seed=seed)
    elif init == "charuco":
        from vbm.calib.charuco import charuco_init_sim

        init_poses, cmsgs, _, _ = charuco_init_sim(sim, seed, spec=job.calib.init.board)
        msgs += cmsgs
    else:
        raise ValueError(f"--init must be 'mocap' or 'charuco', got {init!r}")
    times["init"] = time.perf_counter() - t0
    usable = views
    views = screen_views(views, init_poses, msgs)
    missing: dict[str, str] = {}
    left_out(sim.views, usable, missing)
    left_out(usable, views, missing, init_poses)
    for c in sim.rig.ids:
        if c not in missing and c not in {v.camera_id for v in views}:
            missing[c] = "no view"
    if missing:
        if not job.allow_missing:
            raise CalibrationError(
                f"the rig: {missing_text(missing)}; --allow-missing calibrates the {len(views)} there are"
            )
        msgs.append(f"{missing_text(missing)}; calibrating the {len(views)} there are (--allow-missing)")
    res = job.refine(views, init_poses)
    res.warnings[:0] = msgs
    times["icp"] = res.time_s
    return init_poses, res, times


CalibObjectsOpt = Annotated[
    Path | None,
    typer.Option(
        help="YAML of boxes of known size and pose (vbm.calib.objects): they fix where the rig sits; "
        "with --source sim they are also placed in the simulated room"
    ),
]
AllowMissingOpt = Annotated[
    bool,
    typer.Option(
        help="calibrate the cameras there are when one of the start file, the recording or the rig is missing "
        "(default: refuse, naming them); missing_cameras in the JSON names them"
    ),
]
BoardOpt = Annotated[
    Path | None,
    typer.Option(help="--init charuco: the board file (squares, square, marker, dictionary, centre, yaw)"),
]
PrintBoardOpt = Annotated[
    Path | None,
    typer.Option(help="write the board (--board, else the tree's calib.init.board) as a PNG to print, and exit"),
]
DpiOpt = Annotated[float, typer.Option(min=10.0, max=1200.0, help="--print-board: pixels per inch")]
StartsOutOpt = Annotated[
    Path | None,
    typer.Option(
        help="--source cameras --init charuco: write the board's starts (each camera's pose and start_information) "
        "here and stop; a second placement takes it as --calib-init, the furnished room's run too",
    ),
]
CompareOpt = Annotated[bool, typer.Option(help="run open3d, kiss and posegraph on the same views and report each")]
EpisodeOpt = Annotated[
    int | None, typer.Option(help="--source mcap: the episode whose frames to use (default: the first)")
]
AlignRobotOpt = Annotated[
    bool,
    typer.Option(
        help="then move the whole rig onto the robot's frame: register the robot's known geometry (its URDFs' "
        "visual meshes at rest) to the cameras' points at the pose it reports (vbm.calib.align; calib.align)",
    ),
]
RobotPoseOpt = Annotated[
    list[str] | None,
    typer.Option(
        help="--align-robot: the robot's reported pose x,y,yaw (m, m, deg) in its frame; --source cameras / mcap "
        "need it; --source sim: the scene's pose, and the robot moved to each one given (repeatable)",
    ),
]
CameraNamesOpt = Annotated[
    str | None,
    typer.Option(
        "--cameras",
        help="--source cameras --init charuco: cameras to calibrate, cam0,cam1,... (default: those of --calib-init, "
        "else cam0..cam7)",
    ),
]


@app.command()
@functools.partial(friendly, extra_errors=(MappingError, CharucoError, CalibObjectError))
def calibrate(
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    source: Annotated[
        str, typer.Option(help="sim (the simulated rig), cameras (live, over zenoh) or mcap (a recording)")
    ] = "sim",
    seed: Annotated[int, typer.Option(help="scene and noise seed (sim)")] = 0,
    perturb: Annotated[str, typer.Option(help="simulated mocap error: metres,degrees per camera")] = "0.05,3",
    init: Annotated[str, typer.Option(help="initial extrinsics: mocap or charuco")] = "mocap",
    mocap: Annotated[
        Path | None,
        typer.Option(
            "--calib-init",
            "--mocap",
            help="initial poses (a calib file from mocap, a tape measure or a board; intrinsics optional). "
            "Default with sim: the true poses perturbed by --perturb",
        ),
    ] = None,
    method: Annotated[
        str | None, typer.Option(help="posegraph (joint, with 1-sigma) or open3d / kiss (ICP, one camera at a time)")
    ] = None,
    compare: CompareOpt = False,
    prior_sigma: Annotated[
        str | None,
        typer.Option(
            help="how good the initial poses are, metres,degrees (RMS error per axis; tape 0.01,1). "
            "Default: 0.05,3 from --calib-init / mocap, 0.005,0.1 from the board (sim); a live camera the board "
            "locates, or one whose --calib-init states start_information, has its own"
        ),
    ] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="frames averaged per view (default 50)")] = None,
    rounds: Annotated[int | None, typer.Option(min=1, help="ICP rounds over all cameras")] = None,
    out: Annotated[Path | None, typer.Option(help="write the calib file here")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: every camera's points before and after refinement")] = None,
    mcap_file: Annotated[Path | None, typer.Argument(help="the recording (with --source mcap)")] = None,
    episode: EpisodeOpt = None,
    calib_objects: CalibObjectsOpt = None,
    min_frames: Annotated[
        int | None, typer.Option(min=1, help="--source mcap: raw frames a camera's view needs (else it is left out)")
    ] = None,
    endpoint: Annotated[str | None, typer.Option(help="--source cameras: listen here (cameras connect)")] = None,
    timeout: Annotated[
        float, typer.Option(min=0.1, max=3600.0, help="--source cameras: seconds to wait for the views")
    ] = 20.0,
    truth: Annotated[
        Path | None,
        typer.Option(help="--source cameras / mcap: a calib file of known poses: report the error against it"),
    ] = None,
    allow_missing: AllowMissingOpt = False,
    board: BoardOpt = None,
    print_board: PrintBoardOpt = None,
    dpi: DpiOpt = 100.0,
    camera_names: CameraNamesOpt = None,
    starts_out: StartsOutOpt = None,
    align_robot: AlignRobotOpt = False,
    robot_pose: RobotPoseOpt = None,
) -> None:
    """Calibrate the rig's extrinsics; with the simulated rig also report the error against the true poses.

    Example: vbm-calibrate --source sim --seed 0 --perturb 0.05,3 --init mocap --out out/calib.yaml

    Live cameras, a ChArUco board: vbm-calibrate --source cameras --init charuco --board B.yaml --calib-init m.yaml
    --out calib.yaml (a board session: --starts-out s.yaml, then --calib-init s.yaml in the room); --print-board b.png;
    onto the robot at the pose it reports: vbm-calibrate --source cameras --calib-init m.yaml --align-robot --out c.yaml
    """
    flags = {"calib.method": method, "cameras.n_frames": frames, "calib.init.min_frames": min_frames}
    flags |= {"calib.objects.file": calib_objects, "zenoh.endpoint": endpoint}
    flags[f"calib.init.prior_sigma.{prior_key(init)}"] = prior_sigma
    if board is not None:
        flags["calib.init.board"] = load_board(board).model_dump(mode="json")
    cfg, job = _settings(config, flags, dump_config, init, rounds, compare, out, json_out, plot)
    if print_board is not None:
        _print_board(cfg.calib.init.board, print_board, dpi)
        return
    poses = tuple(parse_robot_pose(p) for p in robot_pose or ())
    job = replace(job, allow_missing=allow_missing, align=align_robot, robot_poses=poses)
    inputs = {"mcap_file": mcap_file, "episode": episode, "config": config, "timeout": timeout, "perturb": perturb}
    inputs |= {"camera_names": _camera_names(camera_names), "starts_out": starts_out}
    _by_source(source, cfg, job, init, mocap, truth, seed, compare, inputs)


def _print_board(spec, path: Path, dpi: float) -> None:
    """``--print-board``: the board as a PNG at ``dpi``; says its printed size."""
    import cv2

    from vbm.calib.charuco import board_image

    check_writable(path, "--print-board")
    img = board_image(spec, dpi)
    if not cv2.imwrite(str(path), img):
        raise ValueError(f"--print-board {path}: could not write a PNG there")
    w, h = spec.size
    typer.echo(
        f"wrote {path}: {img.shape[1]} x {img.shape[0]} px at {dpi:g} dpi, board {w * 100:g} x {h * 100:g} cm "
        f"({spec.squares[0]} x {spec.squares[1]} squares of {spec.square * 1000:g} mm, {spec.dictionary}); print at "
        "100 % and measure a square"
    )


def _camera_names(text: str | None) -> list[str] | None:
    """``--cameras cam0,cam1`` -> the names (each a zenoh key chunk); None: not given."""
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError(f"--cameras must name cameras, e.g. cam0,cam1, got {text!r}")
    for n in names:
        check_chunk(n, "--cameras name")
    return names


def _by_source(source: str, cfg: Config, job: Job, init, mocap, truth, seed, compare, inputs: dict) -> None:
    """The source's own path: a recording, the cameras on the network, or a registered (simulated) rig."""
    n_frames = cfg.cameras.n_frames
    if inputs["starts_out"] is not None:
        if source != "cameras" or init != "charuco":
            raise ValueError("--starts-out is for a board session: --source cameras --init charuco")
        check_writable(inputs["starts_out"], "--starts-out")
    _check_align(source, job)
    if source == "mcap":
        args = (inputs["mcap_file"], init, mocap, n_frames, inputs["episode"], cfg.calib.init.min_frames)
        _calibrate_recording(*args, job, truth)
    elif source == "cameras":
        args = (mocap, n_frames, inputs["config"], cfg.zenoh.endpoint, inputs["timeout"], truth, job)
        if init == "charuco":
            _calibrate_cameras_charuco(*args, inputs["camera_names"], inputs["starts_out"])
        elif init == "mocap":
            _calibrate_cameras(*args)
        else:
            raise ValueError(f"--init must be 'mocap' or 'charuco', got {init!r}")
    else:
        if truth is not None:
            raise ValueError(
                f"--truth is for --source cameras or mcap; --source {source} reports the error against the rig's "
                "own true poses"
            )
        _calibrate_sim(source, seed, parse_perturb(inputs["perturb"]), init, mocap, n_frames, compare, job)


def _check_align(source: str, job: Job) -> None:
    """``--robot-pose`` / ``--align-robot`` make sense together, one pose per capture."""
    if job.robot_poses and not job.align:
        raise ValueError("--robot-pose is for --align-robot")
    if not job.align:
        return
    if len(job.robot_poses) > 1 and source in ("cameras", "mcap"):
        raise ValueError(
            f"--robot-pose: {len(job.robot_poses)} poses for one capture of the rig; give the pose the robot is at"
        )
    if source == "mcap" and not job.robot_poses:
        raise ValueError("--align-robot with --source mcap needs the robot's pose: --robot-pose x,y,yaw (m, m, deg)")


def _live_capture(cams, frames, config, endpoint, timeout, job: Job, pose: bool = True):
    """The cameras' averaged views over the network (registry kind ``live_views``) -> (what came, the usable
    views, the messages, the job): with ``--align-robot`` and no ``--robot-pose`` (and ``pose``), the capture also
    keeps the pose the robot reported meanwhile and the job takes it (:func:`_live_robot_pose`)."""
    from vbm.mapping.pipeline import usable_views

    capture = registry.factory("live_views", "cameras")
    ask = {"robot_pose": True} if pose and job.align and not job.robot_poses else {}
    got = capture(cams, frames, config=config, endpoint=endpoint, timeout_s=timeout, **ask)
    views, msgs = usable_views(got.views, job.undistort)
    msgs = list(got.warnings) + msgs
    return got, views, msgs, (_live_robot_pose(got, job, msgs) if ask else job)


def _live_robot_pose(got, job: Job, msgs: list[str]) -> Job:
    """``--source cameras --align-robot`` without ``--robot-pose``: the pose the robot reported on its pose key
    during the capture (``LiveViews.robot_pose``); none is a one-line error saying how to give it."""
    if not job.align or job.robot_poses:
        return job
    if got.robot_pose is None:
        why = next((w for w in got.warnings if "robot pose" in w), "no robot pose received")
        raise ValueError(f"--align-robot: {why}; start the robot or give its pose: --robot-pose x,y,yaw (m, m, deg)")
    x, y, yaw = got.robot_pose
    msgs.append(f"--align-robot: the robot reports x {x:.3f} y {y:.3f} m, yaw {math.degrees(yaw):.1f} deg")
    return replace(job, robot_poses=(got.robot_pose,))


def _settings(config, flags: dict, dump: bool, init, rounds, compare, out, json_out, plot) -> tuple[Config, Job]:
    """The config tree (``config`` with the flags on top, dotted keys; ``dump``: print it and exit 0) and the Job.

    Runs before any capture or refinement: bad flags, a bad tree, an unwritable ``--out`` or bad calibration
    objects end the command here (one line).
    """
    if flags["calib.method"] is not None:
        check_method(flags["calib.method"])  # the message names --method
    key = f"calib.init.prior_sigma.{prior_key(init)}"
    if flags[key] is not None:
        flags = {**flags, key: parse_prior_sigma(flags[key])}
    cfg = effective_config(config, flags, dump)
    logging.basicConfig(level=logging.ERROR)
    check_writable(out, "--out")  # before any capture or ICP
    calib = cfg.calib
    objects = load_objects(calib.objects.file) if calib.objects.file is not None else None
    if objects and calib.method != "posegraph" and not compare:
        raise ValueError(f"--calib-objects needs --method posegraph (got {calib.method})")
    return cfg, Job(calib, init, rounds, objects, out, json_out, plot, undistort=cfg.mapping.undistort)


def _calibrate_sim(source: str, seed: int, pert, init: str, mocap, frames: int, compare: bool, job: Job) -> None:
    """``--source sim`` (or another ``calib_source``): the rig's views, each method's refinement and its errors
    against the true poses; the tables, the calib file (of the best method with ``--compare``), JSON, plot."""
    simulate = calib_source(source)
    t_start = time.perf_counter()
    methods = list(METHODS) if compare else [job.method]
    sim = simulate(seed, frames, calib_objects=job.objects, progress=True)
    reports, results = {}, {}
    for m in methods:
        init_poses, results[m], reports[m] = _sim_report(sim, seed, pert, init, mocap, job.with_method(m))
    best = methods[0] if not compare else min(methods, key=lambda k: reports[k]["translation_error_m"]["max"])
    rep, res = reports[best], results[best]
    alignment = None
    if job.align:
        alignment = align_result(res, _sim_captures(sim, job, frames), job, rep, sim.rig.true_poses).to_dict()
        rep.update(error_summary(res.extrinsics, sim.rig.true_poses))
    rep["time_s"]["total"] = time.perf_counter() - t_start
    _print_reports(reports, results, rep, init_poses, sim.rig.true_poses)
    if job.out is not None:
        from vbm.calib.calibfile import save_calib

        src = calib_file_source(rep["method"])
        save_calib(job.out, calib_cameras(res, sim.rig.intrinsics), source=src, alignment=alignment)
        typer.echo(f"wrote {job.out}")
    meta = {"seed": seed, "perturb": list(pert), "prior_sigma": list(job.prior_sigma), "init": init, "frames": frames}
    write_json(job.json_out, _sim_summary(rep, reports, best if compare else None, {**meta, "source": source}))
    if job.plot is not None:
        from vbm.common.workspace import DEFAULT_WORKSPACE

        ini = rep["initial"]
        overlay_plot(
            job.plot,
            sim.views,
            init_poses,
            res.extrinsics,
            DEFAULT_WORKSPACE,
            f"seed {seed}: {rep['method']}, max error {rep['translation_error_m']['max'] * 100:.1f} cm / "
            f"{rep['rotation_error_deg']['max']:.2f} deg (initial {ini['translation_error_m']['max'] * 100:.1f} cm / "
            f"{ini['rotation_error_deg']['max']:.1f} deg)",
        )
        typer.echo(f"wrote {job.plot}")


def _sim_captures(sim, job: Job, frames: int) -> list[Capture]:
    """``--align-robot`` on a simulated rig: its views with the robot at the scene's pose, and with each
    ``--robot-pose`` the robot moved there (the source renders the room again: ``views_at``)."""
    captures = [Capture(tuple(float(v) for v in sim.scene.robot), usable_views(sim.views, job.undistort)[0])]
    for pose in job.robot_poses:
        if not hasattr(sim, "views_at"):
            raise ValueError("--robot-pose: this rig cannot move the robot; --align-robot uses the scene's pose")
        views = sim.views_at(pose, frames)
        captures.append(Capture(tuple(pose), usable_views(views, job.undistort)[0]))
    return captures


def _sim_report(sim, seed: int, pert, init: str, mocap, job: Job):
    """One method on the simulated rig -> (initial poses, RefineResult, report: errors against the truth,
    residuals, convergence, history, warnings, timings, the pose graph's quality)."""
    init_poses, res, times = run_sim_calibration(sim, seed, pert, init, mocap, job)
    truth = sim.rig.true_poses
    resid = {c: r.residual_m for c, r in res.cameras.items()}
    rep = {
        "method": job.method,
        "missing_cameras": sorted((c for c in sim.rig.ids if c not in res.cameras), key=_cam_order),
        **error_summary(res.extrinsics, truth),
        "initial": {k: v for k, v in error_summary(init_poses, truth).items() if k != "per_camera"},
        "residual_m": residual_summary(resid),
        "converged": {c: r.converged for c, r in res.cameras.items()},
        "history": res.history,
        "warnings": res.warnings,
        "time_s": {"calibration": times["init"] + times["icp"], **times},
    }
    if res.quality:
        rep["quality"] = res.quality
    return init_poses, res, rep


def _print_reports(reports: dict, results: dict, rep: dict, init_poses: dict, truth: dict) -> None:
    """The chosen report's warnings, a table per camera per method, then one line per method (and the start)."""
    for w in rep["warnings"]:
        typer.echo(f"warning: {w}", err=True)
    for m, res in results.items():
        typer.echo(f"{m}, per camera:")
        for line in camera_table(res, init_poses, truth):
            typer.echo("  " + line)
    typer.echo(
        f"{'method':9s} {'trans max/mean (cm)':>20s} {'rot max/mean (deg)':>20s} {'residual (mm)':>14s} {'ICP s':>7s}"
        f" {'1-sigma max (cm)':>16s}"
    )
    ini = rep["initial"]
    typer.echo(
        f"{'initial':9s} {ini['translation_error_m']['max'] * 100:9.2f} /"
        f"{ini['translation_error_m']['mean'] * 100:6.2f}"
        f"     {ini['rotation_error_deg']['max']:9.3f} /{ini['rotation_error_deg']['mean']:6.3f}"
    )
    for m, r in reports.items():
        sig = f"{r['quality']['sigma_translation_max_cm']:16.2f}" if "quality" in r else f"{'-':>16s}"
        typer.echo(
            f"{m:9s} {r['translation_error_m']['max'] * 100:9.2f} /{r['translation_error_m']['mean'] * 100:6.2f}"
            f"     {r['rotation_error_deg']['max']:9.3f} /{r['rotation_error_deg']['mean']:6.3f}"
            f" {r['residual_m']['mean'] * 1000:14.1f} {r['time_s']['icp']:7.1f} {sig}"
        )


def _sim_summary(rep: dict, reports: dict, best: str | None, meta: dict) -> dict:
    """The JSON summary: the chosen report; with ``--compare`` (``best`` given) each method's errors, residuals,
    timings and quality, and the best method as ``default``; then ``meta`` (seed, perturb, prior sigma, ...)."""
    summary = dict(rep)
    if best is not None:
        summary["comparison"] = {
            m: {
                k: r[k]
                for k in ("translation_error_m", "rotation_error_deg", "residual_m", "time_s", "quality")
                if k in r
            }
            for m, r in reports.items()
        }
        summary["default"] = best
    summary.update(meta)
    return summary


def _calibrate_recording(path, init, mocap, frames, episode, min_frames, job: Job, truth_file=None) -> None:
    """``--source mcap FILE``: the recorded frames, the recorded (or mocap) poses as the start, ICP; errors against
    ``--truth`` when given.

    Every camera of the start file and of the recording (frames or calibration records, any episode) must get a
    view, unless ``job.allow_missing``; so must the cameras after the cut of a recording cut inside the episode's
    frames, which only a start file can name (without one such a recording is refused).
    """
    from vbm.mapping.pipeline import usable_views

    if path is None:
        raise ValueError("--source mcap needs the recording: vbm-calibrate --source mcap FILE.mcap ...")
    if init == "charuco":
        raise ValueError("--init charuco needs board images, which a recording does not hold; use --init mocap")
    t0 = time.perf_counter()
    given = None
    if mocap is not None:
        given = {c: k.T_world_camera for c, k in load_calib(mocap, need_intrinsics=False).items()}
    truth = load_truth(truth_file)
    missing: dict[str, str] = {}
    cut: list[str] = []
    views_from_recording = registry.factory("recorded_views", "mcap")
    views, rec_poses, msgs = views_from_recording(
        path, frames, episode, list(given or ()), min_frames=min_frames, missing=missing, cut=cut
    )
    if len(views) < 2:
        for w in msgs:
            typer.echo(f"warning: {w}", err=True)
        why = missing_text(missing, cut[0] if cut and given is None else None)
        raise CalibrationError(
            f"{path}: {len(views)} camera(s) with a trustworthy view, calibration needs two"
            + (f"; {why}" if why else "")
        )
    read = views
    views, more = usable_views(views, job.undistort)
    msgs += more
    left_out(read, views, missing)
    start = rec_poses if given is None else {c: T for c, T in given.items() if c not in missing}
    summary = {"source": "mcap", "recording": str(path), "missing_cameras": []}
    if truth_file is not None:
        summary["truth"] = str(truth_file)
    times = {"read_average": time.perf_counter() - t0}
    unknown = cut[0] if cut and given is None else None  # a start file names every camera the cut may hide
    _refine_and_write(
        views, start, msgs, summary, times, Path(path).name, job, truth, list(given or ()), missing, unknown
    )


def _calibrate_cameras(calib_init, frames, config, endpoint, timeout, truth_file, job: Job) -> None:
    """``--source cameras``: averaged views of the cameras on the network, the initial poses of
    ``--calib-init`` (a camera whose entry states ``start_information``, a board session's, keeps it as its prior;
    the others ``--prior-sigma``), ICP; errors against ``--truth`` when given (the simulated rig writes it).

    ``config``: the ``--config`` file (the live views read its zenoh section), ``endpoint``: the tree's
    zenoh.endpoint (``--endpoint`` applied).
    """

    if calib_init is None:
        raise ValueError(
            "--source cameras needs the initial poses: --calib-init INIT.yaml (mocap, tape measure or board; "
            "intrinsics optional)"
        )
    init = load_calib(calib_init, need_intrinsics=False)
    priors = {c: i for c, k in init.items() if (i := start_information(c, k, calib_init)) is not None}
    job = replace(job, priors=priors or None)  # a board session's starts: each camera's own prior
    truth = load_truth(truth_file)
    got, views, msgs, job = _live_capture(list(init), frames, config, endpoint, timeout, job)
    reported = {v.camera_id: v.intrinsics for v in got.views}  # as the camera sent them (distortion included)
    missing: dict[str, str] = {}
    left_out(got.views, views, missing)
    for c in init:
        if c not in missing and c not in {v.camera_id for v in got.views}:
            missing[c] = "gave no view"
    for v in views:
        given = init[v.camera_id].intrinsics
        if given is not None and given != reported[v.camera_id]:
            msgs.append(
                f"{v.camera_id}: the camera reports intrinsics {reported[v.camera_id].to_dict()}, --calib-init says "
                f"{given.to_dict()}; using the camera's"
            )
    start = {c: k.T_world_camera for c, k in init.items()}
    summary = {"source": "cameras", "calib_init": str(calib_init), "cameras": list(init), "missing_cameras": []}
    if truth_file is not None:
        summary["truth"] = str(truth_file)
    _refine_and_write(views, start, msgs, summary, dict(got.time_s), "cameras", job, truth, list(init), missing)


def _calibrate_cameras_charuco(
    calib_init, frames, config, endpoint, timeout, truth_file, job: Job, names, starts_out=None
) -> None:
    """``--source cameras --init charuco``: averaged views of the cameras on the network; each colour view is
    searched for the board (``calib.init.board``, ``--board``), PnP (lens distortion undone) gives its start and
    that start's information (its prior in the pose graph); a camera that does not see the board is named and
    starts from ``--calib-init`` when that file has it (with the prior the file states, else
    ``calib.init.prior_sigma.mocap``); then the refinement. ``starts_out``: write the starts (each camera's
    ``start_information``) there instead and stop: a board session, refined later on the furnished room.

    ``names``: the cameras to calibrate (``--cameras``; default: those of ``--calib-init``, else cam0..cam7).
    """
    fallback = load_calib(calib_init, need_intrinsics=False) if calib_init is not None else {}
    cams = names or list(fallback) or [f"cam{i}" for i in range(8)]
    truth = load_truth(truth_file)
    spec = job.calib.init.board
    got, views, msgs, job = _live_capture(cams, frames, config, endpoint, timeout, job, pose=starts_out is None)
    missing: dict[str, str] = {}
    left_out(got.views, views, missing)
    gray = {v.camera_id: _gray(v.rgb) for v in views}
    start, priors, board_report, cmsgs = _board_starts(gray, {v.camera_id: v.intrinsics for v in views}, job,
                                                       fallback, calib_init)  # fmt: skip
    if not start:
        raise ValueError(
            f"--init charuco: no camera sees the board ({'; '.join(cmsgs)}); check --board (squares, sizes, "
            "dictionary) against the printed one, or give --calib-init for a start"
        )
    msgs += cmsgs
    if starts_out is not None:
        _write_starts(starts_out, start, priors, fallback, {v.camera_id: v.intrinsics for v in got.views}, msgs, truth)
        return
    job = replace(job, init="mocap", priors=priors)  # the board's cameras: their own prior; the others: mocap's
    summary = {"source": "cameras", "init": "charuco", "board": spec.model_dump(mode="json"), "cameras": cams}
    summary["board_seen"] = {c: {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}
                             for c, r in board_report.items()}  # fmt: skip
    summary["missing_cameras"] = []
    if calib_init is not None:
        summary["calib_init"] = str(calib_init)
    if truth_file is not None:
        summary["truth"] = str(truth_file)
    _refine_and_write(views, start, msgs, summary, dict(got.time_s), "cameras", job, truth, cams, missing)


def _board_starts(gray: dict, intrinsics: dict, job: Job, fallback: dict, calib_init):
    """The board's start per camera that sees it (PnP, with its information), fused with the start the
    ``--calib-init`` file states for it (a previous board session's); a camera that does not see it starts from
    ``fallback`` (``--calib-init``) with the information that file states, if any.

    Returns:
        (start {camera: T_world_camera}, priors {camera: 6 x 6 information}, board report, messages)
    """
    spec, info = job.calib.init.board, {}
    try:
        start, report, msgs = charuco_init(gray, intrinsics, spec, info, job.calib.init.px_sigma)
    except CharucoError:
        start, report, msgs = {}, {}, [f"no camera located the ChArUco board ({', '.join(gray)})"]
    for c in sorted(set(gray) & set(fallback), key=_cam_order):
        before = start_information(c, fallback[c], calib_init)
        if c in start and before is not None:  # a board seen before too: both placements count
            start[c], info[c] = fuse_starts([(fallback[c].T_world_camera, before), (start[c], info[c])])
        elif c not in start:
            start[c] = fallback[c].T_world_camera
            if before is not None:
                info[c] = before
            msgs.append(f"{c}: starts from --calib-init {calib_init} (it does not see the board)")
    return start, info, report, msgs


def _write_starts(path: Path, start: dict, priors: dict, fallback: dict, intr: dict, msgs: list, truth) -> None:
    """``--starts-out``: every camera's start (``fallback``'s for the cameras with no view) and, where known, its
    ``start_information`` and ``start_sigma`` (largest 1-sigma) as a calib file; one line per camera."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.calib.icp import pose_error

    for w in msgs:
        typer.echo(f"warning: {w}", err=True)
    out = {c: replace(k, extra={}) for c, k in fallback.items() if c not in start}
    for c in sorted(start, key=_cam_order):
        extra, line = {}, f"{c:8s}"
        if c in priors:
            st, sr = prior_sigma_axes(priors[c])
            extra["start_information"] = [[float(f"{x:.6g}") for x in row] for row in priors[c]]
            extra["start_sigma"] = {"translation_cm": round(st * 100, 3), "rotation_deg": round(sr, 4)}
            line += f" 1-sigma {st * 100:5.2f} cm {sr:5.3f} deg"
        else:
            line += " (no board: the --calib-init start)"
        if truth is not None and c in truth:
            a, b = pose_error(start[c], truth[c])
            line += f"  error {a * 100:5.2f} cm {b:5.3f} deg"
        typer.echo(line)
        out[c] = CameraCalib(intr.get(c), start[c], extra=extra)
    save_calib(path, out, source="charuco")
    typer.echo(f"wrote {path}: the board's starts of {len(priors)} camera(s) (--calib-init for the next step)")


def _gray(rgb) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W) uint8 grey (what the board detector reads)."""
    import cv2

    return cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


def _refine_and_write(
    views, start, msgs, summary, times, title, job: Job, truth=None, expected=(), missing=None, unknown=None
):
    """Refine ``views`` from ``start``; print a table per camera, write the calib file, JSON and plot.

    ``expected``: cameras that must be calibrated (the start file's); ``missing``: camera -> why, of those already
    left out (more are added: no initial pose, too little depth, not refined); ``unknown``: why cameras nobody can
    name may be missing (a cut recording). Any of them refuses the run (one line naming them) unless
    ``job.allow_missing``; ``summary["missing_cameras"]`` names them either way.
    """
    from vbm.calib.calibfile import save_calib
    from vbm.common.workspace import DEFAULT_WORKSPACE

    method, out, json_out, plot = job.method, job.out, job.json_out, job.plot
    missing = {} if missing is None else missing
    check_method(method)
    if not any(v.camera_id in start for v in views):
        raise ValueError(f"{title}: no camera with a view has an initial pose (record T_world_camera or --calib-init)")
    given = views
    try:  # the reasons cameras were left out come before any refusal
        views = screen_views(views, start, msgs)
    finally:
        for w in msgs:
            typer.echo(f"warning: {w}", err=True)
    left_out(given, views, missing, start)
    kept = {v.camera_id for v in views}
    for c in expected:
        if c not in kept and c not in missing:
            missing[c] = "no view"
    summary["missing_cameras"] = sorted(missing, key=_cam_order)
    if unknown:
        summary["recording_cut"] = unknown
    label = title if summary.get("source") == "mcap" else f"--source {summary.get('source')}"
    check_missing(label, missing, len(kept), job, unknown)
    if truth is not None and not kept & set(truth):
        raise ValueError(
            f"--truth names none of the cameras calibrated here ({', '.join(sorted(kept, key=_cam_order))}; "
            f"it has {', '.join(sorted(truth, key=_cam_order))})"
        )
    t0 = time.perf_counter()
    res = job.refine(views, start)
    unrefined = {c: "not refined" for c in sorted(kept - set(res.cameras), key=_cam_order)}
    if unrefined:
        missing.update(unrefined)
        summary["missing_cameras"] = sorted(missing, key=_cam_order)
        check_missing(label, unrefined, len(res.cameras), job)
    msgs += res.warnings
    for w in res.warnings:
        typer.echo(f"warning: {w}", err=True)
    if job.align:
        align_result(res, [Capture(job.robot_poses[0], views)], job, summary, truth)
    resid = {c: r.residual_m for c, r in res.cameras.items()}
    for line in camera_table(res, start, truth):
        typer.echo(line)
    intr = {v.camera_id: v.camera_intrinsics or v.intrinsics for v in views}  # the camera's own (with its lens)
    if out is not None:
        save_calib(out, calib_cameras(res, intr), calib_file_source(method), alignment=summary.get("alignment"))
        typer.echo(f"wrote {out}")
    times.update({"icp": res.time_s, "refine": time.perf_counter() - t0})
    times["total"] = sum(v for k, v in times.items() if k != "refine")
    summary.update(
        {
            "method": method,
            "frames_kept": {v.camera_id: int(v.n_frames) for v in views},
            "residual_m": residual_summary(resid),
            "converged": {c: r.converged for c, r in res.cameras.items()},
            "history": res.history,
            "warnings": msgs,
            "time_s": times,
        }
    )
    if res.quality:
        summary["quality"] = res.quality
    if truth is not None:
        _truth_report(summary, res, start, truth)
    write_json(json_out, summary)
    if plot is not None:
        overlay_plot(plot, views, start, res.extrinsics, DEFAULT_WORKSPACE, f"{title}: {method}")
        typer.echo(f"wrote {plot}")


def _truth_report(summary: dict, res, start: dict, truth: dict) -> None:
    """The error against known poses (``--truth``), before and after, into ``summary`` and printed."""
    known = {c: T for c, T in truth.items() if c in res.extrinsics}
    if not known:
        return
    summary.update(error_summary({c: res.extrinsics[c] for c in known}, known))
    summary["initial"] = {
        k: v for k, v in error_summary({c: start[c] for c in known}, known).items() if k != "per_camera"
    }
    typer.echo(
        f"error against the truth: {summary['translation_error_m']['max'] * 100:.2f} cm / "
        f"{summary['rotation_error_deg']['max']:.2f} deg max (initial "
        f"{summary['initial']['translation_error_m']['max'] * 100:.2f} cm / "
        f"{summary['initial']['rotation_error_deg']['max']:.2f} deg)"
    )


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-calibrate")


if __name__ == "__main__":
    main()
