"""Supervised training of stage 1 on A_valid masks (paper: MSE, Adam 1e-4, batch 32).

Resumable: the checkpoint at ``out`` holds the config, the training weights, the optimiser, the epoch
permutation and the position in it, and RNG states; running the same command again continues. Seeds are
fixed (``seed``): the same command on the same data gives the same run (up to torch's CPU kernels).
"""

from __future__ import annotations

import math
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vbm.policy.model import Stage1Config, Stage1Error, forward_full, read_checkpoint
from vbm.policy.nets import n_params
from vbm.train.augment import corrupt_scenes
from vbm.train.data import Stage1Data
from vbm.train.distributed import Dist, any_rank, autocast, check_batch, epoch_share, grad_scaler, no_sync, wrap
from vbm.train.evaluate import summarise
from vbm.train.model import build, save_checkpoint

LOSSES = ("mse", "bce", "dice", "bce+dice")


_CACHED = (".filter", ".expanded_bias")  # e2cnn R2Conv eval-mode caches, rebuilt from the weights


def train_state(model) -> dict:
    """The training weights without e2cnn's eval-mode filter caches (which depend on the module's mode)."""
    return {k: v for k, v in model.state_dict().items() if not k.endswith(_CACHED)}


def load_train_state(model, state: dict, new_ok: bool = False) -> list[str]:
    """Load training weights; with ``new_ok`` the model may have modules the state lacks (returned by name)."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith(_CACHED)]
    unexpected = [k for k in unexpected if not k.endswith(_CACHED)]
    if (missing and not new_ok) or unexpected:
        raise Stage1Error(f"training state does not fit the model: missing {missing[:3]}, unexpected {unexpected[:3]}")
    return sorted({k.split(".")[0] for k in missing})


RESCALABLE = ("refine", "downsample", "crop")  # what --init may change: the nets' weights do not depend on them


def init_from(model, cfg: Stage1Config, path: Path, log=print) -> dict:
    """Start from another training checkpoint's weights: same architecture (widths, dim); a new refinement head
    keeps its initial values, and another ``downsample`` or ``crop`` (the nets on coarser cells: a faster
    model) takes the convolutions as they are, the buffers whose shape follows the crop made anew. Returns
    that checkpoint's training record (kept in the new checkpoint's ``init`` field, so a shipped model lists
    every phase that made it)."""
    ck = read_checkpoint(path)
    if "train_state" not in ck:
        raise Stage1Error(f"{path} has no training weights (a shipped checkpoint?); give a vbm-train checkpoint")
    old = Stage1Config(**ck["config"])
    if old.model_copy(update={k: getattr(cfg, k) for k in RESCALABLE}) != cfg:
        raise Stage1Error(f"{path} holds a {old.describe()} but the command asks for a {cfg.describe()}")
    own = model.state_dict()
    state = {k: v for k, v in ck["train_state"].items() if k not in own or own[k].shape == v.shape}
    remade = sorted(set(ck["train_state"]) - set(state))
    missing = load_train_state(model, state, new_ok=True)
    new, anew = ", ".join(missing) or "none", ", ".join(remade) or "none"
    log(f"initialised from {path} (new modules: {new}; made anew: {anew})")
    return {"checkpoint": str(path), "command": ck.get("command"), "train": ck.get("train"), "init": ck.get("init")}


def loss_fn(logits: torch.Tensor, target: torch.Tensor, kind: str, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Loss of (B, K, H, W) logits against {0, 1} targets. ``mse`` is on sigmoid probabilities (paper).
    ``weight`` (broadcast to the logits): per-cell weights of the bce part (and of mse)."""
    if kind == "mse":
        return (
            F.mse_loss(torch.sigmoid(logits), target, reduction="none").mul(weight).mean()
            if weight is not None
            else F.mse_loss(torch.sigmoid(logits), target)
        )
    if kind == "bce":
        return F.binary_cross_entropy_with_logits(logits, target, weight=weight)
    p = torch.sigmoid(logits).flatten(1)
    t = target.flatten(1)
    dice = 1 - (2 * (p * t).sum(1) + 1) / (p.sum(1) + t.sum(1) + 1)
    if kind == "dice":
        return dice.mean()
    if kind == "bce+dice":
        return F.binary_cross_entropy_with_logits(logits, target, weight=weight) + dice.mean()
    raise ValueError(f"loss must be one of {LOSSES}, got {kind!r}")


