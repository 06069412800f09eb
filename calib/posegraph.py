"""Joint multi-view registration of the rig: pairwise ICP, one pose graph, an error estimate per camera.

:func:`vbm.calib.icp.refine_extrinsics` aligns one camera at a time to the others. In a room of floor and a
few boxes that lets the directions the boxes do not pin (translation along the floor) drift, and its
residual looks the same whether the result is good or not. Here instead:

1. Start: every camera levelled on its floor points, then a few rounds (``init_rounds``) of
   one-camera-against-the-rest ICP: robust to the start's rotation errors (3 deg moves a point 4 m away by
   20 cm, more than pairwise ICP recovers from), its translations along the floor are not trusted.
2. Pairs: every camera with the ``first_partners`` cameras whose structure (surfaces that are not level:
   box walls, what fixes x, y and yaw) it overlaps most, and, from the second pass on, every pair that sees
   ``min_structure`` of the same structure. Opposite cameras share only level surfaces (floor, table
   tops); their registration slides by decimetres, so they are not used. Each pair: open3d point-to-plane
   ICP (Tukey kernel, coarse to fine, on the clouds of :func:`vbm.calib.icp.camera_clouds`): relative pose
   and 6 x 6 information (see below); directions the pair does not pin are reset to the start and get no
   information (``degenerate_points``).
3. One pose graph: a fixed ``world`` node (identity, the reference node), the pairs (uncertain: open3d's
   line process prunes an inconsistent one), a prior per camera from its initial pose (mocap, tape measure,
   board) with the stated start uncertainty, and a floor prior per camera (its floor points fit z = 0:
   information on height, roll and pitch only). open3d's ``global_optimization`` (Levenberg-Marquardt)
   solves it; the pairs are registered again from the optimised poses and the graph solved again
   (``outer`` passes).
4. The covariance of every camera's pose from the graph at the optimum (world node fixed): H = sum J^T W J
   over the edges (first-order Jacobians), reported as a 1-sigma per axis: translation (x, y, z in the world
   frame) and rotation (roll, pitch, yaw about the world axes through the camera). Also relative to the rig
   (the common rigid motion of all cameras removed): a direction whose relative 1-sigma is still that of
   the prior is *unconstrained by this scene*, and a warning names the camera and the direction.

Information of a pair. open3d's ``get_information_matrix_from_point_clouds`` counts every correspondence as a
point-to-point constraint in all three directions: a plane seen by both cameras then "constrains" the two
directions along it, and a floor-only scene would look fully constrained. Here every correspondence is a
point-to-plane constraint, ``J = [p x n, n]`` for a source point ``p`` and the target's normal ``n`` (both in
the source frame, the frame of open3d's edge residual ``X^-1 Tt^-1 Ts``), over the measured variance of the
pair's point-to-plane residuals; only correspondences whose two normals agree count, and normals within
``level_snap_deg`` of the vertical count as vertical (the scatter of estimated normals on the floor would
otherwise pose as information along it). Neighbouring points' errors are correlated (voxel grid, averaged
depth, normals, surface shape), so N points carry less than N independent measurements: the information is
divided by the correlation factor ``info_corr``, fitted on training seeds (``python -m vbm.sim.bench.calib
--seeds 0:5 --fit``: the smallest factor whose 2-sigma bounds hold >= 95 % of the true errors there).
(``cov_corr`` states the covariance with another factor than the weights: the sandwich H^-1 M H^-1.
``information="open3d"`` uses open3d's matrix instead, moved into the source frame, for comparison: it
states millimetres along planes.)

Priors. ``prior_sigma`` (m, deg) is the RMS size of the start error (the length of the translation error,
the rotation angle), as a mocap system or a tape measure is specified; per axis that is ``sigma / sqrt(3)``.
The prior ties each camera to its start where the views leave it free, and fixes where the rig as a whole
sits in x, y and yaw (which no camera-to-camera registration can observe): with 8 cameras that common
part is about ``sigma / sqrt(3 * 8)`` per axis, and it dominates the stated (world) 1-sigma of a
well-constrained rig. A camera may bring its own start information instead (``priors``: a ChArUco board's PnP,
:func:`vbm.calib.charuco.pnp_information`, anisotropic: a far camera's board pins its distance along the view
least); the others keep ``prior_sigma``. Each camera's "unconstrained" test and its move bound then use its own.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from vbm.calib.icp import (
    CameraResult,
    RefineResult,
    _fitness,
    _floor_fix,
    _level_each,
    _rot_deg,
    _transform,
    camera_clouds,
    estimate_normals,
    refine_extrinsics,
)
from vbm.common.config import PoseGraphParams
from vbm.common.workspace import DEFAULT_WORKSPACE

log = logging.getLogger(__name__)

AXES_T = ("x", "y", "z")
AXES_R = ("roll", "pitch", "yaw")


class CalibrationError(ValueError):
    """The inputs cannot give a trustworthy calibration (one line: what is missing)."""


MEASURED = ("pair", "object")  # edges from registrations: weighted by info_corr, pruned by the line process
MODEL = "__objects__"  # the calibration objects' points among the clouds of _Pairs


@dataclass
class Edge:
    source: int  # node index (0: world)
    target: int
    X: np.ndarray  # T_target^-1 T_source measured
    info: np.ndarray  # 6 x 6, open3d's order [rx, ry, rz, tx, ty, tz], source frame
    uncertain: bool
    kind: str  # pair | object (measured: camera to the known calibration objects) | prior | floor
    confidence: float = 1.0
    rmse: float = float("nan")  # pair: inlier point-to-plane RMS, m
    n: int = 0  # pair: correspondences


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * K @ K


def _log_so3(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _lin6(T: np.ndarray) -> np.ndarray:
    """open3d's linearised 6-vector of a near-identity transform: [rx, ry, rz, tx, ty, tz]."""
    return np.array(
        [
            (T[2, 1] - T[1, 2]) / 2,
            (T[0, 2] - T[2, 0]) / 2,
            (T[1, 0] - T[0, 1]) / 2,
            T[0, 3],
            T[1, 3],
            T[2, 3],
        ]
    )


