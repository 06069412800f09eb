"""Where the rig as a whole sits against the robot's frame, from the robot the cameras see (``--align-robot``).

Registering the cameras to each other (:mod:`vbm.calib.posegraph`) fixes them relative to one another and levels
them on the floor; where the rig as a whole sits along the floor (x, y, yaw) only the start poses say, so from a
mocap start the whole rig stays 1-4 cm off. The robot reports its own pose (``<ns>/<robot>/pose``; in the
simulator the scene's) and its shape is known: the cameras' points on the robot, at the pose it reports, pin the
rig's offset against the robot's frame.

Frames: ``W`` the rig's world (where the extrinsics put points), ``R`` the robot's frame (where it reports its
base pose: x, y, yaw). The result is one rigid transform ``G = T_R_W``; every camera becomes ``G @ T_W_camera``.
``G`` is a rotation ``dyaw`` about z through the pivot ``c`` (the reported positions' centroid, on the floor) and
a translation ``(dx, dy, dz)``: ``G p = Rz(dyaw) (p - c) + c + t``, so yaw and translation are nearly
independent. Roll and pitch stay the pose graph's (the whole floor levels them better than a robot can).

The method:

1. the model (:func:`robot_shape`): the robot as cameras see it, its URDFs' visual meshes at rest
   (:mod:`vbm.calib.robot_mesh`; the description's top view ``look.top_view`` is its collision model, which
   differs from what cameras see by centimetres: the Husky's collision box is closed on top where its body is an
   open tray 18 cm lower), and the floor, in an open3d ``RaycastingScene`` in the base frame;
2. the points (:func:`robot_points`): every view back-projected with the rig's extrinsics; those inside the
   robot's box (``base.self_box`` grown by ``margin_m``) at each reported pose, floor included: the floor up to
   the robot's walls outlines it, and pins z;
3. the fit (:func:`fit_offset`): ``G`` that puts every point on the model's surface at its pose (point-to-plane
   residuals against the nearest surface point, open3d's ``compute_closest_points``; 4 parameters, so not a 6-DoF
   ICP), ``scipy.optimize.least_squares`` with a soft-l1 loss; the 1-sigma of each parameter from the jackknife
   over the cameras (each left out in turn), so a camera's own bias counts, and the model's own error
   (``calib.align.model_sigma``) in quadrature; the residual as the inliers' RMS;
4. refusals (:class:`AlignError`, one line): the robot not seen at a reported pose (too few of its top-view
   cells above the floor have points), a poor fit (few inliers, a large RMS or 1-sigma), or an offset beyond
   what a start can be off (a wrong pose, or another object where the robot should be).

Several poses (the robot driven between them, one capture at each) pin yaw over a longer lever arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from vbm.calib.robot_mesh import robot_visual
from vbm.common.config import AlignSettings
from vbm.common.robot_description import RobotDescription, active_robot
from vbm.mapping.fusion import backproject


class AlignError(ValueError):
    """The rig cannot be aligned on the robot (not seen, a poor fit); the message is one line and says why."""


@dataclass(frozen=True)
class RobotShape:
    """The robot's visual geometry at rest over the floor, ready to measure points against, in its base frame.

    ``scene``: an open3d ``RaycastingScene`` of the robot's mesh (:func:`vbm.calib.robot_mesh.robot_visual`) and
    the floor (z = 0) under ``box``; ``top``: (Ny, Nx) float32 the robot's height seen from above, m, cell ``[j, i]``
    centred at ``top_origin + (i, j) * cell`` (x, y, m; 0 where it is not); ``box``: the base-frame box
    (x0, x1, y0, y1) the points are taken from.
    """

    scene: object
    top: np.ndarray
    top_origin: np.ndarray
    cell: float
    box: tuple[float, float, float, float]

    @property
    def z_max(self) -> float:
        return float(self.top.max())

    def distance(self, q: np.ndarray) -> np.ndarray:
        """(N, 3) base-frame points, m -> (N,) float64 distance to the nearest surface of the robot or the floor, m."""
        import open3d as o3d

        t = o3d.core.Tensor(np.ascontiguousarray(q, dtype=np.float32))
        return self.scene.compute_distance(t).numpy().astype(np.float64)


def robot_shape(robot: RobotDescription | None = None, margin_m: float = 0.05) -> RobotShape:
    """The robot's :class:`RobotShape` from its description (its URDFs' visual geometry at rest; None: the active
    robot), the points' box its ``base.self_box`` grown by ``margin_m``. Cached per description and margin."""
    return _shape(robot or active_robot(), float(margin_m))


