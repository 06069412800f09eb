"""Stage-1 evaluation on unseen scenes: a model's Table II metrics on a datagen folder or on fresh scenes
labelled by the oracle now.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from vbm.mapping.orthomap import OrthoMap
from vbm.sim.datagen.scenes import Sample, load_dataset, make_sample, read_shard
from vbm.sim.world.config import SceneConfig
from vbm.train.evaluate import summarise


def shard_paths(folder: Path) -> list[Path]:
    """Shards of a datagen folder: those in its manifest, or (a run still writing it) ``shard_*.npz``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"data folder {folder} does not exist")
    try:
        _, paths = load_dataset(folder)
    except FileNotFoundError:
        paths = sorted(p for p in folder.glob("shard_*.npz") if not p.name.endswith(".tmp.npz"))
    if not paths:
        raise FileNotFoundError(f"{folder} holds no datagen shards (make some with vbm-datagen)")
    return paths


def fresh_samples(scenes: int, seed: int, cfg=None, detail: bool = False) -> Iterator:
    """Scenes ``seed .. seed+scenes-1`` drawn and labelled by the oracle now (:func:`make_sample`).

    ``detail``: also render the map as the planner gets it (with its detail crop) into ``Sample.ortho``."""
    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.ortho import render_ortho

    cfg = cfg or SceneConfig()
    with SimWorld() as world:
        for s in range(seed, seed + scenes):
            d = make_sample(world, cfg, s)
            om = render_ortho(world, cfg.workspace, detail=True) if detail else None
            yield Sample(**{**d, "scene": {}, "ortho": om})


def folder_samples(folder: Path, ws, limit: int | None = None) -> Iterator:
    """The samples of a datagen folder, in shard order (at most ``limit``)."""
    n = 0
    for path in shard_paths(folder):
        for s in read_shard(path, ws):
            if limit is not None and n >= limit:
                return
            n += 1
            yield s


def checked_region(policy, ortho: OrthoMap, robot, prob: np.ndarray | None = None) -> np.ndarray:
    """(K, H, W) bool: the poses the planner chooses from on ``ortho`` (robot drawn in, stage 1, then its
    footprint and reach checks on the map: :func:`vbm.policy.plan.map_checks` with the planner's defaults).

    ``ortho`` is drawn in here unless ``prob`` is given: then ``ortho`` must already have the robot drawn in
    (:func:`vbm.policy.robot.stamp_self`) and ``prob`` be stage 1 on it."""
    from vbm.policy.plan import map_checks
    from vbm.policy.robot import stamp_self

    if prob is None:
        ortho = stamp_self(ortho, robot)
        prob = policy.predict(ortho, robot)
    region, _ = map_checks(ortho, robot, prob)
    return region > 0


def evaluate(
    policy, samples, threshold: float = 0.5, progress: bool = True, keep_first: bool = True, checks: bool = False
) -> dict:
    """Run ``policy`` (a Stage1Policy) on samples; metrics, median inference time, and the first example.

    ``checks``: also score the region the planner chooses from (:func:`checked_region`; on ``Sample.ortho``
    where the sample has it, else on its 3 cm layers) as ``out["checked"]``."""
    from tqdm import tqdm

    ws = policy.workspace
    rows, times, seeds, first, checked = [], [], [], None, []
    blank = OrthoMap(np.zeros((*ws.shape, 3), np.uint8), np.zeros(ws.shape, np.float32), workspace=ws)
    policy.predict(blank, (0, 0, 0))  # warm-up
    for s in tqdm(samples, desc="stage1 eval", unit="scene", disable=not progress):
        om = OrthoMap(s.rgb, s.height, workspace=ws)
        t0 = time.perf_counter()
        prob = policy.predict(om, s.robot)
        times.append(time.perf_counter() - t0)
        pred = prob >= threshold
        t = s.a_valid.astype(bool)
        rows.append([(pred & t).sum(), pred.sum(), t.sum()])
        if checks:
            c = checked_region(policy, s.ortho if s.ortho is not None else om, s.robot)
            checked.append([(c & t).sum(), c.sum(), t.sum()])
        seeds.append(s.seed)
        if first is None and keep_first:
            first = {"rgb": s.rgb, "robot": s.robot, "gt": t, "prob": prob, "seed": s.seed}
    if not rows:
        raise ValueError("no scenes to evaluate")
    out = summarise(np.array(rows))
    out["inference_time_s"] = float(np.median(times))
    out["scenes"] = len(rows)
    out["threshold"] = threshold
    if checks:
        out["checked"] = summarise(np.array(checked))
    out["per_scene"] = [
        {"seed": int(seed), "tp": int(a), "pred": int(b), "gt": int(c), "time_s": t}
        for seed, (a, b, c), t in zip(seeds, rows, times, strict=True)
    ]
    for rec, (a, b, _) in zip(out["per_scene"], checked, strict=False):
        rec["checked_tp"], rec["checked_pred"] = int(a), int(b)
    return out, first


