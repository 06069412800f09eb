"""The simulated camera path used by ``vbm-eval mapping`` and ``vbm-calibrate --source sim``.

One scene (``sim.scene.sample_scene``) in a ``sim.world.SimWorld`` (robot included), the 8-camera rig of
``sim.rig``, ``n_frames`` noisy frames per camera averaged per view. Timings per stage.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mapping.average import AveragedView, AverageParams, average_source


@dataclass
class SimViews:
    scene: object
    rig: object
    views: list[AveragedView]
    truth: object  # OrthoMap from sim.ortho.render_ortho
    time_s: dict[str, float] = field(default_factory=dict)


def simulate_views(
    seed: int,
    n_frames: int = 50,
    rig_cfg=None,
    scene_cfg=None,
    average: AverageParams | None = None,
    world=None,
) -> SimViews:
    """Render the rig over scene ``seed`` and average ``n_frames`` frames per camera.

    Args:
        world: an existing SimWorld to reuse (a new one is made and closed otherwise).
    """
    from sim.config import SceneConfig
    from sim.ortho import render_ortho
    from sim.rig import RigConfig, SimRig
    from sim.scene import sample_scene
    from sim.world import SimWorld

    own = world is None
    world = world or SimWorld()
    try:
        sc = sample_scene(scene_cfg or SceneConfig(), seed)
        world.load(sc)
        t0 = time.perf_counter()
        rig = SimRig(world, rig_cfg or RigConfig(), seed=seed)
        t1 = time.perf_counter()
        truth = render_ortho(world, (scene_cfg or SceneConfig()).workspace)
        views, t_frames, t_avg = [], 0.0, 0.0
        for cam in rig.cameras:
            ta = time.perf_counter()
            v = average_source(cam, n_frames, average)
            t_frames += time.perf_counter() - ta - v.time_s
            t_avg += v.time_s
            views.append(v)
        times = {
            "render": t1 - t0,
            "frames_sim": t_frames,
            "average": t_avg,
            "average_per_view": t_avg / max(len(views), 1),
        }
        return SimViews(sc, rig, views, truth, times)
    finally:
        if own:
            world.close()


def robot_mask(ws, robot_pose, radius: float = 0.8) -> np.ndarray:
    """(H, W) bool: cells within ``radius`` m of the robot's base centre."""
    xy = ws.cell_centres()
    return np.hypot(xy[..., 0] - robot_pose[0], xy[..., 1] - robot_pose[1]) <= radius
