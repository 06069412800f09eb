"""Initial extrinsics without mocap: a ChArUco board on the floor at a known world pose (OpenCV aruco).

The board (default 5 x 5 squares of 0.4 m, 0.3 m markers, ``DICT_4X4_50``: a 2 m calibration mat) lies
flat on the floor, centred at ``centre`` with its image x axis along world +x and its image y axis along
world -y (printed side up). Each camera detects the board corners (``cv2.aruco.CharucoDetector``), solves
PnP for ``T_camera_board`` and so gets ``T_world_camera = T_world_board @ inv(T_camera_board)``, with the
information of that pose (:func:`pnp_information`: what its corners pin, a far camera's distance along its view
least), the camera's own prior in the pose graph. The starts of two placements of the mat are fused per camera
(:func:`fuse_starts`): one placement is out of some cameras' sight.

In the simulator the board images are rendered by warping the board image onto the floor plane with
each camera's true homography (2x supersampled, with blur and noise), as a calibration session on the
empty floor before the scene is set up.
"""

from __future__ import annotations

import numpy as np

from vbm.calib.posegraph import _adjoint, _exp_so3, _inv, _lin6
from vbm.common.camera import Intrinsics
from vbm.common.config import BoardSpec, InitSettings
from vbm.mapping.undistort import distortion_canvas, rectify_maps, undistort_points


class CharucoError(RuntimeError):
    """No camera could locate the board (the message names the cameras)."""


