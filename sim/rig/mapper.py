"""The camera path on the simulated rig (``vbm-eval mapping``, ``vbm-calibrate --source sim``, ``sim-rig``).

One scene (:func:`vbm.sim.world.scene.sample_scene`) in a :class:`vbm.sim.world.bullet.SimWorld` (robot included), the
8-camera rig of :mod:`vbm.sim.rig.render`, ``n_frames`` noisy frames per camera averaged per view
(:mod:`vbm.mapping.average`), then the core's mapping pipeline. Timings per stage.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from vbm.calib.align import Capture, align_rig, apply_alignment
from vbm.calib.calibfile import disagreeing
from vbm.calib.objects import ROBOT_CLEARANCE_M, CalibBox
from vbm.calib.refine import DEFAULT_METHOD, PRIOR_SIGMA, refine
from vbm.calib.uncertainty import rig_sigmas
from vbm.common.config import AverageParams, MappingConfig
from vbm.common.geometry import rects_overlap
from vbm.common.workspace import DEFAULT_WORKSPACE
from vbm.mapping.average import AveragedView, average_source
from vbm.mapping.orthomap import OrthoMap
from vbm.mapping.pipeline import build_map_with
from vbm.mapping.undistort import undistort_views
from vbm.policy.robot import footprint_collides
from vbm.sim.rig.render import RigConfig, SimRig
from vbm.sim.world.bullet import SimWorld
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.ortho import cast_rays, render_ortho
from vbm.sim.world.scene import Box, sample_scene

# calibration boxes for the simulated room (``python -m vbm.sim.bench.calib --calib-objects``): turned, near the
# corners of the workspace, where the cameras of the far side see two faces of each
SIM_CALIB_OBJECTS = (
    CalibBox(name="box_ne", size=(0.50, 0.40, 0.60), pose=(1.55, 1.50, 25.0)),
    CalibBox(name="box_nw", size=(0.45, 0.45, 0.50), pose=(-1.55, 1.45, -35.0)),
    CalibBox(name="box_sw", size=(0.60, 0.35, 0.45), pose=(-1.50, -1.55, 60.0)),
    CalibBox(name="box_se", size=(0.40, 0.55, 0.55), pose=(1.50, -1.50, -15.0)),
)


def with_calib_objects(scene, objects):
    """The scene with the calibration boxes standing in it as extra obstacles."""
    return replace(scene, obstacles=tuple(scene.obstacles) + _calib_boxes(objects))


def _calib_boxes(objects) -> tuple[Box, ...]:
    return tuple(Box(o.pose[0], o.pose[1], math.radians(o.pose[2]), *o.size) for o in objects)


CALIB_BOX_CLEARANCE = 0.05  # m: a calibration box this far from the room's boxes at least, as obstacles are drawn


class CalibObjectsDoNotFit(ValueError):
    """The calibration boxes cannot stand in this room (one line: which box, and what it overlaps)."""


def check_calib_objects_fit(scene, objects) -> None:
    """Raise :class:`CalibObjectsDoNotFit` where a calibration box (:class:`vbm.calib.objects.CalibBox`) of
    ``objects`` comes within ``CALIB_BOX_CLEARANCE`` of the room's table or obstacles, or within
    :data:`vbm.calib.objects.ROBOT_CLEARANCE_M` of the robot's footprint at its start pose (the alignment on the
    robot must see it alone)."""
    rects = scene.box_rects
    for o, box in zip(objects, _calib_boxes(objects), strict=True):
        hit = np.flatnonzero(rects_overlap(box.rect, rects, clearance=CALIB_BOX_CLEARANCE))
        if len(hit):
            what = "the table" if hit[0] == 0 else f"obstacle {int(hit[0])}"
            raise CalibObjectsDoNotFit(f"calibration box {o.name} overlaps {what} of room {scene.seed}")
        if footprint_collides(np.asarray(scene.robot, float), box.rect[None], ROBOT_CLEARANCE_M):
            raise CalibObjectsDoNotFit(
                f"calibration box {o.name} stands within {ROBOT_CLEARANCE_M} m of the robot in room {scene.seed}"
            )


@dataclass
class SimViews:
    scene: object
    rig: object
    views: list[AveragedView]
    truth: OrthoMap | None  # vbm.sim.world.ortho.render_ortho; None in SimRigMapper's calibration views
    time_s: dict[str, float] = field(default_factory=dict)

    def views_at(self, pose, n_frames: int = 50, average: AverageParams | None = None) -> list[AveragedView]:
        """The same rig's averaged views of the same room with the robot moved to ``pose`` (x, y m, yaw rad;
        ``vbm-calibrate --source sim --align-robot --robot-pose``: several poses pin the rig's yaw better)."""
        with SimWorld() as world:
            world.load(replace(self.scene, robot=tuple(float(v) for v in pose)))
            rig = SimRig(world, self.rig.cfg, seed=self.rig.seed)
            return [average_source(cam, n_frames, average) for cam in rig.cameras]


