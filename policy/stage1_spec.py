"""What a stage-1 model is, whatever runs it: its configuration, the checks of its inputs and the public API.

:class:`Stage1Config` (stored in every checkpoint and in every ONNX export) and :class:`Stage1Base` (input
checks, ``predict`` / ``propose``) need neither torch nor ONNX Runtime: :class:`vbm.policy.model.Stage1Policy`
runs a model on torch, :class:`vbm.policy.runtime.OnnxStage1` on ONNX Runtime; both implement
:meth:`Stage1Base.predict_batch` and share the rest.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.orthomap import OrthoMap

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


def check_compatible(cfg: Stage1Config, path: Path, arch: str | None, workspace: Workspace | None) -> None:
    """Raise naming both sides when a checkpoint's architecture or grid is not the one asked for."""
    if arch is not None and cfg.arch != arch:
        raise Stage1Error(f"checkpoint {path} holds architecture {cfg.arch!r} but {arch!r} was asked for")
    if workspace is not None and cfg.workspace != workspace:
        want = Stage1Config(workspace=workspace).grid_text()
        raise Stage1Error(f"checkpoint {path} was trained for grid {cfg.grid_text()} but the workspace is {want}")


def fft_size(n: int) -> int:
    """Smallest 2^a or 3 * 2^a >= n (the FFT lengths that run fastest here; 128 beats 125 by 1.6x): the padded
    size of the Transporter's correlation (:func:`vbm.policy.nets.correlate`, and the ONNX runtime's)."""
    best = 1 << max(n - 1, 0).bit_length()
    three = 3 * (1 << max((n + 2) // 3 - 1, 0).bit_length())
    return min(best, three)


def scene_array(rgb: np.ndarray, height: np.ndarray, ws: Workspace) -> np.ndarray:
    """(…, H, W, 3) uint8 + (…, H, W) float heights -> (…, 4, H, W) float32 network input, the same values as
    :func:`vbm.policy.model.scene_tensor` (the same float32 operations): RGB scaled to [-0.5, 0.5], height to
    [0, 1] by ``ws.z_max``."""
    rgb_f = np.moveaxis(np.asarray(rgb).astype(np.float32), -1, -3) / np.float32(255.0) - np.float32(0.5)
    h = np.asarray(height, dtype=np.float32)[..., None, :, :] / np.float32(ws.z_max)
    return np.concatenate([rgb_f, h], axis=-3)


class Stage1Base:
    """The public API of a loaded stage-1 model; subclasses run the network (:meth:`predict_batch`).

    Attributes: ``cfg`` (:class:`Stage1Config`), ``meta`` (how it was trained), ``path`` (the checkpoint it was
    loaded from, or None for a model built in memory), ``runtime`` (``torch`` | ``onnx``)."""

    cfg: Stage1Config
    meta: dict
    path: Path | None = None
    runtime: str = ""

    @property
    def workspace(self) -> Workspace:
        return self.cfg.workspace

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

    def _checked_batch(self, rgb, height, robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The batch's arrays after the shape and value checks (a :class:`Stage1Error` names the problem)."""
        rgb, height, robot = np.asarray(rgb), np.asarray(height), np.asarray(robot, dtype=np.float64)
        if rgb.ndim != 4 or height.ndim != 3 or robot.ndim != 2:
            raise Stage1Error(
                f"batch shapes must be (B, H, W, 3), (B, H, W), (B, 3); got {rgb.shape}, {height.shape}, {robot.shape}"
            )
        self._check(rgb, height, robot)
        return rgb, height, robot

    def predict_batch(self, rgb: np.ndarray, height: np.ndarray, robot: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8, (B, H, W) heights, (B, 3) poses -> (B, K, H, W) float32 in [0, 1]."""
        raise NotImplementedError

    def _one(self, ortho: OrthoMap, robot_pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One scene as a batch of one: (1, H, W, 3), (1, H, W), (1, 3), after checking its types."""
        if not isinstance(ortho, OrthoMap):
            raise Stage1Error(f"expected an OrthoMap, got {type(ortho).__name__}")
        robot = np.asarray(robot_pose, dtype=np.float64).reshape(-1)
        if robot.shape != (3,):
            raise Stage1Error(f"robot pose must be (x, y, yaw), got {robot.tolist()}")
        return ortho.rgb[None], ortho.height[None], robot[None]

    def predict(self, ortho: OrthoMap, robot_pose) -> np.ndarray:
        """One scene -> (K, H, W) float32 feasibility in [0, 1]; channel k = world yaw 2*pi*k/K."""
        return self.predict_batch(*self._one(ortho, robot_pose))[0]

    def propose(self, ortho: OrthoMap, robot_pose, threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """Feasible base poses: ((N, 3) world poses (x, y, yaw) at cell centres / bin yaws, (N,) scores),
        highest score first."""
        prob = self.predict(ortho, robot_pose)
        kvu = np.argwhere(prob >= threshold)
        score = prob[kvu[:, 0], kvu[:, 1], kvu[:, 2]]
        order = np.argsort(-score, kind="stable")
        return self.workspace.index_to_pose(kvu[order]), score[order]
