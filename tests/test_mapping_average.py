"""Per-view averaging: the compiled estimator equals the numpy reference; depth error drops vs one frame."""

import numpy as np
import pytest

from vbm.common.camera import CameraError, Intrinsics, RGBDFrame
from vbm.common.config import AverageParams
from vbm.mapping.average import ViewAverager, average_source, clip_mean, clip_mean_numpy
from vbm.sim.rig.render import RigConfig, SimRig
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene


def _stack(n=30, p=4000, seed=0):
    rng = np.random.default_rng(seed)
    z = (2.0 + rng.uniform(0, 3, p) + rng.normal(0, 0.01, (n, p))).astype(np.float32)
    z[rng.random((n, p)) < 0.1] = 0.0  # dropouts
    z[rng.random((n, p)) < 0.03] = 0.7  # flying pixels / multipath
    z[:, :10] = np.nan  # NaN is invalid
    return z


def test_kernel_matches_numpy_reference():
    z = _stack()
    p = AverageParams()
    a = clip_mean(z, p, 10)
    b = clip_mean_numpy(z, p, 10)
    assert np.array_equal(a[1], b[1])
    assert np.allclose(a[0], b[0], atol=2e-6) and np.allclose(a[2], b[2], atol=2e-5)
    assert (a[0][:10] == 0).all()


def test_outliers_are_rejected_and_min_valid_enforced():
    z = _stack()
    truth = np.nanmedian(np.where(z > 1.0, z, np.nan), axis=0)
    d, cnt, sd = clip_mean(z, AverageParams(), 10)
    ok = d > 0
    assert ok.mean() > 0.99 * (290 / 300)  # almost all pixels with enough samples
    assert np.abs(d[ok] - truth[ok]).max() < 0.02  # 0.7 m outliers never pull the estimate
    few = z.copy()
    few[5:, 100] = 0.0  # only 5 samples left at pixel 100
    d2, cnt2, _ = clip_mean(few, AverageParams(), 10)
    assert d2[100] == 0 and cnt2[100] <= 5


def test_averaging_50_frames_beats_one_frame(world):
    world.load(sample_scene(SceneConfig(), 4))
    rig = SimRig(world, RigConfig(width=128, height=96, n_cameras=2), seed=2)
    cam = rig.cameras[0]
    clean = cam.clean_depth
    one = next(cam.frames(1)).depth
    view = average_source(cam, 50)
    assert view.n_frames == 50 and view.depth.shape == (96, 128)
    rng = (clean > 0) & (clean < 6.0)  # inside the working range (near max_range the samples are truncated)
    m1 = (one > 0) & rng
    m50 = (view.depth > 0) & rng
    both = m1 & m50
    e1 = np.sqrt(np.mean((one[both] - clean[both]) ** 2))
    e50 = np.sqrt(np.mean((view.depth[both] - clean[both]) ** 2))
    # 50 Gaussian samples: sqrt(50) ~ 7x in theory; clipping and 1 mm quantisation cost a little
    assert e1 / e50 > 4.5, (e1, e50)  # measured 5.1 here (median 33 samples kept per pixel)
    # averaging also fills dropouts: more valid pixels than one frame
    assert m50.sum() > m1.sum()


def test_view_averager_checks_frames():
    intr = Intrinsics.from_fov(8, 6, 60)
    acc = ViewAverager("cam0", intr, 3)
    rgb = np.zeros((6, 8, 3), np.uint8)
    d = np.ones((6, 8), np.float32)
    d[0, 0] = np.inf
    acc.add(RGBDFrame("cam0", 0.0, rgb, d))
    with pytest.raises(CameraError, match="cam0.*cam1"):
        acc.add(RGBDFrame("cam1", 0.0, rgb, d))
    with pytest.raises(CameraError, match="cam0"):
        acc.add(RGBDFrame("cam0", 0.0, rgb, np.ones((5, 8), np.float32)))
    v = acc.result()
    assert v.n_frames == 1 and v.depth[0, 0] == 0 and v.depth[1, 1] == pytest.approx(1.0)
    assert any("inf" in w and "cam0" in w for w in v.warnings)
    empty = ViewAverager("cam9", intr, 3).result()
    assert empty.n_frames == 0 and not (empty.depth > 0).any()