@lru_cache(maxsize=4)
def _shape(robot: RobotDescription, margin_m: float, cell: float = 0.02) -> RobotShape:
    import open3d as o3d

    verts, tris = robot_visual(robot)
    cx, cy, hx, hy = robot.base.self_box
    box = (cx - hx - margin_m, cx + hx + margin_m, cy - hy - margin_m, cy + hy + margin_m)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    xs = np.arange(box[0] + cell / 2, box[1], cell)
    ys = np.arange(box[2] + cell / 2, box[3], cell)
    X, Y = np.meshgrid(xs, ys)
    z0 = float(verts[:, 2].max()) + 1.0
    rays = np.zeros((X.size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), z0, -1.0
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    top = np.where(np.isfinite(t_hit), z0 - t_hit, 0.0).astype(np.float32).reshape(X.shape)
    pad = 0.5  # the floor reaches well beyond the box
    floor = np.array(
        [[box[0] - pad, box[2] - pad, 0], [box[1] + pad, box[2] - pad, 0], [box[1] + pad, box[3] + pad, 0],
         [box[0] - pad, box[3] + pad, 0]], np.float32)  # fmt: skip
    scene.add_triangles(o3d.core.Tensor(floor), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32)))
    return RobotShape(scene, top, np.array([xs[0], ys[0]]), cell, box)


@dataclass
class Capture:
    """The rig's views with the robot at one pose it reported: ``pose`` (x, y m, yaw rad) in the robot's frame."""

    pose: tuple[float, float, float]
    views: list = field(default_factory=list)


@dataclass
class Alignment:
    """The rig's offset against the robot's frame (see the module doc).

    ``G``: (4, 4) float64 ``T_R_W``, applied to every camera as ``G @ T_W_camera``. ``offset``: (dx, dy, dz m,
    dyaw deg), the yaw about ``pivot`` (x, y m, the rig's world). ``sigma``: the same four 1-sigma (jackknife
    over the cameras, with ``calib.align.model_sigma``). ``rms_m``: the inliers' RMS distance to the model's
    surface; ``inliers``: the fraction of the robot's points (above the floor) within ``calib.align.inlier_m`` of
    it. Per pose: ``seen`` (fraction of its top-view cells above the floor with points) and ``points`` (points on
    the robot).
    """

    G: np.ndarray
    offset: tuple[float, float, float, float]
    pivot: tuple[float, float]
    sigma: tuple[float, float, float, float]
    rms_m: float
    inliers: float
    poses: list[tuple[float, float, float]]
    seen: list[float]
    points: list[int]
    cameras: list[str]

    def to_dict(self) -> dict:
        """What the calib file records (``alignment``): plain YAML/JSON types, cm and degrees."""
        dx, dy, dz, dyaw = self.offset
        sx, sy, sz, syaw = self.sigma
        return {
            "reference": "robot",
            "T_robot_rig": [[float(f"{v:.9g}") for v in row] for row in self.G],
            "offset": {"x_cm": _r(dx * 100), "y_cm": _r(dy * 100), "z_cm": _r(dz * 100), "yaw_deg": _r(dyaw)},
            "pivot": [_r(v) for v in self.pivot],
            "sigma": {"x_cm": _r(sx * 100), "y_cm": _r(sy * 100), "z_cm": _r(sz * 100), "yaw_deg": _r(syaw)},
            "residual_rms_mm": _r(self.rms_m * 1000),
            "inlier_fraction": _r(self.inliers),
            "poses": [{"x": _r(x), "y": _r(y), "yaw_deg": _r(math.degrees(t))} for x, y, t in self.poses],
            "seen_fraction": [_r(s) for s in self.seen],
            "robot_points": list(self.points),
            "cameras": list(self.cameras),
        }

    def line(self) -> str:
        """One line: the offset, its 1-sigma and the residual."""
        dx, dy, dz, dyaw = self.offset
        sx, sy, sz, syaw = self.sigma
        return (
            f"rig offset against the robot ({len(self.poses)} pose(s)): x {dx * 100:+.2f} y {dy * 100:+.2f} "
            f"z {dz * 100:+.2f} cm, yaw {dyaw:+.3f} deg (1-sigma {sx * 100:.2f} / {sy * 100:.2f} / {sz * 100:.2f} "
            f"cm, {syaw:.3f} deg); residual {self.rms_m * 1000:.1f} mm RMS, {self.inliers:.0%} inliers"
        )


