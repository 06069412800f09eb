"""Stage-1 commands: ``vbm-train stage1`` and ``vbm-eval stage1`` (registered into the vbm-eval app).

Heavy imports (torch, e2cnn, pybullet) happen inside the commands so ``--help`` stays fast.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from vbm.mapping.cli_common import fail, friendly, machine, write_json

train_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Train the VBM-Net policies.\n\nExample:\n\n  vbm-train stage1 --data data/train15k --arch equivariant "
    "--out out/stage1.pt --epochs 10",
)


@train_app.callback()
def _group() -> None:
    """Train the VBM-Net policies."""


def _ints(text: str | None, name: str = "--widths") -> list[int] | None:
    if text is None:
        return None
    try:
        vals = [int(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ValueError(f"{name} must be integers like '4,8,16,32', got {text!r}") from None
    return vals


@train_app.command("stage1")
@friendly
def train_stage1(
    data: Annotated[Path, typer.Option(help="datagen folder (vbm-datagen --out)")],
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
    seed: Annotated[int, typer.Option()] = 0,
    limit: Annotated[int | None, typer.Option(min=1, help="use only the first N scenes")] = None,
    val: Annotated[int, typer.Option(min=0, help="hold out the last N scenes for a per-epoch IoU")] = 64,
    max_minutes: Annotated[float | None, typer.Option(help="stop (and save) after this wall time")] = None,
    ckpt_every: Annotated[int, typer.Option(min=0, help="save every N steps (0: per epoch only)")] = 50,
    threads: Annotated[int | None, typer.Option(min=1, help="torch CPU threads")] = None,
    device: Annotated[str, typer.Option(help="torch device: cpu, cuda, cuda:1, ...")] = "cpu",
    resume: Annotated[bool, typer.Option(help="continue from --out if it exists")] = True,
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
) -> None:
    """Train stage 1 on A_valid masks (paper: MSE, Adam 1e-4, batch 32; widths 16,32,64,128).

    Example: vbm-train stage1 --data data/train15k --arch equivariant --out out/stage1.pt --epochs 3
    """
    import torch

    from vbm.policy import data as D
    from vbm.policy.model import Stage1Config
    from vbm.policy.train import train

    if threads:
        torch.set_num_threads(threads)
    w = _ints(widths)
    if w is None:
        w = [4, 8, 16, 32] if arch == "equivariant" else [12, 24, 48, 96]
    cfg = Stage1Config(arch=arch, widths=w, dim=dim, crop=crop, downsample=downsample, refine=refine)
    cfg.model_shape()
    t0 = time.perf_counter()
    ds = D.load(data, cfg, limit=limit, progress=not quiet)
    typer.echo(f"loaded {len(ds)} scenes from {data} in {time.perf_counter() - t0:.1f} s")
    n_val = min(val, len(ds) // 5)
    if n_val:
        train_set, val_set = ds.subset(slice(0, len(ds) - n_val)), ds.subset(slice(len(ds) - n_val, len(ds)))
    else:
        train_set, val_set = ds, None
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
    )
    typer.echo(f"wrote {out}: {rec['steps']} steps, {rec['epochs']:.2f} epochs, {rec['seconds'] / 60:.1f} min")


def stage1_eval(
    ckpt: Annotated[Path | None, typer.Option(help="checkpoint (default: the shipped model)")] = None,
    data: Annotated[Path | None, typer.Option(help="datagen folder to evaluate on")] = None,
    scenes: Annotated[int | None, typer.Option(min=1, help="fresh scenes drawn through the oracle")] = None,
    seed: Annotated[int, typer.Option(help="first fresh scene seed (use seeds never trained on)")] = 100000,
    limit: Annotated[int | None, typer.Option(min=1, help="with --data: at most N scenes")] = None,
    arch: Annotated[str | None, typer.Option(help="fail unless the checkpoint has this architecture")] = None,
    threshold: Annotated[float, typer.Option(min=0.0, max=1.0)] = 0.5,
    threads: Annotated[int | None, typer.Option(min=1, help="torch CPU threads")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: ortho image, ground truth and prediction per yaw")] = None,
    quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
) -> None:
    """The paper's Table II for one stage-1 model: IoU, Dice, precision, recall (threshold 0.5) + time.

    Example: vbm-eval stage1 --scenes 50 --seed 100000 --json out/stage1.json --plot out/stage1.png
    """
    import torch

    from vbm.policy.evaluate import evaluate, folder_samples, format_table, fresh_samples, save_plot
    from vbm.policy.model import SHIPPED, Stage1Policy

    if (data is None) == (scenes is None):
        fail("give exactly one of --data DIR or --scenes N (with --seed S)")
    if threads:
        torch.set_num_threads(threads)
    policy = Stage1Policy.load(ckpt, arch=arch)
    samples = folder_samples(data, policy.workspace, limit) if data is not None else fresh_samples(scenes, seed)
    res, first = evaluate(policy, samples, threshold=threshold, progress=not quiet)
    name = f"{policy.cfg.arch} {policy.cfg.widths}"
    typer.echo(format_table(res, name))
    summary = {
        **res,
        "checkpoint": str(ckpt or SHIPPED),
        "arch": policy.cfg.arch,
        "widths": policy.cfg.widths,
        "source": str(data) if data is not None else {"scenes": scenes, "seed": seed},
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
    quiet: Annotated[bool, typer.Option(help="no progress bars")] = False,
) -> None:
    """Sample efficiency: IoU of each architecture after training on N scenes (equal samples seen per run).

    Example: vbm-eval stage1-samples --data data/train15k --out out/samples --json out/samples.json
    --plot out/samples.png
    """
    import torch

    from vbm.policy.evaluate import fresh_samples
    from vbm.policy.sample_study import StudyConfig, format_table, run_study, save_plot

    if threads:
        torch.set_num_threads(threads)
    cfg = StudyConfig(
        sizes=_ints(sizes, "--sizes"),
        archs=[a.strip() for a in archs.split(",") if a.strip()],
        samples=_ints(samples, "--samples"),
        batch=batch,
        lr=lr,
        loss=loss,
        eq_widths=_ints(eq_widths, "--eq-widths"),
        unet_widths=_ints(unet_widths, "--unet-widths"),
        dim=dim,
        crop=crop,
        downsample=downsample,
        seed=seed,
    )
    for arch in cfg.archs:
        cfg.model(arch).model_shape()
    typer.echo(f"drawing {eval_scenes} fresh scenes (seeds {eval_seed}..{eval_seed + eval_scenes - 1})")
    ev = list(fresh_samples(eval_scenes, eval_seed))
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


def train_main() -> None:
    from vbm.policy.stage2_cli import register_train

    register_train(train_app)  # vbm-train stage2 (issue 4)
    train_app(prog_name="vbm-train")
