"""Training data: scenes -> (ortho RGB, height, robot pose, object pose, A_valid, costmap, nav costs).

Layout of an output folder::

    DIR/manifest.json         config, seeds, shard list, counts, throughput
    DIR/shard_00000.npz       scenes seed0 .. seed0 + S - 1 (compressed)
    ...

Shard ``i`` holds the scenes with seeds ``seed + i*S .. seed + (i+1)*S - 1``, so a run is resumable (shards
already on disk are kept) and any shard can be regenerated bit for bit. Arrays in a shard (S scenes,
K x H x W grid):

    rgb        (S, H, W, 3) uint8        ortho colour
    height     (S, H, W) float32         ortho height, m
    robot      (S, 3) float64            start pose (x, y, yaw)
    cube       (S, 4) float64            cube (x, y, z, yaw), z = centre height
    a_valid    (S, ceil(K*H*W/8)) uint8  np.packbits of the (K, H, W) bool mask
    costmap    (S, ceil(H*W/8)) uint8    np.packbits of the (H, W) traversable mask
    cand_kvu   (N, 3) int16              all A_valid poses of all scenes, (k, v, u)
    cand_cost  (N,) float32              their navigation cost from the start, m (inf: unreachable)
    cand_start (S + 1,) int64            scene s owns cand rows cand_start[s] : cand_start[s+1]
    seeds      (S,) int64
    scenes     (S,) str                  SceneState as JSON (table, obstacles, ...)
"""

from __future__ import annotations

import json
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vbm.common.robot_description import active_robot, use_robot
from vbm.common.workspace import Workspace
from vbm.sim.world.config import SceneConfig

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


@dataclass
class Sample:
    """One scene, unpacked."""

    seed: int
    rgb: np.ndarray  # (H, W, 3) uint8
    height: np.ndarray  # (H, W) float32
    robot: np.ndarray  # (3,)
    cube: np.ndarray  # (4,)
    a_valid: np.ndarray  # (K, H, W) bool
    costmap: np.ndarray  # (H, W) bool
    cand_kvu: np.ndarray  # (N, 3) int
    cand_cost: np.ndarray  # (N,) float
    scene: dict
    ortho: object = None  # the OrthoMap with its detail crop, when the scene was rendered for the planner's checks


class _Worker:
    """A worker process's pybullet world, built for the robot description its jobs name (and rebuilt when a job
    names another)."""

    world = None

    @classmethod
    def init(cls) -> None:
        cls.world = None  # built by the first job, for that job's robot

    @classmethod
    def world_for(cls, robot: str):
        """The world with the robot of description ``robot`` (a YAML path or a shipped name), made active."""
        from vbm.sim.world.bullet import SimWorld  # pybullet: only in the workers

        desc = use_robot(robot)
        if cls.world is None or cls.world.robot.desc != desc:
            if cls.world is not None:
                cls.world.close()
            cls.world = SimWorld(desc)
        return cls.world


def make_sample(world, cfg: SceneConfig, seed: int) -> dict:
    """Draw scene ``seed``, load it into ``world`` and compute every label (arrays unpacked)."""
    from vbm.policy.navigation import NavGraph, costmap_from_occupancy
    from vbm.sim.world.navigation import cost_to_all, occupancy
    from vbm.sim.world.oracle import a_valid
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    ws = cfg.workspace
    sc = sample_scene(cfg, seed)
    world.load(sc)
    om = render_ortho(world, ws, detail=False, fine=None)  # samples keep the 3 cm layers only
    mask = a_valid(sc, ws)
    free = costmap_from_occupancy(occupancy(sc, ws), ws)
    dist = cost_to_all(sc, ws, NavGraph.build(free, ws.pixel))
    kvu = np.argwhere(mask)
    cost = dist[kvu[:, 1], kvu[:, 2]] if len(kvu) else np.zeros(0)
    return {
        "seed": seed,
        "rgb": om.rgb,
        "height": om.height,
        "robot": np.array(sc.robot),
        "cube": np.array([sc.cube[0], sc.cube[1], sc.grasp_height, sc.cube[2]]),
        "a_valid": mask,
        "costmap": free,
        "cand_kvu": kvu.astype(np.int16),
        "cand_cost": cost.astype(np.float32),
        "scene": json.dumps(sc.to_dict()),
    }


ROBOT_FILE = "robot.json"  # the dataset's robot description (name, hash, fields), beside the shards