def simulate_views(
    seed: int,
    n_frames: int = 50,
    rig_cfg=None,
    scene_cfg=None,
    average: AverageParams | None = None,
    world=None,
    calib_objects=None,
    progress: bool = False,
) -> SimViews:
    """Render the rig over scene ``seed`` and average ``n_frames`` frames per camera.

    Args:
        world: an existing SimWorld to reuse (a new one is made and closed otherwise).
        calib_objects: calibration boxes (:class:`vbm.calib.objects.CalibBox`) placed in the room too.
        progress: a progress bar over the cameras (stderr).
    """
    own = world is None
    world = world or SimWorld()
    try:
        sc = sample_scene(scene_cfg or SceneConfig(), seed)
        if calib_objects:
            sc = with_calib_objects(sc, calib_objects)
        world.load(sc)
        t0 = time.perf_counter()
        rig = SimRig(world, rig_cfg or RigConfig(), seed=seed)
        t1 = time.perf_counter()
        truth = render_ortho(world, (scene_cfg or SceneConfig()).workspace)
        views, t_frames, t_avg = [], 0.0, 0.0
        from tqdm import tqdm

        for cam in tqdm(rig.cameras, desc=f"capture {n_frames} frames/view", unit="cam", disable=not progress):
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


EXTRINSICS = ("refined", "aligned", "charuco", "mocap", "truth")  # how SimRigMapper calibrates the rig once


