"""Study ``vbm-eval checks``: where the costmap selection loses success, rule by rule, on the same scenes.

    vbm-eval checks --scenes 300 --seed 20000 --json out/checks_20000.json

For every scene (analytic ortho map, the shipped stage 1 or ``--stage1 CKPT``) the candidate mask is built
under each rule from the planner's own functions (``candidates.widen``, ``nbs_map.reach_check`` on the
map's 3 cm cells or on its 5 mm detail crop,
``robot.clear_poses`` / ``clear_poses_fitted``) or from the simulator's truth (the bound rows), and the
hybrid's rule picks its cheapest pose on the map-made costmap. Per rule: success (the pose in A_valid and
within the tolerance of NBS's cost) and the share of picks in A_valid.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, friendly
from vbm.sim.world.config import sim_config

RULES = (
    ("stage 1 >= 0.5, cells grown 1.5 cm, reach at the centroid", "p", "cells", "c0"),
    ("+ boxes fitted to the map", "p", "fit", "c0"),
    ("+ stage 1 widened by 2 cells", "w", "fit", "c0"),
    ("+ reach robust to 3 mm", "w", "fit", "c3"),
    ("+ cube found on the 5 mm detail crop, robust to 1 mm", "w", "fit", "d1"),
    ("+ stage 1 down to 0.1 (widened; the planner's default)", "w01", "fit", "d1"),
    ("  detail crop, reach robust to 3 mm", "w", "fit", "d3"),
    ("  fitted boxes with 5 mm clearance", "w", "fit5", "d1"),
    ("  no stage 1 (the map checks alone)", "all", "fit", "d1"),
    ("  bound: the true cube position", "w01", "fit", "true"),
    ("  bound: the true cube position and the true boxes", "w01", "true", "true"),
)


def register(app: typer.Typer) -> None:
    """Add ``checks`` to the vbm-eval app."""
    app.command("checks")(friendly(checks_cmd))


def checks_cmd(
    scenes: Annotated[int, typer.Option(min=1, help="scenes to draw (those without a valid pose are skipped)")] = 300,
    seed: Annotated[int, typer.Option(help="first scene seed (use seeds never used in training)")] = 20000,
    stage1: Annotated[str, typer.Option(help="'shipped' or a stage-1 checkpoint")] = "shipped",
    json_out: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: bool = False,
) -> None:
    """Success of the costmap selection under each candidate rule: the rules' masks from the planner's own
    functions or the simulator's truth, the hybrid's cheapest pick on the map-made costmap.

    Example: vbm-eval checks --scenes 300 --seed 20000 --json out/checks.json

    Any scene family: --config YAML with a scene section (as vbm-datagen --config).
    """
    cfg = sim_config(config, dump_config)[1]
    from tqdm import tqdm

    from vbm.common.cli import check_writable, machine, write_json
    from vbm.policy.candidates import WIDEN, widen
    from vbm.policy.hybrid import cost_map_from_ortho
    from vbm.policy.model import Stage1Policy
    from vbm.policy.nbs_map import reach_check
    from vbm.policy.robot import clear_poses, clear_poses_fitted, map_occupancy, self_mask, stamp_self
    from vbm.sim.studies.evaluate import prepare_scene
    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.oracle import free_mask, reach_mask
    from vbm.sim.world.ortho import render_ortho
    from vbm.train.stage2 import is_success

    check_writable(json_out, "--json")
    s1 = Stage1Policy.load(None if stage1 == "shipped" else Path(stage1))
    ws = cfg.workspace
    ones = np.ones((ws.n_rot, *ws.shape), np.float32)
    succ = {r[0]: 0 for r in RULES}
    valid = {r[0]: 0 for r in RULES}
    used, t0 = 0, time.perf_counter()
    with SimWorld() as world:
        for s in tqdm(range(seed, seed + scenes), desc="scenes", disable=quiet):
            truth = prepare_scene(world, cfg, s)
            if isinstance(truth, str):
                continue
            used += 1
            robot = np.asarray(truth.scene.robot, float)
            om = stamp_self(render_ortho(world, ws), robot)
            prob = s1.predict(om, robot)
            own = self_mask(robot, ws)
            occ = map_occupancy(om, robot, own=own)
            wide = widen(prob, WIDEN)
            region = {"p": prob >= 0.5, "w": wide >= 0.5, "w01": wide >= 0.1, "all": ones > 0}
            foot = {
                "cells": clear_poses(occ, ws),
                "fit": clear_poses_fitted(occ, ws, hidden=own),
                "fit5": clear_poses_fitted(occ, ws, hidden=own, clearance=0.005),
                "true": free_mask(truth.scene, ws),
            }
            reach = {
                f"{'d' if fine else 'c'}{int(m * 1000)}": reach_check(om, ones, 0.5, robust_m=m, use_detail=fine)[0] > 0
                for fine, m in ((False, 0.0), (False, 0.003), (True, 0.001), (True, 0.003))
            }
            reach["true"] = reach_mask(truth.scene, truth.irm, ws)
            mdist = cost_map_from_ortho(om, robot)
            for name, rg, fp, rc in RULES:
                kvu = np.argwhere(region[rg] & foot[fp] & reach[rc])
                if not len(kvu):
                    continue
                cost = mdist[kvu[:, 1], kvu[:, 2]]
                if not np.isfinite(cost).any():
                    continue
                k = tuple(kvu[int(np.argmin(cost))])
                ok = bool(truth.mask[k])
                valid[name] += ok
                succ[name] += is_success(ok, float(truth.dist[k[1], k[2]]) if ok else np.inf, truth.nbs_cost)
    if not used:
        raise typer.BadParameter("no scene with a valid pose among those drawn", param_hint="--scenes")
    rows = [
        {"rule": name, "success_rate": succ[name] / used, "in_a_valid_rate": valid[name] / used} for name, *_ in RULES
    ]
    typer.echo(f"{used} scenes from seed {seed} (stage 1: {stage1})")
    typer.echo(f"{'rule':64s} {'success':>8s} {'in A_valid':>10s}")
    for r in rows:
        typer.echo(f"{r['rule']:64s} {100 * r['success_rate']:7.1f}% {100 * r['in_a_valid_rate']:9.1f}%")
    write_json(
        json_out,
        {
            "scenes_used": used,
            "seed": seed,
            "stage1": stage1,
            "rows": rows,
            "time_s": time.perf_counter() - t0,
            "machine": machine(),
        },
    )
