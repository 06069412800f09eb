"""What undoing the lens distortion buys: the camera path on a distorted simulated rig, ``mapping.undistort`` on / off.

``python -m vbm.sim.rig.lens_study --seeds 0 1 2 3 4 --k1 -0.05 --k2 0.06 --json out/lens.json``

Per room (scene seed): the 8-camera rig renders with the lens distortion (:mod:`vbm.sim.rig.render`: the ideal
pinhole render distorted by the inverse mapping), ``--frames`` frames per view are averaged, and the map is made
twice from the same views: undistorted onto K (``mapping.undistort: true``) and taken as pinhole (``false``). With
``--extrinsics refined`` each of the two also calibrates (mocap start + the pose graph) on its own views, as a real
run does; ``truth`` isolates the mapping. Each map is compared with the simulator's exact ortho render
(:func:`vbm.sim.world.ortho.render_ortho`) outside the robot's disc: height MAE over the cells both know, the
occupancy IoU and the cells whose occupancy is wrong; where the views' pixels land (back-projected with K along
the true poses) against the true surface, and the averaged views' pixels against the exact pinhole render of the
same cameras; and the camera pose error of the calibration. The same rig without
distortion is the reference (what either can reach). A table per room and the median over rooms; ``--json`` writes
every number.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _height_mae(est, truth, region) -> float:
    """Mean |height - true height| (m) over the cells in ``region`` that both maps know."""
    ok = est.known & truth.known & region
    return float(np.mean(np.abs(est.height[ok].astype(np.float64) - truth.height[ok]))) if ok.any() else float("nan")


def point_errors(views, poses: dict, truth, region, stride: int = 4) -> dict:
    """How far the views' pixels, back-projected with K along the true poses, land from the true surface: |z - the
    exact render's height at the point's cell| (m), median and the share over 5 cm, over the points in ``region``
    (box edges straddle cells: the share counts those too, alike for every variant)."""
    from vbm.mapping.fusion import backproject

    errs = []
    ws = truth.workspace
    for v in views:
        pts, _ = backproject(v.depth, v.intrinsics, poses[v.camera_id], stride)
        vu = ws.world_to_pix(pts[:, :2])
        ok = ws.inside(vu)
        vu, z = vu[ok], pts[ok, 2]
        keep = region[vu[:, 0], vu[:, 1]] & truth.known[vu[:, 0], vu[:, 1]]
        errs.append(np.abs(z[keep] - truth.height[vu[keep, 0], vu[keep, 1]]))
    e = np.concatenate(errs)
    return {"point_median_m": float(np.median(e))}


VIEW_RANGE_M = 6.0


def view_errors(views, clean: dict) -> dict:
    """The averaged views against the exact pinhole render of the same cameras (``clean``: camera -> (H, W) float32
    z-depth, m, of the rig without distortion), pixel by pixel where both are valid: the share off by more than
    2 cm (a pixel that looks at another point), up to ``VIEW_RANGE_M`` (past it: beyond the workspace, where the
    noise model's range limit biases the averages alike for every variant)."""
    bad = n = 0
    for v in views:
        ref = clean[v.camera_id]
        ok = (v.depth > 0) & (ref > 0) & (ref < VIEW_RANGE_M)
        bad += int((np.abs(v.depth[ok] - ref[ok]) > 0.02).sum())
        n += int(ok.sum())
    return {"view_share_over_2cm": bad / max(n, 1)}


def run_room(seed: int, rig_cfg, frames: int, extrinsics: str, world) -> dict:
    """One room: the maps with undistortion on and off, and of the same rig without distortion (``ideal``: the
    best either can do) -> their metrics (see module doc)."""
    from vbm.calib.cli import error_summary
    from vbm.calib.refine import PRIOR_SIGMA, refine
    from vbm.mapping.evaluate import compare_maps
    from vbm.mapping.pipeline import build_map, usable_views
    from vbm.sim.rig.mapper import robot_mask, simulate_views

    out = {"seed": seed}
    runs = (("ideal", True), ("on", True), ("off", False))
    for name, on in runs:
        if name != "off":  # "on" and "off" map the same (distorted) views
            cfg = (
                rig_cfg if name == "on" else rig_cfg.model_copy(update={k: 0.0 for k in ("k1", "k2", "p1", "p2", "k3")})
            )
            sim = simulate_views(seed, frames, rig_cfg=cfg, world=world)
            if name == "ideal":
                clean = {c.id: c.clean_depth for c in sim.rig.cameras}
            ws = sim.truth.workspace
            static = ~robot_mask(ws, sim.scene.robot, 0.9)
        t0 = time.perf_counter()
        views, _ = usable_views(sim.views, on)
        ext, cal = sim.rig.true_poses, None
        if extrinsics == "refined":
            start = sim.rig.mocap_poses(0.05, 3.0, seed=seed)
            ext = refine(views, start, prior_sigma=PRIOR_SIGMA["mocap"], ws=ws).extrinsics
            cal = error_summary(ext, sim.rig.true_poses)
            cal.pop("per_camera", None)
        om = build_map(views, ext, ws, undistort=on).ortho
        cmp = compare_maps(om, sim.truth, region=static)
        out[name] = {
            "height_mae_m": _height_mae(om, sim.truth, static),
            "height_rmse_occupied_m": cmp["height_rmse_m"],
            "occupancy_iou": cmp["occupancy_iou"],
            "occupancy_wrong_cells": cmp["occupancy_false_cells"] + cmp["occupancy_missed_cells"],
            "known_fraction": cmp["known_fraction"],
            **point_errors(views, sim.rig.true_poses, sim.truth, static),
            **view_errors(views, clean),
            "calibration": cal,
            "time_s": time.perf_counter() - t0,
        }
    return out


METRICS = (  # key, header, format of the value
    ("height_mae_m", "height MAE mm", lambda v: f"{v * 1000:13.2f}"),
    ("occupancy_iou", "occ. IoU", lambda v: f"{v:8.3f}"),
    ("occupancy_wrong_cells", "wrong cells", lambda v: f"{v:11.0f}"),
    ("point_median_m", "points median mm", lambda v: f"{v * 1000:16.2f}"),
    ("view_share_over_2cm", "view px > 2 cm %", lambda v: f"{v * 100:16.2f}"),
)
VARIANTS = (("ideal", "no lens distortion"), ("on", "undistort: true"), ("off", "undistort: false"))


def _row(m: dict) -> str:
    cells = [f(m[k]) for k, _, f in METRICS]
    cal = m["calibration"]
    if cal:
        cells.append(f"{cal['translation_error_m']['max'] * 100:15.2f}")
        cells.append(f"{cal['rotation_error_deg']['max']:13.3f}")
    return "  ".join(cells)


def _header(refined: bool) -> str:
    heads = [h for _, h, _ in METRICS] + (["pose err max cm", "rot. max deg"] if refined else [])
    return "  ".join(heads)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m vbm.sim.rig.lens_study",
        description=__doc__.splitlines()[0],
        epilog="example: python -m vbm.sim.rig.lens_study --seeds 0 1 2 3 4 --frames 50 --extrinsics refined "
        "--json out/lens.json",
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--k1", type=float, default=-0.05)
    ap.add_argument("--k2", type=float, default=0.06)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--extrinsics", choices=("truth", "refined"), default="truth")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    from vbm.sim.rig.render import RigConfig
    from vbm.sim.world.bullet import SimWorld

    rig = RigConfig(width=a.width, height=a.height, k1=a.k1, k2=a.k2)
    rows = []
    refined = a.extrinsics == "refined"
    print(f"rig {a.width} x {a.height}, plumb_bob k1 {a.k1} k2 {a.k2}, {a.frames} frames/view, {a.extrinsics} poses")
    print(f"seed  {'variant':18s}  {_header(refined)}")
    with SimWorld() as world:
        for s in a.seeds:
            r = run_room(s, rig, a.frames, a.extrinsics, world)
            rows.append(r)
            for key, label in VARIANTS:
                print(f"{s:4d}  {label:18s}  {_row(r[key])}")
    med = {}
    for key, _ in VARIANTS:
        med[key] = {k: float(np.median([r[key][k] for r in rows])) for k, _, _ in METRICS}
        if refined:
            med[key]["pose_err_max_m"] = float(
                np.median([r[key]["calibration"]["translation_error_m"]["max"] for r in rows])
            )
            med[key]["rot_err_max_deg"] = float(
                np.median([r[key]["calibration"]["rotation_error_deg"]["max"] for r in rows])
            )
    print(f"median over {len(rows)} rooms:")
    for key, label in VARIANTS:
        m = med[key]
        extra = f"  {m['pose_err_max_m'] * 100:15.2f}  {m['rot_err_max_deg']:13.3f}" if refined else ""
        print(f"{'':4s}  {label:18s}  " + "  ".join(f(m[k]) for k, _, f in METRICS) + extra)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(
            json.dumps({"args": {**vars(a), "json": str(a.json)}, "rooms": rows, "median": med}, indent=1)
        )
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
