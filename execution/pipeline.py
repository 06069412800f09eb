"""The pluggable stages of the live loop: where the ortho map comes from, and who picks the base pose.

A **map source** (:class:`MapSource`) turns the room into a :class:`MapFrame` (ortho map + per-stage
timings); a **planner** (:class:`Planner`) turns :class:`PlanInputs` (ortho map, robot pose and, for
planners that use the simulator's true state, the scene) into a ranked :class:`Plan`. The loop
(:mod:`execution.loop`) only sees these two protocols, so the camera path (issue 5: simulated RGB-D rig,
averaging, fusion -> OrthoMap) and the learned policy (issue 3) register here without touching the loop:

    MAP_SOURCES["sim-rig"] = lambda ws: MyRigSource(ws)      # capture -> average -> fuse -> project
    PLANNERS["vbm"] = lambda ws: MyPolicyPlanner(ws)          # stage 1 + stage 2

Available today:

* ``sim-ortho``: :func:`sim.ortho.render_ortho` of the simulated world (analytic, exact).
* ``nbs``: the paper's NBS baseline on the simulator's **true state** (IRM A_valid + navigation cost;
  label ``nbs (true state)``). Candidates are ranked by (navigation cost rounded to 1e-9 m, turn from the
  robot's yaw, grid index), so the first one is :func:`sim.baselines.nbs`'s choice.
* ``nbs-map``: the same selection computed from the ortho map alone (:mod:`execution.mapplan`; label
  ``nbs (on the ortho map)``): works on any map source, the camera path's included.
* ``vbm`` / ``vbm-hybrid``: the learned policy (:mod:`execution.policy_planner` over :mod:`policy.plan`),
  available once its checkpoints ship.

Plans must be deterministic functions of their inputs: ``vbm-replay`` re-runs them from the recording and
compares every decision exactly.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from vbm.mapping.orthomap import OrthoMap
from vbm.mapping.workspace import DEFAULT_WORKSPACE, Workspace


@dataclass
class MapFrame:
    """What a map source delivers for one decision.

    Attributes:
        ortho: the ortho map the planner sees.
        timings: seconds per stage of the source, in order (e.g. ``{"map": 0.02}`` or
            ``{"capture": .., "average": .., "fuse": .., "project": ..}``).
        source: the source's label (written to logs and JSON).
        frames: optional raw inputs (camera frames) for the recorder, ``[{"camera", "rgb", "depth", "K",
            "T_world_camera", "stamp_ns"}]``.
        t_last_input: ``time.perf_counter()`` when the last raw input (camera frame) came in; the loop's
            end-to-end latency counts from it (None: from the end of :meth:`MapSource.capture`).
    """

    ortho: OrthoMap
    timings: dict[str, float]
    source: str
    frames: list[dict] = field(default_factory=list)
    t_last_input: float | None = None


@runtime_checkable
class MapSource(Protocol):
    name: str
    label: str

    def load(self, scene) -> None:
        """The simulated room of the next episode (sources that observe a real room ignore it)."""

    def capture(self) -> MapFrame: ...

    def close(self) -> None: ...


@dataclass
class PlanInputs:
    """Everything a planner may use (and so everything the recording holds to replay the decision)."""

    ortho: OrthoMap
    robot_pose: tuple[float, float, float]
    scene: object | None = None  # sim.scene.SceneState for true-state planners, else None


@dataclass
class Plan:
    """A ranked list of base pose candidates (best first).

    Attributes:
        method: planner label, e.g. ``"nbs (true state)"``.
        poses: (N, 3) float64 world poses (x, y, yaw), N <= the requested number; N = 0: no candidate.
        kvu: (N, 3) int64 grid indices (k, v, u) of the poses.
        scores: (N,) float64, the planner's ranking key (NBS: navigation cost in m; lower is better).
        n_valid: how many candidates the planner considered in all (before keeping the top N).
        mask: (K, H, W) bool of all candidates (for pictures), or None.
        time_s: wall time of :meth:`Planner.plan`.
    """

    method: str
    poses: np.ndarray
    kvu: np.ndarray
    scores: np.ndarray
    n_valid: int
    mask: np.ndarray | None = None
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def chosen(self) -> tuple[float, float, float] | None:
        return tuple(float(v) for v in self.poses[0]) if len(self.poses) else None

    def decision(self) -> dict:
        """The decision as exact JSON (floats round-trip through ``repr``): compared by ``vbm-replay``."""
        return {
            "method": self.method,
            "n_valid": int(self.n_valid),
            "poses": [[float(v) for v in p] for p in self.poses],
            "kvu": [[int(v) for v in p] for p in self.kvu],
            "scores": [float(v) for v in self.scores],
        }


@runtime_checkable
class Planner(Protocol):
    name: str
    label: str
    needs_true_state: bool

    def plan(self, inputs: PlanInputs, n: int) -> Plan: ...


# ------------------------------------------------------------------------------------------ sim-ortho
class SimOrthoSource:
    """Ortho map rendered from the simulator's state (:func:`sim.ortho.render_ortho`)."""

    name = "sim-ortho"
    label = "sim-ortho (rendered from the simulator state)"

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE):
        from vbm.sim.world import SimWorld

        self.ws = ws
        self.world = SimWorld()
        self.loaded = False

    def load(self, scene) -> None:
        self.world.load(scene)
        self.loaded = True

    def capture(self) -> MapFrame:
        from vbm.sim.ortho import render_ortho

        if not self.loaded:
            raise RuntimeError("sim-ortho: load a scene first")
        t0 = time.perf_counter()
        om = render_ortho(self.world, self.ws)
        return MapFrame(om, {"map": time.perf_counter() - t0}, self.label)

    def close(self) -> None:
        self.world.close()


