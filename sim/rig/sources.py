"""The simulator's map sources for the live loop (:class:`vbm.mapping.source.MapSource`).

* ``sim-ortho``: the ortho map rendered from the simulator's state (analytic, exact).
* ``sim-rig``: the camera path. Per episode: the simulated 8-camera RGB-D rig renders the room, ``n_frames``
  noisy frames per camera are averaged, the views are fused into the voxel map and projected
  (:class:`vbm.sim.rig.mapper.SimRigMapper`; the rig is calibrated once, on the first capture: mocap start +
  the pose graph by default). The map shows what the cameras see, the robot's meshes included, like the
  real ``cameras`` source; the planner draws its own robot over them (:func:`vbm.policy.robot.stamp_self`).
  ``robot_stamp`` (off by default) draws it already here, from the simulator's model by ray casting
  (:func:`vbm.sim.rig.mapper.stamp_robot`), for studies of the map alone.

Both have ``load(scene)``: the world driver (:mod:`vbm.sim.world.episodes`) loads each episode's room into them.
"""

from __future__ import annotations

import time

from vbm.common.config import Config, MappingConfig
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.source import MapFrame


class SimOrthoSource:
    """Ortho map rendered from the simulator's state (:func:`vbm.sim.world.ortho.render_ortho`)."""

    name = "sim-ortho"
    label = "sim-ortho (rendered from the simulator state)"

    def __init__(self, ws: Workspace = DEFAULT_WORKSPACE, config: Config | None = None):
        """``config`` (the tree) is not read: the exact render has no parameters."""
        from vbm.sim.world.bullet import SimWorld

        self.ws = ws
        self.world = SimWorld()
        self.loaded = False

    def load(self, scene) -> None:
        self.world.load(scene)
        self.loaded = True

    def capture(self) -> MapFrame:
        from vbm.sim.world.ortho import render_ortho

        if not self.loaded:
            raise RuntimeError("sim-ortho: load a scene first")
        t0 = time.perf_counter()
        om = render_ortho(self.world, self.ws)
        return MapFrame(om, {"map": time.perf_counter() - t0}, self.label)

    def close(self) -> None:
        self.world.close()


class SimRigSource:
    name = "sim-rig"

    def __init__(
        self,
        ws: Workspace = DEFAULT_WORKSPACE,
        n_frames: int = 50,
        extrinsics: str = "refined",
        robot_stamp: bool = False,
        rig_cfg=None,
        seed: int = 0,
        mapping: MappingConfig | None = None,
    ):
        from vbm.sim.rig.mapper import SimRigMapper

        self.ws = ws
        self.mapper = SimRigMapper(
            ws, n_frames=n_frames, extrinsics=extrinsics, rig_cfg=rig_cfg, seed=seed, mapping=mapping
        )
        self.robot_stamp = robot_stamp
        self.label = f"sim-rig (8 RGB-D cameras, {n_frames} frames/view, extrinsics {extrinsics}" + (
            ", robot self-stamped)" if robot_stamp else ")"
        )

    def load(self, scene) -> None:
        """The simulated room of the next episode."""
        self.mapper.load(scene)

    def capture(self) -> MapFrame:
        from vbm.sim.rig.mapper import stamp_robot

        om, timings, frames = self.mapper.capture()
        t_last = time.perf_counter() - sum(timings.get(k, 0.0) for k in ("fuse", "project", "detail"))
        if self.robot_stamp:
            t0 = time.perf_counter()
            om, _ = stamp_robot(om, self.mapper.world)
            timings["robot_stamp"] = time.perf_counter() - t0
        return MapFrame(om, timings, self.label, frames=frames, t_last_input=t_last)

    def close(self) -> None:
        self.mapper.close()


def sim_rig_source(ws: Workspace = DEFAULT_WORKSPACE, config: Config | None = None) -> SimRigSource:
    """``sim-rig`` as the registry makes it: the rig's frames per view (``cameras.n_frames``) and the camera path's
    parameters (``mapping``) from the tree."""
    cfg = config if config is not None else Config()
    return SimRigSource(ws, n_frames=cfg.cameras.n_frames, mapping=cfg.mapping)
