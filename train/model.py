"""The stage-1 training model (e2cnn for the equivariant Transporter), its plain-torch export and checkpoint
writing. Inference (:mod:`vbm.policy.model`) reads what :func:`save_checkpoint` writes and needs none of this."""

from __future__ import annotations

from pathlib import Path

import torch

from vbm.policy.model import CKPT_FORMAT, IN_CH, Stage1Config, build_exported
from vbm.policy.model_robot import robot_stamp
from vbm.policy.nets import Transporter


def build(cfg: Stage1Config) -> torch.nn.Module:
    """The training model: e2cnn's C8 Transporter (equivariant) or the plain U-Net (its export is itself)."""
    if cfg.arch == "unet":
        return build_exported(cfg)
    from vbm.train.equivariant import equivariant_refine, equivariant_unet

    K = cfg.workspace.n_rot
    cfg.model_shape()
    key = equivariant_unet(IN_CH, cfg.widths, cfg.dim)
    query = equivariant_unet(IN_CH, cfg.widths, cfg.dim)
    head = equivariant_refine(K, IN_CH, cfg.refine) if cfg.refine else None
    return Transporter(key, query, cfg.crop, K, head)


def export_model(model: torch.nn.Module, cfg: Stage1Config) -> torch.nn.Module:
    """Plain-torch inference copy (eval mode) of a training model."""
    if cfg.arch == "unet":
        out = build_exported(cfg)
        out.load_state_dict(model.state_dict())
        return out.eval()
    from vbm.train.equivariant import export_head, export_unet

    head = export_head(model.refine) if cfg.refine else None
    out = Transporter(export_unet(model.key), export_unet(model.query), cfg.crop, cfg.workspace.n_rot, head)
    with torch.no_grad():
        out.bias.copy_(model.bias)
    return out.eval()


def save_checkpoint(path: Path, cfg: Stage1Config, model: torch.nn.Module, extra: dict | None = None) -> None:
    """Checkpoint with the config, the training state, the exported (plain torch) inference weights and the robot
    description it was trained for (``robot``: the active one unless ``extra`` names it,
    :func:`vbm.policy.model_robot.robot_stamp`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    exported = export_model(model, cfg).cpu()
    data = {
        "format": CKPT_FORMAT,
        "config": cfg.model_dump(mode="json"),
        "exported": exported.state_dict(),
        "robot": robot_stamp(),
        **(extra or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(data, tmp)
    tmp.replace(path)