def _r(v: float) -> float:
    return float(f"{float(v):.5g}")


def offset_matrix(theta: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """(dx, dy, dyaw rad, dz) and the pivot (x, y, m) -> (4, 4) float64 ``G``: ``G p = Rz(dyaw) (p - c) + c + t``
    with ``c = (pivot, 0)`` and ``t = (dx, dy, dz)``."""
    dx, dy, dyaw, dz = (float(v) for v in theta)
    c, s = math.cos(dyaw), math.sin(dyaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    piv = np.array([pivot[0], pivot[1], 0.0])
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = piv - R @ piv + np.array([dx, dy, dz])
    return G


def to_base(points: np.ndarray, pose) -> np.ndarray:
    """(N, 3) points of the robot's frame, m -> the base frame of ``pose`` (x, y m, yaw rad)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = points[:, :2] - np.array(pose[:2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], points[:, 2]], axis=1)


def robot_points(views, extrinsics: dict, pose, shape: RobotShape, stride: int = 2):
    """The points of ``views`` (back-projected with ``extrinsics``, T_W_camera) inside the robot's box at
    ``pose`` (x, y m, yaw rad; :attr:`RobotShape.box`, up to 0.15 m above its top).

    Returns:
        (N, 3) float64 world points, m, and (N,) the camera id of each (str array).
    """
    pts, cams = [], []
    x0, x1, y0, y1 = shape.box
    z1 = shape.z_max + 0.15
    for v in views:
        if v.camera_id not in extrinsics:
            continue
        P, _ = backproject(v.depth, v.intrinsics, extrinsics[v.camera_id], stride=stride)
        b = to_base(P, pose)
        keep = (b[:, 0] >= x0) & (b[:, 0] <= x1) & (b[:, 1] >= y0) & (b[:, 1] <= y1)
        keep &= (b[:, 2] > -0.1) & (b[:, 2] < z1)
        pts.append(P[keep])
        cams.append(np.full(int(keep.sum()), v.camera_id))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, dtype=str)
    return np.concatenate(pts), np.concatenate(cams)


def seen_fraction(base_points: np.ndarray, shape: RobotShape, floor_tol: float) -> float:
    """The fraction of the robot's top-view cells (:attr:`RobotShape.top`, taller than ``floor_tol``) with a point
    taller than ``floor_tol`` over them (``base_points``: (N, 3) in the base frame, m)."""
    robot = shape.top > floor_tol
    up = base_points[base_points[:, 2] > floor_tol]
    i = np.floor((up[:, 0] - shape.top_origin[0]) / shape.cell + 0.5).astype(int)
    j = np.floor((up[:, 1] - shape.top_origin[1]) / shape.cell + 0.5).astype(int)
    ok = (i >= 0) & (i < robot.shape[1]) & (j >= 0) & (j < robot.shape[0])
    hit = np.zeros_like(robot)
    hit[j[ok], i[ok]] = True
    return float((hit & robot).sum() / max(int(robot.sum()), 1))


@dataclass
class _Points:
    """Every pose's points in one array: (N, 3) world points, (N,) pose index, (N,) camera id."""

    xyz: np.ndarray
    pose_index: np.ndarray
    camera: np.ndarray


class _Residuals:
    """Point-to-plane residuals of the points against the model's planes (the nearest surface point and its normal,
    open3d's ``compute_closest_points``, found once per :meth:`freeze`) and their Jacobian in (dx, dy, dyaw, dz)."""

    def __init__(self, pts: _Points, poses: np.ndarray, pivot: np.ndarray, shape: RobotShape):
        self.pts, self.shape = pts, shape
        P = poses[pts.pose_index]
        self.t = np.stack([P[:, 0], P[:, 1], np.zeros(len(P))], axis=1)
        self.c, self.s = np.cos(P[:, 2]), np.sin(P[:, 2])
        self.pivot = np.array([pivot[0], pivot[1], 0.0])
        self.near = self.normal = None

    def base(self, theta) -> np.ndarray:
        """(N, 3) the points in their pose's base frame after the offset ``theta``."""
        G = offset_matrix(theta, self.pivot)
        w = self.pts.xyz @ G[:3, :3].T + G[:3, 3] - self.t
        c, s = self.c, self.s
        return np.stack([c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1], w[:, 2]], axis=1)

    def freeze(self, theta, gate: float = math.inf) -> None:
        """Find every point's nearest model surface point and normal at ``theta``; the points farther than
        ``gate`` (m) from it are left out until the next freeze (another object beside the robot)."""
        import open3d as o3d

        q = self.base(theta)
        hit = self.shape.scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))
        near = hit["points"].numpy().astype(np.float64)
        self.keep = np.linalg.norm(q - near, axis=1) < gate
        self.near = near[self.keep]
        self.normal = hit["primitive_normals"].numpy().astype(np.float64)[self.keep]

    def fun(self, theta) -> np.ndarray:
        return ((self.base(theta)[self.keep] - self.near) * self.normal).sum(axis=1)

    def jac(self, theta) -> np.ndarray:
        c, s, n = self.c[self.keep], self.s[self.keep], self.normal
        nw = np.stack([c * n[:, 0] - s * n[:, 1], s * n[:, 0] + c * n[:, 1], n[:, 2]], axis=1)  # world axes
        u = self.pts.xyz[self.keep] - self.pivot
        cy, sy = math.cos(theta[2]), math.sin(theta[2])
        du = np.stack([-sy * u[:, 0] - cy * u[:, 1], cy * u[:, 0] - sy * u[:, 1]], axis=1)
        return np.stack([nw[:, 0], nw[:, 1], (nw[:, :2] * du).sum(axis=1), nw[:, 2]], axis=1)