def _record_robot(folder: Path, desc) -> None:
    """Write the dataset's robot (``robot.json``) once; a folder made for another robot is refused."""
    f = folder / ROBOT_FILE
    rec = {"name": desc.name, "hash": desc.hash, "fields": desc.fields()}
    if f.exists():
        old = json.loads(f.read_text())
        if old.get("hash") != desc.hash:
            raise ValueError(f"{folder} holds data of robot {old.get('name')} ({old.get('hash')}), not {desc.label}")
        return
    tmp = f.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(rec, indent=1))
    os.replace(tmp, f)


def _shard_job(args: tuple[str, int, list[int], dict, str]) -> tuple[int, int, float, list[int]]:
    """One shard: (path, index, seeds, scene config, robot description: a shipped name or a YAML path) ->
    (index, scenes, seconds, the seeds skipped). A seed whose scene cannot be drawn (a dense family's rejection
    sampling gives up: :class:`vbm.sim.world.scene.SceneError`) is skipped and recorded in the shard; a shard
    whose every seed fails raises the first seed's error (the family itself cannot be drawn)."""
    from vbm.sim.world.scene import SceneError

    path, index, seeds, cfg_dict, robot = args
    cfg = SceneConfig(**cfg_dict)
    t0 = time.perf_counter()
    world = _Worker.world_for(robot)
    _record_robot(Path(path).parent, world.robot.desc)
    samples, skipped, first = [], [], None
    for s in seeds:
        try:
            samples.append(make_sample(world, cfg, s))
        except SceneError as exc:
            skipped.append(s)
            first = first or exc
    if not samples:
        raise SceneError(f"no scene of seeds {seeds[0]}-{seeds[-1]} can be drawn: {first}")
    write_shard(Path(path), samples, skipped)
    return index, len(samples), time.perf_counter() - t0, skipped


SHARD_TIME = (1980, 1, 1, 0, 0, 0)  # every zip entry's time: the same samples give the same shard bytes


def write_shard(path: Path, samples: list[dict], skipped: list[int] = ()) -> None:
    """Write samples (as from :func:`make_sample`) to one compressed shard (an ``.npz``), atomically; the bytes
    depend on the samples only (no write time inside). ``skipped``: the shard's seeds whose scene could not be
    drawn (kept as ``skipped``, so a resumed run knows the shard is whole)."""
    counts = [len(s["cand_kvu"]) for s in samples]
    arrays = {
        "rgb": np.stack([s["rgb"] for s in samples]),
        "height": np.stack([s["height"] for s in samples]),
        "robot": np.stack([s["robot"] for s in samples]),
        "cube": np.stack([s["cube"] for s in samples]),
        "a_valid": np.stack([np.packbits(s["a_valid"], axis=None) for s in samples]),
        "costmap": np.stack([np.packbits(s["costmap"], axis=None) for s in samples]),
        "cand_kvu": np.concatenate([s["cand_kvu"] for s in samples]).reshape(-1, 3),
        "cand_cost": np.concatenate([s["cand_cost"] for s in samples]),
        "cand_start": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "seeds": np.array([s["seed"] for s in samples], dtype=np.int64),
        "scenes": np.array([s["scene"] for s in samples]),
        "skipped": np.array(list(skipped), dtype=np.int64),
    }
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():  # np.savez_compressed's layout, with a fixed entry time
            info = zipfile.ZipInfo(f"{name}.npy", date_time=SHARD_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(arr), allow_pickle=False)
    os.replace(tmp, path)


def read_shard(path: Path, workspace: Workspace) -> list[Sample]:
    """Unpack a shard into :class:`Sample` objects (each array is decompressed once)."""
    with np.load(path) as f:
        d = {k: f[k] for k in f.files}
    K, (H, W) = workspace.n_rot, workspace.shape
    out = []
    for i, seed in enumerate(d["seeds"]):
        a, b = d["cand_start"][i], d["cand_start"][i + 1]
        out.append(
            Sample(
                seed=int(seed),
                rgb=d["rgb"][i],
                height=d["height"][i],
                robot=d["robot"][i],
                cube=d["cube"][i],
                a_valid=np.unpackbits(d["a_valid"][i], count=K * H * W).reshape(K, H, W).astype(bool),
                costmap=np.unpackbits(d["costmap"][i], count=H * W).reshape(H, W).astype(bool),
                cand_kvu=d["cand_kvu"][a:b].astype(np.int64),
                cand_cost=d["cand_cost"][a:b],
                scene=json.loads(str(d["scenes"][i])),
            )
        )
    return out


