"""``vbm-eval mapping``: the camera path on the simulated rig against the simulator's analytic ortho image."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, fail, friendly, write_json
from vbm.sim.world.config import sim_config


def register(app: typer.Typer) -> None:
    app.command("mapping")(friendly(mapping_cmd))


def _fmt(r: dict) -> str:
    return (
        f"height RMSE {r['height_rmse_m'] * 100:5.2f} cm"
        f" (truth-occupied {r['height_rmse_truth_occupied_m'] * 100:5.2f})"
        f"  IoU {r['occupancy_iou']:.3f}  colour err {r['colour_error']:5.1f}  known {r['known_fraction']:.3f}"
    )


def mapping_cmd(
    seed: Annotated[int, typer.Option(help="first scene seed (also the noise seed)")] = 0,
    scenes: Annotated[int, typer.Option(min=1, help="number of scenes (seeds seed, seed+1, ...)")] = 1,
    frames: Annotated[int | None, typer.Option(min=1, help="cameras.n_frames: frames averaged per view (50)")] = None,
    extrinsics: Annotated[
        str, typer.Option(help="refined (mocap + --method), charuco (ChArUco + --method), mocap, or truth")
    ] = "refined",
    perturb: Annotated[str, typer.Option(help="simulated mocap error: metres,degrees")] = "0.05,3",
    method: Annotated[
        str | None,
        typer.Option(help="calib.method: the refinement, posegraph (joint), open3d or kiss (one camera at a time)"),
    ] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: truth vs map (RGB, height, error) of the first scene")] = None,
    robot_stamp: Annotated[
        bool, typer.Option(help="draw the robot's own model into the map at its known pose (see README)")
    ] = False,
    stage1: Annotated[
        str | None,
        typer.Option(help="also run stage 1 on both maps: 'shipped' or a checkpoint path; reports the IoU drop"),
    ] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
) -> None:
    """Build the ortho map from the simulated 8-camera rig and compare it with the analytic truth.

    Example: vbm-eval mapping --seed 0 --json out/mapping.json --plot out/mapping.png

    The tree (--config) gives the scene family (scene), the camera path's parameters (mapping), the frames per
    view (cameras.n_frames), the refinement (calib.method) and its priors (calib.init.prior_sigma).
    """
    tree, scene_cfg = sim_config(config, dump_config, {"cameras.n_frames": frames, "calib.method": method})
    frames, method, mp = tree.cameras.n_frames, tree.calib.method, tree.mapping
    from vbm.calib.cli import error_summary, parse_perturb
    from vbm.calib.posegraph import CalibrationError
    from vbm.calib.refine import check_method, refine
    from vbm.mapping.evaluate import compare_maps
    from vbm.mapping.pipeline import MappingError, build_map, usable_views
    from vbm.sim.rig.mapper import robot_mask, simulate_views
    from vbm.sim.world.bullet import SimWorld

    if extrinsics not in ("refined", "charuco", "mocap", "truth"):
        fail(f"--extrinsics must be refined, charuco, mocap or truth, got {extrinsics!r}")
    try:
        pert = parse_perturb(perturb)
        check_method(method)
    except ValueError as exc:
        fail(str(exc))
    pol = None
    if stage1 is not None:
        from vbm.policy.model import Stage1Policy

        try:
            pol = Stage1Policy.load(None if stage1 == "shipped" else Path(stage1))
        except (FileNotFoundError, ValueError, RuntimeError) as exc:
            fail(f"--stage1: {exc}")
    records = []
    with SimWorld() as world:
        for s in range(seed, seed + scenes):
            t0 = time.perf_counter()
            sim = simulate_views(s, frames, scene_cfg=scene_cfg, average=mp.average, world=world)
            times = dict(sim.time_s)
            try:
                views, warns = usable_views(sim.views, mp.undistort)
            except MappingError as exc:
                fail(str(exc))
            truth_poses = sim.rig.true_poses
            calib_err = None
            if extrinsics == "truth":
                ext = truth_poses
            else:
                if extrinsics == "charuco":
                    from vbm.calib.charuco import charuco_init_sim

                    ext, cmsgs, _, _ = charuco_init_sim(sim, s)
                    warns += cmsgs
                else:
                    ext = sim.rig.mocap_poses(*pert, seed=s)
                if extrinsics in ("refined", "charuco"):
                    prior = getattr(tree.calib.init.prior_sigma, "charuco" if extrinsics == "charuco" else "mocap")
                    try:
                        res = refine(views, ext, method, prior_sigma=prior, ws=sim.truth.workspace)
                    except CalibrationError as exc:  # the map is then made from the start poses, and says so
                        warns.append(f"calibration refused, map from the start poses: {exc}")
                    else:
                        ext = res.extrinsics
                        times["calibrate"] = res.time_s
                        warns += res.warnings
                calib_err = error_summary(ext, truth_poses)
                calib_err.pop("per_camera")
            mr = build_map(views, ext, sim.truth.workspace, mp.fusion, mp.project, mp.undistort)
            if robot_stamp:
                from vbm.sim.rig.mapper import stamp_robot

                ts = time.perf_counter()
                mr.ortho, mr.info["robot_cells_stamped"] = stamp_robot(mr.ortho, world)
                mr.time_s["robot_stamp"] = time.perf_counter() - ts
            times.update(mr.time_s)
            times["map_from_views"] = mr.time_s["map_total"]
            times["total"] = time.perf_counter() - t0
            ws = sim.truth.workspace
            rob = robot_mask(ws, sim.scene.robot, 0.9)
            full = compare_maps(mr.ortho, sim.truth)
            static = compare_maps(mr.ortho, sim.truth, region=~rob)
            robot = compare_maps(mr.ortho, sim.truth, region=rob)
            rec = {
                "seed": s,
                **{k: full[k] for k in ("height_rmse_m", "occupancy_iou", "colour_error")},
                "full": full,
                "static": static,
                "robot": robot,
                "calibration_error": calib_err,
                "time_s": times,
                "info": {k: v for k, v in mr.info.items()},
                "warnings": warns,
            }
            if pol is not None:
                rec["stage1"] = _stage1_drop(pol, sim, mr.ortho)
                d1 = rec["stage1"]
                typer.echo(
                    f"seed {s}  stage 1 IoU vs A_valid: analytic map {d1['iou_analytic']:.3f}, camera map "
                    f"{d1['iou_camera']:.3f} (drop {d1['iou_drop']:+.3f}); with the planner's checks "
                    f"{d1['checked_analytic']:.3f} / {d1['checked_camera']:.3f}"
                )
            records.append(rec)
            for w in warns:
                typer.echo(f"warning: seed {s}: {w}", err=True)
            typer.echo(f"seed {s}  full:   {_fmt(full)}")
            typer.echo(f"seed {s}  static: {_fmt(static)}   (robot disc excluded)")
            typer.echo(
                "        time: "
                + "  ".join(
                    f"{k} {times[k]:.2f}s"
                    for k in ("render", "frames_sim", "average", "calibrate", "fuse", "project", "map_from_views")
                    if k in times
                )
                + f"  (average per view {times['average_per_view'] * 1000:.0f} ms)"
            )
            if plot is not None and s == seed:
                _plot(plot, mr.ortho, sim.truth, f"seed {s}, extrinsics {extrinsics}: " + _fmt(full))
                typer.echo(f"wrote {plot}")

    def med(path):
        vals = [r for r in records]
        for k in path:
            vals = [v[k] for v in vals]
        return float(np.median(vals))

    summary = {
        "scenes": scenes,
        "seed": seed,
        "frames": frames,
        "extrinsics": extrinsics,
        "robot_stamp": robot_stamp,
        "method": method if extrinsics in ("refined", "charuco") else None,
        "height_rmse_m": med(["height_rmse_m"]),
        "occupancy_iou": med(["occupancy_iou"]),
        "colour_error": med(["colour_error"]),
        "static": {k: med(["static", k]) for k in ("height_rmse_m", "occupancy_iou", "colour_error")},
        "time_s": {k: med(["time_s", k]) for k in records[0]["time_s"]},
        "per_scene": records,
    }
    if pol is not None:
        keys = ("iou_analytic", "iou_camera", "iou_drop", "checked_analytic", "checked_camera", "checked_drop")
        keys += ("checked_recall_analytic", "checked_recall_camera")
        summary["stage1"] = {k: med(["stage1", k]) for k in keys}  # medians; the means as well:
        summary["stage1"]["mean"] = {k: float(np.mean([r["stage1"][k] for r in records])) for k in keys}
        summary["stage1"]["checkpoint"] = stage1
    if scenes > 1:
        typer.echo(
            f"median over {scenes} scenes: height RMSE {summary['height_rmse_m'] * 100:.2f} cm, IoU "
            f"{summary['occupancy_iou']:.3f}; static: {summary['static']['height_rmse_m'] * 100:.2f} cm, "
            f"{summary['static']['occupancy_iou']:.3f}; map from views {summary['time_s']['map_from_views']:.2f} s"
        )
    write_json(json_out, summary)


def _stage1_drop(pol, sim, est) -> dict:
    """Stage 1 IoU (threshold 0.5) against A_valid on the analytic map and on the camera-path map, each with
    the robot drawn in as the planner draws it (:func:`vbm.policy.robot.stamp_self`); and the same for the
    region the planner chooses from (``checked_*``: stage 1 then the planner's checks on that map,
    :func:`vbm.sim.studies.stage1_eval.checked_region`)."""
    from vbm.policy.robot import stamp_self
    from vbm.sim.studies.stage1_eval import checked_region
    from vbm.sim.world.oracle import a_valid

    target = a_valid(sim.scene, sim.truth.workspace)

    def iou(pred):
        union = (pred | target).sum()
        return float((pred & target).sum() / union) if union else 1.0

    def kept(pred):  # the share of the valid poses the region keeps
        return float((pred & target).sum() / target.sum()) if target.any() else 1.0

    r = sim.scene.robot
    (ma, pa), (mc, pc) = ((m, pol.predict(m, r)) for m in (stamp_self(sim.truth, r), stamp_self(est, r)))
    a, c = iou(pa >= 0.5), iou(pc >= 0.5)
    ra, rc = checked_region(pol, ma, r, pa), checked_region(pol, mc, r, pc)
    ca, cc = iou(ra), iou(rc)
    return {
        "checked_recall_analytic": kept(ra),
        "checked_recall_camera": kept(rc),
        "iou_analytic": a,
        "iou_camera": c,
        "iou_drop": a - c,
        "checked_analytic": ca,
        "checked_camera": cc,
        "checked_drop": ca - cc,
    }


def _plot(path: Path, est, truth, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ws = truth.workspace
    ext = [ws.x_min, ws.x_max, ws.y_min, ws.y_max]
    fig, ax = plt.subplots(2, 3, figsize=(15, 10))
    ax[0, 0].imshow(truth.rgb, extent=ext)
    ax[0, 0].set_title("truth (analytic) RGB")
    ax[0, 1].imshow(est.rgb, extent=ext)
    ax[0, 1].set_title("camera path RGB (unknown: black)")
    ax[0, 2].imshow(est.known, extent=ext, cmap="gray")
    ax[0, 2].set_title("known cells")
    vmax = max(float(truth.height.max()), 0.1)
    ax[1, 0].imshow(truth.height, extent=ext, vmin=0, vmax=vmax)
    ax[1, 0].set_title("truth height")
    im = ax[1, 1].imshow(est.height, extent=ext, vmin=0, vmax=vmax)
    ax[1, 1].set_title("map height")
    fig.colorbar(im, ax=ax[1, 1], fraction=0.046, label="m")
    err = np.where(est.known, est.height - truth.height, 0.0)
    im = ax[1, 2].imshow(err, extent=ext, cmap="bwr", vmin=-0.1, vmax=0.1)
    ax[1, 2].set_title("map - truth")
    fig.colorbar(im, ax=ax[1, 2], fraction=0.046, label="m")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
