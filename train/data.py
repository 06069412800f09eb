"""Training data for stage 1: datagen shards -> compact in-memory arrays (model-resolution scenes, packed masks)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vbm.common.workspace import Workspace


@dataclass
class Stage1Data:
    """N scenes ready for training.

    Attributes:
        scene: (N, 4, h, w) float16 network input: at the model's resolution (``pooled``), or at the workspace's
            (models with a refinement head, which also look at the full-resolution scene).
        robot: (N, 3) float32 start poses (x, y, yaw).
        mask: (N, ceil(K*H*W/8)) uint8, np.packbits of the (K, H, W) A_valid target at full resolution.
        seeds: (N,) int64 scene seeds.
        focus: (N, ceil(H*W/8)) uint8, np.packbits of the (H, W) cells where the choice is made: valid poses
            within ``FOCUS_M`` of the cheapest one's navigation cost and ``FOCUS_CELLS`` around them (the
            border of A_valid nearest the robot, where false positives and misses decide the pick); zeros for
            shards without the candidates' costs.
    """

    scene: np.ndarray
    robot: np.ndarray
    mask: np.ndarray
    seeds: np.ndarray
    shape: tuple[int, int, int]  # (K, H, W)
    pooled: bool = True
    focus: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.seeds)

    def targets(self, idx: np.ndarray) -> np.ndarray:
        K, H, W = self.shape
        return np.unpackbits(self.mask[idx], axis=1, count=K * H * W).reshape(len(idx), K, H, W)

    def focus_maps(self, idx: np.ndarray) -> np.ndarray:
        """(B, H, W) {0, 1} uint8 focus cells of the scenes at ``idx`` (zeros without focus data)."""
        _, H, W = self.shape
        if self.focus is None:
            return np.zeros((len(idx), H, W), np.uint8)
        return np.unpackbits(self.focus[idx], axis=1, count=H * W).reshape(len(idx), H, W)

    def subset(self, idx: np.ndarray | slice) -> Stage1Data:
        """The scenes at ``idx`` (a slice gives views, not copies: the full-resolution scenes are GBs)."""
        focus = None if self.focus is None else self.focus[idx]
        return Stage1Data(
            self.scene[idx], self.robot[idx], self.mask[idx], self.seeds[idx], self.shape, self.pooled, focus
        )


def split_folders(parts: list[Stage1Data], val: int) -> tuple[Stage1Data, Stage1Data | None]:
    """(training, validation) scenes of one or more folders' data: each folder keeps the last of its scenes for
    validation, ``val`` in all shared in proportion to the folders' sizes (at most a fifth of each, rounded up), so
    a mix of scene families validates on every family. ``val`` 0: no validation set."""
    if not parts:
        raise ValueError("no data folders")
    total = sum(len(p) for p in parts)
    trains, vals = [], []
    for p in parts:
        n = min(-(-val * len(p) // total), len(p) // 5) if val else 0
        trains.append(p.subset(slice(0, len(p) - n)))
        if n:
            vals.append(p.subset(slice(len(p) - n, len(p))))
    return concat(trains), (concat(vals) if vals else None)


def concat(parts: list[Stage1Data]) -> Stage1Data:
    """One :class:`Stage1Data` of several (same grid and resolution; copies the arrays unless there is one)."""
    if len(parts) == 1:
        return parts[0]
    shapes = {(p.shape, p.pooled, p.scene.shape[1:]) for p in parts}
    if len(shapes) != 1:
        raise ValueError(f"the data folders differ in grid or resolution: {sorted(map(str, shapes))}")
    focus = None if any(p.focus is None for p in parts) else np.concatenate([p.focus for p in parts])
    return Stage1Data(
        np.concatenate([p.scene for p in parts]),
        np.concatenate([p.robot for p in parts]),
        np.concatenate([p.mask for p in parts]),
        np.concatenate([p.seeds for p in parts]),
        parts[0].shape,
        parts[0].pooled,
        focus,
    )


def check_grid(folder: Path, ws: Workspace) -> None:
    """Fail if the datagen folder's manifest names another workspace than the model's."""
    man = Path(folder) / "manifest.json"
    if man.exists():
        cfg = json.loads(man.read_text()).get("config", {})
        if "workspace" in cfg and Workspace(**cfg["workspace"]) != ws:
            raise ValueError(
                f"{folder} was generated on workspace {cfg['workspace']}, the model uses {ws.model_dump()}"
            )


def load(
    folder: Path, shards: list[Path], cfg, limit: int | None = None, progress: bool = True, full_res: bool = False
) -> Stage1Data:
    """Read the ``shards`` of datagen ``folder`` (in seed order) into a :class:`Stage1Data` at the resolution
    of ``cfg`` (a Stage1Config), or at the workspace's with ``full_res`` (for maps corrupted in training before
    they are pooled). The datagen side lists a folder's shards (it owns the folder's layout)."""
    from tqdm import tqdm

    from vbm.policy.model import pool, scene_tensor

    ws = cfg.workspace
    K, (H, W) = ws.n_rot, ws.shape
    check_grid(folder, ws)
    scenes, robots, masks, seeds, focus = [], [], [], [], []
    n = 0
    for path in tqdm(shards, desc="loading shards", unit="shard", disable=not progress):
        try:  # each array once (indexing an NpzFile per sample decompresses the whole array every time)
            with np.load(path) as d:
                arr = {k: d[k] for k in ("rgb", "height", "robot", "a_valid", "seeds")}
                if {"cand_kvu", "cand_cost", "cand_start"} <= set(d.files):
                    arr.update({k: d[k] for k in ("cand_kvu", "cand_cost", "cand_start")})
        except Exception as exc:  # noqa: BLE001 - a shard still being written or torn
            tqdm.write(f"skipping unreadable shard {path.name}: {exc}")
            continue
        take = len(arr["seeds"]) if limit is None else min(len(arr["seeds"]), limit - n)
        if take <= 0:
            break
        if arr["a_valid"].shape[1] != (K * H * W + 7) // 8 or arr["rgb"].shape[1:3] != (H, W):
            raise ValueError(f"{path} does not hold {K}x{H}x{W} masks / {H}x{W} images for the model's grid")
        with torch.no_grad():
            s = scene_tensor(arr["rgb"][:take], arr["height"][:take], ws)
            scenes.append((s if cfg.refine or full_res else pool(s, cfg)).half().numpy())
        robots.append(arr["robot"][:take].astype(np.float32))
        masks.append(arr["a_valid"][:take])  # already np.packbits of each (K, H, W) mask
        seeds.append(arr["seeds"][:take].astype(np.int64))
        focus.append(focus_cells(arr, take, (H, W)))
        n += take
        if limit is not None and n >= limit:
            break
    if not seeds:
        raise ValueError(f"no readable scenes in {folder}")
    return Stage1Data(
        np.concatenate(scenes),
        np.concatenate(robots),
        np.concatenate(masks),
        np.concatenate(seeds),
        (K, H, W),
        pooled=not (cfg.refine or full_res),
        focus=np.concatenate(focus),
    )


FOCUS_M = 0.3  # m of navigation cost above the cheapest valid pose
FOCUS_CELLS = 2  # and this many cells around those poses (the negatives just outside the border)


def focus_cells(arr: dict, take: int, shape: tuple[int, int]) -> np.ndarray:
    """(take, ceil(H*W/8)) packed focus masks (see :class:`Stage1Data`) from a shard's candidate costs."""
    from scipy.ndimage import binary_dilation

    H, W = shape
    out = np.zeros((take, H * W), bool)
    if "cand_kvu" in arr:
        st = np.ones((2 * FOCUS_CELLS + 1, 2 * FOCUS_CELLS + 1), bool)
        for i in range(take):
            a, b = int(arr["cand_start"][i]), int(arr["cand_start"][i + 1])
            kvu, cost = arr["cand_kvu"][a:b], arr["cand_cost"][a:b]
            ok = np.isfinite(cost)
            if not ok.any():
                continue
            near = kvu[ok & (cost <= cost[ok].min() + FOCUS_M)]
            m = np.zeros((H, W), bool)
            m[near[:, 1], near[:, 2]] = True
            out[i] = binary_dilation(m, structure=st).reshape(-1)
    return np.packbits(out, axis=1)