def _perturb(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``T`` turned by ``d[:3]`` (rotation vector, world axes, about the camera's own centre) and moved by
    ``d[3:]`` (world frame): the parametrisation of the reported covariance."""
    out = T.copy()
    out[:3, :3] = _exp_so3(d[:3]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + d[3:]
    return out


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _edge_residual(e: Edge, Ts: np.ndarray, Tt: np.ndarray) -> np.ndarray:
    return _lin6(_inv(e.X) @ _inv(Tt) @ Ts)


def pose_covariance(edges: list[Edge], poses: list[np.ndarray], pair_noise: float = 1.0, h: float = 1e-6) -> np.ndarray:
    """Covariance of the graph's solution at ``poses`` (node 0, the world, fixed): (6 n, 6 n) over nodes 1..n.

    H = sum J^T W J over the edges (W: information times line-process confidence; Jacobians by central
    differences in the parametrisation of :func:`_perturb`, first order). With ``pair_noise`` = 1 the
    covariance is H^-1. When the pairs' true noise is ``pair_noise`` times what their information says
    (the graph was weighted with one correlation factor, the noise follows another), it is the sandwich
    H^-1 M H^-1, M = sum J^T W Sigma_true W J = H with every pair edge's term times pair_noise * confidence.
    """
    n = len(poses) - 1
    H = np.zeros((6 * n, 6 * n))
    M = np.zeros((6 * n, 6 * n))
    for e in edges:
        if e.confidence <= 0:
            continue
        J = {}
        for node in (e.source, e.target):
            if node == 0:
                continue
            Jn = np.zeros((6, 6))
            for k in range(6):
                d = np.zeros(6)
                d[k] = h
                Ts, Tt = poses[e.source], poses[e.target]
                if node == e.source:
                    rp, rm = _edge_residual(e, _perturb(Ts, d), Tt), _edge_residual(e, _perturb(Ts, -d), Tt)
                else:
                    rp, rm = _edge_residual(e, Ts, _perturb(Tt, d)), _edge_residual(e, Ts, _perturb(Tt, -d))
                Jn[:, k] = (rp - rm) / (2 * h)
            J[node] = Jn
        W = e.confidence * e.info
        f = pair_noise * e.confidence if e.kind in MEASURED else 1.0
        for a, Ja in J.items():
            for b, Jb in J.items():
                term = Ja.T @ W @ Jb
                H[6 * (a - 1) : 6 * a, 6 * (b - 1) : 6 * b] += term
                M[6 * (a - 1) : 6 * a, 6 * (b - 1) : 6 * b] += f * term
    # a direction no edge reaches at all: tiny regularisation, so it reads as (very) unconstrained
    reg = np.eye(6 * n) * 1e-9 * max(float(np.trace(H)) / (6 * n), 1.0)
    Hi = np.linalg.inv(H + reg)
    if pair_noise == 1.0 and all(e.confidence in (0.0, 1.0) for e in edges if e.kind in MEASURED):
        return Hi
    C = Hi @ (M + reg) @ Hi
    return 0.5 * (C + C.T)


def _floor_info(R: np.ndarray, sigma_z: float, sigma_tilt: float) -> np.ndarray:
    """Floor prior information in the camera (source) frame: height, roll, pitch in the world frame only."""
    Lw = np.diag([1 / sigma_tilt**2, 1 / sigma_tilt**2, 0.0, 0.0, 0.0, 1 / sigma_z**2])
    B = np.zeros((6, 6))
    B[:3, :3] = R
    B[3:, 3:] = R
    return B.T @ Lw @ B


class _Pairs:
    """Pairwise point-to-plane ICP and its information matrices."""

    def __init__(self, clouds: dict[str, np.ndarray], p: PoseGraphParams):
        import open3d as o3d
        from scipy.spatial import cKDTree

        self.o3d, self.p = o3d, p
        # normals per camera, oriented towards it, in its own frame; points without a well-defined normal
        # (far floor seen as single scan lines) are left out of the pairs
        self.pts, self.nrm = {}, {}
        for c, P in clouds.items():
            n, ok = estimate_normals(P, p.normal_radius, p.normal_nn, p.min_planarity)
            self.pts[c], self.nrm[c] = P[ok], n[ok]
        self.pc = {}
        for c, P in self.pts.items():
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
            pc.normals = o3d.utility.Vector3dVector(self.nrm[c])
            self.pc[c] = pc
        self.tree = {c: cKDTree(P) for c, P in self.pts.items()}

    def add_model(self, P: np.ndarray, N: np.ndarray) -> None:
        """The calibration objects' (N, 3) points and outward normals (world frame) as the cloud ``MODEL``."""
        from scipy.spatial import cKDTree

        pc = self.o3d.geometry.PointCloud(self.o3d.utility.Vector3dVector(P))
        pc.normals = self.o3d.utility.Vector3dVector(N)
        self.pts[MODEL], self.nrm[MODEL], self.pc[MODEL], self.tree[MODEL] = P, N, pc, cKDTree(P)

    def _compatible(self, s: str, t: str, X: np.ndarray, radius: float) -> np.ndarray:
        """Source points whose nearest target point (within ``radius``, at X) has a normal that agrees."""
        d, j = self.tree[t].query(_transform(X, self.pts[s]), distance_upper_bound=radius)
        ok = np.isfinite(d)
        cos = np.einsum("ij,ij->i", self.nrm[s] @ X[:3, :3].T, self.nrm[t][np.where(ok, j, 0)])
        return ok & (cos > math.cos(math.radians(self.p.normal_agree_deg)))

    def register(self, s: str, t: str, X0: np.ndarray, schedule: tuple[float, ...]) -> np.ndarray:
        """Point-to-plane ICP of s onto t from X0, coarse to fine. At every correspondence distance the source
        is cut to the points whose nearest target point has an agreeing normal (``normal_agree_deg``), twice:
        a wall that only s sees would otherwise pair with the other camera's floor or the box's other face
        at the corner and pull the two cameras towards each other (centimetres, the same way on every pair)."""
        o3d, reg = self.o3d, self.o3d.pipelines.registration
        X = X0.copy()
        crit = reg.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=self.p.max_iterations
        )
        for mc in schedule:
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=max(mc, self.p.icp.kernel_min)))
            for _ in range(2):
                keep = self._compatible(s, t, X, mc)
                if keep.sum() < 10:
                    break
                src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.pts[s][keep]))
                X = np.asarray(reg.registration_icp(src, self.pc[t], mc, X, est, crit).transformation).copy()
        return X

    def overlap(self, a: str, b: str, Ta: np.ndarray, Tb: np.ndarray, radius: float) -> float:
        """Fraction of ``a``'s points (floor included) with a point of ``b`` within ``radius``."""
        d, _ = self.tree[b].query(_transform(_inv(Tb) @ Ta, self.pts[a]), distance_upper_bound=radius)
        return float(np.isfinite(d).mean())

    def structure_overlap(self, a: str, b: str, Ta: np.ndarray, Tb: np.ndarray, radius: float = 0.05) -> float:
        """How much of the two views' structure (points on surfaces that are not level: the walls of boxes,
        what fixes x, y and yaw) the other view also sees, at poses Ta, Tb: the smaller of the two fractions
        with a neighbour within ``radius`` whose normal agrees (within 45 deg)."""
        out = []
        for s, t, Ts, Tt in ((a, b, Ta, Tb), (b, a, Tb, Ta)):
            ns = self.nrm[s] @ Ts[:3, :3].T
            v = np.abs(ns[:, 2]) < 0.7
            if v.sum() < 20:
                return 0.0
            X = _inv(Tt) @ Ts
            d, j = self.tree[t].query(_transform(X, self.pts[s][v]), distance_upper_bound=radius)
            ok = np.isfinite(d)
            nt = self.nrm[t][np.where(ok, j, 0)] @ Tt[:3, :3].T
            out.append(float((ok & (np.einsum("ij,ij->i", ns[v], nt) > 0.7)).mean()))
        return min(out)

    def information(
        self, s: str, t: str, X: np.ndarray, R_world_target: np.ndarray
    ) -> tuple[np.ndarray, float, int, float]:
        """(6 x 6 sum of J^T J over the inlier correspondences, in the source frame (unscaled: one unit per
        point and unit normal), inlier RMS m, correspondences, fitness) of the pair at X.

        Normals within ``level_snap_deg`` of the vertical (``R_world_target``: the target's orientation) count
        as exactly vertical: the estimated normals of a level surface scatter by a few degrees (depth noise
        over the normal's neighbourhood), and over the thousands of floor points that scatter would pose as
        information along the floor, which a level surface does not give."""
        p = self.p
        P = self.pts[s]
        Pt = _transform(X, P)
        d, j = self.tree[t].query(Pt, distance_upper_bound=p.info_distance)
        ok = np.isfinite(d)
        n_ok = int(ok.sum())
        fitness = n_ok / max(len(P), 1)
        if n_ok < 10:
            return np.zeros((6, 6)), float("nan"), n_ok, fitness
        q, nt, ps = self.pts[t][j[ok]], self.nrm[t][j[ok]], P[ok]
        # a correspondence counts only where both views' normals agree (a stray normal at a view's edge or
        # on a thin part would otherwise pose as information)
        agree = np.einsum("ij,ij->i", self.nrm[s][ok] @ X[:3, :3].T, nt) > math.cos(math.radians(p.normal_agree_deg))
        q, nt, ps, Pt_ok = q[agree], nt[agree], ps[agree], Pt[ok][agree]
        if len(q) < 10:
            return np.zeros((6, 6)), float("nan"), len(q), fitness
        up = R_world_target[2]  # the world's z axis in the target frame
        cz = nt @ up
        level = np.abs(cz) > math.cos(math.radians(p.level_snap_deg))
        nt = np.where(level[:, None], np.sign(cz)[:, None] * up, nt)
        r = np.einsum("ij,ij->i", Pt_ok - q, nt)
        sig = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-4)
        inl = np.abs(r) < 2.5 * sig
        rmse = float(np.sqrt(np.mean(r[inl] ** 2)))
        ns = nt[inl] @ X[:3, :3]  # target normals in the source frame
        if p.information == "open3d":
            reg = self.o3d.pipelines.registration
            It = np.asarray(reg.get_information_matrix_from_point_clouds(self.pc[s], self.pc[t], p.info_distance, X))
            # open3d's matrix is for a perturbation in the target frame: move it to the source frame
            A = _adjoint(_inv(X))
            Ai = np.linalg.inv(A)
            info = Ai.T @ It @ Ai
        else:
            J = np.hstack([np.cross(ps[inl], ns), ns])
            info = J.T @ J
        return info, rmse, int(inl.sum()), fitness


