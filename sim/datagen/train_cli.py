"""``vbm-train``: train the VBM-Net policies (``stage1`` on datagen folders, ``stage2`` with REINFORCE on
oracle rewards).

The training library (losses, loops, models, dataset readers) is in ``policy/``; this app feeds it the
simulator's data. Heavy imports (torch, e2cnn, torch_geometric, pybullet) happen inside the commands so
``--help`` stays fast.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, check_writable, effective_config, friendly, machine, write_json

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Train the VBM-Net policies.\n\nExample:\n\n  vbm-train stage1 --data data/train15k --arch equivariant "
    "--out out/stage1.pt --epochs 10",
)


@app.callback()
def _group() -> None:
    """Train the VBM-Net policies."""


def parse_ints(text: str | None, name: str = "--widths") -> list[int] | None:
    """'4,8,16,32' (or space separated) -> [4, 8, 16, 32]; None stays None."""
    if text is None:
        return None
    try:
        vals = [int(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"{name} must be integers like '4,8,16,32', got {text!r}") from None
    return vals


@app.command("stage1")
@friendly
def train_stage1(
    data: Annotated[
        list[Path],
        typer.Option(help="datagen folder (vbm-datagen --out); repeat it to train on a mix of folders"),
    ],
    out: Annotated[Path, typer.Option(help="checkpoint to write (and resume from if it exists)")],
    arch: Annotated[str, typer.Option(help="equivariant (C8 Transporter) or unet (plain ablation)")] = "equivariant",
    epochs: Annotated[int, typer.Option(min=1)] = 10,
    widths: Annotated[
        str | None,
        typer.Option(help="per-level widths, e.g. '16,32,64,128' (regular fields for equivariant, channels for unet)"),
    ] = None,
    dim: Annotated[int, typer.Option(min=1, help="feature channels correlated by the Transporter")] = 8,
    crop: Annotated[int, typer.Option(min=3, help="query crop edge in model pixels (odd)")] = 25,
    downsample: Annotated[int, typer.Option(min=1, help="scene pooling factor before the nets (1 = full res)")] = 2,
    refine: Annotated[
        int, typer.Option(min=0, help="width of a full-resolution refinement head (regular fields; 0 = none)")
    ] = 0,
    init: Annotated[
        Path | None, typer.Option(help="start from this training checkpoint's weights (new modules: fresh)")
    ] = None,
    batch: Annotated[int, typer.Option(min=1)] = 32,
    lr: Annotated[float, typer.Option(min=0.0)] = 1e-4,
    loss: Annotated[str, typer.Option(help="mse (paper), bce, dice or bce+dice")] = "mse",
    focus_weight: Annotated[
        float,
        typer.Option(
            min=0.0,
            help="extra bce weight on the border of A_valid nearest the robot (valid poses within 0.3 m of the "
            "cheapest one's cost and 2 cells around them); 0: every cell alike",
        ),
    ] = 0.0,
    camera_look: Annotated[
        Path | None,
        typer.Option(
            help="train on maps that look like camera maps: a camera-look model (JSON, vbm-eval corruption "
            "--look-out; the fitted one is train/data/camera_look.json) applied to --look-share of the scenes",
        ),
    ] = None,
    look_share: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="share of training scenes given the camera look")
    ] = 0.5,
    seed: Annotated[int, typer.Option()] = 0,
    limit: Annotated[int | None, typer.Option(min=1, help="use only the first N scenes of each folder")] = None,
    val: Annotated[
        int,
        typer.Option(min=0, help="hold out the last N scenes for a per-epoch IoU (shared by the folders by size)"),
    ] = 64,
    max_minutes: Annotated[float | None, typer.Option(help="stop (and save) after this wall time")] = None,
    ckpt_every: Annotated[int, typer.Option(min=0, help="save every N steps (0: per epoch only)")] = 50,
    threads: Annotated[int | None, typer.Option(min=1, help="torch CPU threads")] = None,
    device: Annotated[str, typer.Option(help="torch device: cpu, cuda, cuda:1, ...")] = "cpu",
    accum: Annotated[
        int, typer.Option(min=1, help="put each process's share of a batch through in this many parts")
    ] = 1,
    amp: Annotated[bool, typer.Option(help="mixed precision on CUDA (bfloat16, or float16 with a scaler)")] = True,
    resume: Annotated[bool, typer.Option(help="continue from --out if it exists")] = True,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
) -> None:
    """Train stage 1 on A_valid masks (paper: MSE, Adam 1e-4, batch 32; widths 16,32,64,128).

    Example: vbm-train stage1 --data data/train15k --arch equivariant --out out/stage1.pt --epochs 3

    With camera-looking maps: ... --camera-look train/data/camera_look.json --look-share 0.5

    On a mix of scene families: --data data/mix/default --data data/mix/small_table --data data/mix/clutter_6_8

    On N processes (DistributedDataParallel; gloo on CPU, nccl on CUDA; rank 0 writes --out; --batch is the
    global batch): torchrun --nproc-per-node 4 -m vbm.sim.datagen.train_cli stage1 --device cuda --batch 64 ...

    The scenes and their workspace are the --data folder's (its manifest): the tree's scene section is not used.
    """
    effective_config(config, None, dump_config)
    import torch

    from vbm.policy.model import Stage1Config
    from vbm.sim.studies.stage1_eval import shard_paths
    from vbm.train import data as D
    from vbm.train.augment import CameraLook
    from vbm.train.distributed import check_batch, setup, teardown
    from vbm.train.stage1 import train

    check_writable(out, "--out")  # before the data is loaded and the budget spent
    dist = setup(device)  # torchrun's process group, or one process
    check_batch(batch, dist, accum)
    echo = typer.echo if dist.main else (lambda *_: None)
    if threads:
        torch.set_num_threads(threads)
    w = parse_ints(widths)
    if w is None:
        w = [4, 8, 16, 32] if arch == "equivariant" else [12, 24, 48, 96]
    cfg = Stage1Config(arch=arch, widths=w, dim=dim, crop=crop, downsample=downsample, refine=refine)
    cfg.model_shape()
    look = CameraLook.load(camera_look) if camera_look is not None else None
    t0 = time.perf_counter()
    parts = [
        D.load(d, shard_paths(d), cfg, limit=limit, progress=not quiet and dist.main, full_res=look is not None)
        for d in data
    ]
    train_set, val_set = D.split_folders(parts, val)
    where = ", ".join(f"{len(p)} from {d}" for p, d in zip(parts, data, strict=True))
    echo(f"loaded {sum(map(len, parts))} scenes ({where}) in {time.perf_counter() - t0:.1f} s")
    command = "vbm-train " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    rec = train(
        train_set,
        cfg,
        out,
        epochs=epochs,
        batch=batch,
        lr=lr,
        loss=loss,
        seed=seed,
        val=val_set,
        resume=resume,
        max_minutes=max_minutes,
        ckpt_every=ckpt_every,
        init=init,
        progress=not quiet,
        command=command,
        device=device,
        log=typer.echo,
        focus_weight=focus_weight,
        camera_look=look,
        look_share=look_share,
        look_path=None if camera_look is None else str(camera_look),
        dist=dist,
        accum=accum,
        amp=amp,
    )
    teardown(dist)
    echo(f"wrote {out}: {rec['steps']} steps, {rec['epochs']:.2f} epochs, {rec['seconds'] / 60:.1f} min")


@app.command("stage2")
@friendly
def train_stage2(
    data: Annotated[Path, typer.Option(help="datagen folder (vbm-datagen --out)")],
    out: Annotated[Path, typer.Option(help="checkpoint to write")],
    interactions: Annotated[int, typer.Option(min=1, help="one-step episodes (decisions)")] = 20000,
    scenes: Annotated[int, typer.Option(min=2, help="training scenes taken from --data")] = 2000,
    val: Annotated[int, typer.Option(min=1, help="held-out scenes (after the training ones) for the report")] = 200,
    stage1: Annotated[str, typer.Option(help="candidates from: oracle | shipped | CKPT path")] = "oracle",
    advantage: Annotated[str, typer.Option(help="paper | signed | none (no greedy baseline)")] = "signed",
    lr: Annotated[float, typer.Option(min=0.0)] = 1e-4,
    batch: Annotated[int, typer.Option(min=1, help="episodes per gradient step")] = 8,
    map_cost: Annotated[
        bool,
        typer.Option(help="give each candidate its path length on the map-made costmap (the hybrid's) as a feature"),
    ] = False,
    seed: int = 0,
    json_out: Annotated[Path | None, typer.Option("--json")] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    quiet: bool = False,
) -> None:
    """Train the stage-2 GNN with REINFORCE (greedy baseline, log-scaled advantage).

    Example: vbm-train stage2 --data data/train15k --out policy/models/stage2_gnn.pt --interactions 20000

    On N processes (each prepares the episodes, takes 1/N of every batch; rank 0 writes --out):
    torchrun --nproc-per-node 2 -m vbm.sim.datagen.train_cli stage2 --data data/train15k --out O.pt --batch 8

    The scenes are the --data folder's (its manifest): the tree's scene section is not used.
    """
    effective_config(config, None, dump_config)
    import torch

    from vbm.policy.gnn import save_checkpoint
    from vbm.sim.datagen.episodes import folder_episodes
    from vbm.train import stage2 as S
    from vbm.train.distributed import setup, teardown

    if advantage not in S.ADVANTAGES:
        raise ValueError(f"--advantage must be one of {S.ADVANTAGES}, got {advantage!r}")
    check_writable(out, "--out")
    check_writable(json_out, "--json")
    dist = setup()  # torchrun's process group (gloo), or one process
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    eps = folder_episodes(data, scenes + val, stage1, not quiet and dist.main, map_cost=map_cost)
    if len(eps) < 2:
        raise ValueError(f"{data}: fewer than 2 usable scenes")
    train_eps, val_eps = eps[: max(1, len(eps) - val)], eps[max(1, len(eps) - val) :] or eps[-1:]
    t1 = time.perf_counter()
    net, curve = S.train(train_eps, interactions, seed, advantage, lr, batch, progress=not quiet, dist=dist)
    t2 = time.perf_counter()
    teardown(dist)
    if not dist.main:
        return
    report = S.evaluate(net, val_eps)
    meta = {
        "command": "vbm-train " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "interactions": interactions,
        "train_scenes": len(train_eps),
        "val_scenes": len(val_eps),
        "stage1": stage1,
        "advantage": advantage,
        "node_dim": int(net.node_dim),
        "cost_skip": bool(net.cost_skip),
        "map_cost": map_cost,
        "lr": lr,
        "batch": batch,
        "seed": seed,
        "processes": dist.world,
        "episode_prep_s": t1 - t0,
        "train_s": t2 - t1,
        "machine": machine(),
        "success_last100": float(np.mean(curve[-100:])),
        "val": report,
    }
    save_checkpoint(out, net, meta)
    typer.echo(
        f"wrote {out}: {interactions} interactions in {t2 - t1:.0f} s; held-out greedy success "
        f"{100 * report['success_rate']:.1f} %, valid {100 * report['valid_rate']:.1f} %, "
        f"cost/NBS median {report['cost_ratio_median']}"
    )
    write_json(json_out, meta)


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-train")


if __name__ == "__main__":
    main()