def _solve(pts: _Points, poses, pivot, shape: RobotShape, cfg: AlignSettings, x0=None, rounds: int = 12):
    """For each gate of ``cfg.gate_m`` in turn, alternate: the nearest planes at the current offset (points
    farther than the gate left out), then the robust fit to those planes (scipy's ``least_squares``, soft-l1,
    ``cfg.loss_scale_m``), until the offset moves less than 0.05 mm / 0.0006 deg.

    Returns:
        (dx, dy, dyaw, dz) and the residuals (N,) of every point there, m.
    """
    from scipy.optimize import least_squares

    model = _Residuals(pts, poses, pivot, shape)
    theta = np.zeros(4) if x0 is None else np.asarray(x0, dtype=np.float64)
    for gate in cfg.gate_m if x0 is None else cfg.gate_m[-1:]:
        for _ in range(rounds):
            model.freeze(theta, gate)
            res = least_squares(
                model.fun, theta, jac=model.jac, loss="soft_l1", f_scale=cfg.loss_scale_m,
                x_scale=np.array([0.01, 0.01, 0.005, 0.005]), max_nfev=20,
            )  # fmt: skip
            step, theta = np.abs(res.x - theta), res.x
            if step[[0, 1, 3]].max() < 5e-5 and step[2] < 1e-5:
                break
    model.freeze(theta)
    return theta, model.fun(theta)


def fit_offset(pts: _Points, poses, shape: RobotShape, cfg: AlignSettings):
    """The offset (dx, dy, dyaw rad, dz) that puts ``pts`` on the model at ``poses`` ((K, 3) x, y m, yaw rad),
    its jackknife 1-sigma over the cameras (4,), the pivot (2,) and the final residuals (N,) m."""
    poses = np.asarray(poses, dtype=np.float64)
    pivot = poses[:, :2].mean(axis=0)
    theta, r = _solve(pts, poses, pivot, shape, cfg)
    cams = sorted(set(pts.camera.tolist()))
    loo = []
    for c in cams if len(cams) > 2 else []:
        keep = pts.camera != c
        sub = _Points(pts.xyz[keep], pts.pose_index[keep], pts.camera[keep])
        loo.append(_solve(sub, poses, pivot, shape, cfg, x0=theta)[0])
    n = len(loo)
    sigma = np.full(4, np.inf)  # fewer than 3 cameras: no spread to measure
    if n:
        sigma = np.sqrt((n - 1) / n * ((np.array(loo) - np.mean(loo, axis=0)) ** 2).sum(axis=0))
    return theta, sigma, pivot, r


