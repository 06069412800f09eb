"""``sim-rig``: the camera path as the live loop's map source.

Per episode: the simulated 8-camera RGB-D rig renders the room, ``n_frames`` noisy frames per camera are
averaged, the views are fused into the voxel map and projected (:class:`mapping.simrun.SimRigMapper`; the
rig is calibrated once, on the first capture: mocap start + ICP by default). With ``robot_stamp`` (default)
the robot's own model is drawn into the map at its known pose (:func:`mapping.simrun.stamp_robot`): the
policy was trained on maps that show the robot's collision model, while the cameras see its meshes.
"""

from __future__ import annotations

import time

from vbm.execution.pipeline import MapFrame
from vbm.mapping.workspace import DEFAULT_WORKSPACE, Workspace


class SimRigSource:
    name = "sim-rig"

    def __init__(
        self,
        ws: Workspace = DEFAULT_WORKSPACE,
        n_frames: int = 50,
        extrinsics: str = "refined",
        robot_stamp: bool = True,
        rig_cfg=None,
        seed: int = 0,
    ):
        from vbm.mapping.simrun import SimRigMapper

        self.ws = ws
        self.mapper = SimRigMapper(ws, n_frames=n_frames, extrinsics=extrinsics, rig_cfg=rig_cfg, seed=seed)
        self.robot_stamp = robot_stamp
        self.label = f"sim-rig (8 RGB-D cameras, {n_frames} frames/view, extrinsics {extrinsics}" + (
            ", robot self-stamped)" if robot_stamp else ")"
        )

    def load(self, scene) -> None:
        self.mapper.load(scene)

    def capture(self) -> MapFrame:
        from vbm.mapping.simrun import stamp_robot

        om, timings, frames = self.mapper.capture()
        t_last = time.perf_counter() - timings.get("fuse", 0.0) - timings.get("project", 0.0)
        if self.robot_stamp:
            t0 = time.perf_counter()
            om, _ = stamp_robot(om, self.mapper.world)
            timings["robot_stamp"] = time.perf_counter() - t0
        return MapFrame(om, timings, self.label, frames=frames, t_last_input=t_last)

    def close(self) -> None:
        self.mapper.close()