def _stage1_shard(job: tuple) -> tuple[int, dict, dict | None]:
    """One Ray task of :func:`evaluate_sharded`: (index, scenes, checkpoint, first seed, scene config, robot
    description, threshold, checks) -> (index, :func:`evaluate`'s summary, its first example or None)."""
    from vbm.common.robot_description import use_robot
    from vbm.policy.model import Stage1Policy

    index, scenes, ckpt, seed, cfg, robot, threshold, checks = job
    use_robot(robot)
    policy = Stage1Policy.load(ckpt)
    samples = fresh_samples(scenes, seed, cfg, detail=checks)
    res, first = evaluate(policy, samples, threshold, progress=False, keep_first=index == 0, checks=checks)
    return index, res, first


def evaluate_sharded(
    ray: str,
    workers: int,
    shard: int,
    ckpt,
    scenes: int,
    seed: int,
    cfg,
    threshold: float = 0.5,
    checks: bool = False,
    progress: bool = True,
) -> tuple[dict, dict | None]:
    """:func:`evaluate` on fresh scenes cut into shards of ``shard`` seeds, one Ray task each
    (:mod:`vbm.sim.cluster`); the per-scene counts are merged in seed order and summarised as one run."""
    from vbm.common.robot_description import active_robot
    from vbm.sim import cluster

    jobs = [
        (i, n, ckpt, first, cfg, active_robot().source, threshold, checks)
        for i, first, n in cluster.seed_shards(seed, scenes, shard)
    ]
    res = cluster.run_shards(_stage1_shard, jobs, ray, workers, "stage1 eval", progress)
    per = [rec for r in res for rec in r[1]["per_scene"]]
    out = summarise(np.array([[r["tp"], r["pred"], r["gt"]] for r in per]))
    out.update(inference_time_s=float(np.median([r["time_s"] for r in per])), scenes=len(per), threshold=threshold)
    if checks:
        out["checked"] = summarise(np.array([[r["checked_tp"], r["checked_pred"], r["gt"]] for r in per]))
    out["per_scene"] = per
    return out, res[0][2]


def format_table(res: dict, name: str) -> str:
    head = f"{'model':<28} {'IoU':>7} {'Dice':>7} {'Prec':>7} {'Recall':>7} {'ms/scene':>9} {'scenes':>6}"
    row = (
        f"{name:<28} {res['iou']:7.4f} {res['dice']:7.4f} {res['precision']:7.4f} {res['recall']:7.4f} "
        f"{1000 * res['inference_time_s']:9.1f} {res['scenes']:6d}"
    )
    c = res.get("checked")
    if c is not None:  # the planner's region: no time of its own (the checks are timed by vbm-eval plan)
        row += (
            f"\n{'+ planner checks':<28} {c['iou']:7.4f} {c['dice']:7.4f} {c['precision']:7.4f} {c['recall']:7.4f} "
            f"{'':>9} {res['scenes']:6d}"
        )
    return head + "\n" + row


def save_plot(path: Path, first: dict, ws, title: str = "") -> None:
    """Ortho image; ground truth and prediction per orientation (world yaw of each channel in the title)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = first["gt"].shape[0]
    fig, ax = plt.subplots(2, K + 1, figsize=(2.0 * (K + 1), 4.6))
    ext = (ws.x_min, ws.x_max, ws.y_min, ws.y_max)
    for r in range(2):
        ax[r, 0].imshow(first["rgb"], extent=ext)
        x, y, yaw = first["robot"]
        ax[r, 0].arrow(x, y, 0.4 * np.cos(yaw), 0.4 * np.sin(yaw), color="r", width=0.04)
        ax[r, 0].set_title("ortho + robot" if r == 0 else "")
    ax[0, 0].set_ylabel("ground truth")
    ax[1, 0].set_ylabel("prediction")
    for k in range(K):
        ax[0, k + 1].imshow(first["gt"][k], extent=ext, vmin=0, vmax=1)
        ax[1, k + 1].imshow(first["prob"][k], extent=ext, vmin=0, vmax=1)
        ax[0, k + 1].set_title(f"yaw {360 * k / K:.0f} deg")
    for a in ax.flat:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(title or f"scene {first['seed']}")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
