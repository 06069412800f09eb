"""Stage 1 (pi_bp): model configuration, input preparation, checkpoints and the public inference API.

Public entry point: :class:`Stage1Policy` (``Stage1Policy.load()`` reads the shipped checkpoint, no
network access). ``predict(ortho, robot_pose)`` gives the (K, H, W) feasibility map in [0, 1] on the
workspace grid, channel k = world yaw ``theta_k = 2*pi*k/K`` (:mod:`policy.nets` explains how the channels
relate to the robot's heading); ``propose(...)`` gives world poses ``(x, y, yaw)``.

Inference uses plain torch only; the training model (e2cnn), its export and checkpoint writing are in
:mod:`vbm.train.model`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, field_validator

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.orthomap import OrthoMap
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

CKPT_FORMAT = 1
ARCHS = ("equivariant", "unet")
SHIPPED = Path(__file__).parent / "models" / "stage1_equivariant.pt"
IN_CH = 4  # RGB + height


class Stage1Error(ValueError):
    """Bad input to stage 1 (shape, values, pose, checkpoint); the message says what and why."""


class Stage1Config(BaseModel):
    """Architecture of a stage-1 model (stored in every checkpoint).

    Attributes:
        arch: ``equivariant`` (C8 Transporter) or ``unet`` (plain U-Net ablation).
        widths: per U-Net level: regular C8 fields (equivariant; 8 channels each) or channels (unet).
        dim: scalar feature channels the key and query nets output (equivariant only).
        crop: query crop edge in model pixels (odd), centred on the robot.
        downsample: the scene is average-pooled by this factor before the nets; the logits are upsampled
            back (bilinear) to the workspace grid.
        refine: width of a full-resolution refinement head on the upsampled logits and the full-resolution
            scene (regular C8 fields for equivariant, channels for unet; 0 = none).
        workspace: the grid the model was trained on.
    """

    model_config = ConfigDict(extra="forbid")

    arch: str = "equivariant"
    widths: list[int] = Field(default_factory=lambda: [4, 8, 16, 32])
    dim: int = Field(8, ge=1)
    crop: int = Field(25, ge=3)
    downsample: int = Field(2, ge=1)
    refine: int = Field(0, ge=0)
    workspace: Workspace = DEFAULT_WORKSPACE

    @field_validator("arch")
    @classmethod
    def _arch(cls, v: str) -> str:
        if v not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {v!r}")
        return v

    @field_validator("crop")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"crop must be odd (centred on the robot), got {v}")
        return v

    @field_validator("widths")
    @classmethod
    def _widths(cls, v: list[int]) -> list[int]:
        if not v or any(w < 1 for w in v):
            raise ValueError(f"widths must be positive integers, got {v}")
        return v

    def model_shape(self) -> tuple[int, int]:
        H, W = self.workspace.shape
        div = self.downsample * 2 ** (len(self.widths) - 1)
        if H % div or W % div:
            raise ValueError(f"grid {H}x{W} is not divisible by downsample*2^(levels-1) = {div}")
        return H // self.downsample, W // self.downsample

    def describe(self) -> str:
        """One line naming the architecture and the grid (for errors that compare two configs)."""
        return (
            f"{self.arch} model {self.widths} (dim {self.dim}, crop {self.crop}, downsample {self.downsample}, "
            f"refine {self.refine}, grid {self.grid_text()})"
        )

    def grid_text(self) -> str:
        ws = self.workspace
        return (
            f"{ws.height}x{ws.width} @ {ws.pixel} m, K={ws.n_rot}, "
            f"x [{ws.x_min}, {ws.x_max}], y [{ws.y_min}, {ws.y_max}]"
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


def check_compatible(cfg: Stage1Config, path: Path, arch: str | None, workspace: Workspace | None) -> None:
    """Raise naming both sides when a checkpoint's architecture or grid is not the one asked for."""
    if arch is not None and cfg.arch != arch:
        raise Stage1Error(f"checkpoint {path} holds architecture {cfg.arch!r} but {arch!r} was asked for")
    if workspace is not None and cfg.workspace != workspace:
        want = Stage1Config(workspace=workspace).grid_text()
        raise Stage1Error(f"checkpoint {path} was trained for grid {cfg.grid_text()} but the workspace is {want}")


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