# ------------------------------------------------------------------------------------------ nbs
class NbsTruthPlanner:
    """NBS on the simulator's true state (see module doc)."""

    name = "nbs"
    label = "nbs (true state)"
    needs_true_state = True

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE):
        self.ws = ws
        self._lock = threading.Lock()  # the plan queryable may call in from a zenoh thread

    def plan(self, inputs: PlanInputs, n: int) -> Plan:
        from vbm.mapping.geometry import wrap_angle
        from vbm.sim.irm import load_irm
        from vbm.sim.navigation import nav_graph
        from vbm.sim.oracle import a_valid

        if inputs.scene is None:
            raise ValueError("nbs (true state) needs the simulator's scene in PlanInputs.scene")
        with self._lock:
            t0 = time.perf_counter()
            ws = self.ws
            scene = dataclasses.replace(inputs.scene, robot=tuple(float(v) for v in inputs.robot_pose))
            mask = a_valid(scene, ws, load_irm(scene.grasp_height))
            cands = np.argwhere(mask)
            rv, ru = (int(i) for i in ws.world_to_pix(np.array(scene.robot[:2])))
            dist = nav_graph(scene, ws).dijkstra((rv, ru))
            cost = dist[cands[:, 1], cands[:, 2]] if len(cands) else np.zeros(0)
            keep = np.isfinite(cost)
            cands, cost = cands[keep], cost[keep]
            turn = np.abs(wrap_angle(ws.bin_to_yaw(cands[:, 0]) - scene.robot[2]))
            order = np.lexsort((np.arange(len(cands)), turn, np.round(cost * 1e9)))[:n]
            kvu = cands[order].astype(np.int64)
            poses = ws.index_to_pose(kvu) if len(kvu) else np.zeros((0, 3))
            return Plan(
                method=self.label,
                poses=poses,
                kvu=kvu.reshape(-1, 3),
                scores=cost[order].astype(np.float64),
                n_valid=int(len(cands)),
                mask=mask,
                time_s=time.perf_counter() - t0,
                extra={"a_valid": int(mask.sum()), "reachable": int(len(cands))},
            )


# ------------------------------------------------------------------------------------------ registry
def _nbs_map(ws: Workspace) -> Planner:
    from vbm.execution.mapplan import NbsMapPlanner

    return NbsMapPlanner(ws)


def _policy(selector: str) -> Callable[[Workspace], Planner]:
    def make(ws: Workspace) -> Planner:
        from vbm.execution.policy_planner import PolicyPlanner

        return PolicyPlanner(ws, selector)

    return make


def _sim_rig(ws: Workspace) -> MapSource:
    from vbm.execution.rig_source import SimRigSource

    return SimRigSource(ws)


MAP_SOURCES: dict[str, Callable[[Workspace], MapSource]] = {"sim-ortho": SimOrthoSource, "sim-rig": _sim_rig}
# map source name -> function(frames, workspace) -> OrthoMap that re-makes the map from recorded camera
# frames (``MapFrame.frames``); ``vbm-replay`` uses it to re-run mapping, then planning, and compares both
MAP_REPLAYERS: dict[str, Callable[[list[dict], Workspace], OrthoMap]] = {}
PLANNERS: dict[str, Callable[[Workspace], Planner]] = {
    "nbs": NbsTruthPlanner,
    "nbs-map": _nbs_map,
    "vbm": _policy("gnn"),  # the learned policy (issue 3), once its checkpoints ship
    "vbm-hybrid": _policy("hybrid"),
}


def _register_plugins() -> None:
    """Stages that land later register themselves: ``mapping.live.register(MAP_SOURCES, MAP_REPLAYERS)``,
    ``policy.live.register(PLANNERS)`` (each optional)."""
    import importlib

    for mod_name, tables in (("mapping.live", (MAP_SOURCES, MAP_REPLAYERS)), ("policy.live", (PLANNERS,))):
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            if exc.name == mod_name:
                continue
            raise
        mod.register(*tables)


def make_source(name: str, ws: Workspace = DEFAULT_WORKSPACE) -> MapSource:
    _register_plugins()
    if name not in MAP_SOURCES:
        raise ValueError(f"map_source {name!r} is not available; choose one of {sorted(MAP_SOURCES)}")
    return MAP_SOURCES[name](ws)


def make_planner(name: str, ws: Workspace = DEFAULT_WORKSPACE) -> Planner:
    _register_plugins()
    if name not in PLANNERS:
        raise ValueError(f"planner {name!r} is not available; choose one of {sorted(PLANNERS)}")
    return PLANNERS[name](ws)


def pose_tuple(p) -> tuple[float, float, float]:
    x, y, yaw = (float(v) for v in p)
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ValueError(f"pose {p!r} is not finite")
    return (x, y, yaw)
