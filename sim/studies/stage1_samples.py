"""Sample efficiency of stage 1 (the paper's motivation): IoU of each architecture after training on N scenes.

Every run sees the same number of training samples (a budget: gradient steps x batch) from the first ``N``
scenes of a datagen folder (nested subsets: the 250 scenes are among the 1000), so a smaller training set is
seen for more epochs; every model is then scored on the same fresh scenes. With several budgets a run is
scored at each (it trains to the first, is scored, trains on to the next). The checkpoints are kept in
``out`` (``ARCH_N.pt`` trains, ``ARCH_N_sB.pt`` is the copy at budget B) and the study resumes: running the
same command again, or with a larger budget added, skips what is done.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

from vbm.policy.model import ARCHS, Stage1Config


class StudyConfig(BaseModel):
    """What the study trains (defaults: the shipped models' settings at a CPU-hour budget).

    Attributes:
        sizes: training-set sizes (scenes).
        archs: architectures to compare.
        samples: budgets, training samples seen per run (steps = ceil(samples / batch)), scored at each.
        eq_widths / unet_widths: per-level widths (regular C8 fields / channels; about equal parameters).
    """

    model_config = ConfigDict(extra="forbid")

    sizes: list[int] = Field(default_factory=lambda: [250, 1000, 4000])
    archs: list[str] = Field(default_factory=lambda: ["equivariant", "unet"])
    samples: list[int] = Field(default_factory=lambda: [8000, 16000])
    batch: int = Field(16, ge=1)
    lr: float = Field(1e-3, gt=0)
    loss: str = "bce+dice"
    eq_widths: list[int] = Field(default_factory=lambda: [2, 4, 8, 16])
    unet_widths: list[int] = Field(default_factory=lambda: [7, 13, 26, 52])
    dim: int = Field(4, ge=1)
    crop: int = Field(45, ge=3)
    downsample: int = Field(2, ge=1)
    seed: int = 0

    @field_validator("sizes", "samples")
    @classmethod
    def _counts(cls, v: list[int], info) -> list[int]:
        if not v or any(n < 1 for n in v):
            raise ValueError(f"{info.field_name} must be positive counts, got {v}")
        return sorted(set(v))

    @field_validator("archs")
    @classmethod
    def _archs(cls, v: list[str]) -> list[str]:
        bad = [a for a in v if a not in ARCHS]
        if not v or bad:
            raise ValueError(f"archs must be some of {ARCHS}, got {v}")
        return v

    def model(self, arch: str) -> Stage1Config:
        widths = self.eq_widths if arch == "equivariant" else self.unet_widths
        return Stage1Config(arch=arch, widths=widths, dim=self.dim, crop=self.crop, downsample=self.downsample)

    def steps(self, samples: int) -> int:
        return math.ceil(samples / self.batch)


def run_study(
    data_dir: Path, out: Path, cfg: StudyConfig, eval_samples: list, progress: bool = True, log=print
) -> dict:
    """Train and score every (arch, size) pair; returns ``{"runs": [...]}`` (one row per run, in order)."""
    from vbm.policy.model import Stage1Policy
    from vbm.sim.studies.stage1_eval import evaluate, shard_paths
    from vbm.train import data as D
    from vbm.train.stage1 import train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = D.load(data_dir, shard_paths(data_dir), cfg.model(cfg.archs[0]), limit=max(cfg.sizes), progress=progress)
    if len(ds) < max(cfg.sizes):
        raise ValueError(f"{data_dir} holds {len(ds)} scenes, the study needs {max(cfg.sizes)}")
    runs = []
    for arch in cfg.archs:
        mcfg = cfg.model(arch)
        for n in cfg.sizes:
            ck = out / f"{arch}_{n}.pt"
            for budget in cfg.samples:
                steps = cfg.steps(budget)
                snap = out / f"{arch}_{n}_s{budget}.pt"
                epochs = steps / math.ceil(n / cfg.batch)
                log(f"--- {arch} on {n} scenes, {steps} steps of {cfg.batch} ({epochs:.1f} epochs)")
                if not snap.exists():
                    train(
                        ds.subset(slice(0, n)),
                        mcfg,
                        ck,
                        epochs=math.ceil(steps * cfg.batch / n) + 1,
                        batch=cfg.batch,
                        lr=cfg.lr,
                        loss=cfg.loss,
                        seed=cfg.seed,
                        max_steps=steps,
                        ckpt_every=100,
                        progress=progress,
                        command=f"sample study {cfg.model_dump_json()}",
                        log=log,
                    )
                    shutil.copyfile(ck, snap)
                policy = Stage1Policy.load(snap)
                rec = policy.meta["train"]
                res, _ = evaluate(policy, eval_samples, progress=False, keep_first=False)
                metrics = ("iou", "dice", "precision", "recall", "pooled", "inference_time_s")
                runs.append(
                    {
                        "arch": arch,
                        "widths": mcfg.widths,
                        "parameters": rec["parameters"],
                        "scenes": n,
                        "samples": budget,
                        "steps": rec["steps"],
                        "epochs": rec["epochs"],
                        "train_seconds": rec["seconds"],
                        "eval_scenes": res["scenes"],
                        **{k: res[k] for k in metrics},
                    }
                )
                log(f"{arch} {n} scenes, {budget} samples: IoU {res['iou']:.4f} ({rec['seconds'] / 60:.1f} min)")
    return {"runs": runs}


def format_table(runs: list[dict]) -> str:
    head = (
        f"{'arch':<12} {'scenes':>6} {'samples':>7} {'epochs':>7} {'min':>6} {'IoU':>7} {'Dice':>7} {'Prec':>7} "
        f"{'Recall':>7}"
    )
    rows = [
        f"{r['arch']:<12} {r['scenes']:6d} {r['samples']:7d} {r['epochs']:7.1f} {r['train_seconds'] / 60:6.1f} "
        f"{r['iou']:7.4f} {r['dice']:7.4f} {r['precision']:7.4f} {r['recall']:7.4f}"
        for r in runs
    ]
    return "\n".join([head, *rows])


def save_plot(path: Path, runs: list[dict], title: str = "") -> None:
    """IoU (fresh scenes) against training scenes: a colour per architecture, a line per budget (the largest
    solid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    budgets = sorted({r["samples"] for r in runs})
    for i, arch in enumerate(dict.fromkeys(r["arch"] for r in runs)):
        for b in budgets:
            rs = sorted((r for r in runs if r["arch"] == arch and r["samples"] == b), key=lambda r: r["scenes"])
            if not rs:
                continue
            label = f"{arch} {rs[0]['widths']} ({rs[0]['parameters'] / 1000:.1f}k params), {b} samples"
            style = "-" if b == budgets[-1] else ":"
            x, y = [r["scenes"] for r in rs], [r["iou"] for r in rs]
            ax.plot(x, y, "o" + style, color=f"C{i}", label=label, alpha=1.0 if b == budgets[-1] else 0.6)
            for r in rs if b == budgets[-1] else ():
                ax.annotate(f"{r['iou']:.2f}", (r["scenes"], r["iou"]), textcoords="offset points", xytext=(4, 4))
    ax.set_xscale("log")
    sizes = sorted({r["scenes"] for r in runs})
    ax.set_xticks(sizes, [str(n) for n in sizes])
    ax.minorticks_off()
    ax.set_xlabel("training scenes")
    ax.set_ylabel("IoU on fresh scenes (threshold 0.5)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title or "stage 1 sample efficiency", fontsize=9)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
