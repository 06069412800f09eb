"""ICP refinement of all camera extrinsics against each other.

Each camera's averaged depth is back-projected (camera frame), cropped to the workspace box and voxel
down-sampled once. Then, for ``rounds`` rounds, every camera in turn is aligned to the map made of all the
*other* cameras' points (with their current poses; Gauss-Seidel: a refined pose is used at once), with a
correspondence distance that shrinks from round to round (``max_corr``).

Two registration back ends, measured against each other by ``vbm-calibrate --compare``:

* ``kiss``: kiss-icp's robust point-to-point ICP (``kiss_icp.registration.Registration.align_points_to_map``
  against a ``kiss_icp.mapping.VoxelHashMap``, Geman-McClure kernel);
* ``open3d``: open3d's point-to-plane ICP (tensor pipeline) with a Tukey robust kernel; normals are
  estimated once per camera in its own frame and move with it.

Gauge. ICP between cameras fixes their poses relative to each other, not the rig as a whole. After the
rounds the whole rig is moved (one rigid transform for all cameras) so that (1) the floor points
(z < ``floor_band``) fit the plane z = 0 (fixes height, roll, pitch) and (2) the camera centres agree best
with the initial (mocap / ChArUco) centres in x, y and yaw (2-D Procrustes). The common x/y/yaw error left
is the mean of the initial errors, which no camera-to-camera ICP can observe.

A camera whose alignment diverges (fitness too low, or a correction larger than ``max_step``) keeps its
initial pose and its result says so.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from vbm.common.config import ICPParams
from vbm.common.workspace import DEFAULT_WORKSPACE
from vbm.mapping.fusion import backproject

log = logging.getLogger(__name__)


@dataclass
class CameraResult:
    camera_id: str
    T_init: np.ndarray
    T: np.ndarray
    residual_m: float = float("nan")  # RMS distance to the nearest point of the others' map (inliers)
    fitness: float = float("nan")
    converged: bool = True
    note: str = ""
    # joint registration (vbm.calib.posegraph) only: the pose's 6 x 6 covariance ([roll, pitch, yaw] rad about
    # the world axes through the camera, [x, y, z] m in the world frame), its 1-sigma per axis, quality block
    cov: np.ndarray | None = None
    sigma_t_m: np.ndarray | None = None
    sigma_r_deg: np.ndarray | None = None
    quality: dict = field(default_factory=dict)


@dataclass
class RefineResult:
    cameras: dict[str, CameraResult]
    time_s: float
    method: str
    rounds: int
    history: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    quality: dict = field(default_factory=dict)  # posegraph: the rig's uncertainty summary
    graph: list | None = None  # posegraph: the optimised graph's edges (vbm.calib.posegraph.Edge)

    @property
    def extrinsics(self) -> dict[str, np.ndarray]:
        return {cid: c.T for cid, c in self.cameras.items()}


def pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of ``T`` against ``T_true``."""
    dt = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    R = T[:3, :3].T @ T_true[:3, :3]
    c = (np.trace(R) - 1.0) / 2.0
    return dt, math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _rot_deg(T: np.ndarray) -> float:
    c = (np.trace(T[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _transform(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return P @ T[:3, :3].T + T[:3, 3]


def _voxel_down(P: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the centroid) per occupied voxel."""
    if len(P) == 0:
        return P
    key = np.floor(P / voxel).astype(np.int64)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    out = np.zeros((len(cnt), 3))
    np.add.at(out, inv.reshape(-1), P)
    return out / cnt[:, None]


def drop_depth_edges(depth: np.ndarray, jump: float) -> np.ndarray:
    """Depth with pixels next to a depth discontinuity (> ``jump`` + 1 % of the depth) set to 0.

    Silhouette pixels are the least reliable (flying pixels, mixed foreground/background); as ICP points
    they pull each camera towards its own edge bias.
    """
    from scipy.ndimage import binary_dilation

    d = depth
    thr = jump + 0.01 * d
    e = np.zeros(d.shape, bool)
    dx = np.abs(np.diff(d, axis=1)) > thr[:, 1:]
    dy = np.abs(np.diff(d, axis=0)) > thr[1:, :]
    e[:, 1:] |= dx
    e[:, :-1] |= dx
    e[1:, :] |= dy
    e[:-1, :] |= dy
    e = binary_dilation(e, iterations=1)
    return np.where(e, np.float32(0), d)


def camera_clouds(views, init: dict[str, np.ndarray], ws, p: ICPParams) -> dict[str, np.ndarray]:
    """Camera-frame, workspace-cropped, voxel-down-sampled points per camera."""
    out = {}
    for v in views:
        T = init[v.camera_id]
        depth = v.depth
        if p.edge_jump > 0:
            depth = drop_depth_edges(depth, p.edge_jump)
        P, _ = backproject(depth, v.intrinsics, None, p.stride)
        W = _transform(T, P)
        m = p.crop_margin
        ok = (
            (W[:, 0] > ws.x_min - m)
            & (W[:, 0] < ws.x_max + m)
            & (W[:, 1] > ws.y_min - m)
            & (W[:, 1] < ws.y_max + m)
            & (W[:, 2] > -m)
            & (W[:, 2] < ws.z_max + m)
        )
        out[v.camera_id] = _voxel_down(P[ok], p.voxel)
    return out


def estimate_normals(
    P: np.ndarray, radius: float, max_nn: int, min_planarity: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Normals of camera-frame points (open3d, oriented towards the camera at the origin) and which points
    have a well-defined one.

    ``min_planarity`` > 0: a point whose neighbourhood is a line, not a patch (middle eigenvalue of its
    covariance below this times the largest: a single scan line of the floor far away, where rows of
    pixels lie further apart than the voxel) has a normal that can turn freely about that line; it is
    marked False.
    """
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    prm = o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn)
    pc.estimate_normals(prm)
    pc.orient_normals_towards_camera_location(np.zeros(3))  # the camera is the origin of its frame
    ok = np.ones(len(P), bool)
    if min_planarity > 0 and len(P):
        pc.estimate_covariances(prm)
        w = np.linalg.eigvalsh(np.asarray(pc.covariances))
        ok = w[:, 1] > min_planarity * np.maximum(w[:, 2], 1e-12)
    return np.asarray(pc.normals).copy(), ok


class _Open3D:
    def __init__(self, clouds: dict[str, np.ndarray], p: ICPParams):
        import open3d as o3d

        self.o3d = o3d
        self.p = p
        self.pts, self.nrm = {}, {}
        for cid, P in clouds.items():
            self.pts[cid], self.nrm[cid] = P, estimate_normals(P, 3 * p.voxel, 20)[0]

    def align(self, cid: str, others: list[str], poses: dict, max_corr: float) -> tuple[np.ndarray, float, float]:
        o3d = self.o3d
        reg = o3d.pipelines.registration
        target = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(np.concatenate([_transform(poses[o], self.pts[o]) for o in others]))
        )
        target.normals = o3d.utility.Vector3dVector(np.concatenate([self.nrm[o] @ poses[o][:3, :3].T for o in others]))
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.pts[cid]))
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=max(max_corr, self.p.kernel_min)))
        crit = reg.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.p.max_iterations
        )
        res = reg.registration_icp(source, target, max_corr, poses[cid].copy(), est, crit)
        return np.asarray(res.transformation).copy(), float(res.fitness), float(res.inlier_rmse)