class Stage1Policy:
    """Inference wrapper around an exported stage-1 model (plain torch, eval mode, no e2cnn)."""

    def __init__(self, model: torch.nn.Module, cfg: Stage1Config, meta: dict | None = None):
        self.model = fuse_bn(model.eval())
        self.cfg = cfg
        self.meta = meta or {}

    @property
    def workspace(self) -> Workspace:
        return self.cfg.workspace

    @classmethod
    def load(
        cls, path: Path | None = None, arch: str | None = None, workspace: Workspace | None = None
    ) -> Stage1Policy:
        """Load a checkpoint (default: the shipped one). ``arch``/``workspace``: what the caller expects."""
        path = Path(path) if path is not None else SHIPPED
        data = read_checkpoint(path)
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
        meta = {k: v for k, v in data.items() if k in ("train", "history", "command")}
        return cls(model, cfg, meta)

    # ---------------------------------------------------------------- validation
    def _check(self, rgb: np.ndarray, height: np.ndarray, robot: np.ndarray) -> None:
        ws = self.workspace
        shape = ws.shape
        if rgb.shape[-3:] != (*shape, 3):
            raise Stage1Error(f"rgb must be (H, W, 3) = {(*shape, 3)} for this model's grid, got {rgb.shape}")
        if height.shape[-2:] != shape:
            raise Stage1Error(f"height must be (H, W) = {shape} for this model's grid, got {height.shape}")
        if not np.isfinite(height).all():
            raise Stage1Error("height has NaN or inf values; fill unknown cells before planning")
        robot = np.asarray(robot, dtype=np.float64)
        if robot.shape[-1:] != (3,) or not np.isfinite(robot).all():
            raise Stage1Error(f"robot pose must be finite (x, y, yaw), got {robot.tolist()}")
        inside = ws.contains_xy(robot[..., :2])
        if not np.all(inside):
            raise Stage1Error(
                f"robot pose {robot.tolist()} is outside the workspace x [{ws.x_min}, {ws.x_max}], "
                f"y [{ws.y_min}, {ws.y_max}]"
            )

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_batch(self, rgb: np.ndarray, height: np.ndarray, robot: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8, (B, H, W) heights, (B, 3) poses -> (B, K, H, W) float32 in [0, 1]."""
        rgb, height, robot = np.asarray(rgb), np.asarray(height), np.asarray(robot, dtype=np.float64)
        if rgb.ndim != 4 or height.ndim != 3 or robot.ndim != 2:
            raise Stage1Error(
                f"batch shapes must be (B, H, W, 3), (B, H, W), (B, 3); got {rgb.shape}, {height.shape}, {robot.shape}"
            )
        self._check(rgb, height, robot)
        scene = scene_tensor(rgb, height, self.workspace)
        logits = forward_full(self.model, scene, torch.as_tensor(robot, dtype=torch.float32), self.cfg)
        return torch.sigmoid(logits).numpy()

    def predict(self, ortho: OrthoMap, robot_pose) -> np.ndarray:
        """One scene -> (K, H, W) float32 feasibility in [0, 1]; channel k = world yaw 2*pi*k/K."""
        if not isinstance(ortho, OrthoMap):
            raise Stage1Error(f"expected an OrthoMap, got {type(ortho).__name__}")
        robot = np.asarray(robot_pose, dtype=np.float64).reshape(-1)
        if robot.shape != (3,):
            raise Stage1Error(f"robot pose must be (x, y, yaw), got {robot.tolist()}")
        return self.predict_batch(ortho.rgb[None], ortho.height[None], robot[None])[0]

    def propose(self, ortho: OrthoMap, robot_pose, threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """Feasible base poses: ((N, 3) world poses (x, y, yaw) at cell centres / bin yaws, (N,) scores),
        highest score first."""
        prob = self.predict(ortho, robot_pose)
        kvu = np.argwhere(prob >= threshold)
        score = prob[kvu[:, 0], kvu[:, 1], kvu[:, 2]]
        order = np.argsort(-score, kind="stable")
        return self.workspace.index_to_pose(kvu[order]), score[order]
