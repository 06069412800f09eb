"""Ortho maps saved on disk, and the ``file`` map source that plans on one (``vbm-run --map file:ORTHO.npz``).

A static room mapped once, a map exported from a recording (``vbm-replay FILE --export-map DIR``), or a test
with no cameras: :func:`save_ortho` writes an :class:`~vbm.mapping.orthomap.OrthoMap` (its detail crop
included) to one ``.npz`` file, :func:`load_ortho` reads it back, exactly (every layer bit for bit, the same
workspaces). The format is the one of ``tests/data/ortho_seed0.npz``: plain numpy arrays, no pickles.

Arrays (H, W: the workspace's shape; h, w: the detail crop's):

* ``rgb`` (H, W, 3) uint8: colour of the highest surface per cell.
* ``height`` (H, W) float32: metres above the floor of that surface (0: bare floor).
* ``known`` (H, W) bool: False where nothing was observed (height 0 there, not to be trusted).
* ``workspace`` () unicode: the grid as JSON, the :class:`~vbm.common.workspace.Workspace` fields (``x_min``,
  ``x_max``, ``y_min``, ``y_max``, ``pixel``, ``z_max`` in metres, ``n_rot``). A file without it (such as
  ``ortho_seed0.npz``) is on the default grid (160 x 160 cells of 3 cm), or the one the caller gives.
* ``robot_pose`` (3,) float64, optional: (x, y, yaw) of the robot when the map was made (m, m, rad, world
  frame), e.g. for :func:`vbm.policy.plan.plan`; the ``file`` map source does not read it (the robot says where
  it is).
* ``detail_rgb`` (h, w, 3) uint8, ``detail_height`` (h, w) float32, ``detail_known`` (h, w) bool,
  ``detail_workspace`` () unicode JSON, optional (all four or none): the detail crop (:mod:`vbm.mapping.detail`),
  the same layers on its own finer grid inside the map's.
* ``fine_state`` (h', w') uint8, ``fine_workspace`` () unicode JSON, optional (both or none): the fine layer
  (:mod:`vbm.mapping.fine`: 0 free, 255 occupied, 128 unknown), the map's bounds on finer cells.
* ``edge_points`` (N, 3) float32, optional: the views' points by the map's box edges (:mod:`vbm.mapping.edges`;
  world frame, m), where the planner puts its fitted boxes' sides.
* ``sigma_m`` () float, optional: the map's stated 1-sigma (m, ``OrthoMap.sigma_m``: its worst camera's, from the
  calibration), which the planner's footprint clearance follows.

Frames (:mod:`vbm.common.workspace`): the rig's world frame (metres, z up, origin on the floor at the workspace
centre); row ``v`` = floor((y_max - y) / pixel), column ``u`` = floor((x - x_min) / pixel), so row 0 is the
room's +y edge and an image shown with row 0 on top is the room seen from above.

The map source: ``run.map_source: file:PATH`` (``vbm-run --map file:PATH``) names the registered source ``file``
(:func:`source_name` is the one place the prefix is read) with the file's path. The file is read once, when the
source opens; every decision plans on that map. A file that is missing, not an npz archive, lacks an array, holds
a bad one, or whose workspace is not the run's (the tree's ``workspace:``) is a :class:`SavedMapError`.
"""

from __future__ import annotations

import json
import os
import time
import zipfile
from pathlib import Path

import numpy as np

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.fine import FineLayer
from vbm.mapping.orthomap import OrthoMap
from vbm.mapping.source import MapFrame

FILE_PREFIX = "file:"  # run.map_source: file:PATH
LAYERS = ("rgb", "height", "known")
DETAIL_KEYS = tuple(f"detail_{k}" for k in (*LAYERS, "workspace"))
FINE_KEYS = ("fine_state", "fine_workspace")


class SavedMapError(ValueError):
    """A saved ortho map cannot be read or used; the text (one line) names the file and says why."""


