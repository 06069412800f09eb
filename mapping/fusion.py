"""Back-projection and TSDF fusion of averaged views into open3d's VoxelBlockGrid (TSDF + colour).

``o3d.t.geometry.VoxelBlockGrid`` is used (the legacy ScalableTSDFVolume returns no points in open3d
0.20). Every view is integrated with its ``T_world_camera``; the zero crossing of the fused TSDF is
extracted as a coloured point cloud in the world frame.
"""

from __future__ import annotations

import numpy as np

from vbm.common.camera import Intrinsics
from vbm.common.config import FusionParams
from vbm.common.workspace import DEFAULT_WORKSPACE


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) float32 camera-frame rays with z = 1 through every pixel centre."""
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def backproject(
    depth: np.ndarray, intr: Intrinsics, T_world_camera: np.ndarray | None = None, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Valid depth pixels -> 3-D points.

    Args:
        depth: (H, W) float32 m (0/NaN invalid).
        T_world_camera: if given, points are returned in the world frame, else in the camera frame.
        stride: take every ``stride``-th pixel in u and v.
    Returns:
        (N, 3) float64 points and (N,) int64 flat pixel indices they came from.
    """
    H, W = depth.shape
    if (H, W) != intr.shape:
        raise ValueError(f"depth is {W} x {H} but intrinsics are {intr.width} x {intr.height}")
    d = depth[::stride, ::stride]
    rays = pixel_rays(intr)[::stride, ::stride]
    ok = np.isfinite(d) & (d > 0)
    idx = np.flatnonzero(ok)
    vv, uu = np.divmod(idx, d.shape[1])
    flat = (vv * stride) * W + uu * stride
    pts = rays.reshape(-1, 3)[idx].astype(np.float64) * d.reshape(-1)[idx, None]
    if T_world_camera is not None:
        pts = pts @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
    return pts, flat


def views_points(views, extrinsics: dict[str, np.ndarray], stride: int = 1) -> np.ndarray:
    """Averaged views (:class:`vbm.mapping.average.AveragedView`) -> (N, 3) float64 world points (m): every
    ``stride``-th valid depth pixel (in u and v) of each view back-projected with its camera's T_world_camera, in
    the views' order; views without one are left out."""
    pts = [np.zeros((0, 3))]
    for v in views:
        T = extrinsics.get(v.camera_id)
        if T is not None:
            pts.append(backproject(v.depth, v.intrinsics, np.asarray(T, dtype=np.float64), stride)[0])
    return np.concatenate(pts)