class SimRigMapper:
    """The camera path as a live map source over a simulated room.

    :class:`vbm.sim.rig.sources.SimRigSource` wraps it into the ``sim-rig`` map source (``load(scene)``,
    ``capture()``, ``close()``). The rig does not move between scenes, so it is calibrated once (on the first
    capture) and the extrinsics are reused.

    Args:
        extrinsics: ``refined`` (mocap + refinement), ``aligned`` (refined, then the whole rig moved onto the robot's
            frame by the robot the cameras see at the first scene's pose, :mod:`vbm.calib.align`), ``charuco``
            (ChArUco + refinement), ``mocap`` or ``truth``.
        method: the refinement (:mod:`vbm.calib.refine`; default the joint pose graph).
        calib_objects: calibration boxes (:class:`vbm.calib.objects.CalibBox`; e.g. :data:`SIM_CALIB_OBJECTS`) that
            stand in the room the rig calibrates on, and only there (a user places them, calibrates and takes them
            away), the refinement anchored on them; None: the room alone.
    """

    def __init__(
        self,
        ws=None,
        n_frames: int = 50,
        extrinsics: str = "refined",
        rig_cfg=None,
        seed: int = 0,
        perturb: tuple[float, float] = (0.05, 3.0),
        method: str = DEFAULT_METHOD,
        mapping: MappingConfig | None = None,
        calib_objects: list[CalibBox] | tuple[CalibBox, ...] | None = None,
    ):
        if extrinsics not in EXTRINSICS:
            raise ValueError(f"extrinsics must be refined, aligned, charuco, mocap or truth, got {extrinsics!r}")
        self.ws = ws or DEFAULT_WORKSPACE
        self.n_frames = n_frames
        self.mode = extrinsics
        self.rig_cfg = rig_cfg
        self.seed = seed
        self.perturb = perturb
        self.method = method
        self.mapping = mapping or MappingConfig()
        self.calib_objects = list(calib_objects) if calib_objects else None
        self.world = SimWorld()
        self.scene = None
        self.extrinsics: dict[str, np.ndarray] | None = None
        self.sigma: dict[str, float] | None = None  # each camera's stated 1-sigma (m), as a calib file states it
        self.calibration_s = 0.0
        self.calibrated_on: dict | None = None  # {"room": its scene seed, "calib_objects": the boxes stood in it}
        self.n_captures = 0
        self.captures: dict[int, int] = {}  # captures made of each room (its scene seed): they seed its noise
        self.warnings: list[str] = []

    def load(self, scene) -> None:
        self.world.load(scene)
        self.scene = scene

    def _calibrate(self, sim, objects=None) -> dict[str, np.ndarray]:
        """The extrinsics of ``self.mode``, and ``self.sigma`` as its calib file would state them
        (:mod:`vbm.calib.uncertainty`: 0 for the truth, the start's for mocap, the pose graph's quality)."""
        if self.mode == "truth":
            self.sigma = {c: 0.0 for c in sim.rig.true_poses}
            return sim.rig.true_poses
        if self.mode == "charuco":
            from vbm.calib.charuco import charuco_init_sim

            init, msgs, _, _ = charuco_init_sim(sim, self.seed)
            self.warnings += msgs
        else:
            init = sim.rig.mocap_poses(*self.perturb, seed=self.seed)
        prior = PRIOR_SIGMA["charuco" if self.mode == "charuco" else "mocap"]
        if self.mode == "mocap":
            self.sigma = rig_sigmas(init, start=prior)
            return init
        res = refine(sim.views, init, self.method, prior_sigma=prior, ws=self.ws, objects=objects)
        self.warnings += res.warnings
        qualities = (res.quality or {}).get("cameras")
        bad = disagreeing(qualities or {})  # left out of the map and the alignment, as the live loop does
        ext = {c: T for c, T in res.extrinsics.items() if c not in bad}
        if self.mode == "aligned":  # the robot stands at the scene's pose, which it reports
            a = align_rig([Capture(tuple(float(v) for v in self.scene.robot), sim.views)], ext)
            self.warnings.append(a.line())
            ext = apply_alignment(ext, a)
            self.sigma = rig_sigmas(ext, qualities, prior, a.to_dict())
            return ext
        self.sigma = rig_sigmas(ext, qualities, prior)
        return ext

    def _rig(self) -> SimRig:
        """The rig over the loaded room, its noise seeded by the mapper's seed, the room's scene seed and how many
        captures of that room came before (a room's maps do not depend on the rooms mapped before it)."""
        room = int(self.scene.seed) + 1  # a scene built by hand has seed -1
        k = self.captures.get(room, 0)
        self.captures[room] = k + 1
        seed = (int(self.seed) << 40) + (room << 16) + k % (1 << 16)
        return SimRig(self.world, self.rig_cfg or RigConfig(), seed=seed)

    def _views(self, rig: SimRig) -> list[AveragedView]:
        return [average_source(c, self.n_frames, self.mapping.average) for c in rig.cameras]

    def _calibrate_now(self, rig: SimRig, views: list[AveragedView], objects=None) -> float:
        """Calibrate on these views of the loaded room (the refinement sees what the map sees: the views
        undistorted when mapping.undistort is on; ``objects``: the calibration boxes standing in it); returns the
        time it took (s)."""
        sim = SimViews(self.scene, rig, undistort_views(views, self.mapping.undistort), None)
        tc = time.perf_counter()
        self.extrinsics = self._calibrate(sim, objects)
        self.calibration_s = time.perf_counter() - tc
        self.calibrated_on = {"room": int(self.scene.seed), "calib_objects": bool(objects)}
        return self.calibration_s

    def calibrate_on(self, scene) -> None:
        """Calibrate the rig on ``scene`` now, from a capture of its own (``vbm-eval plan --map sim-rig``: every
        shard of a run calibrates on the run's first room, so a room's map does not depend on the sharding),
        with the calibration boxes standing in it (``calib_objects``; the room is loaded again without them).

        Raises:
            vbm.calib.align.AlignError: the alignment on the robot is refused there (the rig stays uncalibrated:
                the next :meth:`capture` calibrates on its own room).
            CalibObjectsDoNotFit: the calibration boxes cannot stand in this room (the rig stays uncalibrated).
        """
        if self.calib_objects:
            check_calib_objects_fit(scene, self.calib_objects)
            self.load(with_calib_objects(scene, self.calib_objects))
        else:
            self.load(scene)
        try:
            rig = self._rig()
            self._calibrate_now(rig, self._views(rig), self.calib_objects)
        finally:
            if self.calib_objects:
                self.load(scene)

    def _calibrate_here(self, rig: SimRig, views: list[AveragedView]) -> float:
        """Calibrate on the loaded room: with the calibration boxes standing in it where they fit (a capture of its
        own, :meth:`calibrate_on`), else on these views of it alone (a warning says so); the time it took (s)."""
        if self.calib_objects:
            try:
                self.calibrate_on(self.scene)
                return self.calibration_s
            except CalibObjectsDoNotFit as exc:
                self.warnings.append(f"{exc}: calibrated on the room alone")
        return self._calibrate_now(rig, views)

    def capture(self):
        """-> (OrthoMap, timings {render, average, calibrate?, fuse, project}, frames for a recorder). An
        uncalibrated rig calibrates on this capture's views first."""
        if self.scene is None:
            raise RuntimeError("sim-rig: load a scene first")
        t0 = time.perf_counter()
        rig = self._rig()
        t1 = time.perf_counter()
        views = self._views(rig)
        t2 = time.perf_counter()
        timings = {"render": t1 - t0, "capture_average": t2 - t1}
        if self.extrinsics is None:
            timings["calibrate"] = self._calibrate_here(rig, views)
        views = [v for v in views if v.camera_id in self.extrinsics]  # a camera that disagrees is left out
        mr = build_map_with(views, self.extrinsics, self.ws, self.mapping, self.sigma)
        timings.update({k: mr.time_s[k] for k in ("fuse", "project", "detail", "fine")})
        self.n_captures += 1
        frames = [
            {
                "camera": v.camera_id,
                "rgb": v.rgb,
                "depth": v.depth,
                "K": v.intrinsics.K,
                "distortion_model": v.intrinsics.distortion_model,
                "D": v.intrinsics.D,  # the views as averaged (distorted): a replay undoes D as the live map did
                "T_world_camera": self.extrinsics[v.camera_id],
                **({} if v.camera_id not in (self.sigma or {}) else {"sigma_m": self.sigma[v.camera_id]}),
                "stamp_ns": int(v.stamp * 1e9),
                "n_frames": int(v.n_frames),
            }
            for v in views
            if v.camera_id in self.extrinsics
        ]
        return mr.ortho, timings, frames

    def close(self) -> None:
        self.world.close()


