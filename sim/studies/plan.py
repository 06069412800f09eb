"""Stage-2 studies for ``vbm-eval``: ``plan`` (the paper's Table I for every method, see
:mod:`vbm.sim.studies.plan_eval`) and ``stage2-curve`` (the REINFORCE learning curve over seeds).

Heavy imports (torch, torch_geometric, pybullet) happen inside the commands.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, effective_config, fail, friendly, machine, write_json
from vbm.policy.candidates import WIDEN
from vbm.policy.plan import REGION_THRESHOLD
from vbm.sim.cluster import RayOpt
from vbm.sim.world.config import sim_config


def register(app: typer.Typer) -> None:
    """Add ``plan`` and ``stage2-curve`` to the vbm-eval app."""

    @app.command("plan")
    @friendly
    def plan_cmd(
        scenes: Annotated[int, typer.Option(min=1)] = 100,
        seed: Annotated[int, typer.Option(help="first scene seed (use seeds never used in training)")] = 100000,
        methods: Annotated[
            str, typer.Option(help="comma list of fbp,pbs,nbs,vbm,vbm-hybrid")
        ] = "fbp,pbs,nbs,vbm,vbm-hybrid",
        stage1: Annotated[
            str,
            typer.Option(
                help="policy (the planner's own: policy.stage1_model, by default stage1_faster) | shipped "
                "(stage1_equivariant) | oracle (true A_valid: stage 2 alone) | CKPT"
            ),
        ] = "policy",
        stage2: Annotated[Path | None, typer.Option(help="stage-2 checkpoint (default: the shipped one)")] = None,
        no_astar: Annotated[bool, typer.Option("--no-astar", help="skip timing NBS with A* per candidate")] = False,
        config: ConfigOpt = None,
        dump_config: DumpOpt = False,
        infeasible: Annotated[
            bool,
            typer.Option(
                help="also score scenes without a valid pose: proposals of each visual method, and how many fail "
                "the full pybullet check"
            ),
        ] = False,
        reach_check: Annotated[
            bool | None,
            typer.Option(help="policy.check_reach: keep only poses from which the arm reaches the cube on the map"),
        ] = None,
        widen: Annotated[
            int | None,
            typer.Option(min=0, help=f"policy.widen_cells: stage-1 poses widened by this before the checks ({WIDEN})"),
        ] = None,
        region: Annotated[
            float | None,
            typer.Option(
                min=0.001,
                max=1.0,
                help=f"policy.region_threshold: with the reach check, widened poses down to this ({REGION_THRESHOLD})",
            ),
        ] = None,
        detail: Annotated[
            bool,
            typer.Option(help="the maps carry the 5 mm detail crop around the object (the planners find it there)"),
        ] = True,
        map_source: Annotated[
            str,
            typer.Option(
                "--map",
                help="what the visual planners plan on: analytic (the exact render) or sim-rig (the map the "
                "simulated camera rig makes of the same room, as vbm-run --map sim-rig); scores use the truth",
            ),
        ] = "analytic",
        extrinsics: Annotated[
            str,
            typer.Option(
                help="with --map sim-rig: refined (mocap + refinement), aligned (refined, then --align-robot), "
                "charuco, mocap or truth"
            ),
        ] = "refined",
        calib_objects: Annotated[
            bool,
            typer.Option(
                "--calib-objects",
                help="with --map sim-rig: the simulator's four calibration boxes stand in the room the rig calibrates "
                "on (the next from --seed where they fit), as vbm-robot --sim --calib-objects-out places them",
            ),
        ] = False,
        json_out: Annotated[Path | None, typer.Option("--json")] = None,
        plot: Annotated[Path | None, typer.Option(help="PNG: six scenes, candidates and choices")] = None,
        ray: RayOpt = None,
        workers: Annotated[int, typer.Option(min=1, help="with --ray local: CPUs Ray may use")] = 2,
        shard_size: Annotated[int, typer.Option(min=1, help="with --ray: scenes per task")] = 10,
        quiet: bool = False,
    ) -> None:
        """The paper's Table I for every method on the same scenes, with executes and optimal rates.

        Example: vbm-eval plan --scenes 100 --seed 100000 --json out/plan.json --plot out/plan.png

        Any scene family: --config YAML with a scene section (as vbm-datagen --config); with --infeasible
        the scenes without a valid pose are scored too (JSON ``infeasible``: scenes, proposed,
        proposed_failing per visual method).

        On camera maps: vbm-eval plan --map sim-rig --scenes 20 --seed 500300 --methods nbs,vbm,vbm-hybrid

        The rig calibrated with the calibration boxes, then on the robot: vbm-eval plan --map sim-rig --extrinsics
        aligned --calib-objects --scenes 40 --seed 1140000 --methods nbs,vbm --no-astar

        On Ray (shards of --shard-size scenes, merged in seed order): vbm-eval plan --scenes 600 --ray HEAD:6379
        """
        from vbm.sim.studies.plan_eval import (
            MAP_SOURCES,
            evaluate_plan,
            evaluate_plan_sharded,
            format_plan_table,
            save_plan_plot,
            stage1_from_spec,
        )

        overrides = {"policy.check_reach": reach_check, "policy.widen_cells": widen, "policy.region_threshold": region}
        tree, cfg = sim_config(config, dump_config, overrides)
        reach_check, widen, region = tree.policy.check_reach, tree.policy.widen_cells, tree.policy.region_threshold
        if map_source not in MAP_SOURCES:
            fail(f"--map must be one of {', '.join(MAP_SOURCES)}, got {map_source!r}")
        from vbm.sim.rig.mapper import EXTRINSICS

        if extrinsics not in EXTRINSICS:
            fail(f"--extrinsics must be one of {', '.join(EXTRINSICS)}, got {extrinsics!r}")
        if calib_objects and map_source != "sim-rig":
            fail("--calib-objects places calibration boxes for the rig's calibration: it needs --map sim-rig")
        ms = [m.strip() for m in methods.split(",") if m.strip()]
        visual = any(m.startswith("vbm") for m in ms)
        t0 = time.perf_counter()
        kw = dict(
            methods=ms,
            stage2_path=stage2,
            astar=not no_astar,
            cfg=cfg,
            infeasible=infeasible,
            reach_check=reach_check,
            widen=widen,
            detail=detail,
            region=region,
            map_source=map_source,
            extrinsics=extrinsics,
            calib_objects=calib_objects,
            runtime=tree.policy.runtime,  # policy.runtime of --config: auto | onnx | torch
            policy=tree.policy,  # the rest of --config's policy section (clearances, selector settings)
            mapping=tree.mapping,  # and its mapping section (the camera maps' fusion and projection)
        )
        if ray:
            spec = stage1 if visual else None
            summary, records, plots = evaluate_plan_sharded(
                ray, workers, shard_size, scenes, seed, spec, progress=not quiet, **kw
            )
            summary["ray"] = {"address": ray, "shard_size": shard_size}
        else:
            s1 = stage1_from_spec(stage1) if visual else None
            summary, records, plots = evaluate_plan(scenes, seed, stage1=s1, progress=not quiet, **kw)
        summary["runtime"] = tree.policy.runtime
        summary["policy"] = tree.policy.model_dump(mode="json")
        if map_source == "sim-rig":
            summary["mapping"] = tree.mapping.model_dump(mode="json")
        summary["config"] = cfg.model_dump()
        summary["detail"] = detail
        summary["region_threshold"] = region
        summary["reach_check"] = reach_check
        summary["widen_cells"] = widen
        summary.update({"seed": seed, "wall_s": time.perf_counter() - t0, "machine": machine(), "methods": ms})
        typer.echo(format_plan_table(summary, ms))
        cal = summary.get("calibration")
        if cal:
            sig = "none" if cal["stated_sigma_m"] is None else f"{100 * cal['stated_sigma_m']:.2f} cm"
            boxes = " with the 4 calibration boxes" if cal["calib_objects"] else ""
            typer.echo(f"rig calibrated on room {cal['room']}{boxes} ({extrinsics}); stated worst 1-sigma {sig}")
        write_json(json_out, {**summary, "per_scene": records})
        if plot is not None and plots:
            plot.parent.mkdir(parents=True, exist_ok=True)
            save_plan_plot(plot, plots, cfg.workspace)
            typer.echo(f"wrote {plot}")

    @app.command("stage2-curve")
    @friendly
    def curve_cmd(
        data: Annotated[Path, typer.Option(help="datagen folder")],
        png: Annotated[Path, typer.Option(help="learning-curve picture")],
        seeds: Annotated[int, typer.Option(min=1)] = 5,
        interactions: Annotated[int, typer.Option(min=100)] = 3000,
        scenes: Annotated[int, typer.Option(min=2)] = 1000,
        variants: Annotated[str, typer.Option(help="comma list of paper,signed,none")] = "paper,signed,none",
        stage1: str = "oracle",
        lr: Annotated[float, typer.Option(min=0.0)] = 1e-3,
        map_cost: Annotated[
            bool, typer.Option(help="candidates with their map-made cost and the cost skip, as vbm-train --map-cost")
        ] = False,
        json_out: Annotated[Path | None, typer.Option("--json")] = None,
        config: ConfigOpt = None,
        dump_config: DumpOpt = False,
        quiet: bool = False,
    ) -> None:
        """The paper's learning-curve figure: success over the last 100 interactions, mean and min/max over seeds.

        Example: vbm-eval stage2-curve --data data/train15k --png out/stage2_curve.png --seeds 5

        The scenes are the --data folder's (its manifest): the tree's scene section is not used.
        """
        effective_config(config, None, dump_config)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import torch

        from vbm.sim.datagen.episodes import folder_episodes
        from vbm.train import stage2 as S

        torch.set_num_threads(1)
        eps = folder_episodes(data, scenes, stage1, not quiet, map_cost=map_cost)
        res = {}
        fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
        for v in [x.strip() for x in variants.split(",") if x.strip()]:
            curves = []
            for s in range(seeds):
                _, c = S.train(eps, interactions, s, v, lr=lr, progress=not quiet)
                c = np.asarray(c, float)
                curves.append(np.convolve(c, np.ones(100) / 100, mode="valid"))
            a = np.stack(curves)
            x = np.arange(100, interactions + 1)
            ax.plot(x, a.mean(0), label=v)
            ax.fill_between(x, a.min(0), a.max(0), alpha=0.2)
            res[v] = {
                "final_mean": float(a[:, -1].mean()),
                "final_min": float(a[:, -1].min()),
                "final_max": float(a[:, -1].max()),
            }
            typer.echo(
                f"{v}: success over the last 100 interactions at {interactions}: mean "
                f"{100 * res[v]['final_mean']:.1f} % (min {100 * res[v]['final_min']:.1f}, max "
                f"{100 * res[v]['final_max']:.1f}) over {seeds} seeds"
            )
        cheap = S.cheapest_success(eps)
        ax.axhline(cheap, color="k", ls="--", lw=1, label="cheapest candidate (vbm-hybrid's rule)")
        typer.echo(f"cheapest candidate (vbm-hybrid's rule) on the same episodes: {100 * cheap:.1f} %")
        ax.set_xlabel("interactions")
        ax.set_ylabel("success, last 100 interactions")
        ax.set_ylim(0, 1)
        ax.legend()
        ax.set_title(f"stage 2 REINFORCE, {seeds} seeds (mean, min/max), candidates: {stage1}")
        fig.tight_layout()
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png)
        plt.close(fig)
        typer.echo(f"wrote {png}")
        write_json(
            json_out,
            {
                "variants": res,
                "cheapest_candidate_success": cheap,
                "seeds": seeds,
                "interactions": interactions,
                "scenes": len(eps),
                "stage1": stage1,
                "lr": lr,
                "map_cost": map_cost,
                "machine": machine(),
            },
        )