def align_rig(captures: list[Capture], extrinsics: dict, cfg: AlignSettings | None = None, shape=None) -> Alignment:
    """The rig's offset against the robot's frame from ``captures`` (the views at each pose the robot reported)
    and the rig's ``extrinsics`` (camera -> (4, 4) T_W_camera); ``shape``: the robot's (None: the active one's).

    Raises:
        AlignError: no pose; the robot not seen at a pose; a poor fit; an offset or 1-sigma beyond the limits
            (``calib.align``).
    """
    cfg = cfg or AlignSettings()
    shape = shape or robot_shape(margin_m=cfg.margin_m)
    if not captures:
        raise AlignError("--align-robot needs at least one robot pose (--robot-pose x,y,yaw)")
    xyz, index, cams, seen, n_up = [], [], [], [], []
    for k, cap in enumerate(captures):
        P, C = robot_points(cap.views, extrinsics, cap.pose, shape, cfg.stride)
        s = seen_fraction(to_base(P, cap.pose), shape, cfg.floor_tol)
        if s < cfg.min_seen:
            x, y, t = cap.pose
            raise AlignError(
                f"--align-robot: the robot is not seen at its reported pose ({x:.3f}, {y:.3f}, {math.degrees(t):.1f} "
                f"deg): {s:.0%} of its top view's cells above the floor have points (calib.align.min_seen "
                f"{cfg.min_seen:.0%}); check the pose and that the cameras see the robot"
            )
        xyz.append(P)
        index.append(np.full(len(P), k))
        cams.append(C)
        seen.append(s)
        n_up.append(int((to_base(P, cap.pose)[:, 2] > cfg.floor_tol).sum()))
    pts = _Points(np.concatenate(xyz), np.concatenate(index), np.concatenate(cams))
    poses = [tuple(float(v) for v in c.pose) for c in captures]
    theta, sigma, pivot, r = fit_offset(pts, poses, shape, cfg)
    m_t, m_r = cfg.model_sigma
    sigma = np.sqrt(sigma**2 + np.array([m_t, m_t, math.radians(m_r), m_t]) ** 2)
    G = offset_matrix(theta, pivot)
    up = _robot_mask(pts, G, cfg.floor_tol)
    inl = up & (np.abs(r) < cfg.inlier_m)
    out = Alignment(
        G, (theta[0], theta[1], theta[3], math.degrees(theta[2])), (float(pivot[0]), float(pivot[1])),
        (sigma[0], sigma[1], sigma[3], math.degrees(sigma[2])), float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any()
        else math.inf, float(inl.sum() / max(int(up.sum()), 1)), poses, seen, n_up, sorted(set(pts.camera.tolist())),
    )  # fmt: skip
    check_alignment(out, cfg)
    return out


def _robot_mask(pts: _Points, G: np.ndarray, floor_tol: float) -> np.ndarray:
    """(N,) bool: the points above the floor (in the robot's frame, after ``G``)."""
    return (pts.xyz @ G[2, :3] + G[2, 3]) > floor_tol


def check_alignment(a: Alignment, cfg: AlignSettings) -> None:
    """Refuse (:class:`AlignError`) a poor fit, an offset beyond ``cfg.max_offset`` or a 1-sigma beyond
    ``cfg.max_sigma``; the message names the limit (``calib.align.*``)."""
    dx, dy, dz, dyaw = a.offset
    sx, sy, sz, syaw = a.sigma
    head = f"--align-robot: poor fit ({a.line().split('; ')[0]}; {a.rms_m * 1000:.1f} mm RMS, {a.inliers:.0%} inliers)"
    if a.inliers < cfg.min_inliers:
        raise AlignError(f"{head}: fewer inliers than calib.align.min_inliers {cfg.min_inliers:.0%}")
    if a.rms_m > cfg.max_rms_m:
        raise AlignError(f"{head}: RMS above calib.align.max_rms_m {cfg.max_rms_m * 1000:.0f} mm")
    if max(math.hypot(dx, dy), abs(dz)) > cfg.max_offset[0] or abs(dyaw) > cfg.max_offset[1]:
        raise AlignError(
            f"{head}: beyond calib.align.max_offset {cfg.max_offset[0] * 100:g} cm / {cfg.max_offset[1]:g} deg "
            "(a wrong pose, or something else where the robot should be)"
        )
    if max(sx, sy, sz) > cfg.max_sigma[0] or syaw > cfg.max_sigma[1]:
        raise AlignError(
            f"{head}: 1-sigma beyond calib.align.max_sigma {cfg.max_sigma[0] * 100:g} cm / {cfg.max_sigma[1]:g} deg "
            "(the robot seen by too few cameras; another pose helps)"
        )


def apply_alignment(extrinsics: dict, a: Alignment) -> dict:
    """Every camera's T_W_camera -> ``G @ T_W_camera`` (the whole rig moved as one), camera -> (4, 4) float64."""
    return {c: a.G @ np.asarray(T, dtype=np.float64) for c, T in extrinsics.items()}
