"""Stage 1 (pi_bp) on torch: input preparation, checkpoints and the torch model behind the public inference API.

Public entry point: :class:`Stage1Policy` (``Stage1Policy.load()`` reads the robot's own checkpoint, else the
shipped one, no network access; a model trained for another robot is refused). ``predict(ortho, robot_pose)``
gives the (K, H, W) feasibility map in [0, 1] on the workspace grid, channel k = world yaw
``theta_k = 2*pi*k/K`` (:mod:`policy.nets` explains how the channels relate to the robot's heading);
``propose(...)`` gives world poses ``(x, y, yaw)``.

Inference uses plain torch only; the training model (e2cnn), its export and checkpoint writing are in
:mod:`vbm.train.model`. The configuration and the input checks live in :mod:`vbm.policy.stage1_spec` (no
torch), shared with the same model exported to ONNX (:class:`vbm.policy.runtime.OnnxStage1`, which the planner
runs when the export is there: ``policy.runtime``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vbm.common.robot_description import active_robot
from vbm.common.workspace import Workspace
from vbm.policy.model_robot import check_models
from vbm.policy.nets import (
    N_GROUP,
    PlainStage1,
    Transporter,
    channels,
    plain_refine,
    plain_unet,
    refined,
    robot_crop,
)
from vbm.policy.stage1_spec import (  # noqa: F401 - the model's config and API, re-exported for its users
    ARCHS,
    CKPT_FORMAT,
    IN_CH,
    SHIPPED,
    Stage1Base,
    Stage1Config,
    Stage1Error,
    check_compatible,
)

# ------------------------------------------------------------------------------------ building


def build_exported(cfg: Stage1Config) -> torch.nn.Module:
    """The plain-torch inference shape of a stage-1 model (training builds the e2cnn one: :mod:`vbm.train.model`)."""
    K = cfg.workspace.n_rot
    cfg.model_shape()
    if cfg.arch == "unet":
        return PlainStage1(plain_unet(IN_CH, cfg.widths, K), plain_refine(K, IN_CH, cfg.refine) if cfg.refine else None)
    ch = channels(cfg.widths)
    head = plain_refine(K, IN_CH, N_GROUP * cfg.refine) if cfg.refine else None
    return Transporter(plain_unet(IN_CH, ch, cfg.dim), plain_unet(IN_CH, ch, cfg.dim), cfg.crop, K, head)


# ------------------------------------------------------------------------------------- inputs


def scene_tensor(rgb: np.ndarray, height: np.ndarray, ws: Workspace) -> torch.Tensor:
    """(…, H, W, 3) uint8 + (…, H, W) float heights -> (…, 4, H, W) float32 network input.

    RGB is scaled to [-0.5, 0.5], height to [0, 1] by ``ws.z_max`` (per-channel affine maps: rotation
    commutes with them).
    """
    rgb_t = torch.as_tensor(np.asarray(rgb)).float().movedim(-1, -3) / 255.0 - 0.5
    h = torch.as_tensor(np.asarray(height, dtype=np.float32)).unsqueeze(-3) / ws.z_max
    return torch.cat([rgb_t, h], dim=-3)


def pool(scene: torch.Tensor, cfg: Stage1Config) -> torch.Tensor:
    """Full-resolution scene -> the model's resolution (average pooling by ``cfg.downsample``)."""
    return F.avg_pool2d(scene, cfg.downsample) if cfg.downsample > 1 else scene


