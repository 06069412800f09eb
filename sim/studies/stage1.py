"""Stage-1 studies for ``vbm-eval``: ``stage1`` (the paper's Table II for one model) and ``stage1-samples``
(sample efficiency of the architectures). The work is in :mod:`vbm.sim.studies.stage1_eval` and
:mod:`vbm.sim.studies.stage1_samples`.

Heavy imports (torch, e2cnn, pybullet) happen inside the commands so ``--help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, fail, friendly, machine, write_json
from vbm.sim.cluster import RayOpt
from vbm.sim.datagen.train_cli import parse_ints
from vbm.sim.world.config import sim_config


def stage1_eval(
    ckpt: Annotated[Path | None, typer.Option(help="checkpoint (default: the shipped model)")] = None,
    data: Annotated[Path | None, typer.Option(help="datagen folder to evaluate on")] = None,
    scenes: Annotated[int | None, typer.Option(min=1, help="fresh scenes drawn through the oracle")] = None,
    seed: Annotated[int, typer.Option(help="first fresh scene seed (use seeds never trained on)")] = 100000,
    limit: Annotated[int | None, typer.Option(min=1, help="with --data: at most N scenes")] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    arch: Annotated[str | None, typer.Option(help="fail unless the checkpoint has this architecture")] = None,
    threshold: Annotated[float, typer.Option(min=0.0, max=1.0)] = 0.5,
    checks: Annotated[
        bool,
        typer.Option(
            help="also score the region the planner chooses from: stage 1 on the map with the robot drawn in, "
            "then the planner's footprint and reach checks (fresh scenes: on the map with its detail crop)"
        ),
    ] = False,
    threads: Annotated[int | None, typer.Option(min=1, help="torch CPU threads")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: ortho image, ground truth and prediction per yaw")] = None,
    ray: RayOpt = None,
    workers: Annotated[int, typer.Option(min=1, help="with --ray local: CPUs Ray may use")] = 2,
    shard_size: Annotated[int, typer.Option(min=1, help="with --ray: fresh scenes per task")] = 10,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """The paper's Table II for one stage-1 model: IoU, Dice, precision, recall (threshold 0.5) + time.

    Example: vbm-eval stage1 --scenes 50 --seed 100000 --json out/stage1.json --plot out/stage1.png

    Fresh scenes on Ray (shards merged in seed order): vbm-eval stage1 --scenes 500 --ray local --workers 2

    The planner's region against A_valid too: vbm-eval stage1 --scenes 50 --checks

    Any scene family: --config YAML with a scene section (as vbm-datagen --config), e.g. dense clutter.
    """
    tree, cfg = sim_config(config, dump_config)
    import torch

    from vbm.policy.model import SHIPPED, Stage1Policy
    from vbm.sim.studies.stage1_eval import (
        evaluate,
        evaluate_sharded,
        folder_samples,
        format_table,
        fresh_samples,
        save_plot,
    )

    if (data is None) == (scenes is None):
        fail("give exactly one of --data DIR or --scenes N (with --seed S)")
    if tree.scene and data is not None:
        fail("--config: its scene section sets the scenes drawn with --scenes; a --data folder has its own")
    if threads:
        torch.set_num_threads(threads)
    policy = Stage1Policy.load(ckpt, arch=arch)
    if cfg.workspace != policy.workspace:
        fail(f"--config: its workspace {cfg.workspace} is not the model's {policy.workspace}")
    if ray and data is not None:
        fail("--ray shards fresh scenes (--scenes N); a --data folder is read here")
    if ray:
        res, first = evaluate_sharded(ray, workers, shard_size, ckpt, scenes, seed, cfg, threshold, checks, not quiet)
    else:
        samples = folder_samples(data, policy.workspace, limit) if data else fresh_samples(scenes, seed, cfg, checks)
        res, first = evaluate(policy, samples, threshold=threshold, progress=not quiet, checks=checks)
    name = f"{policy.cfg.arch} {policy.cfg.widths}"
    typer.echo(format_table(res, name))
    summary = {
        **res,
        "checkpoint": str(ckpt or SHIPPED),
        "arch": policy.cfg.arch,
        "widths": policy.cfg.widths,
        "source": str(data) if data is not None else {"scenes": scenes, "seed": seed, "config": cfg.model_dump()},
        "train": policy.meta.get("train"),
        "threads": torch.get_num_threads(),
        "machine": machine(),
    }
    write_json(json_out, summary)
    if plot is not None and first is not None:
        save_plot(plot, first, policy.workspace, f"{name}, scene {first['seed']}: ground truth (top), prediction")
        typer.echo(f"wrote {plot}")


def stage1_samples(
    data: Annotated[Path, typer.Option(help="datagen folder; runs train on its first N scenes")],
    out: Annotated[Path, typer.Option(help="folder for the run checkpoints (the study resumes from them)")],
    sizes: Annotated[str, typer.Option(help="training-set sizes")] = "250,1000,4000",
    archs: Annotated[str, typer.Option(help="architectures to compare")] = "equivariant,unet",
    samples: Annotated[
        str, typer.Option(help="budgets: training samples seen per run (steps x batch), scored at each")
    ] = "8000,16000",
    batch: Annotated[int, typer.Option(min=1)] = 16,
    lr: Annotated[float, typer.Option(min=0.0)] = 1e-3,
    loss: Annotated[str, typer.Option(help="mse (paper), bce, dice or bce+dice")] = "bce+dice",
    eq_widths: Annotated[str, typer.Option(help="equivariant widths (regular C8 fields)")] = "2,4,8,16",
    unet_widths: Annotated[str, typer.Option(help="U-Net widths (channels; about the same parameters)")] = "7,13,26,52",
    dim: Annotated[int, typer.Option(min=1)] = 4,
    crop: Annotated[int, typer.Option(min=3)] = 45,
    downsample: Annotated[int, typer.Option(min=1)] = 2,
    eval_scenes: Annotated[int, typer.Option(min=1, help="fresh scenes each model is scored on")] = 100,
    eval_seed: Annotated[int, typer.Option(help="first fresh scene seed (never trained on)")] = 100000,
    seed: Annotated[int, typer.Option()] = 0,
    threads: Annotated[int | None, typer.Option(min=1, help="torch CPU threads")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the runs here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: IoU against training scenes per architecture")] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
) -> None:
    """Sample efficiency: IoU of each architecture after training on N scenes (equal samples seen per run).

    Example: vbm-eval stage1-samples --data data/train15k --out out/samples --json out/samples.json
    --plot out/samples.png

    The fresh scenes each model is scored on are drawn from the tree's scene section (--config).
    """
    scene_cfg = sim_config(config, dump_config)[1]
    import torch

    from vbm.sim.studies.stage1_eval import fresh_samples
    from vbm.sim.studies.stage1_samples import StudyConfig, format_table, run_study, save_plot

    if threads:
        torch.set_num_threads(threads)
    cfg = StudyConfig(
        sizes=parse_ints(sizes, "--sizes"),
        archs=[a.strip() for a in archs.split(",") if a.strip()],
        samples=parse_ints(samples, "--samples"),
        batch=batch,
        lr=lr,
        loss=loss,
        eq_widths=parse_ints(eq_widths, "--eq-widths"),
        unet_widths=parse_ints(unet_widths, "--unet-widths"),
        dim=dim,
        crop=crop,
        downsample=downsample,
        seed=seed,
    )
    for arch in cfg.archs:
        cfg.model(arch).model_shape()
    typer.echo(f"drawing {eval_scenes} fresh scenes (seeds {eval_seed}..{eval_seed + eval_scenes - 1})")
    ev = list(fresh_samples(eval_scenes, eval_seed, scene_cfg))
    res = run_study(data, out, cfg, ev, progress=not quiet, log=typer.echo)
    typer.echo(format_table(res["runs"]))
    summary = {
        **res,
        "config": cfg.model_dump(),
        "data": str(data),
        "eval": {"scenes": eval_scenes, "seed": eval_seed, "threshold": 0.5},
        "threads": torch.get_num_threads(),
        "machine": machine(),
    }
    write_json(json_out, summary)
    if plot is not None:
        save_plot(plot, res["runs"], f"IoU on {eval_scenes} fresh scenes after a budget of training samples")
        typer.echo(f"wrote {plot}")


def register(app: typer.Typer) -> None:
    """Add ``stage1`` and ``stage1-samples`` to the vbm-eval app."""
    app.command("stage1")(friendly(stage1_eval))
    app.command("stage1-samples")(friendly(stage1_samples))