class _Kiss:
    def __init__(self, clouds: dict[str, np.ndarray], p: ICPParams):
        from kiss_icp.registration import Registration

        self.clouds = clouds
        self.p = p
        self.reg = Registration(max_num_iterations=p.max_iterations, convergence_criterion=1e-5, max_num_threads=0)

    def align(self, cid: str, others: list[str], poses: dict, max_corr: float) -> tuple[np.ndarray, float, float]:
        from kiss_icp.mapping import VoxelHashMap

        vmap = VoxelHashMap(voxel_size=self.p.voxel, max_distance=1e4, max_points_per_voxel=8)
        vmap.add_points(np.concatenate([_transform(poses[o], self.clouds[o]) for o in others]))
        T = self.reg.align_points_to_map(
            points=self.clouds[cid],
            voxel_map=vmap,
            initial_guess=poses[cid].copy(),
            max_correspondance_distance=max_corr,
            kernel=max(max_corr / 3, self.p.kernel_min / 3),
        )
        return np.asarray(T), 1.0, float("nan")  # fitness is checked once, after the rounds


def _fitness(src: np.ndarray, tgt: np.ndarray, max_corr: float) -> tuple[float, float]:
    from scipy.spatial import cKDTree

    if len(src) == 0 or len(tgt) == 0:
        return 0.0, float("nan")
    d, _ = cKDTree(tgt).query(src, distance_upper_bound=max_corr)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan")


