"""Calibration benchmark: one-camera-at-a-time ICP (``open3d``) against the joint pose graph (``posegraph``)
on the same simulated views, and how often the pose graph's stated 2-sigma bound holds the true error.

    python -m vbm.sim.bench.calib --seeds 9000:9020 --frames 20 --json out/bench_calib.json
    python -m vbm.sim.bench.calib --seeds 0:5 --frames 20 --fit       # fit info_corr on training seeds
    python -m vbm.sim.bench.calib --calib-objects --no-baseline       # the room with 4 known boxes in it
    python -m vbm.sim.bench.calib --init charuco --no-baseline        # from the board's start

Every seed: a scene, the 8-camera rig, ``--frames`` frames averaged per view, mocap start poses (the true
poses moved by ``--perturb``: 5 cm in a random direction, 3 deg about a random axis, per camera). Both
methods run on the same views from the same start. Per seed the table shows the start error, each method's
final translation error (max / mean over the cameras), the pose graph's largest stated 1-sigma, its
coverage and the times.

``--calib-objects`` places the simulator's four calibration boxes (``vbm.sim.rig.mapper.SIM_CALIB_OBJECTS``)
in every room and anchors the graph on them (``vbm-calibrate --calib-objects``). ``--map`` (default) also
builds the static-scene map (robot disc excluded) from the refined extrinsics and compares it with the
analytic truth. The last line checks the goals: every camera within 1 cm / 0.3 deg, within 2 cm, within
0.5 cm / 0.15 deg; cameras the refinement made worse than their start; map IoU and height RMSE.

Coverage: per camera and per axis, the true error (translation x, y, z in the world frame; rotation about
the world x, y, z axes) lies within twice the stated 1-sigma. ``xy`` is the coverage of the two translation
axes along the floor, the ones the scene may leave unconstrained; ``3d`` is the share of cameras whose
translation error is inside the 95 % ellipsoid (Mahalanobis^2 <= 7.81).

``--fit``: neighbouring points' errors are not independent, so the pairs' information (one unit per
correspondence over the measured residual variance) is divided by a correlation factor ``info_corr``. On
the given (training) seeds each graph is solved again for every factor of a grid; the smallest one whose
per-axis 2-sigma coverage, in the world and relative to the rig, is >= 95 % on those seeds is printed.
(``--cov-corr``: state the covariance with another factor than the weights, the sandwich H^-1 M H^-1.)
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

app = typer.Typer(add_completion=False)

CHI2_3_95 = 7.815
MAP_FRAMES = 50  # frames per view of the map check (as vbm-run averages)
COVERAGE_KEYS = (
    "translation",
    "xy",
    "rotation",
    "3d",
    "relative_translation",
    "relative_xy",
    "relative_rotation",
    "relative_3d",
)
FIT_GRID = (3.0, 10.0, 20.0, 30.0, 50.0, 75.0, 100.0, 150.0, 200.0, 300.0, 500.0)


def parse_seeds(text: str) -> list[int]:
    """``9000:9020`` (end excluded) or ``1,5,7``."""
    try:
        if ":" in text:
            a, b = (int(x) for x in text.split(":"))
            return list(range(a, b))
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise typer.BadParameter(f"--seeds must be A:B or a comma list, got {text!r}") from None


def coverage_stats(graph, truth: dict) -> dict:
    """Coverage of the pose graph's 2-sigma bounds by the true errors: in the world frame (what the calib
    file states) and relative to the rig (the common rigid motion of all cameras removed from errors and
    covariance alike: the part the views measure, and the one ``info_corr`` scales)."""
    from vbm.calib.posegraph import axis_errors, gauge_projector, graph_covariance

    C = graph_covariance(graph)
    poses = [graph.poses[c] for c in graph.ids]
    e = np.concatenate([axis_errors(graph.poses[c], truth[c]) for c in graph.ids])
    M = gauge_projector(poses)
    out = {"n_cameras": len(graph.ids)}
    for name, err, cov in (("", e, C), ("relative_", M @ e, M @ C @ M.T)):
        E = err.reshape(-1, 6)
        S = np.sqrt(np.maximum(np.diag(cov), 1e-30)).reshape(-1, 6)
        z = np.abs(E / S)
        maha = [
            float(
                E[k, 3:] @ np.linalg.lstsq(cov[6 * k + 3 : 6 * k + 6, 6 * k + 3 : 6 * k + 6], E[k, 3:], rcond=None)[0]
            )
            for k in range(len(E))
        ]
        inside = z <= 2.0
        out.update(
            {
                name + "translation": float(inside[:, 3:].mean()),
                name + "xy": float(inside[:, 3:5].mean()),
                name + "rotation": float(inside[:, :3].mean()),
                name + "3d": float(np.mean(np.array(maha) <= CHI2_3_95)),
                name + "max_z_translation": float(z[:, 3:].max()),
                name + "max_z_rotation": float(z[:, :3].max()),
            }
        )
    return out


def _errors(ext: dict, truth: dict) -> dict:
    from vbm.calib.icp import pose_error

    e = [pose_error(ext[c], truth[c]) for c in truth if c in ext]
    t = [x[0] for x in e]
    r = [x[1] for x in e]
    return {"max_cm": max(t) * 100, "mean_cm": float(np.mean(t)) * 100, "rot_max_deg": max(r)}


@app.command()
def main(
    seeds: Annotated[str, typer.Option(help="scene seeds: A:B (B excluded) or a comma list")] = "9000:9020",
    frames: Annotated[int, typer.Option(min=1, help="frames averaged per view")] = 20,
    perturb: Annotated[str, typer.Option(help="mocap error per camera: metres,degrees")] = "0.05,3",
    prior_sigma: Annotated[
        str | None,
        typer.Option(help="the pose graph's start uncertainty: metres,degrees (default: that of --init)"),
    ] = None,
    init: Annotated[
        str, typer.Option(help="start poses: mocap (the truth perturbed by --perturb) or charuco")
    ] = "mocap",
    calib_objects: Annotated[
        bool, typer.Option(help="place the simulator's calibration boxes in the room and anchor the graph on them")
    ] = False,
    map_check: Annotated[
        bool, typer.Option("--map/--no-map", help="also build the static-scene map from the refined extrinsics")
    ] = True,
    info_corr: Annotated[float | None, typer.Option(help="weighting correlation factor (default: fitted)")] = None,
    cov_corr: Annotated[float | None, typer.Option(help="noise correlation factor (default: fitted)")] = None,
    baseline: Annotated[bool, typer.Option(help="also run one-camera-at-a-time ICP (open3d)")] = True,
    fit: Annotated[bool, typer.Option(help="fit info_corr on these (training) seeds")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
) -> None:
    """open3d ICP vs the pose graph per seed, and the pose graph's 2-sigma coverage (see module doc).

    Example: python -m vbm.sim.bench.calib --seeds 9000:9020 --frames 20 --json out/bench_calib.json
    """

    from vbm.calib.charuco import charuco_init_sim
    from vbm.calib.cli import parse_perturb
    from vbm.calib.icp import refine_extrinsics
    from vbm.calib.objects import model_points
    from vbm.calib.posegraph import refine_posegraph
    from vbm.calib.refine import PRIOR_SIGMA
    from vbm.common.cli import machine, write_json
    from vbm.common.config import ICPParams, PoseGraphParams
    from vbm.mapping.evaluate import compare_maps
    from vbm.mapping.pipeline import build_map, usable_views
    from vbm.sim.rig.mapper import SIM_CALIB_OBJECTS, robot_mask, simulate_views
    from vbm.sim.world.bullet import SimWorld

    if init not in PRIOR_SIGMA:
        raise typer.BadParameter(f"--init must be one of {', '.join(PRIOR_SIGMA)}, got {init!r}")
    seed_list = parse_seeds(seeds)
    pert = parse_perturb(perturb)
    psig = parse_perturb(prior_sigma) if prior_sigma is not None else PRIOR_SIGMA[init]
    objects = SIM_CALIB_OBJECTS if calib_objects else None
    model = model_points(list(objects)) if objects else None
    params = PoseGraphParams(prior_sigma=psig)
    if info_corr is not None:
        params = params.model_copy(update={"info_corr": info_corr})
    if cov_corr is not None:
        params = params.model_copy(update={"cov_corr": cov_corr})
    rows, graphs = [], []
    head = (
        f"{'seed':>6s} {'start':>6s} {'open3d max/mean':>16s} {'posegraph max/mean':>19s} {'1-sig max':>9s}"
        f" {'cov t':>6s} {'xy':>5s} {'rot':>5s} {'rel t':>6s} {'rel r':>5s} {'o3d s':>6s} {'pg s':>5s} warn"
    )
    typer.echo(head)
    logging.getLogger("vbm.calib").setLevel(logging.ERROR)  # warnings are counted in the table, not printed
    with SimWorld() as world:
        for seed in seed_list:
            t0 = time.perf_counter()
            sim = simulate_views(seed, frames, world=world, calib_objects=objects)
            t_sim = time.perf_counter() - t0
            views, _ = usable_views(sim.views)
            truth = sim.rig.true_poses
            if init == "charuco":
                start, _, _, _ = charuco_init_sim(sim, seed)
            else:
                start = sim.rig.mocap_poses(*pert, seed=seed)
            row = {"seed": seed, "initial": _errors(start, truth), "time_s": {"simulate": t_sim}}
            if baseline:
                t0 = time.perf_counter()
                ro = refine_extrinsics(views, start, params=ICPParams(method="open3d"))
                row["time_s"]["open3d"] = time.perf_counter() - t0
                row["open3d"] = _errors(ro.extrinsics, truth)
            t0 = time.perf_counter()
            rp = refine_posegraph(views, start, params=params, objects=model)
            row["time_s"]["posegraph"] = time.perf_counter() - t0
            row["posegraph"] = _errors(rp.extrinsics, truth)
            row["posegraph_cameras"] = _per_camera(rp.extrinsics, start, truth)
            if map_check:  # the room as the robot will work in it: calibration boxes taken away, 50 frames
                t0 = time.perf_counter()
                room = simulate_views(seed, MAP_FRAMES, world=world)
                mr = build_map(usable_views(room.views)[0], rp.extrinsics, room.truth.workspace)
                static = compare_maps(
                    mr.ortho, room.truth, region=~robot_mask(room.truth.workspace, room.scene.robot, 0.9)
                )
                row["time_s"]["map"] = time.perf_counter() - t0
                row["map_static"] = {k: static[k] for k in ("occupancy_iou", "height_rmse_m")}
            row["coverage"] = coverage_stats(rp.graph, truth)
            row["sigma_translation_max_cm"] = rp.quality["sigma_translation_max_cm"]
            row["pair_edges"] = rp.quality["pair_edges"]
            row["warnings"] = [w for w in rp.warnings]
            rows.append(row)
            graphs.append((rp.graph, truth))
            o = row.get("open3d")
            cv = row["coverage"]
            typer.echo(
                f"{seed:6d} {row['initial']['max_cm']:6.2f}"
                + (f" {o['max_cm']:8.2f} /{o['mean_cm']:5.2f}" if o else f" {'-':>16s}")
                + f" {row['posegraph']['max_cm']:10.2f} /{row['posegraph']['mean_cm']:5.2f}"
                f" {row['sigma_translation_max_cm']:9.2f} {cv['translation']:6.2f} {cv['xy']:5.2f}"
                f" {cv['rotation']:5.2f} {cv['relative_translation']:6.2f} {cv['relative_rotation']:5.2f}"
                + (f" {row['time_s']['open3d']:6.1f}" if o else f" {'-':>6s}")
                + f" {row['time_s']['posegraph']:5.1f} {len(row['warnings'])}"
            )
    summary = _summary(rows)
    typer.echo(
        f"all {len(rows)} seeds: posegraph max {summary['posegraph_max_cm']['max']:.2f} cm (median "
        f"{summary['posegraph_max_cm']['median']:.2f})"
        + (
            f", open3d max {summary['open3d_max_cm']['max']:.2f} cm (median {summary['open3d_max_cm']['median']:.2f})"
            if baseline
            else ""
        )
        + f"; 2-sigma coverage per axis: translation {summary['coverage']['translation']:.3f}"
        f" (x/y {summary['coverage']['xy']:.3f}), rotation {summary['coverage']['rotation']:.3f}, 3-D translation"
        f" {summary['coverage']['3d']:.3f}; relative to the rig: translation"
        f" {summary['coverage']['relative_translation']:.3f}, rotation {summary['coverage']['relative_rotation']:.3f}"
    )
    g = summary["goals"]
    typer.echo(
        f"goals: every camera within 1 cm / 0.3 deg on {g['seeds_within_1cm_0.3deg'] * 100:.0f} % of seeds, within"
        f" 2 cm on {g['seeds_within_2cm'] * 100:.0f} %, within 0.5 cm / 0.15 deg on"
        f" {g['seeds_within_0.5cm_0.15deg'] * 100:.0f} %; cameras worse than their start"
        f" {g['cameras_worse_than_start'] * 100:.1f} % (seeds with one: {g['seeds_with_a_camera_worse'] * 100:.0f} %)"
        + (
            f"; static map IoU min {g['map_iou_min']:.3f} (mean {g['map_iou_mean']:.3f}), height RMSE max"
            f" {g['map_height_rmse_cm_max']:.2f} cm; maps meeting both: {g['seeds_map_ok'] * 100:.0f} %"
            if "map_iou_min" in g
            else ""
        )
    )
    out = {
        "machine": machine(),
        "init": init,
        "calib_objects": [o.model_dump() for o in objects] if objects else None,
        "frames": frames,
        "perturb": list(pert),
        "prior_sigma": list(psig),
        "info_corr": params.info_corr,
        "cov_corr": params.cov_corr,
        "seeds": rows,
        "summary": summary,
    }
    if fit:
        out["fit"] = _fit(graphs, params)
    write_json(json_out, out)


def _pooled(stats: list[dict]) -> dict:
    n = np.array([s["n_cameras"] for s in stats])
    return {key: float(np.average([s[key] for s in stats], weights=n)) for key in COVERAGE_KEYS}


def _fit(graphs: list, params) -> dict:
    """The correlation factor on training graphs: each graph re-solved with every factor of a grid (the
    pairs' information divided by it, for the weights and the stated covariance alike); the smallest factor
    whose per-axis 2-sigma coverage, in the world and relative to the rig, is >= 95 % wins."""
    from vbm.calib.posegraph import reweight

    typer.echo(
        f"{'info_corr':>9s} {'cov t':>6s} {'xy':>5s} {'rot':>5s} {'rel t':>6s} {'rel xy':>6s} {'rel r':>6s}"
        f" {'max err cm':>10s} {'mean':>6s}"
    )
    table = []
    for k in FIT_GRID:
        gs = [(reweight(g, k, params), truth) for g, truth in graphs]
        errs = [_errors(g.poses, truth) for g, truth in gs]
        cov = _pooled([coverage_stats(g, truth) for g, truth in gs])
        ent = {
            "info_corr": k,
            **cov,
            "max_cm": max(e["max_cm"] for e in errs),
            "mean_cm": float(np.mean([e["mean_cm"] for e in errs])),
        }
        table.append(ent)
        typer.echo(
            f"{k:9.0f} {cov['translation']:6.3f} {cov['xy']:5.3f} {cov['rotation']:5.3f}"
            f" {cov['relative_translation']:6.3f} {cov['relative_xy']:6.3f} {cov['relative_rotation']:6.3f}"
            f" {ent['max_cm']:10.2f} {ent['mean_cm']:6.2f}"
        )
    keys = ("translation", "rotation", "relative_translation", "relative_rotation")
    ok = [t for t in table if min(t[k] for k in keys) >= 0.95]
    best = ok[0]["info_corr"] if ok else None
    typer.echo(
        f"fitted info_corr: {best} (smallest factor whose per-axis 2-sigma coverage, in the world and relative to"
        " the rig, is >= 0.95)"
    )
    return {"grid": table, "info_corr": best}


def _per_camera(ext: dict, start: dict, truth: dict) -> dict:
    """Per camera: error against the truth after and at the start (cm, deg)."""
    from vbm.calib.icp import pose_error

    out = {}
    for c in truth:
        if c in ext:
            (t1, r1), (t0, r0) = pose_error(ext[c], truth[c]), pose_error(start[c], truth[c])
            out[c] = {"cm": t1 * 100, "deg": r1, "start_cm": t0 * 100, "start_deg": r0}
    return out


def goals(rows: list[dict]) -> dict:
    """The issue's goals over the seeds: share of seeds whose every camera is within 1 cm / 0.3 deg, within
    2 cm, within 0.5 cm / 0.15 deg (a board's start), share of cameras made worse than their start (more
    than 1 mm or 0.01 deg), and the static map's IoU / height RMSE."""

    def all_within(r, cm, deg):
        return all(v["cm"] <= cm and v["deg"] <= deg for v in r["posegraph_cameras"].values())

    cams = [v for r in rows for v in r["posegraph_cameras"].values()]
    out = {
        "seeds_within_1cm_0.3deg": float(np.mean([all_within(r, 1.0, 0.3) for r in rows])),
        "seeds_within_2cm": float(np.mean([all_within(r, 2.0, 180.0) for r in rows])),
        "seeds_within_0.5cm_0.15deg": float(np.mean([all_within(r, 0.5, 0.15) for r in rows])),
        "cameras_worse_than_start": float(
            np.mean([v["cm"] > v["start_cm"] + 0.1 or v["deg"] > v["start_deg"] + 0.01 for v in cams])
        ),
        "seeds_with_a_camera_worse": float(
            np.mean(
                [
                    any(
                        v["cm"] > v["start_cm"] + 0.1 or v["deg"] > v["start_deg"] + 0.01
                        for v in r["posegraph_cameras"].values()
                    )
                    for r in rows
                ]
            )
        ),
    }
    if all("map_static" in r for r in rows):
        iou = [r["map_static"]["occupancy_iou"] for r in rows]
        rmse = [r["map_static"]["height_rmse_m"] * 100 for r in rows]
        out.update(
            {
                "map_iou_min": float(np.min(iou)),
                "map_iou_mean": float(np.mean(iou)),
                "map_height_rmse_cm_max": float(np.max(rmse)),
                "map_height_rmse_cm_mean": float(np.mean(rmse)),
                "seeds_map_ok": float(np.mean([a >= 0.95 and b <= 1.0 for a, b in zip(iou, rmse, strict=True)])),
            }
        )
    return out


def _summary(rows: list[dict]) -> dict:
    def stat(vals):
        return {"max": float(np.max(vals)), "median": float(np.median(vals)), "mean": float(np.mean(vals))}

    n = np.array([r["coverage"]["n_cameras"] for r in rows])
    out = {
        "seeds": len(rows),
        "initial_max_cm": stat([r["initial"]["max_cm"] for r in rows]),
        "posegraph_max_cm": stat([r["posegraph"]["max_cm"] for r in rows]),
        "posegraph_mean_cm": stat([r["posegraph"]["mean_cm"] for r in rows]),
        "posegraph_rot_max_deg": stat([r["posegraph"]["rot_max_deg"] for r in rows]),
        "coverage": {k: float(np.average([r["coverage"][k] for r in rows], weights=n)) for k in COVERAGE_KEYS},
        "time_s": {"posegraph": stat([r["time_s"]["posegraph"] for r in rows])},
        "goals": goals(rows),
    }
    if all("open3d" in r for r in rows):
        out["open3d_max_cm"] = stat([r["open3d"]["max_cm"] for r in rows])
        out["open3d_mean_cm"] = stat([r["open3d"]["mean_cm"] for r in rows])
        out["open3d_rot_max_deg"] = stat([r["open3d"]["rot_max_deg"] for r in rows])
        out["time_s"]["open3d"] = stat([r["time_s"]["open3d"] for r in rows])
        out["posegraph_better"] = int(sum(r["posegraph"]["max_cm"] < r["open3d"]["max_cm"] for r in rows))
    return out


if __name__ == "__main__":
    app()