def _shard_counts(path: Path) -> tuple[int, list[int]] | None:
    """(scenes, skipped seeds) of a shard file; None for a torn or foreign file (regenerate it)."""
    try:
        with np.load(path) as d:
            return len(d["seeds"]), ([int(x) for x in d["skipped"]] if "skipped" in d.files else [])
    except Exception:  # noqa: BLE001 - a torn or foreign file: regenerate it
        return None


def load_dataset(folder: Path) -> tuple[dict, list[Path]]:
    """(manifest, shard paths) of a finished or partial datagen folder."""
    folder = Path(folder)
    man_path = folder / MANIFEST
    if not man_path.exists():
        raise FileNotFoundError(f"{folder} is not a dataset: no {MANIFEST}")
    man = json.loads(man_path.read_text())
    return man, [folder / s["file"] for s in man["shards"] if (folder / s["file"]).exists()]


def _run_pool(jobs: list[tuple], workers: int, finished) -> None:
    """The shard jobs on a local process pool; ``finished`` gets each result as it arrives."""
    from multiprocessing import get_context

    # spawn, not fork: the parent may hold threads (zenoh, numba, tqdm) whose locks a forked child
    # inherits locked (a test process hung exactly so); a fresh interpreter per worker is safe
    with get_context("spawn").Pool(workers, initializer=_Worker.init) as pool:
        for res in pool.imap_unordered(_shard_job, jobs):
            finished(res)


def generate(
    out: Path,
    scenes: int,
    seed: int,
    cfg: SceneConfig,
    workers: int = 2,
    shard_size: int = 100,
    progress: bool = True,
    ray: str | None = None,
) -> dict:
    """Generate ``scenes`` samples into ``out`` (resumable). Returns the manifest (also written).

    ``ray``: run the shards as Ray tasks (:mod:`vbm.sim.cluster`: ``local``, ``auto`` or an address) instead
    of the local process pool; the shards' bytes are the same either way (:func:`write_shard`)."""
    from tqdm import tqdm

    if scenes <= 0:
        raise ValueError("scenes must be > 0")
    if workers <= 0:
        raise ValueError("workers must be > 0")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    man_path = out / MANIFEST
    cfg_dict = cfg.model_dump(mode="json")
    if man_path.exists():
        old = json.loads(man_path.read_text())
        if old.get("config") != cfg_dict or old.get("seed") != seed or old.get("shard_size") != shard_size:
            raise ValueError(f"{out} holds a dataset with another config/seed/shard size; use a new folder")
    n_shards = (scenes + shard_size - 1) // shard_size
    jobs, done = [], []
    for i in range(n_shards):
        seeds = list(range(seed + i * shard_size, seed + min((i + 1) * shard_size, scenes)))
        path = out / f"shard_{i:05d}.npz"
        counts = _shard_counts(path) if path.exists() else None
        if counts is not None and counts[0] + len(counts[1]) == len(seeds):
            done.append({"file": path.name, "first_seed": seeds[0], "scenes": counts[0], "skipped": counts[1]})
        else:
            jobs.append((str(path), i, seeds, cfg_dict, active_robot().spec))
    t0 = time.perf_counter()
    resumed = sum(d["scenes"] + len(d["skipped"]) for d in done)
    bar = tqdm(total=scenes, initial=resumed, desc="datagen", unit="scene", disable=not progress)
    made = []

    def finished(res: tuple[int, int, float, list[int]]) -> None:
        index, n, _dt, skip = res
        first = seed + index * shard_size
        made.append({"file": f"shard_{index:05d}.npz", "first_seed": first, "scenes": n, "skipped": skip})
        bar.update(n + len(skip))

    if jobs and ray:
        from vbm.sim import cluster

        with cluster.session(ray, workers):
            cluster.run(_shard_job, jobs, on_result=finished)
    elif jobs:
        _run_pool(jobs, workers, finished)
    bar.close()
    wall = time.perf_counter() - t0
    shards = sorted(done + made, key=lambda s: s["file"])
    new = sum(s["scenes"] for s in made)
    man = {
        "format": FORMAT_VERSION,
        "scenes": sum(s["scenes"] for s in shards),
        "skipped_seeds": [x for s in shards for x in s["skipped"]],
        "seed": seed,
        "shard_size": shard_size,
        "config": cfg_dict,
        "shards": shards,
        "last_run": {
            "new_scenes": new,
            "wall_s": wall,
            "workers": workers,
            "ray": ray,
            "scenes_per_s": new / wall if wall > 0 and new else None,
        },
    }
    man_path.write_text(json.dumps(man, indent=1))
    return man
