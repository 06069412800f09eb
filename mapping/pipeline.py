"""The camera path end to end: sources -> averaged views -> TSDF -> clutter removal -> OrthoMap (+ detail crop, fine
layer).

Bad input is handled here, once, for every caller:

* a camera that delivers no frames, or whose averaged depth has no valid pixel, is left out with a warning
  naming it; if no camera is left, :class:`MappingError`;
* frames of the wrong size or dtype raise :class:`mapping.camera.CameraError` naming the camera;
  NaN/inf depth is masked (NaN is the contract's "invalid"; inf and negative values are counted in a warning);
* a camera without extrinsics raises :class:`MappingError` naming it.

Lens distortion is undone here too, once, for every consumer (fusion, the free-space check, the detail crop, and
``vbm-calibrate``'s ICP / pose graph / ChArUco, which take their views through :func:`usable_views`): each kept view
is remapped onto its K (:func:`vbm.mapping.undistort.undistort_views`) when ``undistort`` (``mapping.undistort``)
is on.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from vbm.common.config import FusionParams, ProjectParams
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.average import AveragedView
from vbm.mapping.detail import detail_from_views, detail_window
from vbm.mapping.edges import edge_points
from vbm.mapping.fine import fine_from_views, fine_workspace
from vbm.mapping.fusion import fuse_views
from vbm.mapping.orthomap import OrthoMap
from vbm.mapping.project import project_fused
from vbm.mapping.undistort import undistort_views

log = logging.getLogger(__name__)


class MappingError(RuntimeError):
    """The camera path cannot produce a map; the message says why (and names the camera)."""


@dataclass
class MapResult:
    ortho: OrthoMap
    time_s: dict[str, float]
    info: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    fused: object = None


def usable_views(views: list[AveragedView], undistort: bool = True) -> tuple[list[AveragedView], list[str]]:
    """Drop views with no frames or no valid depth; warnings name each dropped camera. ``undistort``
    (``mapping.undistort``): the kept views are undistorted onto their K (:mod:`vbm.mapping.undistort`; a view
    without distortion is kept as it is); off, a distorted view goes on as a pinhole one (the loss it shows).

    Raises:
        MappingError: if none is left.
    """
    keep, msgs = [], []
    for v in views:
        msgs.extend(v.warnings)
        if v.n_frames == 0:
            msgs.append(f"camera {v.camera_id}: no frames received; left out")
        elif not (v.depth > 0).any():
            msgs.append(f"camera {v.camera_id}: no valid depth in {v.n_frames} frames; left out")
        else:
            keep.append(v)
    for m in msgs:
        log.warning(m)
    if not keep:
        names = ", ".join(v.camera_id for v in views) or "none given"
        raise MappingError(f"no usable camera: every camera delivered no frames or no valid depth ({names})")
    return undistort_views(keep, undistort), msgs


def outlying_cameras(sigma: dict[str, float] | None, ratio: float | None) -> dict[str, str]:
    """{camera: why} for each camera whose stated 1-sigma (m, of ``sigma``) is over ``ratio`` times the median of
    the stated ones: a camera the calibration pinned down much worse than the rest of the rig (room 1070000: one
    camera stating 4.5 cm, the others 0.9-1.2 cm, was 2.5 cm and 2.1 deg off), whose surfaces would land where
    none is and whose error the whole map would state. None: none (``ratio`` None, or fewer than 3 stated)."""
    if not sigma or ratio is None or len(sigma) < 3:
        return {}
    med = float(np.median(list(sigma.values())))
    return {
        c: f"camera {c}: its calibration states {s * 100:.1f} cm 1-sigma, over {ratio:g} times the rig's median "
        f"({med * 100:.1f} cm, mapping.outlier_sigma_ratio); left out of the map"
        for c, s in sorted(sigma.items())
        if s > ratio * med
    }


def build_map_with(views: list[AveragedView], extrinsics: dict, ws: Workspace, mapping, sigma=None) -> MapResult:
    """:func:`build_map` with the settings of a ``mapping`` section (:class:`vbm.common.config.MappingConfig`)."""
    m = mapping
    return build_map(
        views,
        extrinsics,
        ws,
        m.fusion,
        m.project,
        m.undistort,
        sigma,
        m.fine_pixel,
        m.outlier_sigma_ratio,
        m.edge_points,
    )


def build_map(
    views: list[AveragedView],
    extrinsics: dict[str, np.ndarray],
    ws: Workspace = DEFAULT_WORKSPACE,
    fusion: FusionParams | None = None,
    project: ProjectParams | None = None,
    undistort: bool = True,
    sigma: dict[str, float] | None = None,
    fine: float | None = None,
    outlier_ratio: float | None = None,
    edges: bool = True,
) -> MapResult:
    """Averaged views + T_world_camera per camera -> OrthoMap (timed per stage), with its detail crop around the
    object (:mod:`vbm.mapping.detail`) when the map shows one. ``undistort``: ``mapping.undistort``
    (:func:`usable_views`). ``sigma``: each camera's stated 1-sigma (m, :mod:`vbm.calib.uncertainty`; None or a
    camera left out: not stated): its free-space votes loosen by it (:func:`vbm.mapping.project.free_space_votes`)
    and the map states the worst used camera's (``OrthoMap.sigma_m``, when every used camera has one). ``fine``:
    the cell (m) of the map's fine layer (``mapping.fine_pixel``, :mod:`vbm.mapping.fine`; None: none).
    ``outlier_ratio`` (``mapping.outlier_sigma_ratio``): a camera stating more than this many times the rig's median
    1-sigma is left out, with a warning (:func:`outlying_cameras`; None: none is). ``edges`` (on, as the tree)
    (``mapping.edge_points``): the map keeps the views' points by its raised cells' borders
    (:mod:`vbm.mapping.edges`)."""
    tu = time.perf_counter()
    views, msgs = usable_views(views, undistort)
    t_undistort = time.perf_counter() - tu
    out = outlying_cameras(
        {v.camera_id: sigma[v.camera_id] for v in views if v.camera_id in (sigma or {})}, outlier_ratio
    )
    if out and len(out) < len(views):
        views = [v for v in views if v.camera_id not in out]
        for why in out.values():
            log.warning(why)
        msgs = [*msgs, *out.values()]
    missing = [v.camera_id for v in views if v.camera_id not in extrinsics]
    if missing:
        raise MappingError(f"no extrinsics for camera(s) {', '.join(missing)}; calibrate them or leave them out")
    for cid, T in extrinsics.items():
        T = np.asarray(T)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise MappingError(f"camera {cid}: extrinsics must be a finite 4 x 4 T_world_camera")
    for cid, s in (sigma or {}).items():
        if not (np.isfinite(s) and 0.0 <= s < 1.0):
            raise MappingError(f"camera {cid}: its stated 1-sigma must be in [0, 1) m, got {s}")
    t0 = time.perf_counter()
    fused = fuse_views(views, extrinsics, ws, fusion)
    t1 = time.perf_counter()
    om, info = project_fused(fused, project, sigma)
    used = [v.camera_id for v in views]
    if sigma and all(c in sigma for c in used):
        om.sigma_m = float(max(sigma[c] for c in used))
    t2 = time.perf_counter()
    win = detail_window(om)
    if win is not None:
        om.detail = detail_from_views(views, extrinsics, win)
    t3 = time.perf_counter()
    if fine is not None:
        om.fine = fine_from_views(views, extrinsics, fine_workspace(ws, fine)).with_tables()
    t4 = time.perf_counter()
    if edges:
        om.edge_points = edge_points(views, extrinsics, om)
    t5 = time.perf_counter()
    info["cameras_used"] = [v.camera_id for v in views]
    times = {
        "fuse": t1 - t0,
        "project": t2 - t1,
        "detail": t3 - t2,
        "fine": t4 - t3,
        "edges": t5 - t4,
        "map_total": t5 - t0,
    }
    times["undistort"] = t_undistort
    return MapResult(om, times, info, msgs, fused)