def stamp_robot(om, world, radius: float = 1.25):
    """Draw the robot's own model into an ortho map at its known pose (robot self-stamping).

    The planner knows where its robot is and what it looks like; the cameras see its visual meshes, while
    the policy was trained on maps that show its collision model. Cells where a vertical ray
    (:func:`vbm.sim.world.ortho.cast_rays` in ``world``, the robot placed at the scene's start pose) hits the robot
    get the model's height and colour; every other cell keeps the camera data.

    Returns:
        a new OrthoMap and the number of stamped cells.
    """
    ws = om.workspace
    sc = world.scene
    xy = ws.cell_centres().reshape(-1, 2)
    near = np.flatnonzero(np.hypot(xy[:, 0] - sc.robot[0], xy[:, 1] - sc.robot[1]) <= radius)
    h_hit, c_hit, body = cast_rays(world, xy[near], ws.z_max + 0.5)
    own = np.isin(body, [world.robot.base, world.robot.arm])
    rgb = om.rgb.reshape(-1, 3).copy()
    height = om.height.reshape(-1).copy()
    known = om.known.reshape(-1).copy()
    j = near[own]
    height[j] = np.minimum(h_hit[own], ws.z_max)
    rgb[j] = c_hit[own]
    known[j] = True
    n = int(own.sum())
    H, W = ws.shape
    return om.with_layers(rgb.reshape(H, W, 3), height.reshape(H, W).astype(np.float32), known.reshape(H, W)), n