class Fused:
    """The fused TSDF: the open3d grid plus the frame shift that aligns it with the workspace grid."""

    def __init__(self, vbg, ws, params: FusionParams, shift: np.ndarray, views=(), extrinsics=None):
        self.views = list(views)  # the averaged views (used by the free-space check in mapping.project)
        self.extrinsics = dict(extrinsics or {})
        self.vbg = vbg
        self.ws = ws
        self.params = params
        self.shift = shift  # world -> grid frame translation (x, y, 0)

    @property
    def voxel(self) -> float:
        return self.ws.pixel / self.params.columns_per_pixel

    def columns(self):
        """Dense TSDF and weight on the voxel columns through the cell centres.

        Returns:
            z (Nz,) float64 level heights (m), tsdf (Nz, H, W) float32 (NaN unobserved),
            weight (Nz, H, W) float32, and ``colour_of(k, v, u) -> (..., 3) float32`` (0..255).
        """
        ws, p = self.ws, self.params
        H, W = ws.shape
        r, R, vx = p.columns_per_pixel, p.block_resolution, self.voxel
        hm = self.vbg.hashmap()
        idx = hm.active_buf_indices().numpy().astype(np.int64)
        k_lo = int(np.floor(p.z_min / vx)) - 1
        k_top = int(np.ceil((ws.z_max + 0.1) / vx)) + 1
        if len(idx) == 0:
            Nz = 2
            return (
                (k_lo + np.arange(Nz)) * vx,
                np.full((Nz, H, W), np.nan, np.float32),
                np.zeros((Nz, H, W), np.float32),
                lambda k, v, u: np.zeros((*np.shape(k), 3), np.float32),
            )
        keys = hm.key_tensor().numpy()[idx].astype(np.int64)
        k_hi = min(k_top, int(keys[:, 2].max()) * R + R - 1)
        k_lo = max(k_lo, int(keys[:, 2].min()) * R)
        Nz = k_hi - k_lo + 1
        t = self.vbg.attribute("tsdf").numpy()[idx][..., 0][:, :, ::r, ::r]  # (n, z, y, x)
        w = self.vbg.attribute("weight").numpy()[idx][..., 0][:, :, ::r, ::r]
        m = R // r
        gz = keys[:, 2, None] * R + np.arange(R)[None] - k_lo  # (n, R) level index
        gu = (keys[:, 0, None] * R) // r + np.arange(m)[None]  # (n, m) cell column u
        gv = H - 1 - ((keys[:, 1, None] * R) // r + np.arange(m)[None])  # (n, m) cell row v
        okz = (gz >= 0) & (gz < Nz)
        okv = (gv >= 0) & (gv < H)
        oku = (gu >= 0) & (gu < W)
        ok = (w > 0) & okz[:, :, None, None] & okv[:, None, :, None] & oku[:, None, None, :]
        nb, zz, vv, uu = np.nonzero(ok)
        zi, vi, ui = gz[nb, zz], gv[nb, vv], gu[nb, uu]
        tsdf = np.full((Nz, H, W), np.nan, np.float32)
        weight = np.zeros((Nz, H, W), np.float32)
        tsdf[zi, vi, ui] = t[nb, zz, vv, uu]
        weight[zi, vi, ui] = w[nb, zz, vv, uu]
        where = np.full((Nz, H, W), -1, np.int64)
        where[zi, vi, ui] = np.arange(len(zi))
        col_all = self.vbg.attribute("color").numpy()
        flat = idx[nb] * (R * R * R) + zz * (R * R) + (vv * r) * R + uu * r
        col = col_all.reshape(-1, 3)

        def colour_of(k, v, u):
            j = where[k, v, u]
            out = col[flat[np.maximum(j, 0)]].astype(np.float32)
            out[j < 0] = 0
            return out

        return (k_lo + np.arange(Nz)) * vx, tsdf, weight, colour_of


def crop_depth(
    depth: np.ndarray, intr: Intrinsics, T_world_camera: np.ndarray, ws, margin: float, z_min: float, stride: int = 1
) -> np.ndarray:
    """Workspace crop on the image: zero the depth of pixels whose 3-D point lies outside the workspace box.

    Returns the (strided) depth, float32, with cropped pixels set to 0.
    """
    d = np.ascontiguousarray(depth[::stride, ::stride], dtype=np.float32)
    rays = pixel_rays(intr)[::stride, ::stride]
    R, t = T_world_camera[:3, :3].astype(np.float32), T_world_camera[:3, 3].astype(np.float32)
    dirs = rays @ R.T  # world direction per unit depth
    x = t[0] + dirs[..., 0] * d
    y = t[1] + dirs[..., 1] * d
    z = t[2] + dirs[..., 2] * d
    inside = (
        (x >= ws.x_min - margin)
        & (x <= ws.x_max + margin)
        & (y >= ws.y_min - margin)
        & (y <= ws.y_max + margin)
        & (z >= z_min)
        & (z <= ws.z_max + margin)
    )
    d[~inside] = 0.0
    return d


def strided_intrinsics(intr: Intrinsics, stride: int) -> np.ndarray:
    """K of the image sampled at every ``stride``-th pixel (pixel (0, 0) kept)."""
    K = intr.K.copy()
    K[0, 0] /= stride
    K[1, 1] /= stride
    K[0, 2] /= stride
    K[1, 2] /= stride
    return K


def fuse_views(views, extrinsics: dict[str, np.ndarray], ws=None, params: FusionParams | None = None) -> Fused:
    """Integrate averaged views (workspace-cropped) into a VoxelBlockGrid aligned with the workspace grid.

    Args:
        views: iterable of :class:`mapping.average.AveragedView`.
        extrinsics: camera id -> T_world_camera.
        ws: the workspace grid (default :data:`mapping.workspace.DEFAULT_WORKSPACE`).
    """
    import open3d as o3d
    import open3d.core as o3c

    ws = ws or DEFAULT_WORKSPACE
    p = params or FusionParams()
    if p.columns_per_pixel not in (1, 2, 4) or p.block_resolution % p.columns_per_pixel:
        raise ValueError("columns_per_pixel must be 1, 2 or 4 and divide block_resolution")
    voxel = ws.pixel / p.columns_per_pixel
    # grid frame: the centre of cell (v = H-1, u = 0) is the origin, so every cell centre is a voxel column
    shift = np.array([-(ws.x_min + ws.pixel / 2), -(ws.y_min + ws.pixel / 2), 0.0])
    S = np.eye(4)
    S[:3, 3] = shift
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=p.block_resolution,
        block_count=p.block_count,
        device=o3c.Device("CPU:0"),
    )
    views = list(views)
    for v in views:
        s = p.depth_stride or max(1, v.intrinsics.width // 320)
        T = extrinsics[v.camera_id]
        d = crop_depth(v.depth, v.intrinsics, T, ws, p.crop_margin, p.z_min, s)
        if not (d > 0).any():
            continue
        K = o3c.Tensor(strided_intrinsics(v.intrinsics, s), o3c.float64)
        ext = o3c.Tensor(np.linalg.inv(S @ T), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(d))
        rgb = np.ascontiguousarray(v.rgb[::s, ::s], dtype=np.float32) * np.float32(1 / 255)
        color = o3d.t.geometry.Image(o3c.Tensor(rgb))
        trunc = float(p.trunc_voxels)
        blocks = vbg.compute_unique_block_coordinates(depth, K, ext, 1.0, float(p.depth_max), trunc)
        vbg.integrate(blocks, depth, color, K, K, ext, 1.0, float(p.depth_max), trunc)
    return Fused(vbg, ws, p, shift, views, extrinsics)
