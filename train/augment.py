"""What the camera path does to an ortho map, as a training-time corruption of analytic maps.

Camera-path maps (fused depth from 8 RGB-D cameras) differ from the analytic maps stage 1 is trained on almost
only around height steps (``vbm-eval corruption``, BENCHMARKS.md): the cameras see the sides of boxes,
so the floor cell just outside a box edge often holds part of the side (a height between the floor and the
top, a dark shaded colour), the top's edge cells sit a little lower, and tops are shaded a few percent darker.
Replacing only those cells of a camera map by the analytic ones brings stage 1 back to its analytic IoU.

:class:`CameraLook` holds what was measured on paired maps of the simulated rig: samples of the outer rim
(height as a fraction of the neighbouring top, colour as a ratio of the top's colour, or "left as floor"),
samples of the inner rim (height offset, colour ratio), the tops' colour ratio and height offset, and the
share of unknown cells. :func:`corrupt` draws a camera-looking map from an analytic one with them, for
training (``vbm-train stage1 --camera-look``). Fitted by ``vbm-eval corruption --look-out FILE``; the
shipped fit is :data:`DEFAULT_LOOK`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vbm.policy.robot import self_mask

STEP_M = 0.05  # a height step (m) that makes an edge
DEFAULT_LOOK = Path(__file__).with_name("data") / "camera_look.json"

FLOOR, OUTER, INNER, TOP = 0, 1, 2, 3  # cell kinds of :func:`cell_kinds`
KINDS = ("floor", "outer", "inner", "top")


class CameraLook(BaseModel):
    """Measured camera-path look of an ortho map (see module doc). Colours are 0..255, heights metres.

    outer: (N, 5) rows [left_as_floor (0/1), height / neighbour top height, r, g, b ratio to the top's colour].
    inner: (N, 4) rows [height offset m, r, g, b ratio to the cell's own colour].
    top_ratio: mean, sd of the tops' colour ratio; top_dh: mean, sd of their height offset (m).
    unknown: share of unknown cells per kind (floor, outer, inner, top).
    """

    model_config = ConfigDict(extra="forbid")
    outer: list[list[float]]
    inner: list[list[float]]
    top_ratio: tuple[float, float] = (1.0, 0.0)
    top_dh: tuple[float, float] = (0.0, 0.0)
    unknown: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    scenes: int = 0
    frames: int = 0
    calib_error: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def load(cls, path: Path | str = DEFAULT_LOOK) -> CameraLook:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no camera-look model at {path} (fit one: vbm-eval corruption --look-out)")
        look = cls.model_validate_json(path.read_text())
        if (
            not look.outer
            or not look.inner
            or any(len(r) != 5 for r in look.outer)
            or any(len(r) != 4 for r in look.inner)
        ):
            raise ValueError(f"{path}: outer rows need 5 values and inner rows 4, and neither may be empty")
        return look


def _shifts(a: np.ndarray, fill) -> list[np.ndarray]:
    """The 8 neighbour views of (H, W, ...) ``a`` (cells beyond the border get ``fill``)."""
    H, W = a.shape[:2]
    p = np.pad(a, ((1, 1), (1, 1)) + ((0, 0),) * (a.ndim - 2), constant_values=fill)
    return [p[1 + dv : 1 + dv + H, 1 + du : 1 + du + W] for dv in (-1, 0, 1) for du in (-1, 0, 1) if dv or du]


def neighbour_top(height: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The highest of each cell's 8 neighbours: (H, W) height (m) and (H, W, 3) its colour."""
    best_h = np.full(height.shape, -np.inf, dtype=np.float32)
    best_c = np.zeros(rgb.shape, dtype=rgb.dtype)
    for h, c in zip(_shifts(height, -np.inf), _shifts(rgb, 0), strict=True):
        up = h > best_h
        best_h[up] = h[up]
        best_c[up] = c[up]
    return best_h, best_c


def cell_kinds(height: np.ndarray) -> np.ndarray:
    """(H, W) int8 kind of every cell of an analytic height map (m): FLOOR, OUTER (a cell with a neighbour more
    than STEP_M higher: just outside an edge), INNER (a top cell with a neighbour more than STEP_M lower) or TOP
    (any other cell higher than STEP_M)."""
    hi = np.max(np.stack(_shifts(height, -np.inf)), axis=0)
    lo = np.min(np.stack(_shifts(height, np.inf)), axis=0)
    kind = np.full(height.shape, FLOOR, dtype=np.int8)
    kind[height > STEP_M] = TOP
    kind[(height > STEP_M) & (lo < height - STEP_M)] = INNER
    kind[hi > height + STEP_M] = OUTER
    return kind


def corrupt(
    rgb: np.ndarray, height: np.ndarray, look: CameraLook, rng: np.random.Generator, keep: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A camera-looking version of an analytic ortho map.

    Args:
        rgb: (H, W, 3) colours 0..255 (any float or uint8 dtype); height: (H, W) metres above the floor.
        look: the measured statistics; rng: the random source (seeded by the caller).
        keep: (H, W) bool cells left as they are (the robot, which the planner draws itself).
    Returns:
        rgb (H, W, 3) float32 0..255, height (H, W) float32 m, known (H, W) bool; unknown cells are black and
        0 m high, as the camera path leaves them.
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    height = np.asarray(height, dtype=np.float32)
    kind = cell_kinds(height)
    if keep is not None:
        kind = np.where(keep, -1, kind)
    out_rgb, out_h = rgb.copy(), height.copy()
    nb_h, nb_c = neighbour_top(height, rgb)

    m = kind == OUTER
    if m.any():
        s = np.asarray(look.outer, dtype=np.float32)[rng.integers(len(look.outer), size=int(m.sum()))]
        side = s[:, 0] < 0.5
        idx = np.flatnonzero(m.reshape(-1))[side]
        out_h.reshape(-1)[idx] = np.clip(s[side, 1], 0, 1) * nb_h.reshape(-1)[idx]
        out_rgb.reshape(-1, 3)[idx] = s[side, 2:5] * nb_c.reshape(-1, 3)[idx]
    m = kind == INNER
    if m.any():
        s = np.asarray(look.inner, dtype=np.float32)[rng.integers(len(look.inner), size=int(m.sum()))]
        out_h[m] = np.maximum(height[m] + s[:, 0], 0)
        out_rgb[m] = rgb[m] * s[:, 1:4]
    m = kind == TOP
    if m.any():
        n = int(m.sum())
        out_rgb[m] = rgb[m] * rng.normal(look.top_ratio[0], look.top_ratio[1], size=(n, 1)).astype(np.float32)
        out_h[m] = np.maximum(height[m] + rng.normal(look.top_dh[0], look.top_dh[1], size=n), 0)
    known = np.ones(height.shape, dtype=bool)
    for k, share in enumerate(look.unknown):
        if share > 0:
            m = kind == k
            known[m] = rng.random(int(m.sum())) >= share
    out_rgb[~known] = 0
    out_h[~known] = 0
    return np.clip(out_rgb, 0, 255), out_h, known


def corrupt_scenes(
    scene: np.ndarray, robots: np.ndarray, ws, look: CameraLook, rng: np.random.Generator, prob: float = 0.5
) -> np.ndarray:
    """Corrupt a share ``prob`` of a batch of full-resolution network inputs (:func:`vbm.policy.model.scene_tensor`:
    (B, 4, H, W) float, RGB in [-0.5, 0.5], height / ``ws.z_max``) with :func:`corrupt`; the robot's own cells
    (:func:`vbm.policy.robot.self_mask` at (B, 3) ``robots``) are left as they are. Returns a new array."""
    out = np.array(scene, dtype=np.float32, copy=True)
    for b in np.flatnonzero(rng.random(len(out)) < prob):
        rgb = (np.moveaxis(out[b, :3], 0, -1) + 0.5) * 255.0
        rgb, h, _ = corrupt(rgb, out[b, 3] * ws.z_max, look, rng, keep=self_mask(robots[b], ws))
        out[b, :3] = np.moveaxis(rgb, -1, 0) / 255.0 - 0.5
        out[b, 3] = h / ws.z_max
    return out