def _structure_fitness(clouds, cid: str, others: list[str], T: np.ndarray, poses: dict, max_corr: float) -> float:
    """Fraction of ``cid``'s points above the floor that have a neighbour among the others' within max_corr."""
    src = _transform(T, clouds[cid])
    src = src[src[:, 2] > 0.1]
    tgt = np.concatenate([_transform(poses[o], clouds[o]) for o in others])
    tgt = tgt[tgt[:, 2] > 0.05]
    if len(src) < 20:
        return 1.0  # nothing but floor in view: nothing to judge by
    return _fitness(src, tgt, max_corr)[0]


def _structure_score(clouds, cid: str, others: list[str], T: np.ndarray, poses: dict, tol: float = 0.02) -> float:
    """Fraction of ``cid``'s points above the floor within ``tol`` of the others' points above the floor."""
    src = _transform(T, clouds[cid])
    src = src[src[:, 2] > 0.1]
    tgt = np.concatenate([_transform(poses[o], clouds[o]) for o in others])
    tgt = tgt[tgt[:, 2] > 0.05]
    if len(src) < 20:
        return 0.0
    return _fitness(src, tgt, tol)[0]


def _floor_fix(clouds: dict[str, np.ndarray], poses: dict[str, np.ndarray], band: float) -> np.ndarray | None:
    """Rigid transform that puts the floor points of these clouds on z = 0, level (None if too few).

    The rotation pivots about the mean camera centre (a camera's orientation error turns it about its own
    centre), so levelling does not move the cameras sideways.
    """
    P = np.concatenate([_transform(poses[c], clouds[c]) for c in clouds])
    F = P[P[:, 2] < band]
    if len(F) < 100:
        return None
    # robust plane fit: shrink the inlier band around the current plane
    n, c = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    for tol in (band, 0.1, 0.04, 0.02):
        d = (F - c) @ n
        G = F[np.abs(d) < tol]
        if len(G) < 50:
            return None
        c = G.mean(0)
        _, _, Vt = np.linalg.svd(G - c, full_matrices=False)
        n = Vt[2] if Vt[2, 2] > 0 else -Vt[2]
    from scipy.spatial.transform import Rotation

    z = np.array([0.0, 0.0, 1.0])
    ax = np.cross(n, z)
    s = np.linalg.norm(ax)
    R = np.eye(3) if s < 1e-12 else Rotation.from_rotvec(ax / s * math.atan2(s, float(n @ z))).as_matrix()
    pivot = np.mean([poses[k][:3, 3] for k in clouds], axis=0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot - R @ pivot
    T[2, 3] -= (R @ c + T[:3, 3])[2]
    return T


def _height_image(W: np.ndarray, ws, cell: float, margin: float) -> np.ndarray:
    """Max height per cell (0 where only floor was seen or nothing), over the workspace + margin."""
    n = int(np.ceil((ws.x_max - ws.x_min + 2 * margin) / cell))
    u = np.floor((W[:, 0] - ws.x_min + margin) / cell).astype(np.int64)
    v = np.floor((ws.y_max + margin - W[:, 1]) / cell).astype(np.int64)
    ok = (u >= 0) & (u < n) & (v >= 0) & (v < n)
    img = np.zeros(n * n)
    np.maximum.at(img, v[ok] * n + u[ok], np.clip(W[ok, 2], 0.0, 2.0))
    return img.reshape(n, n)


def _yaw_about(T: np.ndarray, yaw: float, shift_xy=(0.0, 0.0)) -> np.ndarray:
    """``T`` turned by ``yaw`` about the vertical through its own centre, then moved by ``shift_xy``."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:2, 3] += shift_xy
    return out


def coarse_planar_search(clouds: dict, poses: dict, ws, p: ICPParams) -> dict[str, np.ndarray]:
    """Global search of every camera's x, y, yaw against the others' height image (one Jacobi pass).

    After levelling, what is left of a mocap error is mostly x, y and yaw; a yaw error turns far points
    tens of centimetres aside, beyond what ICP's local correspondences fix reliably. For each camera and
    each yaw in +-``coarse_yaw_deg`` (step ``coarse_yaw_step_deg``) its max-height image is
    cross-correlated (FFT) with the mean of the others'; the best (yaw, shift within +-``coarse_shift``)
    wins.
    """
    cell, margin = p.coarse_cell, 0.5
    imgs = {c: _height_image(_transform(poses[c], clouds[c]), ws, cell, margin) for c in clouds}
    n = next(iter(imgs.values())).shape[0]
    r = int(round(p.coarse_shift / cell))
    yaws = np.deg2rad(np.arange(-p.coarse_yaw_deg, p.coarse_yaw_deg + 1e-9, p.coarse_yaw_step_deg))
    out = {}
    for c in clouds:
        ref = np.mean([imgs[o] for o in clouds if o != c], axis=0)
        F_ref = np.conj(np.fft.rfft2(ref))
        best = (-np.inf, 0.0, 0, 0)
        for yaw in yaws:
            img = _height_image(_transform(_yaw_about(poses[c], yaw), clouds[c]), ws, cell, margin)
            X = np.fft.rfft2(img) * F_ref
            cc = np.fft.irfft2(X / (np.abs(X) + 1e-9), s=(n, n))  # phase correlation: sharp, level-free
            win = np.roll(np.roll(cc, r, 0), r, 1)[: 2 * r + 1, : 2 * r + 1]  # shifts -r..r
            k = int(np.argmax(win))
            dv, du = divmod(k, 2 * r + 1)
            if win.flat[k] > best[0]:
                best = (float(win.flat[k]), float(yaw), dv - r, du - r)
        _, yaw, dv, du = best
        # image shift (dv rows down, du columns right) of this camera relative to the reference: undo it
        out[c] = _yaw_about(poses[c], yaw, (-du * cell, dv * cell))
    return out


def _planar_procrustes(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid x/y/yaw transform (4 x 4) taking 2-D points ``src`` onto ``dst`` in the least-squares sense."""
    a, b = src[:, :2], dst[:, :2]
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    yaw = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    T = np.eye(4)
    T[:2, :2] = R
    T[:2, 3] = cb - R @ ca
    return T


def refine_extrinsics(views, init: dict[str, np.ndarray], ws=None, params: ICPParams | None = None) -> RefineResult:
    """Refine every camera's T_world_camera against the others (see module doc)."""

    ws = ws or DEFAULT_WORKSPACE
    p = params or ICPParams()
    t0 = time.perf_counter()
    warnings: list[str] = []
    views = [v for v in views if v.camera_id in init]
    clouds = camera_clouds(views, init, ws, p)
    ids = _cameras_with_points(clouds, warnings)
    results = {c: CameraResult(c, init[c].copy(), init[c].copy()) for c in clouds}
    if len(ids) < 2:
        warnings.append("ICP needs at least two cameras with points; initial poses kept")
        return RefineResult(results, time.perf_counter() - t0, p.method, 0, [], warnings)
    backend = _backend({c: clouds[c] for c in ids}, p)
    poses = {c: init[c].copy() for c in ids}
    if p.level_each:
        # the floor is z = 0 by definition: level every camera on its own floor points first (absolute
        # height, roll and pitch per camera; this removes most of the far-field error of a tilted start)
        for c in _level_each(clouds, ids, poses, p.floor_start_band, p.max_step):
            warnings.append(f"camera {c}: no floor plane found; not levelled")
    if p.coarse:
        poses = coarse_planar_search({c: clouds[c] for c in ids}, poses, ws, p)
    start = {c: poses[c].copy() for c in ids}
    failed: set[str] = set()
    history = []
    for r in range(p.rounds):
        history.append(_icp_round(r, backend, clouds, ids, init, poses, failed, results, p, warnings))
    good = [c for c in ids if c not in failed]
    if p.restart and len(good) >= 3:
        history.append({"restarts_kept": _restart(backend, clouds, good, start, poses, p)})
    if p.fix_gauge and len(good) >= 2:
        _fix_gauge(clouds, good, init, poses, p, warnings)
    _final_residuals(clouds, ids, poses, results, p)
    return RefineResult(results, time.perf_counter() - t0, p.method, p.rounds, history, warnings)


def _cameras_with_points(clouds: dict[str, np.ndarray], warnings: list[str]) -> list[str]:
    """The cameras with enough points (>= 50) for ICP; a warning (appended) for each of the others."""
    ids = [c for c in clouds if len(clouds[c]) >= 50]
    for c in clouds:
        if c not in ids:
            warnings.append(
                f"camera {c}: too few points in the workspace for ICP ({len(clouds[c])}); initial pose kept"
            )
    return ids


def _backend(clouds: dict[str, np.ndarray], p: ICPParams) -> _Open3D | _Kiss:
    """The registration back end named by ``p.method`` over these camera-frame clouds (N_c x 3, m)."""
    if p.method == "open3d":
        return _Open3D(clouds, p)
    if p.method == "kiss":
        return _Kiss(clouds, p)
    raise ValueError(f"ICP method must be 'kiss' or 'open3d', got {p.method!r}")


def _level_each(
    clouds: dict[str, np.ndarray], ids: list[str], poses: dict[str, np.ndarray], band: float, max_step
) -> list[str]:
    """Level every camera on its own floor points (world z < ``band``, m): ``poses`` (4 x 4 T_world_camera)
    updated in place where the fix is within ``max_step`` (m, deg); returns the cameras left as they were."""
    not_levelled = []
    for c in ids:
        F = _floor_fix({c: clouds[c]}, poses, band)
        if F is not None and _rot_deg(F) <= max_step[1] and abs(F[2, 3]) <= max_step[0]:
            poses[c] = F @ poses[c]
        else:
            not_levelled.append(c)
    return not_levelled


def _icp_round(
    r: int,
    backend,
    clouds: dict[str, np.ndarray],
    ids: list[str],
    init: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    failed: set[str],
    results: dict[str, CameraResult],
    p: ICPParams,
    warnings: list[str],
) -> dict:
    """Round ``r`` (0-based): every camera not ``failed`` aligned to the others (``poses``, 4 x 4 T_world_camera,
    updated in place; Gauss-Seidel or Jacobi); one that diverges gets its initial pose back and joins ``failed``.
    Returns the round's history entry (correspondence distance, largest accepted step: m, deg)."""
    mc = p.max_corr[min(r, len(p.max_corr) - 1)]
    moved = []
    ref = dict(poses) if p.update == "jacobi" else poses  # Jacobi: everyone against last round's poses
    for cid in ids:
        if cid in failed:
            continue
        others = [o for o in ids if o != cid]
        T, fit, rmse = backend.align(cid, others, ref, mc)
        # the floor matches anywhere: judge convergence on the structures (points above the floor)
        fit = _structure_fitness(clouds, cid, others, T, ref, 0.1)
        step = np.linalg.inv(poses[cid]) @ T
        dt, dr = float(np.linalg.norm(step[:3, 3])), _rot_deg(step)
        ok = np.isfinite(T).all() and fit >= p.min_fitness and dt <= p.max_step[0] and dr <= p.max_step[1]
        if not ok:
            why = (
                f"fitness {fit:.2f} < {p.min_fitness}"
                if fit < p.min_fitness
                else f"correction {dt * 100:.1f} cm / {dr:.1f} deg exceeds {p.max_step[0] * 100:.0f} cm / "
                f"{p.max_step[1]:.0f} deg"
            )
            msg = f"camera {cid}: ICP did not converge in round {r + 1} ({why}); initial pose kept"
            warnings.append(msg)
            log.warning(msg)
            failed.add(cid)
            poses[cid] = init[cid].copy()
            results[cid].converged = False
            results[cid].note = "ICP did not converge; initial pose kept"
            continue
        poses[cid] = T
        results[cid].fitness, results[cid].residual_m = fit, rmse
        moved.append((dt, dr))
    return {
        "round": r + 1,
        "max_corr_m": mc,
        "max_step_m": max((m[0] for m in moved), default=0.0),
        "max_step_deg": max((m[1] for m in moved), default=0.0),
    }


def _restart(
    backend, clouds: dict[str, np.ndarray], good: list[str], start: dict[str, np.ndarray], poses: dict, p: ICPParams
) -> int:
    """Re-register each ``good`` camera from its levelled ``start`` (4 x 4 T_world_camera), keep it where its
    structure agrees better, then polish all (``poses`` updated in place); returns the restarts kept."""
    # a camera can settle in a local minimum (sliding along a table edge) while the others converge:
    # re-register each camera from its levelled start against the now consistent others, keep the pose
    # whose structure points (above the floor) agree better, then polish all together
    n_restart = 0
    for cid in good:
        others = [o for o in good if o != cid]
        T = start[cid]
        for mc in p.restart_corr:
            cur = dict(poses)
            cur[cid] = T
            T, _, _ = backend.align(cid, others, cur, mc)
        a = _structure_score(clouds, cid, others, poses[cid], poses)
        b = _structure_score(clouds, cid, others, T, poses)
        if b > a + 0.02:
            poses[cid] = T
            n_restart += 1
    for _ in range(p.polish_rounds):
        for cid in good:
            T, _, _ = backend.align(cid, [o for o in good if o != cid], poses, p.max_corr[-1])
            step = np.linalg.inv(poses[cid]) @ T
            if np.linalg.norm(step[:3, 3]) <= 0.05 and _rot_deg(step) <= 1.0:
                poses[cid] = T
    return n_restart


def _fix_gauge(
    clouds: dict[str, np.ndarray],
    good: list[str],
    init: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    p: ICPParams,
    warnings: list[str],
) -> None:
    """Move the whole rig (``poses``, 4 x 4 T_world_camera, in place): its floor points onto z = 0, then its
    camera centres onto the ``init`` centres in x, y, yaw (2-D Procrustes)."""
    F = _floor_fix({c: clouds[c] for c in good}, poses, p.floor_band)
    if F is not None:
        for c in good:
            poses[c] = F @ poses[c]
    else:
        warnings.append("too few floor points to level the rig; floor fix skipped")
    G = _planar_procrustes(np.array([poses[c][:3, 3] for c in good]), np.array([init[c][:3, 3] for c in good]))
    for c in good:
        poses[c] = G @ poses[c]


def _final_residuals(
    clouds: dict[str, np.ndarray], ids: list[str], poses: dict[str, np.ndarray], results: dict, p: ICPParams
) -> None:
    """Every camera's refined pose, fitness and residual (m) against the refined map of the others, into
    ``results``."""
    for cid in ids:
        results[cid].T = poses[cid]
        others = [o for o in ids if o != cid]
        tgt = np.concatenate([_transform(poses[o], clouds[o]) for o in others])
        fit, rmse = _fitness(_transform(poses[cid], clouds[cid]), tgt, p.max_corr[-1])
        results[cid].fitness, results[cid].residual_m = fit, rmse