def _degeneracy(
    X0: np.ndarray, X: np.ndarray, JtJ: np.ndarray, rmse: float, p: PoseGraphParams
) -> tuple[np.ndarray, np.ndarray]:
    """A pair's correction and information along the directions the pair pins; (X, information).

    Two views that share little but horizontal surfaces (opposite cameras: the floor and table tops) do not
    fix their relative x, y and yaw; point-to-plane ICP then slides along those directions, decimetres at
    times, on a cost that is almost flat and decided by a handful of points. Directions of ``JtJ`` (rotation
    scaled by ``degenerate_length``) worth fewer than ``degenerate_points`` points with a normal along them
    are reset to the start ``X0`` and get no information: the other pairs and the priors decide them. The
    rest is divided by the residual variance and ``info_corr``.
    """
    L = p.degenerate_length
    S = np.diag([L, L, L, 1.0, 1.0, 1.0])
    Si = np.diag([1 / L, 1 / L, 1 / L, 1.0, 1.0, 1.0])
    w, V = np.linalg.eigh(Si @ JtJ @ Si)
    keep = w > p.degenerate_points
    scale = 1.0 / (rmse**2 * p.info_corr)
    if keep.all():
        return X, JtJ * scale
    Vk = V[:, keep]
    d = S @ _lin6(_inv(X0) @ X)  # the correction in the source frame, rotation scaled
    d = Si @ (Vk @ (Vk.T @ d))
    D = np.eye(4)
    D[:3, :3] = _exp_so3(d[:3])
    D[:3, 3] = d[3:]
    info_k = S @ (Vk * w[keep]) @ Vk.T @ S
    return X0 @ D, 0.5 * (info_k + info_k.T) * scale


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint of T for 6-vectors [rotation, translation]: the perturbation d in T's source frame seen in
    its target frame (T exp(d) = exp(Ad d) T)."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


