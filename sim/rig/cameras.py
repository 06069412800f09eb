"""The simulated rig on the real cameras' wire: one camera endpoint per simulated camera, beside the robot.

``vbm-robot --sim --cameras 8`` serves, next to the simulated robot, the 8 cameras of the room it holds as
:class:`vbm.execution.cameras.link.CameraServer` endpoints (names ``cam0``..``cam7``: preview topics, the
averaged-view queryable, liveliness), exactly what a real camera process serves. Each camera renders the
room when it changed (a new scene, the robot moved: :attr:`SimRobotServer.version`) under the robot's world
lock, then delivers noisy frames (:class:`vbm.sim.rig.render.SimCamera`) paced at the rig's frame rate, as a
real camera does (50 frames take 1.67 s at 30 fps), so 8 cameras capture in parallel.
"""

from __future__ import annotations

import time

from vbm.calib.charuco import overlay_board
from vbm.execution.cameras.link import CameraServer
from vbm.sim.rig.render import RigConfig, SimCamera, _drop_probability, _View, render_view, rig_poses


class LiveSimCamera:
    """A :class:`vbm.common.camera.CameraSource` over the robot's world, re-rendered when it changes."""

    def __init__(self, robot, camera_id: str, index: int, T_world_camera, cfg: RigConfig, seed: int, board=None):
        """``board``: a :class:`vbm.common.config.BoardSpec` lying on the floor in every view (a calibration
        session: ``vbm-robot --sim --cameras 8 --board BOARD.yaml``), or None."""
        self.robot, self._id, self.index, self.T = robot, camera_id, index, T_world_camera
        self.cfg, self.seed, self.board = cfg, seed, board
        self._cam: SimCamera | None = None
        self._version = -1
        self._k = 0

    @property
    def id(self) -> str:
        return self._id

    @property
    def intrinsics(self):
        return self.cfg.intrinsics

    def _camera(self) -> SimCamera:
        with self.robot.world_lock:
            if self._cam is None or self._version != self.robot.version:
                if self.robot.scene is None and self.board is None:  # a board session may show the bare floor
                    raise ValueError(f"{self._id}: the simulated room is empty (no scene loaded yet)")
                intr, nz = self.cfg.intrinsics, self.cfg.noise
                rgb, depth = render_view(self.robot.world, intr, self.T, self.cfg.near, self.cfg.far)
                if self.board is not None:  # printed on the floor: colour only, the depth is the floor's
                    rgb = overlay_board(rgb, self.board, intr, self.T, depth)
                view = _View(rgb, depth, nz.sigma(depth).astype("float32"), _drop_probability(rgb, depth, nz))
                old = self._cam
                self._cam = SimCamera(self._id, intr, view, nz, self.seed, self.index, self.cfg.fps)
                if old is not None:  # the noise banks depend on the camera, not on the scene: keep them
                    self._cam._bank = getattr(old, "_bank", None)
                self._cam._n_sent = self._k  # frame numbers (and noise draws) go on across re-renders
                self._version = self.robot.version
            return self._cam

    def frames(self, n: int):
        cam = self._camera()
        period = 1.0 / self.cfg.fps
        t_next = time.perf_counter()
        for frame in cam.frames(n):
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)  # a camera cannot deliver faster than its frame rate
            self._k += 1
            yield frame

    def close(self) -> None:
        pass


def serve_rig(
    session, keys, robot, n_cameras: int = 8, cfg: RigConfig | None = None, seed: int = 0, board=None, **server_kw
):
    """Start a :class:`CameraServer` for each of the first ``n_cameras`` cameras of the rig; returns them.
    ``board``: a ChArUco board on the floor in every view (:class:`LiveSimCamera`)."""
    cfg = cfg or RigConfig()
    poses = list(rig_poses(cfg).items())[:n_cameras]
    return [
        CameraServer(session, keys, LiveSimCamera(robot, cid, i, T, cfg, seed, board), **server_kw).start()
        for i, (cid, T) in enumerate(poses)
    ]


class _Room:
    """A pybullet world holding one scene, in the shape :class:`LiveSimCamera` reads (the robot server's)."""

    def __init__(self, scene):
        import threading

        from vbm.sim.world.bullet import SimWorld

        self.world_lock = threading.RLock()
        self.world = SimWorld()
        self.world.load(scene)
        self.scene, self.version = scene, 0


class RoomCamera(LiveSimCamera):
    """``vbm-camera sim``: one camera of the simulated rig over its own copy of a scene's room (the robot at
    its start pose), as a standalone camera process. Driver options (``--option``): ``seed`` (the scene,
    default 0), ``noise_seed`` (default 0), the lens ``k1``, ``k2``, ``p1``, ``p2``, ``k3`` (plumb_bob, default 0:
    :class:`~vbm.sim.rig.render.RigConfig`). ``name`` must be a rig camera (``cam0`` .. ``cam7``)."""

    def __init__(self, name, serial=None, file=None, width=640, height=480, fps=30, options=None):
        from vbm.common.camera import CameraError
        from vbm.sim.world.config import SceneConfig
        from vbm.sim.world.scene import sample_scene

        opts = dict(options or {})
        lens_keys = ("k1", "k2", "p1", "p2", "k3")
        unknown = set(opts) - {"seed", "noise_seed", *lens_keys}
        if unknown or serial or file:
            what = ", ".join(sorted(unknown)) or ("--serial" if serial else "--file")
            raise CameraError(
                f"{name}: the sim driver takes --option seed=N / noise_seed=N / k1, k2, p1, p2, k3=X only, not {what}"
            )
        try:
            seed, noise_seed = int(opts.get("seed", 0)), int(opts.get("noise_seed", 0))
        except ValueError:
            raise CameraError(f"{name}: --option seed / noise_seed must be integers, got {opts}") from None
        lens = {k: opts[k] for k in lens_keys if k in opts}
        try:
            cfg = RigConfig(width=width, height=height, fps=fps, **{k: float(v) for k, v in lens.items()})
        except (ValueError, TypeError) as exc:  # not a number, or out of RigConfig's range (pydantic's message)
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            why = lines[2] if len(lines) > 2 and lines[0].endswith("RigConfig") else lines[0]
            raise CameraError(f"{name}: --option {', '.join(f'{k}={v}' for k, v in lens.items())}: {why}") from None
        poses = rig_poses(cfg)
        if name not in poses:
            raise CameraError(f"{name}: the simulated rig has cameras {', '.join(poses)}")
        index = list(poses).index(name)
        self._room = _Room(sample_scene(SceneConfig(), seed))
        super().__init__(self._room, name, index, poses[name], cfg, noise_seed)

    def close(self) -> None:
        self._room.world.close()