def render_board_view(
    spec: BoardSpec,
    intr: Intrinsics,
    T_world_camera: np.ndarray,
    background: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    noise: float = 2.0,
) -> np.ndarray:
    """Grey (H, W) uint8 image of the board on the floor seen by a camera (over ``background`` if given). A camera
    with lens distortion sees it distorted: drawn on the ideal canvas of
    :func:`vbm.mapping.undistort.distortion_canvas` (the background remapped onto it), then remapped (bilinear)."""
    import cv2

    if intr.distorted:
        canvas, mx, my = distortion_canvas(intr)
        bg = background
        if bg is not None:  # the background is of the distorted image: onto the canvas along the same rays
            g = cv2.cvtColor(bg, cv2.COLOR_RGB2GRAY) if bg.ndim == 3 else bg
            bx, by = rectify_maps(intr, canvas.K, (canvas.width, canvas.height))
            bg = cv2.remap(g, bx, by, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ideal = render_board_view(spec, canvas, T_world_camera, bg, noise=0.0)
        out = cv2.remap(ideal.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if noise > 0:
            rng = rng or np.random.default_rng(0)
            out = out + rng.normal(0, noise, out.shape)
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)

    nx, ny = spec.squares
    px = spec.px_per_square
    img = spec.board().generateImage((nx * px, ny * px), marginSize=0, borderBits=1)
    s = spec.square / px
    S = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1.0]])  # board pixel -> board metres
    T_cb = np.linalg.inv(T_world_camera) @ spec.T_world_board()
    ss = 2  # supersampling
    K = intr.K.copy()
    K[:2] *= ss
    K[0, 2] = (intr.cx + 0.5) * ss - 0.5
    K[1, 2] = (intr.cy + 0.5) * ss - 0.5
    Hm = K @ np.column_stack([T_cb[:3, 0], T_cb[:3, 1], T_cb[:3, 3]]) @ S
    size = (intr.width * ss, intr.height * ss)
    warped = cv2.warpPerspective(img, Hm, size, flags=cv2.INTER_AREA, borderValue=0)
    mask = cv2.warpPerspective(np.full(img.shape, 255, np.uint8), Hm, size, flags=cv2.INTER_LINEAR, borderValue=0)
    # only where the board is in front of the camera (the homography also maps points behind it)
    if background is None:
        base = np.full((intr.height * ss, intr.width * ss), 200, np.uint8)
    else:
        g = cv2.cvtColor(background, cv2.COLOR_RGB2GRAY) if background.ndim == 3 else background
        base = cv2.resize(g, size, interpolation=cv2.INTER_NEAREST)
    a = mask.astype(np.float32) / 255.0
    out = base * (1 - a) + warped * a
    out = cv2.resize(out, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
    out = cv2.GaussianBlur(out, (3, 3), 0.6)
    if noise > 0:
        rng = rng or np.random.default_rng(0)
        out = out + rng.normal(0, noise, out.shape)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def board_image(spec: BoardSpec, dpi: float = 100.0, margin_m: float = 0.02) -> np.ndarray:
    """The board to print, at ``dpi`` pixels per inch: (H, W) uint8, white margin of ``margin_m`` metres around
    it; printed at 100 % one square measures ``spec.square`` metres."""
    px_per_m = dpi / 0.0254
    nx, ny = spec.squares
    w, h = (round(n * spec.square * px_per_m) for n in (nx, ny))
    m = round(margin_m * px_per_m)
    if w > 30000 or h > 30000:
        raise ValueError(f"--dpi {dpi:g}: the image would be {w} x {h} px; give a lower --dpi")
    return spec.board().generateImage((w + 2 * m, h + 2 * m), marginSize=m, borderBits=1)


def overlay_board(
    rgb: np.ndarray, spec: BoardSpec, intr: Intrinsics, T_world_camera: np.ndarray, depth: np.ndarray | None = None
) -> np.ndarray:
    """The board drawn onto a camera's colour image where the camera sees it, the rest of the image kept:
    ``rgb`` (H, W, 3) uint8 -> (H, W, 3) uint8. Two noise-free renders of :func:`render_board_view` over black and
    over white give the board's grey value premultiplied by its coverage (``B``) and the coverage itself
    (``1 - (W - B) / 255``), so ``out = rgb * (W - B) / 255 + B`` (lens distortion as ``intr`` has it).
    ``depth`` (H, W) float32 m, the view's z-depth: the board shows only where the camera sees the floor (a
    point within 2 cm of z = 0), not through the table or a box standing on it."""
    h, w = rgb.shape[:2]
    black = render_board_view(spec, intr, T_world_camera, np.zeros((h, w), np.uint8), noise=0.0).astype(np.float32)
    white = render_board_view(spec, intr, T_world_camera, np.full((h, w), 255, np.uint8), noise=0.0)
    keep = (white.astype(np.float32) - black) / 255.0
    if depth is not None:
        floor = _floor_mask(np.asarray(depth, dtype=np.float64), intr, T_world_camera)
        keep = np.where(floor, keep, 1.0)
        black = np.where(floor, black, 0.0)
    out = rgb.astype(np.float32) * keep[..., None] + black[..., None]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _floor_mask(depth: np.ndarray, intr: Intrinsics, T_world_camera: np.ndarray, tol: float = 0.03) -> np.ndarray:
    """(H, W) bool: pixels whose depth puts them on the floor (world z within ``tol`` m of 0), or without depth."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1)
    if intr.distorted:
        ideal = undistort_points(intr, pix)  # where an ideal lens would image these rays, on K
    else:
        ideal = pix
    x = (ideal[:, 0] - intr.cx) / intr.fx
    y = (ideal[:, 1] - intr.cy) / intr.fy
    d = depth.ravel()
    P = np.stack([x * d, y * d, d], axis=1)
    z = P @ T_world_camera[2, :3] + T_world_camera[2, 3]
    return ((d <= 0) | (np.abs(z) < tol)).reshape(h, w)  # no depth (a hole): the floor's print shows


PX_SIGMA_FLOOR = InitSettings().px_sigma  # px: the least error a corner coordinate is given (calib.init.px_sigma)


def locate_camera(spec: BoardSpec, gray: np.ndarray, intr: Intrinsics, min_corners: int = 6):
    """Board pose in one image -> (T_world_camera or None, number of corners, reprojection RMS px). The image may be
    distorted (``intr`` says how): the corners are undistorted before PnP; an undistorted view is on K."""
    return locate_board(spec, gray, intr, min_corners)[:3]


def locate_board(
    spec: BoardSpec, gray: np.ndarray, intr: Intrinsics, min_corners: int = 6, px_sigma: float = PX_SIGMA_FLOOR
):
    """:func:`locate_camera` and the pose's (6, 6) information (:func:`pnp_information`; None without a pose):
    a corner coordinate's error is its reprojection RMS (degrees of freedom counted), at least ``px_sigma``."""
    import cv2

    board = spec.board()
    det = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = det.detectBoard(gray)
    n = 0 if ids is None else len(ids)
    if n < min_corners:
        return None, n, float("nan"), None
    obj, imgp = board.matchImagePoints(corners, ids)
    if intr.distorted:  # PnP on K: the corners where an ideal lens would have imaged them
        imgp = undistort_points(intr, imgp.reshape(-1, 2)).reshape(-1, 1, 2).astype(np.float32)
    ok, rvec, tvec = cv2.solvePnP(obj, imgp, intr.K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None, n, float("nan"), None
    proj, _ = cv2.projectPoints(obj, rvec, tvec, intr.K, None)
    sq = np.sum((proj.reshape(-1, 2) - imgp.reshape(-1, 2)) ** 2, axis=1)
    rms = float(np.sqrt(np.mean(sq)))
    R, _ = cv2.Rodrigues(rvec)
    T_cb = np.eye(4)
    T_cb[:3, :3] = R
    T_cb[:3, 3] = tvec.reshape(3)
    # the residual's scale per coordinate, degrees of freedom counted (2 n coordinates, 6 parameters)
    sigma_px = max(float(np.sqrt(np.sum(sq) / max(2 * n - 6, 1))), px_sigma)
    info = pnp_information(obj.reshape(-1, 3), T_cb, intr.K, sigma_px)
    return spec.T_world_board() @ np.linalg.inv(T_cb), n, rms, info


def pnp_information(obj: np.ndarray, T_camera_board: np.ndarray, K: np.ndarray, sigma_px: float) -> np.ndarray:
    """(6, 6) information of a camera pose from its board corners: J^T J / sigma_px^2, J the (2 N, 6) Jacobian of
    the corners' pixels (on ``K``, an ideal lens) by a small motion of the camera ``[rx, ry, rz, tx, ty, tz]``
    (rad, m) in its own frame (``T_world_camera @ exp(d)``: the order and frame of the pose graph's prior edge).

    ``obj``: (N, 3) corners in the board frame (m); ``T_camera_board``: (4, 4) the PnP pose; ``sigma_px``: one
    corner coordinate's error (px)."""
    P = (T_camera_board[:3, :3] @ obj.T).T + T_camera_board[:3, 3]  # (N, 3) in the camera, metres
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    # pixel by camera point: d(u, v) / dP
    du = np.stack([fx / z, np.zeros_like(z), -fx * x / z**2], axis=1)
    dv = np.stack([np.zeros_like(z), fy / z, -fy * y / z**2], axis=1)
    # the camera moved by exp(d): the point in the new camera frame is exp(-d) P ~ P - w x P - t
    J = np.zeros((2 * len(P), 6))
    for k, dp in enumerate((du, dv)):
        J[k::2, :3] = np.cross(dp, P)  # dp . (P x w) = w . (dp x P)
        J[k::2, 3:] = -dp
    return J.T @ J / sigma_px**2


def charuco_init(
    images: dict[str, np.ndarray],
    intrinsics: dict[str, Intrinsics],
    spec: BoardSpec | None = None,
    information: dict[str, np.ndarray] | None = None,
    px_sigma: float = PX_SIGMA_FLOOR,
):
    """Initial T_world_camera for every camera that sees the board; ``information`` (a dict, if given) gets each
    located camera's (6, 6) pose information (:func:`pnp_information`, corners known to ``px_sigma`` px at best:
    the pose graph's prior for it).

    Returns:
        poses {camera: T_world_camera}, report {camera: {"corners", "rms_px"}}, warnings (cameras left out).
    Raises:
        CharucoError: if no camera locates the board.
    """
    spec = spec or BoardSpec()
    poses, report, msgs = {}, {}, []
    for cid, img in images.items():
        T, n, rms, info = locate_board(spec, img, intrinsics[cid], px_sigma=px_sigma)
        report[cid] = {"corners": n, "rms_px": rms}
        if info is not None and information is not None:
            information[cid] = info
        if T is None:
            msgs.append(f"camera {cid}: ChArUco board not found ({n} corners); no initial pose")
        else:
            poses[cid] = T
    if not poses:
        raise CharucoError(f"no camera located the ChArUco board ({', '.join(images)})")
    return poses, report, msgs


def fuse_starts(starts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One camera's starts from several board placements, ``[(T_world_camera (4, 4), information (6, 6)), ...]``
    (information in the camera frame, open3d's order [rx, ry, rz, tx, ty, tz]), fused into one: the
    information-weighted mean of their small motions from the most informative one, and the summed information
    (each moved into that frame). Returns (T_world_camera, information)."""
    ref = max(range(len(starts)), key=lambda k: float(np.trace(starts[k][1][3:, 3:])))
    T0 = starts[ref][0]
    H, g = np.zeros((6, 6)), np.zeros(6)
    for T, info in starts:
        X = _inv(T0) @ T  # T = T0 X: a motion d_k of T's frame is Ad(X) d_k in T0's
        A = np.linalg.inv(_adjoint(X))
        I0 = A.T @ info @ A
        H += I0
        g += I0 @ _lin6(X)
    d = np.linalg.solve(H, g)
    D = np.eye(4)
    D[:3, :3] = _exp_so3(d[:3])
    D[:3, 3] = d[3:]
    return T0 @ D, 0.5 * (H + H.T)


def charuco_init_sim(sim, seed: int = 0, spec: BoardSpec | None = None):
    """ChArUco initialisation in the simulated rig: render the board views, detect, solve PnP."""
    spec = spec or BoardSpec()
    rng = np.random.default_rng([4242, seed])
    images, intr = {}, {}
    for cam in sim.rig.cameras:
        T = sim.rig.true_poses[cam.id]
        images[cam.id] = render_board_view(spec, cam.intrinsics, T, rng=rng)
        intr[cam.id] = cam.intrinsics
    poses, report, msgs = charuco_init(images, intr, spec)
    return poses, msgs, report, images