# ----------------------------------------------------------------------------------------------- files
def save_ortho(path: Path | str, om: OrthoMap, robot_pose=None) -> Path:
    """Write ``om`` (and its detail crop, if any) to ``path`` as a compressed npz (the module doc's arrays).

    Args:
        path: the file to write (written as given, no suffix added; replaced atomically if it exists).
        om: the map.
        robot_pose: optional (x, y, yaw) world pose of the robot (m, m, rad), stored as ``robot_pose``.
    Returns:
        the path written.
    """
    path = Path(path)
    arrays = _layers(om, "")
    arrays["workspace"] = np.array(json.dumps(om.workspace.model_dump()))
    if om.detail is not None:
        arrays |= _layers(om.detail, "detail_")
        arrays["detail_workspace"] = np.array(json.dumps(om.detail.workspace.model_dump()))
    if om.fine is not None:
        arrays["fine_state"] = np.ascontiguousarray(om.fine.state, dtype=np.uint8)
        arrays["fine_workspace"] = np.array(json.dumps(om.fine.workspace.model_dump()))
    if om.edge_points is not None:
        arrays["edge_points"] = np.ascontiguousarray(om.edge_points, dtype=np.float32)
    if om.sigma_m is not None:
        arrays["sigma_m"] = np.array(float(om.sigma_m))
    if robot_pose is not None:
        pose = np.asarray([float(v) for v in robot_pose], dtype=np.float64)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise ValueError(f"robot_pose must be 3 finite numbers (x, y, yaw), got {robot_pose!r}")
        arrays["robot_pose"] = pose
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _layers(om: OrthoMap, prefix: str) -> dict[str, np.ndarray]:
    return {
        f"{prefix}rgb": np.ascontiguousarray(om.rgb, dtype=np.uint8),
        f"{prefix}height": np.ascontiguousarray(om.height, dtype=np.float32),
        f"{prefix}known": np.ascontiguousarray(om.known, dtype=bool),
    }


def load_ortho(path: Path | str, workspace: Workspace | None = None) -> OrthoMap:
    """The ortho map saved in ``path`` (:func:`save_ortho`, or a file of the same arrays).

    Args:
        path: an npz file.
        workspace: the grid of a file that stores none (default: :data:`DEFAULT_WORKSPACE`); a file's own
            workspace always wins.
    Returns:
        the OrthoMap with its detail crop (None when the file has none).
    Raises:
        SavedMapError: missing file, not an npz archive, a missing or malformed array (one line, naming it).
    """
    return load_saved(path, workspace)[0]


def load_saved(path: Path | str, workspace: Workspace | None = None) -> tuple[OrthoMap, tuple | None]:
    """:func:`load_ortho` and the stored ``robot_pose`` ((x, y, yaw) floats, or None when the file has none)."""
    path = Path(path)
    arrays = _read_npz(path)
    ws = _workspace(path, arrays, "workspace") or workspace or DEFAULT_WORKSPACE
    detail = None
    present = [k for k in DETAIL_KEYS if k in arrays]
    if present and len(present) != len(DETAIL_KEYS):
        missing = sorted(set(DETAIL_KEYS) - set(present))
        raise SavedMapError(
            f"{path}: a detail crop needs all of {', '.join(DETAIL_KEYS)}; missing {', '.join(missing)}"
        )
    if present:
        detail = _ortho(path, arrays, "detail_", _workspace(path, arrays, "detail_workspace"))
    sigma = None
    if "sigma_m" in arrays:  # the map's stated 1-sigma (m)
        s = arrays["sigma_m"]
        if s.shape != () or s.dtype.kind != "f":
            raise SavedMapError(f"{path}: sigma_m must be one float (m), got {s.dtype} {s.shape}")
        sigma = float(s)
    om = _ortho(path, arrays, "", ws, detail, sigma, _fine(path, arrays), arrays.get("edge_points"))
    pose = None
    if "robot_pose" in arrays:
        p = arrays["robot_pose"]
        if p.shape != (3,) or p.dtype.kind not in "fi" or not np.isfinite(p).all():
            raise SavedMapError(f"{path}: robot_pose must be 3 finite numbers, got shape {p.shape} {p.dtype}")
        pose = tuple(float(v) for v in p)
    return om, pose


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise SavedMapError(f"{path}: no such file")
    if not path.is_file():
        raise SavedMapError(f"{path} is not a regular file (an ortho map is an .npz file)")
    try:
        with open(path, "rb") as f:
            head = f.read(6)
        if head[:2] != b"PK":  # every zip archive (an npz is one) starts with a "PK" record
            what = "a single .npy array" if head == b"\x93NUMPY" else f"{path.stat().st_size} bytes, no zip signature"
            raise SavedMapError(f"{path}: not an npz archive ({what})")
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        if isinstance(exc, SavedMapError):
            raise
        why = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        if "pickle" in why:
            why = "an array holds Python objects (pickles), which are not read"
        raise SavedMapError(f"{path}: not a readable npz archive ({why[:160]})") from None


def _workspace(path: Path, arrays: dict, key: str) -> Workspace | None:
    if key not in arrays:
        return None
    a = arrays[key]
    try:
        if a.shape != () or a.dtype.kind != "U":
            raise ValueError(f"must be JSON text, got shape {a.shape} {a.dtype}")
        return Workspace(**json.loads(str(a[()])))
    except (ValueError, TypeError) as exc:
        why = " ".join(str(exc).split())[:160]
        raise SavedMapError(f"{path}: bad {key}: {why}") from None