def _optimise(edges: list[Edge], poses: list[np.ndarray], p: PoseGraphParams) -> tuple[list[np.ndarray], list[Edge]]:
    """open3d global_optimization of the graph; returns the poses and the edges with their confidence
    (pruned pair edges: confidence 0)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    g = reg.PoseGraph()
    for T in poses:
        g.nodes.append(reg.PoseGraphNode(T.copy()))
    for e in edges:
        g.edges.append(reg.PoseGraphEdge(e.source, e.target, e.X.copy(), e.info.copy(), uncertain=e.uncertain))
    # open3d's line-process weight is preference * max_corr^2 * mean(information[5, 5]) (open3d assumes the
    # count of correspondences there); an uncertain edge is cut once its e^T I e exceeds that weight
    mean55 = float(np.mean([e.info[5, 5] for e in edges]))
    opt = reg.GlobalOptimizationOption(
        max_correspondence_distance=1.0,
        edge_prune_threshold=p.edge_prune_threshold,
        preference_loop_closure=p.line_process_chi2 / max(mean55, 1e-12),
        reference_node=0,
    )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(
            g, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(), opt
        )
    out = [np.asarray(nd.pose).copy() for nd in g.nodes]
    kept = {(ge.source_node_id, ge.target_node_id, bool(ge.uncertain)): float(ge.confidence) for ge in g.edges}
    new = []
    for e in edges:
        c = kept.get((e.source, e.target, e.uncertain), 0.0) if e.uncertain else 1.0
        new.append(replace(e, confidence=c))
    return out, new


def axis_errors(T: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Error of ``T`` in the covariance's axes: [roll, pitch, yaw] rad (rotation vector of R R_true^T, world
    axes), [x, y, z] m (centre, world frame)."""
    return np.concatenate([_log_so3(T[:3, :3] @ T_true[:3, :3].T), T[:3, 3] - T_true[:3, 3]])


def _sigmas(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1-sigma translation x, y, z in m, 1-sigma rotation roll, pitch, yaw in deg) of a 6 x 6 covariance."""
    s = np.sqrt(np.maximum(np.diag(C), 0.0))
    return s[3:], np.degrees(s[:3])


def _direction_name(v: np.ndarray) -> str:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if abs(v[k]) > 0.9:
        return AXES_T[k]
    return "(" + ", ".join(f"{x:+.2f}" for x in (v if v[k] > 0 else -v)) + ")"


def quality_of(
    C: np.ndarray, C_rel: np.ndarray, prior_sigma_axis: tuple[float, float], p: PoseGraphParams, cid: str
) -> tuple[dict, list[str]]:
    """The ``quality`` block of one camera and its warnings, from its 6 x 6 pose covariance ``C`` (world)
    and ``C_rel`` (relative to the rig, :func:`relative_covariances`).

    A direction is *unconstrained by this scene* when its 1-sigma relative to the rig is still more than
    ``unconstrained`` times the prior's (the views pinned it no better than the start did); *weakly
    constrained* when its 1-sigma in the world is above ``warn_sigma``. The worst translation direction is the
    covariance's main axis, named x, y or z when within 25 deg of one.
    """
    st, sr = _sigmas(C)
    st_rel, sr_rel = _sigmas(C_rel)
    warns = []
    w, V = np.linalg.eigh(C[3:, 3:])
    worst = float(np.sqrt(max(w[-1], 0.0)))
    wr, Vr = np.linalg.eigh(C_rel[3:, 3:])
    worst_rel = float(np.sqrt(max(wr[-1], 0.0)))
    advice = "add a calibration object (--calib-objects) or use the board"
    if worst_rel > p.unconstrained * prior_sigma_axis[0]:
        warns.append(
            f"{cid}: translation along {_direction_name(Vr[:, -1])} unconstrained by this scene (1-sigma "
            f"{worst * 100:.1f} cm); {advice}"
        )
    elif worst > p.warn_sigma[0]:
        warns.append(
            f"{cid}: translation along {_direction_name(V[:, -1])} weakly constrained (1-sigma {worst * 100:.1f} cm)"
            f"; {advice}"
        )
    for k, name in enumerate(AXES_R):
        if sr_rel[k] > p.unconstrained * prior_sigma_axis[1]:
            warns.append(f"{cid}: rotation {name} unconstrained by this scene (1-sigma {sr[k]:.2f} deg); {advice}")
        elif sr[k] > p.warn_sigma[1]:
            warns.append(f"{cid}: rotation {name} weakly constrained (1-sigma {sr[k]:.2f} deg); {advice}")
    q = {
        "sigma_translation_cm": {a: round(float(v) * 100, 3) for a, v in zip(AXES_T, st, strict=True)},
        "sigma_rotation_deg": {a: round(float(v), 4) for a, v in zip(AXES_R, sr, strict=True)},
        "sigma_translation_max_cm": round(worst * 100, 3),
        "relative_sigma_translation_cm": {a: round(float(v) * 100, 3) for a, v in zip(AXES_T, st_rel, strict=True)},
        "relative_sigma_rotation_deg": {a: round(float(v), 4) for a, v in zip(AXES_R, sr_rel, strict=True)},
        "constrained": not warns,
    }
    return q, warns


@dataclass
class Graph:
    """The optimised pose graph: node 0 is the world, node k the camera ``ids[k - 1]``."""

    ids: list[str]
    edges: list[Edge]
    poses: dict[str, np.ndarray]
    info_corr: float  # the pairs' information was divided by this to weight the graph
    prior_sigma_axis: tuple[float, float]  # m, deg
    cov_corr: float | None = None  # ... and their noise is this much larger than one point each: the covariance
    objects: np.ndarray | None = None  # the calibration objects' node (T_world_objects), after the cameras
    prior_axes: dict = field(default_factory=dict)  # camera -> its start's largest 1-sigma (m, deg), if its own

    def all_poses(self) -> list[np.ndarray]:
        """Node poses in graph order: the world, the cameras, the objects' node (if any)."""
        return [np.eye(4)] + [self.poses[c] for c in self.ids] + ([] if self.objects is None else [self.objects])


