"""The one registry of the pipeline's pluggable stages: map sources, map replayers, planners, worlds.

Each kind is a Python entry-point group, so a package adds a stage by declaring it in its
``pyproject.toml`` and the core never names (nor imports) the package that provides it::

    [project.entry-points."vbm.planners"]
    my-planner = "my_pkg.planner:MyPlanner"          # called as factory(workspace, config) -> Planner

The groups and what their entries are called with:

* ``vbm.map_sources``: ``factory(workspace, config) -> MapSource`` (:mod:`vbm.mapping.source`)
* ``vbm.map_replayers``: ``replayer(frames, workspace, config) -> OrthoMap``: re-maps recorded camera frames
  offline (``vbm-replay``), registered under the name of the map source that recorded them
* ``vbm.planners``: ``factory(workspace, config) -> Planner`` (:mod:`vbm.policy.planner`)
* ``vbm.worlds``: ``factory() -> World``: a driver that sets up a room before each decision (the
  simulator's episodes); see :mod:`vbm.execution.world`
* ``vbm.calib_sources``: ``factory(seed, frames, **options) -> views`` of a rig to calibrate (options:
  ``calib_objects``, ``progress``; ``vbm-calibrate --source NAME``; the contract is in :mod:`vbm.calib.cli`)
* ``vbm.live_views``: ``factory(cameras, n_frames, config=, endpoint=, timeout_s=, wait_s=, progress=[,
  robot_pose=True]) -> LiveViews`` (``views``, ``warnings``, ``time_s``, ``robot_pose``: the pose the robot
  reported during the capture, asked for by ``--align-robot`` without ``--robot-pose``): averaged views of
  cameras on the network
  (``vbm-calibrate --source cameras``; the core's: :func:`vbm.execution.cameras.source.live_views`)
* ``vbm.recorded_views``: ``factory(path, n_frames, episode, expected, min_frames=, missing=, cut=) -> (views,
  recorded T_world_camera per camera, warnings)``: averaged views from a recording (``vbm-calibrate --source
  mcap``; the core's: :func:`vbm.logs.views.views_from_recording`; ``missing``, a list or a dict, gets the
  cameras left out (with the reason), ``cut`` why the file may have lost cameras)
* ``vbm.camera_drivers``: ``factory(name, serial=, file=, width=, height=, fps=) -> CameraSource``
  (``vbm-camera DRIVER``, :mod:`vbm.common.camera`)

``config`` is the whole tree (:class:`vbm.common.config.Config`, or None: the defaults); each stage reads
its own section (a planner ``policy``, the cameras source ``cameras`` and ``mapping``).

This distribution's own entries (the core's and the simulator's) are in its ``pyproject.toml``.
:func:`register` adds an entry at run time (tests, notebooks); it wins over an entry point of that name.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points

KINDS = {
    "map_source": "vbm.map_sources",
    "map_replayer": "vbm.map_replayers",
    "planner": "vbm.planners",
    "world": "vbm.worlds",
    "calib_source": "vbm.calib_sources",
    "camera_driver": "vbm.camera_drivers",
    "live_views": "vbm.live_views",
    "recorded_views": "vbm.recorded_views",
}
_EXTRA: dict[str, dict[str, Callable]] = {k: {} for k in KINDS}


class RegistryError(ValueError):
    """An unknown kind or name, or a stage that cannot load here (the message says why and what exists)."""


def _group(kind: str) -> str:
    if kind not in KINDS:
        raise RegistryError(f"unknown stage kind {kind!r}; kinds: {sorted(KINDS)}")
    return KINDS[kind]


def names(kind: str) -> list[str]:
    """Registered names of a kind (entry points and run-time additions), sorted."""
    group = _group(kind)
    return sorted({ep.name for ep in entry_points(group=group)} | set(_EXTRA[kind]))


def register(kind: str, name: str, factory: Callable) -> None:
    """Add (or replace) a stage at run time."""
    _group(kind)
    _EXTRA[kind][name] = factory


def unregister(kind: str, name: str) -> None:
    """Remove a run-time addition (entry points stay)."""
    _group(kind)
    _EXTRA[kind].pop(name, None)


def factory(kind: str, name: str) -> Callable:
    """The factory registered under ``name``.

    Raises:
        RegistryError: unknown name (lists the known ones), or its module cannot be imported here (for
            example the simulator's stages without the ``sim`` extra installed).
    """
    group = _group(kind)
    if name in _EXTRA[kind]:
        return _EXTRA[kind][name]
    eps = [ep for ep in entry_points(group=group) if ep.name == name]
    if not eps:
        raise RegistryError(f"{kind.replace('_', ' ')} {name!r} is not available; choose one of {names(kind)}")
    try:
        return eps[0].load()
    except ImportError as exc:
        raise RegistryError(_missing(kind, name, exc)) from None


_EXTRAS = {"pybullet": "sim", "e2cnn": "train"}


def _missing(kind: str, name: str, exc: ImportError) -> str:
    extra = _EXTRAS.get((exc.name or "").split(".")[0])
    hint = f" (install the extra: pip install 'vbm-stack[{extra}]')" if extra and "pip install" not in str(exc) else ""
    return f"{kind.replace('_', ' ')} {name!r} cannot run here: {exc}{hint}"


def has(kind: str, name: str) -> bool:
    """Is ``name`` registered (without loading it)?"""
    return name in _EXTRA.get(kind, {}) or any(ep.name == name for ep in entry_points(group=_group(kind)))


def make(kind: str, name: str, *args):
    """``factory(kind, name)(*args)``: e.g. ``make("planner", "nbs-map", workspace)``.

    Raises:
        RegistryError: as :func:`factory`, or the stage needs a package that is not installed.
    """
    fn = factory(kind, name)
    try:
        return fn(*args)
    except ModuleNotFoundError as exc:
        raise RegistryError(_missing(kind, name, exc)) from None
