"""Per-view averaging of N RGB-D frames against depth noise (the paper averages 50 frames per view).

Depth estimator, per pixel, over the valid samples (depth > 0, finite, below ``max_depth``):

1. median of the valid samples among ``N_REF`` = 5 evenly spaced frames (a robust starting point);
2. mean and standard deviation of the samples within a wide band (``wide_abs + wide_rel * z``) of it
   (drops gross outliers: flying pixels, multipath);
3. the **sigma-clipped mean**: mean of the samples within ``k_sigma`` standard deviations (at least
   ``min_band``) of step 2's mean -- a trimmed mean whose trimming adapts to each pixel's noise.

A pixel with fewer than ``min_valid`` samples left is invalid (0). The kernel is compiled with numba
(three streaming passes over an (N, H*W) stack, tiled to stay in cache); :func:`clip_mean_numpy` is the
same estimator in plain numpy (the reference the tests compare against, and the fallback without numba).

Colour: the per-pixel mean of the first ``n_colour`` frames (colour noise is small; averaging all N colour
frames would cost more than the depth).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from vbm.common.camera import CameraError, Intrinsics, RGBDFrame, check_frame
from vbm.common.config import AverageParams

log = logging.getLogger(__name__)

N_REF = 5  # frames (evenly spaced) whose median is the robust starting point
TILE = 1024  # pixels per tile: 50 frames x 1024 px x 4 B = 200 kB, stays in L2 across the three passes


@dataclass
class AveragedView:
    """One camera's averaged view.

    Attributes:
        depth: (H, W) float32 m, 0 where fewer than ``min_valid`` samples.
        rgb: (H, W, 3) uint8.
        count: (H, W) int32 samples kept per pixel.
        std: (H, W) float32 sample standard deviation of the kept samples (m).
        n_frames: frames received.
        stamp: time of the last frame, s.
        time_s: averaging time (the estimator only, not frame delivery).
        camera_intrinsics: after undistortion (:func:`vbm.mapping.undistort.undistort_view`), the camera's own
            intrinsics, lens distortion included (``intrinsics`` is then K without distortion); None before.
    """

    camera_id: str
    intrinsics: Intrinsics
    depth: np.ndarray
    rgb: np.ndarray
    count: np.ndarray
    std: np.ndarray
    n_frames: int
    stamp: float = 0.0
    time_s: float = 0.0
    warnings: list[str] = field(default_factory=list)
    camera_intrinsics: Intrinsics | None = None


def clip_mean_numpy(stack: np.ndarray, p: AverageParams, min_valid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference estimator. stack (N, P) float32 -> depth (P,), count (P,) int32, std (P,)."""
    z = stack
    ok = (z > 0) & (z < p.max_depth)
    ns = min(len(z), N_REF)
    rows = [(j * (len(z) - 1)) // (ns - 1) if ns > 1 else 0 for j in range(ns)]
    ref = np.where(ok[rows], z[rows], np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mu = np.nanmedian(ref, axis=0).astype(np.float32)
    seen = np.isfinite(mu)
    mu = np.where(seen, mu, 0).astype(np.float32)
    band = np.where(seen, p.wide_abs + p.wide_rel * mu, -1.0)
    d = z - mu
    ok2 = ok & (np.abs(d) <= band)
    c2 = ok2.sum(0).astype(np.float32)
    s2 = np.where(ok2, d, 0).sum(0)
    ss2 = np.where(ok2, d * d, 0).sum(0)
    a = np.where(c2 > 0, s2 / np.maximum(c2, 1), 0)
    var = np.maximum(ss2 / np.maximum(c2, 1) - a * a, 0)
    mu = mu + a
    band = np.where(c2 > 0, np.maximum(p.k_sigma * np.sqrt(var), p.min_band), -1.0)
    d = z - mu
    ok3 = ok & (np.abs(d) <= band)
    c3 = ok3.sum(0)
    s3 = np.where(ok3, d, 0).sum(0)
    ss3 = np.where(ok3, d * d, 0).sum(0)
    a = np.where(c3 > 0, s3 / np.maximum(c3, 1), 0)
    good = (c3 >= min_valid) & (c3 > 0)
    depth = np.where(good, mu + a, 0).astype(np.float32)
    std = np.where(good, np.sqrt(np.maximum(ss3 / np.maximum(c3, 1) - a * a, 0)), 0).astype(np.float32)
    return depth, c3.astype(np.int32), std


try:
    import numba as _nb
except ImportError:  # pragma: no cover - numba is a declared dependency
    _nb = None

_f32 = np.float32

if _nb is not None:

    @_nb.njit(cache=True, nogil=True)
    def _clip_mean_tile(
        z, p0, p1, dmax, wide_abs, wide_rel, k_sigma, floor, min_valid, out, cnt, sd
    ):  # pragma: no cover
        n = z.shape[0]
        m = p1 - p0
        s = np.zeros(m, _f32)
        ss = np.zeros(m, _f32)
        c = np.zeros(m, _f32)
        mu = np.zeros(m, _f32)
        band = np.empty(m, _f32)
        ns = min(n, N_REF)
        buf = np.empty(N_REF, _f32)
        for q in range(m):
            k = 0
            for j in range(ns):
                i = (j * (n - 1)) // (ns - 1) if ns > 1 else 0
                v = z[i, p0 + q]
                if (v > 0) & (v < dmax):
                    t = k
                    while t > 0 and buf[t - 1] > v:
                        buf[t] = buf[t - 1]
                        t -= 1
                    buf[t] = v
                    k += 1
            if k > 0:
                mu[q] = _f32(0.5) * (buf[(k - 1) // 2] + buf[k // 2])
            band[q] = wide_abs + wide_rel * mu[q] if k > 0 else _f32(-1)
        for i in range(n):
            for q in range(m):
                v = z[i, p0 + q]
                d = v - mu[q]
                ok = (v > 0) & (v < dmax) & (abs(d) <= band[q])
                s[q] += d if ok else _f32(0)
                ss[q] += d * d if ok else _f32(0)
                c[q] += _f32(1) if ok else _f32(0)
        for q in range(m):
            cc = c[q]
            if cc > 0:
                a = s[q] / cc
                var = ss[q] / cc - a * a
                mu[q] += a
                band[q] = max(k_sigma * np.sqrt(max(var, _f32(0))), floor)
            else:
                band[q] = -1
            s[q] = 0
            ss[q] = 0
            c[q] = 0
        for i in range(n):
            for q in range(m):
                v = z[i, p0 + q]
                d = v - mu[q]
                ok = (v > 0) & (v < dmax) & (abs(d) <= band[q])
                s[q] += d if ok else _f32(0)
                ss[q] += d * d if ok else _f32(0)
                c[q] += _f32(1) if ok else _f32(0)
        for q in range(m):
            cc = c[q]
            if cc >= min_valid and cc > 0:
                a = s[q] / cc
                out[p0 + q] = mu[q] + a
                sd[p0 + q] = np.sqrt(max(ss[q] / cc - a * a, _f32(0)))
            else:
                out[p0 + q] = 0
                sd[p0 + q] = 0
            cnt[p0 + q] = np.int32(cc)

    @_nb.njit(cache=True, nogil=True)
    def _clip_mean_all(z, dmax, wide_abs, wide_rel, k_sigma, floor, min_valid, out, cnt, sd):  # pragma: no cover
        P = z.shape[1]
        for p0 in range(0, P, TILE):
            _clip_mean_tile(z, p0, min(P, p0 + TILE), dmax, wide_abs, wide_rel, k_sigma, floor, min_valid, out, cnt, sd)


def _kernel():
    """The numba kernel (compiled on first use, cached on disk); None without numba."""
    return _clip_mean_all if _nb is not None else None


def clip_mean(stack: np.ndarray, p: AverageParams, min_valid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The estimator on an (N, P) float32 C-contiguous stack (numba when available)."""
    stack = np.ascontiguousarray(stack, dtype=np.float32)
    k = _kernel()
    if k is None:
        return clip_mean_numpy(stack, p, min_valid)
    P = stack.shape[1]
    out = np.empty(P, np.float32)
    cnt = np.empty(P, np.int32)
    sd = np.empty(P, np.float32)
    f = np.float32
    k(stack, f(p.max_depth), f(p.wide_abs), f(p.wide_rel), f(p.k_sigma), f(p.min_band), int(min_valid), out, cnt, sd)
    return out, cnt, sd


class ViewAverager:
    """Accumulates one camera's frames into a preallocated stack; :meth:`result` runs the estimator.

    Frames are checked against the contract as they arrive (size, dtype; NaN/inf masked with a warning).
    """

    def __init__(self, camera_id: str, intr: Intrinsics, n_max: int, params: AverageParams | None = None):
        self.camera_id = camera_id
        self.intr = intr
        self.params = params or AverageParams()
        H, W = intr.shape
        self.stack = np.empty((n_max, H * W), np.float32)
        self.rgb_sum = np.zeros((H, W, 3), np.float32)
        self.n = 0
        self.n_rgb = 0
        self.n_nonfinite = 0
        self.stamp = 0.0

    def add(self, frame: RGBDFrame) -> None:
        if frame.camera_id != self.camera_id:
            raise CameraError(f"camera {self.camera_id}: got a frame from camera {frame.camera_id}")
        if self.n >= len(self.stack):
            raise CameraError(f"camera {self.camera_id}: more than {len(self.stack)} frames")
        self.n_nonfinite += check_frame(frame, self.intr)
        self.stack[self.n] = frame.depth.reshape(-1)
        if self.n_rgb < self.params.n_colour:
            self.rgb_sum += frame.rgb
            self.n_rgb += 1
        self.stamp = frame.stamp
        self.n += 1

    def result(self) -> AveragedView:
        H, W = self.intr.shape
        msgs: list[str] = []
        if self.n_nonfinite:
            msg = f"camera {self.camera_id}: {self.n_nonfinite} depth pixels were inf or negative; treated as invalid"
            log.warning(msg)
            msgs.append(msg)
        if self.n == 0:
            z = np.zeros((H, W), np.float32)
            return AveragedView(
                self.camera_id,
                self.intr,
                z,
                np.zeros((H, W, 3), np.uint8),
                np.zeros((H, W), np.int32),
                z.copy(),
                0,
                warnings=msgs,
            )
        t0 = time.perf_counter()
        mv = self.params.effective_min_valid(self.n)
        depth, cnt, sd = clip_mean(self.stack[: self.n], self.params, mv)
        dt = time.perf_counter() - t0
        rgb = np.clip(self.rgb_sum / max(self.n_rgb, 1) + 0.5, 0, 255).astype(np.uint8)
        return AveragedView(
            self.camera_id,
            self.intr,
            depth.reshape(H, W),
            rgb,
            cnt.reshape(H, W),
            sd.reshape(H, W),
            self.n,
            self.stamp,
            dt,
            msgs,
        )


def average_frames(
    camera_id: str, intr: Intrinsics, frames: Iterable[RGBDFrame], n_max: int, params: AverageParams | None = None
) -> AveragedView:
    """Average up to ``n_max`` frames of one camera."""
    acc = ViewAverager(camera_id, intr, n_max, params)
    for f in frames:
        if acc.n >= n_max:
            break
        acc.add(f)
    return acc.result()


def average_source(source, n: int = 50, params: AverageParams | None = None) -> AveragedView:
    """Pull ``n`` frames from a :class:`mapping.camera.CameraSource` and average them."""
    return average_frames(source.id, source.intrinsics, source.frames(n), n, params)
