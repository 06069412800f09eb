"""The simulated RGB-D rig: 8 cameras high around the room, looking down at the table area.

Each view is rendered once with pybullet's CPU renderer (``ER_TINY_RENDERER``, perspective, works in DIRECT
mode); the floor (not a pybullet body) is filled in analytically where the render hit nothing. Frames are
the clean render plus a depth-noise model of a structured-light / ToF camera, drawn fresh per frame from a
seeded generator:

* axial noise, sigma(z) = ``sigma_base + sigma_quad * z^2`` (metres);
* dropouts: at depth edges (prob ``edge_dropout``), on dark surfaces (prob ``dark_dropout`` scaled by how
  far the luminance is below ``dark_luminance``), at random (``random_dropout``), outside
  [``min_range``, ``max_range``];
* quantisation to ``quantum`` metres (1 mm: the 16UC1 millimetre format of real devices);
* colour noise, Gaussian with ``colour_sigma`` (uint8 levels; a bank of 4 noise images drawn once per camera,
  picked and rolled per frame -- colour is averaged over only a few frames).

**Lens distortion** (``RigConfig.k1``, ``k2``, ``p1``, ``p2``, ``k3``: ROS ``plumb_bob``, OpenCV's order; all 0 by
default): a view is rendered as an ideal pinhole image on K, on a canvas padded so that it holds every ray the
distorted image sees, and then distorted by the inverse mapping: for each pixel of the distorted image,
``cv2.undistortPoints`` gives the ideal pixel on K seen along the same ray, and the ideal image is remapped there
(``cv2.remap``; depth, a property of the 3-D point along the ray, by :func:`vbm.mapping.undistort.remap_depth`:
bilinear inside one surface, nearest neighbour across depth edges, never blended; colour bilinear). The noise
model then acts on the distorted image, as a real sensor's does. The cameras' intrinsics (``RigConfig.intrinsics``,
their CameraInfo) carry the coefficients, so the core undoes them (:mod:`vbm.mapping.undistort`).

"Mocap" extrinsics are the true poses perturbed by a fixed-magnitude error in a random direction
(default 5 cm and 3 deg per camera), written in the calib file format (:mod:`calib.calibfile`).

Camera frames follow :mod:`mapping.camera` (OpenCV axes, ``T_world_camera``, float32 depth in metres).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from vbm.common.camera import Intrinsics, RGBDFrame
from vbm.mapping.fusion import pixel_rays
from vbm.mapping.undistort import distortion_canvas, remap_depth
from vbm.sim.world.bullet import COLOUR_FLOOR, SimWorld

CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes (and back)


class NoiseModel(BaseModel):
    """Depth/colour noise of the simulated cameras (defaults: a mid-range structured-light/ToF device)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sigma_base: float = Field(0.0015, ge=0.0, description="axial depth noise at 0 m, m")
    sigma_quad: float = Field(0.0012, ge=0.0, description="axial depth noise growth, m per m^2 of depth")
    quantum: float = Field(0.001, ge=0.0, description="depth quantisation step, m (0 = none)")
    edge_jump: float = Field(0.04, gt=0.0, description="neighbour depth jump that marks an edge, m")
    edge_dropout: float = Field(0.5, ge=0.0, le=1.0, description="dropout probability at depth edges")
    dark_luminance: float = Field(45.0, ge=0.0, description="luminance (0-255) below which depth drops out")
    dark_dropout: float = Field(0.7, ge=0.0, le=1.0, description="dropout probability on black surfaces")
    random_dropout: float = Field(0.005, ge=0.0, le=1.0, description="dropout probability anywhere")
    min_range: float = Field(0.3, ge=0.0, description="nearest valid depth, m")
    max_range: float = Field(8.0, gt=0.0, description="farthest valid depth, m")
    colour_sigma: float = Field(2.0, ge=0.0, description="colour noise, uint8 levels")

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial noise sigma (m) at depth ``z`` (m)."""
        return self.sigma_base + self.sigma_quad * np.asarray(z) ** 2


class RigConfig(BaseModel):
    """Placement and optics of the simulated rig (defaults like the paper's real room: high, looking down)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_cameras: int = Field(8, ge=1, le=32)
    width: int = Field(640, ge=16)
    height: int = Field(480, ge=12)
    hfov_deg: float = Field(80.0, gt=10.0, lt=170.0, description="horizontal field of view")
    radius: float = Field(3.2, gt=0.0, description="camera ring radius around the workspace centre, m")
    mount_height: float = Field(2.6, gt=0.0, description="camera height above the floor, m")
    first_yaw_deg: float = Field(22.5, description="azimuth of cam0 on the ring, deg")
    target_z: float = Field(0.3, description="height of the point the cameras look at, m")
    target_offset: float = Field(0.4, ge=0.0, description="aim this far past the centre (wider coverage), m")
    near: float = Field(0.1, gt=0.0)
    far: float = Field(12.0, gt=0.0)
    fps: float = Field(30.0, gt=0.0)
    k1: float = Field(0.0, ge=-1.0, le=1.0, description="lens distortion, radial k1 (plumb_bob; e.g. -0.05)")
    k2: float = Field(0.0, ge=-1.0, le=1.0, description="lens distortion, radial k2 (plumb_bob; e.g. 0.06)")
    p1: float = Field(0.0, ge=-0.1, le=0.1, description="lens distortion, tangential p1 (plumb_bob t1)")
    p2: float = Field(0.0, ge=-0.1, le=0.1, description="lens distortion, tangential p2 (plumb_bob t2)")
    k3: float = Field(0.0, ge=-1.0, le=1.0, description="lens distortion, radial k3 (plumb_bob)")
    noise: NoiseModel = NoiseModel()

    @property
    def intrinsics(self) -> Intrinsics:
        """The cameras' intrinsics: K from the field of view, and the ``plumb_bob`` distortion (k1 k2 p1 p2 k3)."""
        base = Intrinsics.from_fov(self.width, self.height, self.hfov_deg)
        d = (self.k1, self.k2, self.p1, self.p2, self.k3)
        return Intrinsics(base.width, base.height, base.fx, base.fy, base.cx, base.cy, "plumb_bob", d)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_world_camera (OpenCV axes: z forward, x right, y down) of a camera at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight down/up: pick world +x as image right
        x = np.array([1.0, 0.0, 0.0]) - z * z[0]
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def rig_poses(cfg: RigConfig) -> dict[str, np.ndarray]:
    """True T_world_camera of every camera, keyed ``cam0`` .. ``cam{n-1}``."""
    out = {}
    for i in range(cfg.n_cameras):
        a = math.radians(cfg.first_yaw_deg) + 2 * math.pi * i / cfg.n_cameras
        d = np.array([math.cos(a), math.sin(a)])
        eye = np.array([*(cfg.radius * d), cfg.mount_height])
        target = np.array([*(-cfg.target_offset * d), cfg.target_z])
        out[f"cam{i}"] = look_at(eye, target)
    return out


def gl_matrices(intr: Intrinsics, T_world_camera: np.ndarray, near: float, far: float) -> tuple[list, list]:
    """pybullet (column-major) view and projection matrices for OpenCV intrinsics/extrinsics."""
    W, H = intr.width, intr.height
    view = np.linalg.inv(T_world_camera @ CV_TO_GL)
    P = np.zeros((4, 4))
    P[0, 0] = 2 * intr.fx / W
    P[0, 2] = 1 - (2 * intr.cx + 1) / W
    P[1, 1] = 2 * intr.fy / H
    P[1, 2] = (2 * intr.cy + 1) / H - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1.0
    return view.T.reshape(-1).tolist(), P.T.reshape(-1).tolist()


def render_view(
    world: SimWorld, intr: Intrinsics, T_world_camera: np.ndarray, near: float = 0.1, far: float = 12.0
) -> tuple[np.ndarray, np.ndarray]:
    """Clean RGB (H, W, 3) uint8 and metric z-depth (H, W) float32 (0 = nothing within ``far``) of the camera at
    ``T_world_camera`` (OpenCV axes). With lens distortion in ``intr``: the ideal render on the padded canvas of
    :func:`vbm.mapping.undistort.distortion_canvas`, distorted by remapping (depth edge-aware, colour bilinear;
    see the module doc)."""
    if intr.distorted:
        import cv2

        canvas, mx, my = distortion_canvas(intr)
        rgb, depth = render_view(world, canvas, T_world_camera, near, far)
        depth = remap_depth(depth, mx, my)
        rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return rgb, depth
    p = world.p
    view, proj = gl_matrices(intr, T_world_camera, near, far)
    r = p.getCameraImage(
        intr.width,
        intr.height,
        view,
        proj,
        renderer=p.ER_TINY_RENDERER,
        shadow=0,
        lightDirection=[0.3, 0.2, 1.0],
        lightAmbientCoeff=0.55,
        lightDiffuseCoeff=0.45,
        lightSpecularCoeff=0.0,
        flags=p.ER_NO_SEGMENTATION_MASK,
        physicsClientId=world.cid,
    )
    rgb = np.asarray(r[2], dtype=np.uint8).reshape(intr.height, intr.width, 4)[..., :3].copy()
    buf = np.asarray(r[3], dtype=np.float64).reshape(intr.height, intr.width)
    depth = (far * near / (far - (far - near) * buf)).astype(np.float32)
    empty = buf >= 1.0 - 1e-7
    # analytic floor (z = 0) where the render hit nothing
    rays = pixel_rays(intr)
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    dz = rays @ R[2].astype(np.float32)  # world z of each ray per unit depth
    with np.errstate(divide="ignore", invalid="ignore"):
        zf = np.where(dz < -1e-6, -t[2] / dz, np.inf).astype(np.float32)
    floor = empty & (zf < far)
    depth[empty] = 0.0
    depth[floor] = zf[floor]
    rgb[empty] = 0
    rgb[floor] = COLOUR_FLOOR
    return rgb, depth


def perturb_pose(T: np.ndarray, trans_m: float, rot_deg: float, rng: np.random.Generator) -> np.ndarray:
    """``T`` moved by exactly ``trans_m`` in a random direction and rotated by ``rot_deg`` about a random axis."""
    from scipy.spatial.transform import Rotation

    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    out = T.copy()
    out[:3, :3] = Rotation.from_rotvec(ax * math.radians(rot_deg)).as_matrix() @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + trans_m * d
    return out


@dataclass
class _View:
    rgb: np.ndarray
    depth: np.ndarray
    sigma: np.ndarray
    p_drop: np.ndarray


class SimCamera:
    """One simulated camera: a :class:`mapping.camera.CameraSource` over a fixed clean render."""

    def __init__(
        self, camera_id: str, intr: Intrinsics, view: _View, noise: NoiseModel, seed: int, index: int, fps: float
    ):
        self._id = camera_id
        self._intr = intr
        self._view = view
        self.noise = noise
        self._seed = seed
        self._index = index
        self._fps = fps
        self._n_sent = 0

    @property
    def id(self) -> str:
        return self._id

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    @property
    def clean_depth(self) -> np.ndarray:
        return self._view.depth

    @property
    def clean_rgb(self) -> np.ndarray:
        return self._view.rgb

    def frames(self, n: int) -> Iterator[RGBDFrame]:
        """``n`` noisy frames of the clean render.

        Noise comes from banks drawn once per camera (:meth:`_banks`: standard normals, uniforms, colour
        noise, each 4 images long), read at a random offset per frame; so a pixel's samples across frames are
        independent draws, a frame costs one compiled pass (:func:`_noisy_frame`, no GIL: cameras on threads
        synthesise in parallel), and a camera's k-th frame is the same in every run (offsets seeded by
        (seed, camera index, k)).
        """
        nz = self.noise
        v = self._view
        kernel = _frame_kernel()
        depth, sigma, p_drop = (a.reshape(-1) for a in (v.depth, v.sigma, v.p_drop))
        rgb_flat = v.rgb.reshape(-1)
        normal, uniform, colour = self._banks()
        for _ in range(n):
            k = self._n_sent
            self._n_sent += 1
            s_n, s_u, s_c = (int(x) for x in np.random.SeedSequence([self._seed, self._index, k]).generate_state(3))
            d = np.empty(depth.shape, np.float32)
            rgb = np.empty(rgb_flat.shape, np.uint8)
            kernel(depth, sigma, p_drop, rgb_flat, normal, uniform, colour, s_n % normal.size, s_u % uniform.size,
                   s_c % colour.size, nz.quantum, nz.min_range, nz.max_range, d, rgb)  # fmt: skip
            yield RGBDFrame(self._id, k / self._fps, rgb.reshape(v.rgb.shape), d.reshape(v.depth.shape))

    def close(self) -> None:
        pass

    def _banks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normal (4P,) float32, uniform (4P,) float32, colour (12P,) int16 levels), P pixels; drawn once."""
        if getattr(self, "_bank", None) is None:
            rng = np.random.default_rng([self._seed, self._index, 10**9])
            P = self._view.depth.size
            colour = np.rint(self.noise.colour_sigma * rng.standard_normal(12 * P, dtype=np.float32))
            self._bank = (
                rng.standard_normal(4 * P, dtype=np.float32),
                rng.random(4 * P, dtype=np.float32),
                colour.astype(np.int16),
            )
        return self._bank


_KERNEL = None


def _frame_kernel():
    """The numba-compiled :func:`_noisy_frame` (compiled on first use, cached on disk)."""
    global _KERNEL
    if _KERNEL is None:
        import numba

        _KERNEL = numba.njit(cache=True, nogil=True)(_noisy_frame)
    return _KERNEL


def _noisy_frame(
    depth, sigma, p_drop, rgb, normal, uniform, colour, s_n, s_u, s_c, quantum, min_range, max_range, out_depth, out_rgb
):
    """One noisy frame of a clean render, in one pass (run compiled: :func:`_frame_kernel`).

    Args:
        depth, sigma, p_drop: (P,) float32: clean depth (m, 0 = no surface), axial noise sigma (m), dropout
            probability per pixel.
        rgb: (3P,) uint8 clean colour.
        normal, uniform: float32 banks of standard normals and U[0, 1) draws, read from offsets ``s_n``,
            ``s_u`` (wrapping); colour: int16 bank of colour noise (levels), read from ``s_c``.
        quantum: depth step (m, 0 none); min_range, max_range: valid depth band (m).
        out_depth: (P,) float32 noisy depth, 0 dropped; out_rgb: (3P,) uint8.
    """
    inv_q = 1.0 / quantum if quantum > 0 else 0.0
    jn, ju, ln, lu = s_n, s_u, normal.size, uniform.size
    for i in range(depth.size):
        z = depth[i]
        e, u = normal[jn], uniform[ju]
        jn += 1
        ju += 1
        if jn == ln:
            jn = 0
        if ju == lu:
            ju = 0
        if z <= 0.0:
            out_depth[i] = 0.0
            continue
        d = z + sigma[i] * e
        if quantum > 0:
            d = np.round(d * inv_q) * quantum
        if u < p_drop[i] or d < min_range or d > max_range:
            d = 0.0
        out_depth[i] = d
    jc, lc = s_c, colour.size
    for i in range(rgb.size):
        c = np.int32(rgb[i]) + np.int32(colour[jc])
        jc += 1
        if jc == lc:
            jc = 0
        out_rgb[i] = 0 if c < 0 else (255 if c > 255 else c)


def _drop_probability(rgb: np.ndarray, depth: np.ndarray, nz: NoiseModel) -> np.ndarray:
    from scipy.ndimage import binary_dilation

    p = np.full(depth.shape, nz.random_dropout, dtype=np.float32)
    d = depth
    jump = np.zeros(d.shape, dtype=bool)
    dx = np.abs(np.diff(d, axis=1)) > nz.edge_jump
    dy = np.abs(np.diff(d, axis=0)) > nz.edge_jump
    jump[:, 1:] |= dx
    jump[:, :-1] |= dx
    jump[1:, :] |= dy
    jump[:-1, :] |= dy
    jump = binary_dilation(jump, iterations=1)
    p = np.maximum(p, np.where(jump, nz.edge_dropout, 0.0).astype(np.float32))
    if nz.dark_luminance > 0:
        lum = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        dark = np.clip((nz.dark_luminance - lum) / nz.dark_luminance, 0.0, 1.0)
        p = np.maximum(p, nz.dark_dropout * dark)
    return p


class SimRig:
    """The rig over the world's current scene: renders every view once, then serves noisy frames.

    Args:
        world: a :class:`sim.world.SimWorld` with a scene loaded (the robot is rendered too).
        cfg: placement, optics and noise.
        seed: noise seed (frames of camera i, frame k use ``default_rng([seed, i, k])``).
    """

    def __init__(self, world: SimWorld, cfg: RigConfig | None = None, seed: int = 0):
        self.cfg = cfg or RigConfig()
        self.seed = seed
        self.intrinsics = self.cfg.intrinsics
        self.true_poses = rig_poses(self.cfg)
        self.cameras: list[SimCamera] = []
        for i, (cid, T) in enumerate(self.true_poses.items()):
            rgb, depth = render_view(world, self.intrinsics, T, self.cfg.near, self.cfg.far)
            nz = self.cfg.noise
            view = _View(rgb, depth, nz.sigma(depth).astype(np.float32), _drop_probability(rgb, depth, nz))
            self.cameras.append(SimCamera(cid, self.intrinsics, view, nz, seed, i, self.cfg.fps))

    @property
    def ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def camera(self, cid: str) -> SimCamera:
        for c in self.cameras:
            if c.id == cid:
                return c
        raise KeyError(f"unknown camera {cid!r} (rig has {', '.join(self.ids)})")

    def mocap_poses(
        self, trans_m: float = 0.05, rot_deg: float = 3.0, seed: int | None = None
    ) -> dict[str, np.ndarray]:
        """True poses perturbed by ``trans_m`` / ``rot_deg`` each (random directions, seeded)."""
        rng = np.random.default_rng([7919, self.seed if seed is None else seed])
        return {cid: perturb_pose(T, trans_m, rot_deg, rng) for cid, T in self.true_poses.items()}

    def write_mocap(self, path, trans_m: float = 0.05, rot_deg: float = 3.0, seed: int | None = None) -> dict:
        """Write the perturbed poses as a calib file (source ``mocap``); returns them."""
        from vbm.calib.calibfile import CameraCalib, save_calib

        poses = self.mocap_poses(trans_m, rot_deg, seed)
        save_calib(path, {cid: CameraCalib(self.intrinsics, T) for cid, T in poses.items()}, source="mocap")
        return poses
