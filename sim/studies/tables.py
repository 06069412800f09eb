"""Command-line tools of the simulated world: ``vbm-eval``, ``vbm-datagen``, ``vbm-irm``."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, check_writable, friendly, machine, write_json
from vbm.common.robot_description import active_robot
from vbm.sim.cluster import RayOpt
from vbm.sim.world.config import SceneConfig, sim_config

eval_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Evaluate planners on simulated scenes.\n\nExamples:\n\n  vbm-eval baselines --scenes 100 --seed 0 "
    "--json out/baselines.json --plot out/baselines.png\n\n  vbm-eval oracle --scenes 20 --seed 1000",
)


@eval_app.command("baselines")
@friendly
def baselines_cmd(
    scenes: Annotated[int, typer.Option(min=1, help="number of scenes")] = 100,
    seed: Annotated[int, typer.Option(help="first scene seed")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG of a scene with A_valid and each method's choice")] = None,
    no_astar: Annotated[bool, typer.Option("--no-astar", help="skip the (slow) A*-per-candidate NBS timing")] = False,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """The paper's Table I for FBP, PBS and NBS on the same scenes (true simulator state).

    Example: vbm-eval baselines --scenes 100 --seed 0 --json out/baselines.json --plot out/baselines.png
    """
    from vbm.sim.studies.evaluate import evaluate_baselines, format_table

    cfg = sim_config(config, dump_config)[1]
    t0 = time.perf_counter()
    summary, records = evaluate_baselines(scenes, seed, cfg, astar=not no_astar, progress=not quiet)
    summary["seed"] = seed
    summary["wall_s"] = time.perf_counter() - t0
    summary["machine"] = machine()
    typer.echo(format_table(summary))
    write_json(json_out, {**summary, "per_scene": records})
    if plot is not None and records:
        # show the scene (of the first ten) where the methods differ most
        rec = max(records[:10], key=lambda r: r["fbp"]["path_length_m"] - r["nbs"]["path_length_m"])
        _plot_scene(plot, rec, cfg)
        typer.echo(f"wrote {plot}")


def _plot_scene(path: Path, rec: dict, cfg: SceneConfig) -> None:
    from vbm.mapping.plots import save_scene_plot
    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.oracle import a_valid
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    sc = sample_scene(cfg, rec["seed"])
    with SimWorld() as world:
        world.load(sc)
        om = render_ortho(world, cfg.workspace)
    poses = {"robot": sc.robot, **{m: rec[m]["pose"] for m in ("fbp", "pbs", "nbs")}}
    lengths = ", ".join(f"{m.upper()} {rec[m]['path_length_m']:.2f} m" for m in ("fbp", "pbs", "nbs"))
    save_scene_plot(
        path,
        om,
        a_valid(sc, cfg.workspace),
        poses,
        f"scene {rec['seed']}: A_valid (yellow), choices; path {lengths}",
    )


@eval_app.command("oracle")
@friendly
def oracle_cmd(
    scenes: Annotated[int, typer.Option(min=1)] = 20,
    seed: Annotated[int, typer.Option()] = 1000,
    poses: Annotated[int, typer.Option(min=2, help="poses checked per scene")] = 40,
    json_out: Annotated[Path | None, typer.Option("--json")] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: bool = False,
) -> None:
    """Agreement of the fast A_valid mask with the full pybullet check (IK + contacts) of sampled poses.

    Example: vbm-eval oracle --scenes 50 --seed 1000 --json out/oracle.json
    """
    from vbm.sim.studies.evaluate import evaluate_oracle

    res = evaluate_oracle(scenes, seed, poses, sim_config(config, dump_config)[1], progress=not quiet)
    typer.echo(
        f"oracle agreement {100 * res['agreement']:.2f} % over {res['poses']} poses in {scenes} scenes "
        f"(TP {res['true_pos']}, TN {res['true_neg']}, FP {res['false_pos']}, FN {res['false_neg']}), "
        f"{res['time_s']:.1f} s"
    )
    write_json(json_out, {**res, "machine": machine()})


# ------------------------------------------------------------------------------------------ datagen
datagen_app = typer.Typer(add_completion=False)


@datagen_app.command()
@friendly
def datagen_cmd(
    out: Annotated[Path, typer.Option(help="output folder (resumable: finished shards are kept)")],
    scenes: Annotated[int, typer.Option(min=1)] = 1000,
    seed: Annotated[int, typer.Option(help="first scene seed")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="worker processes")] = 2,
    shard_size: Annotated[int, typer.Option(min=1, help="scenes per shard file")] = 100,
    ray: RayOpt = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the manifest summary here")] = None,
    quiet: bool = False,
) -> None:
    """Generate training samples (ortho RGB + height, poses, A_valid, costmap, nav costs) in shards.

    Example: vbm-datagen --scenes 15000 --seed 0 --out data/train --workers 2

    On Ray (one task per shard, retried; the same bytes as the local pool): --ray local (this machine,
    --workers CPUs), --ray auto (this node's cluster) or --ray HEAD:6379
    """
    from vbm.sim.datagen.scenes import generate

    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; it must be a folder (new, or one to resume)")
    man = generate(
        out, scenes, seed, sim_config(config, dump_config)[1], workers, shard_size, progress=not quiet, ray=ray
    )
    run = man["last_run"]
    rate = run["scenes_per_s"]
    typer.echo(
        f"{man['scenes']} scenes in {out} ({len(man['shards'])} shards); this run: {run['new_scenes']} new in "
        f"{run['wall_s']:.1f} s" + (f" = {rate:.1f} scenes/s" if rate else "")
    )
    if man["skipped_seeds"]:
        n = len(man["skipped_seeds"])
        typer.echo(f"{n} seed(s) skipped: their scene could not be drawn (first {man['skipped_seeds'][0]})")
    write_json(json_out, {k: v for k, v in man.items() if k != "shards"} | {"machine": machine()})


def datagen_main() -> None:
    from vbm.common.cli import run_app

    run_app(datagen_app, "vbm-datagen")


# ------------------------------------------------------------------------------------------ irm
irm_app = typer.Typer(add_completion=False)


RobotOpt = Annotated[
    str | None,
    typer.Option(
        "--robot", help="robot description: a shipped name or a YAML path (default: the config's robot.description)"
    ),
]
HeightsOpt = Annotated[
    str | None,
    typer.Option("--table-heights", help="comma list of table top heights, m (e.g. 0.5,0.6,0.7); one IRM each"),
]


def parse_heights(text: str) -> list[float]:
    """'0.5,0.6,0.7' -> [0.5, 0.6, 0.7]; a one-line error naming --table-heights."""
    try:
        out = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"--table-heights: {text!r} is not a comma list of numbers (e.g. 0.5,0.6,0.7)") from None
    if not out or not all(0.05 <= h <= 1.5 for h in out):
        raise ValueError(f"--table-heights: {text!r} needs heights in 0.05..1.5 m")
    return out


@irm_app.command()
@friendly
def irm_cmd(
    robot: RobotOpt = None,
    table_heights: HeightsOpt = None,
    table_height: Annotated[
        float | None, typer.Option(min=0.05, max=1.5, help="scene.table_height: table top height, m (0.6)")
    ] = None,
    cube_size: Annotated[
        float | None, typer.Option(min=0.005, max=0.3, help="scene.cube_size: cube edge, m (0.075)")
    ] = None,
    res: Annotated[
        float | None, typer.Option(min=0.002, help="grid step, m (default: the description's irm.res)")
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="file to write, one height only (default: beside the description)")
    ] = None,
    force: Annotated[bool, typer.Option(help="recompute even if cached")] = False,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: bool = False,
) -> None:
    """Compute a robot's inverse reachability maps (top-down grasp, pybullet IK on its arm's URDF) into its
    description's data folder (robots/NAME/irm_h<mm>.npz), where the planner reads them.

    Examples:

      vbm-irm --robot robots/box_iiwa.yaml --table-heights 0.5,0.6,0.7

      vbm-irm --table-height 0.6 --force      (the config's robot, the husky_panda preset by default)

    The grasp height is a table top plus half the cube (scene.cube_size); --config with a scene section computes
    the map for that scene family. The planner takes the map of the measured height, or between two maps the
    poses both reach.
    """
    overrides = {"scene.table_height": table_height, "scene.cube_size": cube_size, "robot.description": robot}
    cfg, scene = sim_config(config, dump_config, overrides)
    from vbm.policy.irm import irm_path
    from vbm.sim.world.irm import compute_irm, save_computed

    desc = active_robot()
    tables = parse_heights(table_heights) if table_heights else [scene.table_height]
    if out is not None and len(tables) > 1:
        raise ValueError("--out: one file, but --table-heights gives several maps (leave --out out)")
    for t in tables:
        h = t + scene.cube_size / 2
        path = out if out is not None else irm_path(h, desc)
        check_writable(path, "--out")  # before minutes of IK
        if path.exists() and not force:
            typer.echo(f"{path} exists (use --force to recompute)")
            continue
        irm, info = compute_irm(h, res=res, progress=not quiet, robot=desc)
        save_computed(irm, path, info, desc)
        typer.echo(
            f"wrote {path}: robot {desc.name}, grasp height {h:.4f} m, {info['reachable']} of {info['points']} "
            f"points reachable, {info['time_s']:.1f} s"
        )


def irm_main() -> None:
    from vbm.common.cli import run_app

    run_app(irm_app, "vbm-irm")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(eval_app())