def graph_covariance(g: Graph) -> np.ndarray:
    """The joint (6 n, 6 n) covariance of all cameras (order ``g.ids``)."""
    noise = 1.0 if g.cov_corr is None else g.cov_corr / g.info_corr
    n = 6 * len(g.ids)
    return pose_covariance(g.edges, g.all_poses(), noise)[:n, :n]


def gauge_projector(poses: list[np.ndarray], length: float = 1.0) -> np.ndarray:
    """(6 n, 6 n) matrix M that removes from stacked per-camera errors (the parametrisation of
    :func:`axis_errors`) the one rigid motion of the whole rig that fits them best (least squares, rotation
    weighted by ``length`` m per rad): what is left is each camera's error *relative to the rig*, the part
    camera-to-camera registration observes. A common motion [w, v] moves camera i by [w, v + w x t_i]."""
    n = len(poses)
    A = np.zeros((6 * n, 6))
    for i, T in enumerate(poses):
        t = T[:3, 3]
        A[6 * i : 6 * i + 3, :3] = np.eye(3)
        A[6 * i + 3 : 6 * i + 6, :3] = -np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        A[6 * i + 3 : 6 * i + 6, 3:] = np.eye(3)
    W = np.tile([length**2] * 3 + [1.0] * 3, n)
    P = A @ np.linalg.solve(A.T @ (W[:, None] * A), A.T * W)
    return np.eye(6 * n) - P


