"""What the camera path does to an ortho map: camera-path maps against analytic maps of the same scenes.

Fitting (``vbm-eval corruption --scenes 20 --seed 700000 --out sim/data/corruption.json``): for each
scene, the analytic map (:func:`vbm.sim.world.ortho.render_ortho`) and the camera-path map of the same room (the
8-camera rig, ``--frames`` averaged per view, the true extrinsics plus a small calibration error) are compared
cell by cell, in three classes of the analytic map:

* ``edge``: within ``EDGE_CELLS`` of a height step of more than ``STEP_M`` (box and table sides, where the
  cameras see mixed pixels and occlusion shadows);
* ``robot``: the robot's own cells and their edge band (the cameras see its meshes, the analytic map its
  collision boxes);
* ``flat``: everything else.

Per class: the share of cells the camera map leaves unknown, the share of known cells whose height is off by
more than ``OUTLIER_M`` (taken, in the replay, from a neighbour within ``EDGE_CELLS``: the mixed-pixel
bleeding seen at edges), the standard deviation of the other cells' height error, and of the colour error.

Measured on 20 unseen scenes (BENCHMARKS.md): camera maps match the analytic ones almost everywhere but on
the robot (43 % of its cells off by more than 5 cm, colour error sd 70: the cameras see its meshes) and at
box edges (4 % outliers, colour sd 27). Hence :func:`vbm.policy.robot.stamp_self`, which draws the robot as
training saw it; a training set corrupted with these statistics is the next step for the edges.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from pydantic import BaseModel, ConfigDict

from vbm.common.cli import ConfigOpt, DumpOpt, friendly
from vbm.sim.world.config import sim_config

STEP_M = 0.05
EDGE_CELLS = 2
OUTLIER_M = 0.05
CLASSES = ("flat", "edge", "robot")


class ClassStats(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cells: int = 0
    unknown: float = 0.0  # share of the class's cells unknown in the camera map
    outlier: float = 0.0  # share of known cells with |height error| > OUTLIER_M
    height_std_m: float = 0.0  # std of the other known cells' height error
    colour_std: float = 0.0  # std of the colour error (0..255) of known cells


class CorruptionModel(BaseModel):
    """Per-class statistics of camera-path maps against analytic maps of the same scenes (JSON, ``--out``)."""

    model_config = ConfigDict(extra="forbid")
    classes: dict[str, ClassStats]
    scenes: int = 0
    frames: int = 0
    calib_error: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def load(cls, path: Path | str) -> CorruptionModel:
        return cls.model_validate_json(Path(path).read_text())


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, structure=np.ones((2 * r + 1, 2 * r + 1), bool))


def cell_classes(height: np.ndarray, robot_cells: np.ndarray) -> np.ndarray:
    """(H, W) int8 class of every cell (index into ``CLASSES``) of an analytic height map (m)."""
    step = np.zeros(height.shape, dtype=bool)
    step[:, 1:] |= np.abs(np.diff(height, axis=1)) > STEP_M
    step[:, :-1] |= np.abs(np.diff(height, axis=1)) > STEP_M
    step[1:] |= np.abs(np.diff(height, axis=0)) > STEP_M
    step[:-1] |= np.abs(np.diff(height, axis=0)) > STEP_M
    cls = np.zeros(height.shape, dtype=np.int8)
    cls[_dilate(step, EDGE_CELLS)] = 1
    cls[_dilate(robot_cells, EDGE_CELLS)] = 2
    return cls


def pair_stats(truth, camera, robot_cells: np.ndarray) -> dict[str, np.ndarray]:
    """Per class: (unknown count, cells, outliers, known, sum err^2 of inliers, inliers, sum colour err^2)."""
    cls = cell_classes(truth.height, robot_cells)
    out = {}
    for k, name in enumerate(CLASSES):
        m = cls == k
        kn = m & camera.known
        err = camera.height[kn] - truth.height[kn]
        out_ = np.abs(err) > OUTLIER_M
        cerr = camera.rgb[kn].astype(np.float64) - truth.rgb[kn].astype(np.float64)
        out[name] = np.array(
            [
                (m & ~camera.known).sum(),
                m.sum(),
                out_.sum(),
                kn.sum(),
                float((err[~out_] ** 2).sum()),
                (~out_).sum(),
                float((cerr**2).sum() / 3),
            ],
            dtype=np.float64,
        )
    return out


def summarise(acc: dict[str, np.ndarray], scenes: int, frames: int, calib: tuple[float, float]) -> CorruptionModel:
    classes = {}
    for name, a in acc.items():
        unk, cells, outl, known, se2, inl, ce2 = a
        classes[name] = ClassStats(
            cells=int(cells),
            unknown=float(unk / max(cells, 1)),
            outlier=float(outl / max(known, 1)),
            height_std_m=float(np.sqrt(se2 / max(inl, 1))),
            colour_std=float(np.sqrt(ce2 / max(known, 1))),
        )
    return CorruptionModel(classes=classes, scenes=scenes, frames=frames, calib_error=calib)


def robot_cells_of(world, ws) -> np.ndarray:
    """(H, W) bool: cells where a vertical ray hits the robot (its collision model, as the analytic map)."""
    from vbm.sim.world.ortho import cast_rays

    sc = world.scene
    xy = ws.cell_centres().reshape(-1, 2)
    near = np.flatnonzero(np.hypot(xy[:, 0] - sc.robot[0], xy[:, 1] - sc.robot[1]) <= 1.25)
    _, _, body = cast_rays(world, xy[near], ws.z_max + 0.5)
    out = np.zeros(len(xy), dtype=bool)
    out[near[np.isin(body, [world.robot.base, world.robot.arm])]] = True
    return out.reshape(ws.shape)


def look_samples(truth, camera, robot_cells: np.ndarray) -> dict[str, np.ndarray]:
    """The rows :class:`vbm.train.augment.CameraLook` is made of, from one paired scene (robot band left out).

    Returns: ``outer`` (N, 5), ``inner`` (M, 4), ``top`` (T, 2) [colour ratio, height offset m] and ``unknown``
    (4, 2) [unknown cells, cells] per kind."""
    from vbm.train.augment import FLOOR, INNER, OUTER, TOP, cell_kinds, neighbour_top

    kind = cell_kinds(truth.height)
    kind[_dilate(robot_cells, 2 * EDGE_CELLS)] = -1
    t_rgb = truth.rgb.astype(np.float64)
    c_rgb = camera.rgb.astype(np.float64)
    nb_h, nb_c = neighbour_top(truth.height, truth.rgb)
    kn = camera.known
    m = (kind == OUTER) & kn
    floorish = (np.abs(camera.height[m] - truth.height[m]) < 0.01) & (np.abs(c_rgb[m] - t_rgb[m]).max(-1) < 15)
    outer = np.concatenate(
        [
            floorish[:, None].astype(np.float64),
            (camera.height[m] / np.maximum(nb_h[m], STEP_M))[:, None],
            c_rgb[m] / np.maximum(nb_c[m].astype(np.float64), 1.0),
        ],
        axis=1,
    )
    m = (kind == INNER) & kn
    inner = np.concatenate(
        [(camera.height[m] - truth.height[m])[:, None], c_rgb[m] / np.maximum(t_rgb[m], 1.0)], axis=1
    )
    m = (kind == TOP) & kn
    top = np.stack([(c_rgb[m] / np.maximum(t_rgb[m], 1.0)).mean(-1), camera.height[m] - truth.height[m]], axis=1)
    unknown = np.array([[((kind == k) & ~kn).sum(), (kind == k).sum()] for k in (FLOOR, OUTER, INNER, TOP)])
    return {"outer": outer, "inner": inner, "top": top, "unknown": unknown.astype(np.float64)}


LOOK_ROWS = 3000  # samples kept per rim kind in the fitted look


def summarise_look(parts: list[dict[str, np.ndarray]], frames: int, calib: tuple[float, float], seed: int = 0):
    """Pool :func:`look_samples` of many scenes into a :class:`vbm.train.augment.CameraLook`."""
    from vbm.train.augment import CameraLook

    rng = np.random.default_rng(seed)

    def rows(key):
        a = np.concatenate([p[key] for p in parts])
        a = a[np.all(np.isfinite(a), axis=1)]
        return np.round(a[rng.permutation(len(a))[:LOOK_ROWS]], 4).tolist()

    top = np.concatenate([p["top"] for p in parts])
    unk = sum(p["unknown"] for p in parts)
    return CameraLook(
        outer=rows("outer"),
        inner=rows("inner"),
        top_ratio=(float(top[:, 0].mean()), float(top[:, 0].std())),
        top_dh=(float(top[:, 1].mean()), float(top[:, 1].std())),
        unknown=[float(u / max(c, 1)) for u, c in unk],
        scenes=len(parts),
        frames=frames,
        calib_error=calib,
    )


def register(app: typer.Typer) -> None:
    """Add ``corruption`` to the vbm-eval app."""
    app.command("corruption")(friendly(fit))


def fit(
    scenes: Annotated[int, typer.Option(min=1, help="paired scenes to measure")] = 20,
    seed: Annotated[int, typer.Option(help="first scene seed")] = 700000,
    frames: Annotated[int | None, typer.Option(min=1, help="cameras.n_frames: frames averaged per view (50)")] = None,
    calib: Annotated[str, typer.Option(help="calibration error of the camera maps: metres,degrees")] = "0.005,0.1",
    out: Annotated[Path | None, typer.Option(help="write the model (JSON) here")] = None,
    look_out: Annotated[
        Path | None, typer.Option(help="write the camera look for training (vbm-train stage1 --camera-look) here")
    ] = None,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
) -> None:
    """Measure the camera path against the analytic map on paired scenes, per cell class (flat, box edges, robot),
    and fit the camera look that vbm-train stage1 --camera-look draws.

    Example: vbm-eval corruption --scenes 20 --seed 700000 --out out/corruption.json \\
        --look-out train/data/camera_look.json

    The tree (--config) gives the scene family (scene), the camera path's parameters (mapping) and the frames
    per view (cameras.n_frames).
    """
    tree, scene_cfg = sim_config(config, dump_config, {"cameras.n_frames": frames})
    frames, mp = tree.cameras.n_frames, tree.mapping
    from tqdm import tqdm

    from vbm.calib.cli import parse_perturb
    from vbm.common.cli import check_writable
    from vbm.mapping.pipeline import build_map, usable_views
    from vbm.sim.rig.mapper import simulate_views
    from vbm.sim.world.bullet import SimWorld

    check_writable(out, "--out")
    check_writable(look_out, "--look-out")
    looks = []
    cal = parse_perturb(calib)
    acc: dict[str, np.ndarray] = {}
    with SimWorld() as world:
        for s in tqdm(range(seed, seed + scenes), desc="paired maps", unit="scene"):
            sim = simulate_views(s, frames, scene_cfg=scene_cfg, average=mp.average, world=world)
            ext = sim.rig.mocap_poses(*cal, seed=s) if cal[0] > 0 or cal[1] > 0 else sim.rig.true_poses
            kept = usable_views(sim.views, mp.undistort)[0]
            cam = build_map(kept, ext, sim.truth.workspace, mp.fusion, mp.project, mp.undistort).ortho
            rc = robot_cells_of(world, sim.truth.workspace)
            st = pair_stats(sim.truth, cam, rc)
            looks.append(look_samples(sim.truth, cam, rc))
            for k, v in st.items():
                acc[k] = acc.get(k, 0) + v
    model = summarise(acc, scenes, frames, cal)
    typer.echo(f"{'class':6s} {'cells':>8s} {'unknown':>8s} {'outlier':>8s} {'height sd (cm)':>15s} {'colour sd':>10s}")
    for name, c in model.classes.items():
        typer.echo(
            f"{name:6s} {c.cells:8d} {c.unknown:8.3f} {c.outlier:8.3f} {c.height_std_m * 100:15.2f}"
            f" {c.colour_std:10.1f}"
        )
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(model.model_dump(), indent=1))
        typer.echo(f"wrote {out}")
    look = summarise_look(looks, frames, cal)
    o = np.asarray(look.outer)
    side = o[o[:, 0] < 0.5]
    typer.echo(
        f"camera look: outer rim {100 * (1 - o[:, 0].mean()):.0f} % side-coloured (height {np.median(side[:, 1]):.2f}"
        f" of the top, colour x{np.median(side[:, 2:]):.2f} median), tops colour x{look.top_ratio[0]:.3f}"
        f" +- {look.top_ratio[1]:.3f}, height {100 * look.top_dh[0]:+.2f} +- {100 * look.top_dh[1]:.2f} cm, unknown "
        + " / ".join(f"{100 * u:.2f} %" for u in look.unknown)
        + " (floor / outer / inner / top)"
    )
    if look_out is not None:
        look_out.parent.mkdir(parents=True, exist_ok=True)
        look_out.write_text(look.model_dump_json())
        typer.echo(f"wrote {look_out}")