class _Full(torch.nn.Module):
    """The training model with its whole forward (the refinement head included) in one ``forward``, so that
    DistributedDataParallel sees every parameter used."""

    def __init__(self, model: torch.nn.Module, cfg: Stage1Config, pooled: bool):
        super().__init__()
        self.model, self.cfg, self.pooled = model, cfg, pooled

    def forward(self, scene: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        return forward_full(self.model, scene, robot, self.cfg, pooled=self.pooled)


def _part_loss(net, cfg, data, *, idx, loss, focus_weight, camera_look, look_share, seed, step, part, device):
    """The loss of one part of a step's batch: the scenes at ``idx`` (sorted (b,) int64), the camera look drawn
    from a generator seeded by (``seed``, ``step``) or, when a step has several parts, (``seed``, ``step``,
    ``part``)."""
    if camera_look is not None:
        look_rng = np.random.default_rng([seed, step] if part is None else [seed, step, part])
        s = corrupt_scenes(data.scene[idx], data.robot[idx], cfg.workspace, camera_look, look_rng, look_share)
        s = torch.from_numpy(s).to(device)
    else:
        s = torch.from_numpy(data.scene[idx]).to(device).float()
    r = torch.from_numpy(data.robot[idx]).to(device)
    target = torch.from_numpy(data.targets(idx)).to(device).float()
    logits = net(s, r)
    w = None
    if focus_weight > 0:
        w = 1.0 + focus_weight * torch.from_numpy(data.focus_maps(idx)).to(device).float()[:, None]
    return loss_fn(logits.float(), target, loss, w)


def counts(prob: np.ndarray, target: np.ndarray, thr: float = 0.5) -> np.ndarray:
    """Per-scene (B, 3) true positives, predicted positives, target positives at ``thr``."""
    pred = prob >= thr
    t = target.astype(bool)
    ax = tuple(range(1, pred.ndim))
    return np.stack([(pred & t).sum(ax), pred.sum(ax), t.sum(ax)], axis=1)


@torch.no_grad()
def validate(model, cfg: Stage1Config, data: Stage1Data, batch: int = 16, device: str = "cpu") -> dict:
    """Mean per-scene IoU / Dice on ``data`` (model put in eval mode and back)."""

    was = model.training
    model.eval()
    rows = []
    for a in range(0, len(data), batch):
        idx = np.arange(a, min(a + batch, len(data)))
        s = torch.from_numpy(data.scene[idx]).to(device).float()
        r = torch.from_numpy(data.robot[idx]).to(device)
        logits = forward_full(model, s, r, cfg, pooled=data.pooled)
        rows.append(counts(torch.sigmoid(logits).cpu().numpy(), data.targets(idx)))
    model.train(was)
    return summarise(np.concatenate(rows))


def train(
    data: Stage1Data,
    cfg: Stage1Config,
    out: Path,
    epochs: int = 10,
    batch: int = 32,
    lr: float = 1e-4,
    loss: str = "mse",
    seed: int = 0,
    val: Stage1Data | None = None,
    resume: bool = True,
    max_minutes: float | None = None,
    max_steps: int | None = None,
    ckpt_every: int = 50,
    init: Path | None = None,
    progress: bool = True,
    command: str = "",
    device: str = "cpu",
    log=print,
    focus_weight: float = 0.0,
    camera_look=None,
    look_share: float = 0.5,
    look_path: str | None = None,
    dist: Dist | None = None,
    accum: int = 1,
    amp: bool = True,
) -> dict:
    """Train (or continue training) and write the checkpoint to ``out``. Returns the training record.

    ``focus_weight``: the bce weight of the focus cells (:class:`vbm.train.data.Stage1Data`: the border of
    A_valid nearest the robot, where the pick is made) is 1 + this; 0 weighs every cell alike.
    ``camera_look`` (a :class:`vbm.train.augment.CameraLook`): a share ``look_share`` of each batch is given
    the camera path's look (:func:`vbm.train.augment.corrupt_scenes`; needs full-resolution ``data``), drawn
    from a generator seeded by (``seed``, step), so a resumed run draws what the uninterrupted one would.

    ``dist`` (:func:`vbm.train.distributed.setup`): under torchrun each process trains on its share of every
    global batch of ``batch`` scenes (DistributedDataParallel); rank 0 alone validates, logs and writes ``out``.
    ``accum``: each process's share goes through in this many parts (less memory, batch norm over each part),
    one optimiser step after the last: one process at ``accum`` N takes the steps N processes take at the same
    ``batch``. ``amp``: mixed precision on CUDA."""
    from tqdm import tqdm

    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if camera_look is not None and data.pooled:
        raise ValueError("the camera look is drawn on full-resolution maps: load the data with full_res=True")
    out = Path(out)
    dist = dist or Dist(device=device)
    device = dist.device
    share = check_batch(batch, dist, accum)
    if not dist.main:
        log, progress = (lambda *_: None), False
    torch.manual_seed(seed)
    model = build(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    scaler = grad_scaler(dist, amp)
    state = {"epoch": 0, "pos": 0, "step": 0, "seconds": 0.0, "perm": None, "history": []}
    if resume and out.exists():
        ck = read_checkpoint(out)
        old = Stage1Config(**ck["config"])
        if old != cfg:
            raise Stage1Error(
                f"{out} holds a {old.describe()} but the command asks for a {cfg.describe()}; use another --out"
            )
        if "train_state" in ck:
            load_train_state(model, ck["train_state"])
            opt.load_state_dict(ck["optimizer"])
            for g in opt.param_groups:
                g["lr"] = lr
            state.update(ck["progress"])
            torch.set_rng_state(ck["rng"]["torch"])
            log(f"resuming {out}: epoch {state['epoch']}, step {state['step']}")
    if init is not None and state["step"] == 0:
        state["init"] = init_from(model, cfg, Path(init), log)
    n = len(data)
    if n < 1:
        raise ValueError("no training scenes")
    steps_per_epoch = math.ceil(n / batch)
    log(f"{cfg.arch} {cfg.widths}: {n_params(model)} parameters, {n} scenes, {steps_per_epoch} steps/epoch")
    if dist.on:
        log(f"{dist.world} processes, {share} scenes each per step ({torch.get_num_threads()} threads each)")
    net = wrap(_Full(model, cfg, data.pooled), dist)
    t_start = time.perf_counter()
    seconds0 = state["seconds"]
    rng = np.random.default_rng(seed + 7919 * state["epoch"])

    def save(final: bool = False):
        if not dist.main:
            return
        state["seconds"] = seconds0 + time.perf_counter() - t_start
        extra = {
            "train_state": train_state(model),
            "optimizer": opt.state_dict(),
            "progress": dict(state),
            "rng": {"torch": torch.get_rng_state()},
            "train": {
                "scenes": n,
                "seeds": [int(data.seeds.min()), int(data.seeds.max())],
                "epochs": state["epoch"] + state["pos"] / n,
                "steps": state["step"],
                "seconds": state["seconds"],
                "batch": batch,
                "lr": lr,
                "loss": loss,
                "focus_weight": focus_weight,
                "camera_look": look_path if camera_look is not None else None,
                "look_share": look_share if camera_look is not None else 0.0,
                "seed": seed,
                "parameters": n_params(model),
                "threads": torch.get_num_threads(),
                "device": str(device),
                "processes": dist.world,
                "accum": accum,
                "amp": bool(amp and str(device).startswith("cuda")),
            },
            "history": state["history"],
            "command": command,
            "init": state.get("init"),
        }
        save_checkpoint(out, cfg, model, extra)

    stop = max_steps is not None and state["step"] >= max_steps
    part_loss = partial(
        _part_loss,
        net,
        cfg,
        data,
        loss=loss,
        focus_weight=focus_weight,
        camera_look=camera_look,
        look_share=look_share,
        seed=seed,
        device=device,
    )
    model.train()
    while state["epoch"] < epochs and not stop:
        if state["perm"] is None or len(state["perm"]) != n:
            state["perm"] = rng.permutation(n)
        perm = state["perm"]
        bar = tqdm(
            total=steps_per_epoch,
            initial=state["pos"] // batch,
            desc=f"epoch {state['epoch'] + 1}/{epochs}",
            unit="batch",
            disable=not progress,
        )
        mine = epoch_share(perm, dist)
        while state["pos"] < n:
            rows = mine[state["pos"] // dist.world :][:share]
            parts = [np.sort(p) for p in (rows[a::accum] for a in range(accum)) if len(p)]
            value = 0.0
            for a, idx in enumerate(parts):
                part = None if dist.world * accum == 1 else dist.rank * accum + a
                with no_sync(net, a == len(parts) - 1):  # the backward inside: DDP syncs the last part only
                    with autocast(dist, amp):
                        loss_value = part_loss(idx=idx, step=state["step"], part=part) / len(parts)
                    (scaler.scale(loss_value) if scaler else loss_value).backward()
                value += float(loss_value.item())
            if scaler:
                scaler.step(opt)
                scaler.update()
            else:
                opt.step()
            opt.zero_grad(set_to_none=True)
            state["pos"] += min(batch, n - state["pos"])
            state["step"] += 1
            bar.update(1)
            bar.set_postfix(loss=f"{value:.4f}")
            if state["step"] % 10 == 0:
                state["history"].append({"step": state["step"], "loss": value})
            if ckpt_every and state["step"] % ckpt_every == 0:
                save()
            late = max_minutes is not None and time.perf_counter() - t_start > 60 * max_minutes
            if any_rank(late, dist):  # every rank stops at the same step
                stop = True
                break
            if max_steps is not None and state["step"] >= max_steps:
                stop = True
                break
        bar.close()
        if not stop:
            state["epoch"] += 1
            state["pos"] = 0
            state["perm"] = None
        if val is not None and len(val) and dist.main:
            v = validate(model, cfg, val, device=device)
            state["history"].append({"step": state["step"], "val_iou": v["iou"], "val_dice": v["dice"]})
            log(f"epoch {state['epoch']} step {state['step']}: val IoU {v['iou']:.4f} Dice {v['dice']:.4f}")
        save()
    if stop and max_steps is not None and state["step"] >= max_steps:
        log(f"stopped at step {state['step']} (max_steps)")
    elif stop:
        log(f"stopped after {max_minutes} min at epoch {state['epoch']} + {state['pos']}/{n} scenes")
    save(final=True)
    return {"steps": state["step"], "epochs": state["epoch"] + state["pos"] / n, "seconds": state["seconds"]}