def model_inputs(
    scene: torch.Tensor, robot: torch.Tensor, cfg: Stage1Config, pooled: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 4, H, W) scene (full resolution, or already :func:`pool`-ed) + (B, 3) robot poses ->
    (model-resolution scene, robot crop)."""
    ws = cfg.workspace
    if not pooled:
        scene = pool(scene, cfg)
    if cfg.arch == "unet":
        return scene, torch.zeros(scene.shape[0], 0)
    extent = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
    return scene, robot_crop(scene, robot, cfg.crop, extent, ws.pixel * cfg.downsample)


def upsample(logits: torch.Tensor, cfg: Stage1Config) -> torch.Tensor:
    if cfg.downsample > 1:
        return F.interpolate(logits, scale_factor=cfg.downsample, mode="bilinear", align_corners=False)
    return logits


def forward_full(
    model: torch.nn.Module, scene: torch.Tensor, robot: torch.Tensor, cfg: Stage1Config, pooled: bool = False
) -> torch.Tensor:
    """(B, 4, H, W) full-res scene (or, without a refinement head, the :func:`pool`-ed one) + (B, 3) poses ->
    (B, K, H, W) logits on the workspace grid."""
    if pooled and cfg.refine:
        raise ValueError("a model with a refinement head needs the full-resolution scene")
    s, q = model_inputs(scene, robot, cfg, pooled=pooled)
    logits = upsample(model(s, q), cfg)
    return refined(model, logits, scene)


# --------------------------------------------------------------------------------- checkpoints


def read_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file
        raise Stage1Error(f"{path} is not a stage-1 checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != CKPT_FORMAT or "config" not in data:
        raise Stage1Error(f"{path} is not a stage-1 checkpoint (format {CKPT_FORMAT})")
    return data


# ------------------------------------------------------------------------------------ the policy


def fuse_bn(model: torch.nn.Module) -> torch.nn.Module:
    """Fold every eval-mode Conv2d + BatchNorm2d pair of the U-Net blocks into one Conv2d (in place)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for mod in model.modules():
        if isinstance(mod, torch.nn.Sequential):
            for i in range(len(mod) - 1):
                conv, bn = mod[i], mod[i + 1]
                if isinstance(conv, torch.nn.Conv2d) and isinstance(bn, torch.nn.BatchNorm2d):
                    mod[i] = fuse_conv_bn_eval(conv, bn)
                    mod[i + 1] = torch.nn.Identity()
    return model


class Stage1Policy(Stage1Base):
    """Inference wrapper around an exported stage-1 model on torch (plain torch, eval mode, no e2cnn); the
    input checks, ``predict`` and ``propose`` are :class:`~vbm.policy.stage1_spec.Stage1Base`'s."""

    runtime = "torch"

    def __init__(self, model: torch.nn.Module, cfg: Stage1Config, meta: dict | None = None, path: Path | None = None):
        self.model = fuse_bn(model.eval())
        self.cfg = cfg
        self.meta = meta or {}
        self.path = None if path is None else Path(path)

    @classmethod
    def load(
        cls,
        path: Path | None = None,
        arch: str | None = None,
        workspace: Workspace | None = None,
        robot_check: bool = True,
    ) -> Stage1Policy:
        """Load a checkpoint (default: the active robot's own, ``models.stage1`` of its description, else the shipped
        one). ``arch``/``workspace``: what the caller expects. ``robot_check``: refuse a model trained for another
        robot than the active one (:class:`vbm.policy.model_robot.ModelRobotError`; the planner checks itself, with
        its override)."""
        path = Path(path) if path is not None else (active_robot().model_file("stage1") or SHIPPED)
        data = read_checkpoint(path)
        if robot_check:
            check_models({f"stage-1 model {path}": data})
        try:
            cfg = Stage1Config(**data["config"])
        except ValueError as exc:
            raise Stage1Error(f"{path}: bad model config: {exc}") from None
        check_compatible(cfg, path, arch, workspace)
        model = build_exported(cfg)
        try:
            model.load_state_dict(data["exported"])
        except RuntimeError as exc:
            raise Stage1Error(f"{path}: weights do not fit architecture {cfg.arch!r} {cfg.widths}: {exc}") from None
        meta = {k: v for k, v in data.items() if k in ("train", "history", "command", "robot")}
        return cls(model, cfg, meta, path)

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_batch(self, rgb: np.ndarray, height: np.ndarray, robot: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8, (B, H, W) heights, (B, 3) poses -> (B, K, H, W) float32 in [0, 1]."""
        rgb, height, robot = self._checked_batch(rgb, height, robot)
        scene = scene_tensor(rgb, height, self.workspace)
        logits = forward_full(self.model, scene, torch.as_tensor(robot, dtype=torch.float32), self.cfg)
        return torch.sigmoid(logits).numpy()