def relative_covariances(g: Graph, C: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """6 x 6 covariance per camera of its pose relative to the rig (:func:`gauge_projector`): how well the
    views pin it against the others, whatever the start poses say about where the whole rig is."""
    C = graph_covariance(g) if C is None else C
    M = gauge_projector([g.poses[c] for c in g.ids])
    R = M @ C @ M.T
    return {c: R[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] for k, c in enumerate(g.ids)}


def reweight(g: Graph, info_corr: float, params: PoseGraphParams | None = None) -> Graph:
    """The same graph with the pairs' information divided by ``info_corr`` instead, optimised again (for
    fitting the correlation factor on training data without registering the pairs again)."""
    p = (params or PoseGraphParams()).model_copy(update={"info_corr": info_corr})
    f = g.info_corr / info_corr
    edges = [replace(e, info=e.info * f, confidence=1.0) if e.kind in MEASURED else e for e in g.edges]
    out, edges = _optimise(edges, g.all_poses(), p)
    for e in edges:
        if e.kind in MEASURED and e.confidence <= p.edge_prune_threshold:
            e.confidence = 0.0
    poses = {c: out[k + 1] for k, c in enumerate(g.ids)}
    objects = None if g.objects is None else out[len(g.ids) + 1]
    return Graph(g.ids, edges, poses, info_corr, g.prior_sigma_axis, g.cov_corr, objects, dict(g.prior_axes))


def _pair_edges(pairs, use, poses, node, schedule, p, desc: str | None = None) -> list[Edge]:
    """Registered pairs as edges; ``desc``: show a progress bar (stderr) with this label."""
    from tqdm import tqdm

    edges = []
    for a, b in tqdm(sorted(use), desc=desc, unit="pair", disable=desc is None, leave=False):
        X0 = _inv(poses[b]) @ poses[a]
        X = pairs.register(a, b, X0, schedule)
        JtJ, rmse, n, fit = pairs.information(a, b, X, poses[b][:3, :3])
        if not np.isfinite(X).all() or n < p.min_pair_points or fit < p.min_pair_fitness:
            continue
        X, info = _degeneracy(X0, X, JtJ, rmse, p)
        step = _inv(X0) @ X
        if np.linalg.norm(step[:3, 3]) > p.max_pair_step[0] or _rot_deg(step) > p.max_pair_step[1]:
            continue
        edges.append(Edge(node[a], node[b], X, info, True, "pair", rmse=rmse, n=n))
    return edges


def _object_edges(pairs, ids, poses, T_obj, node, obj_node, schedule, p) -> list[Edge]:
    """Camera-to-objects edges from registering each camera's cloud onto the calibration objects' model (in
    the objects' frame, which sits at ``T_obj`` in the world)."""
    edges = []
    for c in ids:
        X0 = _inv(T_obj) @ poses[c]
        X = pairs.register(c, MODEL, X0, schedule)
        JtJ, rmse, n, _ = pairs.information(c, MODEL, X, T_obj[:3, :3])
        if not np.isfinite(X).all() or n < p.min_object_points:
            continue
        X, info = _degeneracy(X0, X, JtJ, rmse, p)
        step = _inv(X0) @ X
        if np.linalg.norm(step[:3, 3]) > p.max_pair_step[0] or _rot_deg(step) > p.max_pair_step[1]:
            continue
        # covariance info^-1 + S with S the floor, written so that directions without information stay so
        S = np.diag([math.radians(p.object_edge_floor[1]) ** 2] * 3 + [p.object_edge_floor[0] ** 2] * 3)
        info = info @ np.linalg.inv(np.eye(6) + S @ info)
        edges.append(Edge(node[c], obj_node, X, 0.5 * (info + info.T), True, "object", rmse=rmse, n=n))
    return edges


def refine_posegraph(
    views,
    init: dict[str, np.ndarray],
    ws=None,
    params: PoseGraphParams | None = None,
    objects: tuple[np.ndarray, np.ndarray] | None = None,
    progress: bool = False,
    priors: dict[str, np.ndarray] | None = None,
) -> RefineResult:
    """Refine every camera's T_world_camera jointly (see module doc) and estimate its uncertainty.

    Returns:
        RefineResult with ``method="posegraph"``; every refined camera's ``CameraResult`` has ``cov`` (6 x 6,
        [roll, pitch, yaw rad, x, y, z m] about/along the world axes), ``sigma_t_m``, ``sigma_r_deg`` and
        ``quality``; ``RefineResult.quality`` holds the rig's summary, ``RefineResult.graph`` the
        :class:`Graph`.
    Args:
        objects: the calibration objects' model, (N, 3) points and outward normals in the world frame
            (:func:`vbm.calib.objects.model_points`): every camera that sees enough of it gets a measured
            camera-to-world edge, which fixes where the rig sits (otherwise only the start poses say).
        progress: a progress bar per pass of pairwise registration (stderr).
        priors: a camera's own start information, (6, 6) in its frame, open3d's order [rx, ry, rz, tx, ty, tz]
            (rad, m; a board's PnP, :func:`vbm.calib.charuco.pnp_information`); the other cameras' start is
            ``params.prior_sigma`` (:func:`sigma_information`).
    Raises:
        CalibrationError: fewer than two cameras with enough points, or no two views that overlap.
    """
    ws = ws or DEFAULT_WORKSPACE
    p = params or PoseGraphParams()
    if p.information not in ("point-to-plane", "open3d"):
        raise ValueError(f"information must be 'point-to-plane' or 'open3d', got {p.information!r}")
    t0 = time.perf_counter()
    warnings: list[str] = []
    views = [v for v in views if v.camera_id in init]
    clouds = camera_clouds(views, init, ws, p.icp)
    results = {c: CameraResult(c, init[c].copy(), init[c].copy()) for c in clouds}
    ids = _usable_cameras(clouds, results, p, warnings)
    node = {c: k + 1 for k, c in enumerate(ids)}
    pairs = _Pairs({c: clouds[c] for c in ids}, p)
    if objects is not None:
        pairs.add_model(*objects)
    poses = _start_poses(views, init, ws, clouds, ids, node, p)
    pair_list = [(a, b) for i, a in enumerate(ids) for b in ids[i + 1 :]]
    first = _first_pairs(pairs, pair_list, ids, poses, p)
    prior_info = {c: (priors or {}).get(c, sigma_information(p.prior_sigma)) for c in ids}
    poses, T_obj, edges, history = _optimise_passes(
        pairs, first, pair_list, clouds, init, poses, node, objects is not None, p, progress, warnings, prior_info
    )
    for e in edges:
        if e.kind in MEASURED and e.confidence <= p.edge_prune_threshold:
            e.confidence = 0.0
    sig_t, sig_r = _prior_sigma_axis(p)
    graph = Graph(ids, edges, poses, p.info_corr, (sig_t, math.degrees(sig_r)), p.cov_corr, T_obj)
    graph.prior_axes = {c: prior_sigma_axes(prior_info[c]) for c in ids}
    quality = _camera_quality(graph, clouds, results, node, objects is not None, p, warnings)
    for msg in warnings:
        log.warning(msg)
    _rig_quality(quality, edges, len(pair_list), objects is not None, warnings)
    res = RefineResult(results, time.perf_counter() - t0, "posegraph", p.outer, history, warnings)
    res.quality = quality
    res.graph = graph
    return res


def _usable_cameras(
    clouds: dict[str, np.ndarray], results: dict[str, CameraResult], p: PoseGraphParams, warnings: list[str]
) -> list[str]:
    """The cameras with at least ``min_points`` points; the others marked left out (``results``, a warning).

    Raises:
        CalibrationError: fewer than two usable cameras.
    """
    ids = [c for c in clouds if len(clouds[c]) >= p.min_points]
    for c in clouds:
        if c not in ids:
            warnings.append(
                f"camera {c}: too few valid depth points in the workspace ({len(clouds[c])} < {p.min_points}); left out"
            )
            results[c].converged = False
            results[c].note = "left out: too few valid depth points; initial pose kept"
    if len(ids) < 2:
        out = [c for c in clouds if c not in ids]
        raise CalibrationError(
            "calibration needs at least two cameras with overlapping depth views; got "
            f"{len(ids)} usable ({', '.join(ids) or 'none'})"
            + (f", too few depth points: {', '.join(out)}" if out else "")
        )
    return ids


def _prior_sigma_axis(p: PoseGraphParams) -> tuple[float, float]:
    """The start uncertainty per axis: (m, rad), the RMS ``prior_sigma`` (m, deg) over sqrt(3)."""
    return p.prior_sigma[0] / math.sqrt(3), math.radians(p.prior_sigma[1]) / math.sqrt(3)


def sigma_information(prior_sigma: tuple[float, float]) -> np.ndarray:
    """(6, 6) information of a start known to ``prior_sigma`` (m, deg; RMS error, the same in every direction, so
    in any frame), open3d's order [rx, ry, rz, tx, ty, tz] (rad, m)."""
    s_t, s_r = prior_sigma[0] / math.sqrt(3), math.radians(prior_sigma[1]) / math.sqrt(3)
    return np.diag([1 / s_r**2] * 3 + [1 / s_t**2] * 3)


def prior_sigma_axes(info: np.ndarray) -> tuple[float, float]:
    """The largest 1-sigma of a start along any direction (the same in any frame): (m, deg), from its (6, 6)
    information (open3d's order). An isotropic start gives its ``prior_sigma`` / sqrt(3)."""
    C = np.linalg.inv(info + np.eye(6) * 1e-12)
    s_t, s_r = (float(np.sqrt(np.linalg.eigvalsh(B)[-1])) for B in (C[3:, 3:], C[:3, :3]))
    return s_t, float(np.degrees(s_r))


def _start_poses(views, init: dict[str, np.ndarray], ws, clouds: dict, ids: list[str], node: dict, p: PoseGraphParams):
    """The graph's start: every camera (T_world_camera, 4 x 4) levelled on its own floor points, then
    ``init_rounds`` of one-camera-against-the-rest ICP (the cameras where it converged)."""
    # the start: every camera levelled on its own floor points (height, roll, pitch), then a few rounds of
    # one-camera-against-the-rest ICP (robust to the start's rotation errors, which move far points by
    # decimetres); its translations along the floor are not trusted: the priors stay at ``init``
    ip = p.icp
    poses = {c: init[c].copy() for c in ids}
    _level_each(clouds, ids, poses, ip.floor_start_band, ip.max_step)
    if p.init_rounds > 0:
        coarse = ip.model_copy(
            update={"rounds": p.init_rounds, "max_corr": p.init_corr, "fix_gauge": False, "voxel": p.init_voxel}
        )
        start = refine_extrinsics([v for v in views if v.camera_id in node], init, ws, coarse)
        poses.update({c: start.cameras[c].T for c in ids if start.cameras[c].converged})
    return poses


def _first_pairs(pairs, pair_list: list[tuple[str, str]], ids: list[str], poses: dict, p: PoseGraphParams):
    """The first pass's pairs: every camera with the ``first_partners`` cameras whose structure it overlaps
    most at the start ``poses`` (4 x 4 T_world_camera; within ``first_radius`` m)."""
    # first pass: every camera with the cameras whose structure it overlaps most at the start (neighbours:
    # their ICP converges and is not biased); later passes: those and every pair that sees enough of the
    # same structure at the optimised poses (opposite cameras share only level surfaces)
    # (a camera whose structure no other sees, or a room of bare floor: the views that overlap most at all)
    rank = {
        pr: (
            round(pairs.structure_overlap(*pr, poses[pr[0]], poses[pr[1]], p.first_radius), 2),
            pairs.overlap(*pr, poses[pr[0]], poses[pr[1]], p.first_radius),
        )
        for pr in pair_list
    }
    first: set[tuple[str, str]] = set()
    for c in ids:
        mine = sorted((pr for pr in pair_list if c in pr and rank[pr][1] > 0.05), key=lambda pr: rank[pr], reverse=True)
        first.update(mine[: p.first_partners])
    return first


def _optimise_passes(
    pairs,
    first: set[tuple[str, str]],
    pair_list: list[tuple[str, str]],
    clouds: dict[str, np.ndarray],
    init: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    node: dict[str, int],
    with_objects: bool,
    p: PoseGraphParams,
    progress: bool,
    warnings: list[str],
    prior_info: dict[str, np.ndarray],
):
    """``outer`` passes of pairwise ICP + one optimisation of the graph (pairs, object edges, priors, floor);
    ``prior_info``: each camera's start information (6 x 6, its frame).

    Returns:
        (poses: camera id -> optimised T_world_camera 4 x 4, T_obj: T_world_objects 4 x 4 or None, the last
        pass's edges, history: one entry per pass)
    Raises:
        CalibrationError: no pair registered in a pass.
    """
    ids = list(node)
    # the calibration objects: one node (where they really are), tied to the world by how well their poses
    # are known; every camera that sees them gets an edge to that node
    T_obj, obj_node = None, len(ids) + 1
    if with_objects:
        T_obj = np.eye(4)
        s_t, s_r = p.object_sigma[0], math.radians(p.object_sigma[1])
        obj_info = np.diag([1 / s_r**2] * 3 + [1 / s_t**2] * 3)
    history: list[dict] = []
    edges: list[Edge] = []
    for it in range(p.outer):
        use = set(first)
        if it > 0:
            use |= {
                pr for pr in pair_list if pairs.structure_overlap(*pr, poses[pr[0]], poses[pr[1]]) >= p.min_structure
            }
        schedule = p.pair_corr if it == 0 else p.refine_corr
        desc = f"pose graph pass {it + 1}/{p.outer}: pairwise ICP" if progress else None
        edges = _pair_edges(pairs, use, poses, node, schedule, p, desc)
        n_pairs = len(edges)
        if with_objects:
            edges += _object_edges(pairs, ids, poses, T_obj, node, obj_node, schedule, p)
            edges.append(Edge(obj_node, 0, np.eye(4), obj_info.copy(), False, "objects-prior"))
        edges += _prior_edges(clouds, init, poses, node, prior_info, it, p, warnings)
        if n_pairs == 0:
            raise CalibrationError(
                f"no two cameras' views overlap enough to register them ({', '.join(ids)}): no trustworthy "
                "calibration; check the initial poses and that the cameras see the same floor and objects"
            )
        before = dict(poses)
        extra = [] if T_obj is None else [T_obj]
        out, edges = _optimise(edges, [np.eye(4)] + [poses[c] for c in ids] + extra, p)
        poses = {c: out[node[c]] for c in ids}
        if T_obj is not None:
            T_obj = out[obj_node]
        history.append(
            {
                "outer": it + 1,
                "pairs_registered": len(use),
                "pair_edges": n_pairs,
                "object_edges": sum(e.kind == "object" for e in edges),
                "pruned": sum(e.kind == "pair" and e.confidence <= p.edge_prune_threshold for e in edges),
                "max_step_m": float(max(np.linalg.norm(poses[c][:3, 3] - before[c][:3, 3]) for c in ids)),
            }
        )
    return poses, T_obj, edges, history


def _prior_edges(
    clouds: dict[str, np.ndarray],
    init: dict[str, np.ndarray],
    poses: dict[str, np.ndarray],
    node: dict[str, int],
    prior_info: dict[str, np.ndarray],
    it: int,
    p: PoseGraphParams,
    warnings: list[str],
) -> list[Edge]:
    """Per camera: the prior edge to the world (its ``init`` pose, ``prior_info[camera]`` 6 x 6) and, with
    ``use_floor``, the floor edge (its floor points on z = 0 at ``poses``: height, roll, pitch) of pass ``it``."""
    ip = p.icp
    edges = []
    for c in node:
        edges.append(Edge(node[c], 0, init[c].copy(), prior_info[c].copy(), False, "prior"))
        if p.use_floor:
            F = _floor_fix({c: clouds[c]}, poses, ip.floor_band if it else ip.floor_start_band)
            if F is not None:
                Tf = F @ poses[c]
                info = _floor_info(Tf[:3, :3], p.floor_sigma[0], math.radians(p.floor_sigma[1]))
                edges.append(Edge(node[c], 0, Tf, info, False, "floor"))
            elif it == 0:
                warnings.append(f"camera {c}: no floor plane found; no floor prior")
    return edges


def _camera_quality(
    graph: Graph,
    clouds: dict[str, np.ndarray],
    results: dict[str, CameraResult],
    node: dict[str, int],
    with_objects: bool,
    p: PoseGraphParams,
    warnings: list[str],
) -> dict:
    """Every camera's result from the optimised ``graph``: pose, fitness and residual (m), covariance (6 x 6)
    and its 1-sigma, quality block; returns the rig's quality dict with the cameras' blocks."""
    ids, edges, poses = graph.ids, graph.edges, graph.poses
    C_all = graph_covariance(graph)
    covs = {c: C_all[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] for k, c in enumerate(ids)}
    rel = relative_covariances(graph, C_all)
    quality: dict = {
        "method": "posegraph",
        "prior_sigma": list(p.prior_sigma),
        "info_corr": p.info_corr,
        "cov_corr": p.cov_corr,
        "cameras": {},
    }
    for c in ids:
        q, warns = quality_of(covs[c], rel[c], graph.prior_axes.get(c, graph.prior_sigma_axis), p, c)
        mine = [e for e in edges if e.kind == "pair" and node[c] in (e.source, e.target) and e.confidence > 0]
        n_corr = [e.n for e in mine]
        rms = float(np.sqrt(np.average([e.rmse**2 for e in mine], weights=n_corr))) if mine else float("nan")
        q["inlier_rmse_mm"] = round(rms * 1000, 2) if mine else None
        q["pairs"] = len(mine)
        s_t, s_r = graph.prior_axes.get(c, graph.prior_sigma_axis)
        q["start_sigma"] = {"translation_cm": round(s_t * 100, 3), "rotation_deg": round(s_r, 4)}  # its prior's
        if with_objects:
            obj = [e for e in edges if e.kind == "object" and e.source == node[c] and e.confidence > 0]
            q["object_points"] = int(sum(e.n for e in obj))
        q["correspondences"] = int(sum(n_corr))
        tgt = np.concatenate([_transform(poses[o], clouds[o]) for o in ids if o != c])
        r = results[c]
        r.T = poses[c]
        r.fitness, r.residual_m = _fitness(_transform(poses[c], clouds[c]), tgt, p.icp.max_corr[-1])
        q["agreement"] = round(r.fitness, 4)
        r.cov = covs[c]
        r.sigma_t_m, r.sigma_r_deg = _sigmas(covs[c])
        r.quality = q
        if not mine:
            r.note = "no pair with another camera kept: pose from the initial pose and the floor only"
            warns.append(f"{c}: no pair with another camera kept; its pose rests on the initial pose and the floor")
        warnings += warns
        quality["cameras"][c] = q
    _agreement(quality["cameras"], p, warnings)
    return quality


def _agreement(blocks: dict[str, dict], p: PoseGraphParams, warnings: list[str]) -> None:
    """Flag (``agrees: false``, not constrained, a warning) each camera of the quality ``blocks`` whose points lie
    on the other cameras' less than ``p.min_agreement`` of the time and that misses ``p.agreement_ratio`` times as
    often as the rig's median camera (a sparser or noisier rig misses more everywhere)."""
    med = float(np.median([1.0 - b["agreement"] for b in blocks.values()]))
    for c, b in blocks.items():
        miss = 1.0 - b["agreement"]
        b["agrees"] = bool(b["agreement"] >= p.min_agreement or miss < p.agreement_ratio * med)
        if not b["agrees"]:
            b["constrained"] = False
            warnings.append(
                f"{c}: only {b['agreement']:.1%} of its points lie on the other cameras' (the rig's median "
                f"{1 - med:.1%}; calib.posegraph.min_agreement {p.min_agreement:.0%}): its pose may be centimetres "
                "off, so it is left out of the map and the alignment; recalibrate with more overlap, calibration "
                "objects (--calib-objects) or the board"
            )


def _rig_quality(quality: dict, edges: list[Edge], pairs_tried: int, with_objects: bool, warnings: list[str]) -> None:
    """The rig's summary into ``quality`` (largest 1-sigma, edges kept, constrained); a warning (appended and
    logged) when no camera sees the calibration objects."""
    quality["sigma_translation_max_cm"] = max(q["sigma_translation_max_cm"] for q in quality["cameras"].values())
    quality["pair_edges"] = sum(e.kind == "pair" and e.confidence > 0 for e in edges)
    quality["pairs_tried"] = pairs_tried
    if with_objects:
        quality["object_edges"] = sum(e.kind == "object" and e.confidence > 0 for e in edges)
        if quality["object_edges"] == 0:
            warnings.append("no camera sees enough of the calibration objects (--calib-objects): check their poses")
            log.warning(warnings[-1])
    quality["constrained"] = all(q["constrained"] for q in quality["cameras"].values())