def _fine(path: Path, arrays: dict):
    """The file's fine layer (:class:`vbm.mapping.fine.FineLayer`), or None where it holds none."""
    present = [k for k in FINE_KEYS if k in arrays]
    if not present:
        return None
    if len(present) != len(FINE_KEYS):
        (missing,) = set(FINE_KEYS) - set(present)
        raise SavedMapError(f"{path}: a fine layer needs both of {', '.join(FINE_KEYS)}; missing {missing}")
    try:
        return FineLayer(arrays["fine_state"], _workspace(path, arrays, "fine_workspace")).with_tables()
    except ValueError as exc:  # FineLayerError: wrong shape, dtype or states
        raise SavedMapError(f"{path}: fine layer: {str(exc).splitlines()[0]}") from None


def _ortho(
    path: Path,
    arrays: dict,
    prefix: str,
    ws: Workspace,
    detail: OrthoMap | None = None,
    sigma_m: float | None = None,
    fine=None,
    edge_points: np.ndarray | None = None,
) -> OrthoMap:
    layers = {} if sigma_m is None else {"sigma_m": sigma_m}
    if fine is not None:
        layers["fine"] = fine
    if edge_points is not None:
        layers["edge_points"] = edge_points
    for name, kinds in (("rgb", "u"), ("height", "f"), ("known", "b")):
        key = prefix + name
        if key not in arrays:
            raise SavedMapError(f"{path}: no {key!r} array (an ortho map file holds {', '.join(LAYERS)})")
        if arrays[key].dtype.kind not in kinds:
            raise SavedMapError(f"{path}: {key} has dtype {arrays[key].dtype}, not {_KIND_NAMES[kinds]}")
        layers[name] = arrays[key]
    try:
        return OrthoMap(**layers, workspace=ws, detail=detail)
    except ValueError as exc:  # OrthoMapError: wrong shape, dtype or values
        what = f"{prefix.rstrip('_')} layers" if prefix else "layers"
        raise SavedMapError(f"{path}: {what}: {str(exc).splitlines()[0]}") from None


_KIND_NAMES = {"u": "uint8", "f": "floating point (float32)", "b": "bool"}


# ---------------------------------------------------------------------------------------------- source
def source_name(spec: str) -> str:
    """The registered map source a ``run.map_source`` value names: ``file:PATH`` -> ``file``; others as given."""
    return "file" if spec.startswith(FILE_PREFIX) else spec


def map_file(spec: str) -> Path:
    """The path in ``file:PATH``.

    Raises:
        SavedMapError: ``spec`` is not ``file:`` followed by a path.
    """
    path = spec[len(FILE_PREFIX) :] if spec.startswith(FILE_PREFIX) else ""
    if not path.strip():
        raise SavedMapError(f"map source {spec!r}: give the map's file as file:PATH (e.g. --map file:room.npz)")
    return Path(path).expanduser()


def _grid_text(ws: Workspace) -> str:
    return (
        f"x [{ws.x_min:g}, {ws.x_max:g}] y [{ws.y_min:g}, {ws.y_max:g}] m, pixel {ws.pixel:g} m, "
        f"z_max {ws.z_max:g} m, n_rot {ws.n_rot}"
    )


class FileMapSource:
    """The map source ``file`` (:class:`vbm.mapping.source.MapSource`): one ortho map read from disk.

    Called ``FileMapSource(workspace, config)`` by the registry; the path comes from ``config.run.map_source``
    (``file:PATH``). The file is read here, once; :meth:`capture` hands out that map (``{"map": s}``: the time
    of the hand-out). ``fixed_room`` tells a world driver that this map cannot follow rooms it sets up.

    Raises:
        SavedMapError: no path, a bad file, or a workspace other than ``workspace`` (the run's).
    """

    name = "file"
    fixed_room = True

    def __init__(self, workspace: Workspace = DEFAULT_WORKSPACE, config=None):
        spec = config.run.map_source if config is not None else ""
        self.path = map_file(spec)
        t0 = time.perf_counter()
        om = load_ortho(self.path, workspace)
        if om.workspace != workspace:
            raise SavedMapError(
                f"{self.path}: the map's workspace ({_grid_text(om.workspace)}) is not the run's "
                f"({_grid_text(workspace)}); set the tree's workspace: section to the map's"
            )
        self.ortho = om
        self.load_s = time.perf_counter() - t0
        self.label = f"file ({self.path}{', with detail crop' if om.detail is not None else ''})"

    def capture(self) -> MapFrame:
        t0 = time.perf_counter()
        return MapFrame(self.ortho, {"map": time.perf_counter() - t0}, self.label)

    def close(self) -> None:
        pass
