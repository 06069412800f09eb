"""Stage 1 model: export == training model, C8 equivariance, bad input."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.model import Stage1Config, Stage1Error, Stage1Policy, build_exported, forward_full
from vbm.policy.nets import n_params, query_rotations, rotate
from vbm.train.model import build, export_model, save_checkpoint

TINY = dict(widths=[2, 2, 3, 3], dim=3, crop=9, downsample=2)


def _trained(cfg, steps=2, seed=0):
    """A model whose BN statistics and weights moved away from their initial values."""
    torch.manual_seed(seed)
    m = build(cfg)
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    scene, robot = _inputs(2, seed)
    for _ in range(steps):
        out = forward_full(m, scene, robot, cfg)
        loss = (torch.sigmoid(out) - 0.3).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return m.eval()


def _inputs(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    scene = torch.rand(b, 4, 160, 160, generator=g)
    robot = torch.tensor([[0.3, -0.7, 0.4], [-1.1, 1.3, 2.9], [1.7, 0.2, -1.0]][:b])
    return scene, robot


def _rot90_pose(robot):
    return torch.stack([-robot[:, 1], robot[:, 0], robot[:, 2] + math.pi / 2], dim=1)


def test_rotate_is_ccw_and_composes():
    x = torch.zeros(1, 1, 9, 9)
    x[0, 0, 4, 7] = 1.0  # right of centre
    assert torch.equal(rotate(x, math.pi / 2), torch.rot90(x, 1, dims=(-2, -1)))
    assert torch.rot90(x, 1, dims=(-2, -1))[0, 0, 1, 4] == 1  # -> above centre (CCW as displayed)
    r = rotate(rotate(x, math.pi / 4), math.pi / 4)
    assert r[0, 0].argmax() == torch.rot90(x, 1, dims=(-2, -1))[0, 0].argmax()
    q = torch.randn(2, 3, 9, 9)
    rots = query_rotations(q, 8)
    for k in range(8):  # channel k+2 is exactly rot90 of channel k
        assert torch.equal(rots[:, (k + 2) % 8], torch.rot90(rots[:, k], 1, dims=(-2, -1)))


@pytest.mark.parametrize(("downsample", "refine"), [(1, 0), (2, 0), (2, 1)])
def test_export_equals_training_model(downsample, refine):
    cfg = Stage1Config(**{**TINY, "downsample": downsample, "refine": refine})
    m = _trained(cfg)
    ex = export_model(m, cfg)
    assert not any("e2cnn" in type(mod).__module__ for mod in ex.modules())
    scene, robot = _inputs(3, seed=1)
    with torch.no_grad():
        a = forward_full(m, scene, robot, cfg)
        b = forward_full(ex, scene, robot, cfg)
    assert a.shape == (3, 8, 160, 160)
    assert a.std() > 1e-3  # a non-trivial output
    assert (a - b).abs().max() < 1e-4
    if refine:  # the trained head moved away from its zero start, and the BN-folded policy gives the same
        assert ex.refine(torch.cat([b, scene], 1)).abs().max() > 1e-3
        with torch.no_grad():
            c = forward_full(Stage1Policy(export_model(m, cfg), cfg).model, scene, robot, cfg)
        assert (a - c).abs().max() < 1e-4


@pytest.mark.parametrize(("downsample", "refine"), [(1, 0), (2, 0), (2, 1)])
def test_rot90_rotates_maps_and_shifts_channels_by_two(downsample, refine):
    cfg = Stage1Config(**{**TINY, "downsample": downsample, "refine": refine})
    m = _trained(cfg)
    ex = export_model(m, cfg)
    scene, robot = _inputs(3, seed=2)
    with torch.no_grad():
        for net in (m, ex):
            a = forward_full(net, scene, robot, cfg)
            b = forward_full(net, torch.rot90(scene, 1, dims=(-2, -1)), _rot90_pose(robot), cfg)
            expect = torch.rot90(torch.roll(a, 2, dims=1), 1, dims=(-2, -1))
            assert (b - expect).abs().max() < 1e-4, (b - expect).abs().max()
            assert (b - torch.rot90(a, 1, dims=(-2, -1))).abs().max() > 1e-3  # the shift is really needed


def _smooth_scene():
    """A room-like scene: table, cube, boxes with soft edges (so a 45 deg resampling is accurate)."""
    ws = DEFAULT_WORKSPACE
    xy = torch.from_numpy(ws.cell_centres()).float()
    x, y = xy[..., 0], xy[..., 1]

    def box(cx, cy, hx, hy, a):
        c, s = math.cos(a), math.sin(a)
        u, v = (x - cx) * c + (y - cy) * s, -(x - cx) * s + (y - cy) * c
        return torch.sigmoid((hx - u.abs()) / 0.04) * torch.sigmoid((hy - v.abs()) / 0.04)

    table = box(0.3, 0.2, 0.8, 0.4, 0.3)
    cube = box(0.45, 0.25, 0.1, 0.1, 0.3)
    obs = box(-1.2, -0.9, 0.3, 0.2, -0.6)
    rgb = torch.stack([0.3 * table + 0.6 * cube, 0.2 * table + 0.9 * cube, 0.5 * obs, 0 * x], 0)
    rgb[3] = 0.3 * table + 0.05 * cube + 0.4 * obs
    return rgb[None]


def test_rot45_equivariance_error_small_against_plain_unet():
    torch.manual_seed(0)
    cfg_e = Stage1Config(widths=[2, 2, 4, 4], dim=4, crop=15, downsample=2)
    eq_train = build(cfg_e)
    eq = export_model(eq_train, cfg_e)
    # a plain U-Net with about the same number of (learnable) parameters
    cfg_u = Stage1Config(arch="unet", widths=[4, 8, 12, 16], downsample=2)
    un = export_model(build(cfg_u), cfg_u)
    with torch.no_grad():  # a constant output offset is trivially equivariant: compare without it (as for eq)
        un.net.head.bias.zero_()
    assert 0.8 < n_params(un) / n_params(eq_train) < 1.25
    scene = _smooth_scene()
    robot = torch.tensor([[-1.0, 0.8, 0.7]])
    a45 = math.pi / 4
    scene_r = rotate(scene, a45)
    c, s = math.cos(a45), math.sin(a45)
    robot_r = torch.tensor([[c * robot[0, 0] - s * robot[0, 1], s * robot[0, 0] + c * robot[0, 1], robot[0, 2] + a45]])
    inside = torch.from_numpy(np.hypot(*np.meshgrid(np.arange(160) - 79.5, np.arange(160) - 79.5)) < 60)

    def rel_err(net, cfg):
        with torch.no_grad():
            a = forward_full(net, scene, robot, cfg)
            b = forward_full(net, scene_r, robot_r, cfg)
        bias = float(getattr(net, "bias", torch.zeros(())).detach())
        a, b = a - bias, b - bias
        expect = rotate(torch.roll(a, 1, dims=1), a45)
        return float(((b - expect)[..., inside]).norm() / (expect[..., inside]).norm())

    e_eq, e_un = rel_err(eq, cfg_e), rel_err(un, cfg_u)
    print(f"45 deg relative error: equivariant {e_eq:.3f}, plain U-Net {e_un:.3f}")
    assert e_eq < 0.5 * e_un, (e_eq, e_un)


# ------------------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    cfg = Stage1Config(**TINY)
    path = tmp_path_factory.mktemp("ck") / "eq.pt"
    save_checkpoint(path, cfg, _trained(cfg))
    return path


def _ortho():
    ws = DEFAULT_WORKSPACE
    rng = np.random.default_rng(0)
    return OrthoMap(rng.integers(0, 255, (*ws.shape, 3), dtype=np.uint8), rng.random(ws.shape, dtype=np.float32))


def test_policy_predicts_world_poses(tiny_ckpt):
    pol = Stage1Policy.load(tiny_ckpt)
    prob = pol.predict(_ortho(), (0.2, -0.3, 1.0))
    # the BN-folded inference model gives what the exported model gives
    cfg = pol.cfg
    ex = build_exported(cfg)
    ex.load_state_dict(torch.load(tiny_ckpt, weights_only=False)["exported"])
    from vbm.policy.model import scene_tensor

    om = _ortho()
    scene = scene_tensor(om.rgb[None], om.height[None], cfg.workspace)
    with torch.no_grad():
        ref = torch.sigmoid(forward_full(ex.eval(), scene, torch.tensor([[0.2, -0.3, 1.0]]), cfg))[0].numpy()
    assert np.abs(prob - ref).max() < 1e-5
    assert prob.shape == (8, 160, 160) and prob.dtype == np.float32
    assert 0 <= prob.min() and prob.max() <= 1
    thr = float(np.quantile(prob, 0.999))
    poses, score = pol.propose(_ortho(), (0.2, -0.3, 1.0), threshold=thr)
    assert poses.shape[1] == 3 and len(poses) == len(score) > 0
    assert np.all(np.diff(score) <= 0)
    k, v, u = np.unravel_index(prob.argmax(), prob.shape)
    np.testing.assert_allclose(poses[0], DEFAULT_WORKSPACE.index_to_pose(np.array([k, v, u])))


def test_inference_does_not_import_e2cnn(tiny_ckpt):
    code = (
        "import sys, numpy as np; from vbm.policy.model import Stage1Policy; from vbm.mapping.orthomap import OrthoMap;"
        f"p = Stage1Policy.load({str(tiny_ckpt)!r});"
        "p.predict(OrthoMap(np.zeros((160, 160, 3), np.uint8), np.zeros((160, 160), np.float32)), (0, 0, 0));"
        "assert 'e2cnn' not in sys.modules, 'e2cnn imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_bad_maps_and_poses(tiny_ckpt):
    pol = Stage1Policy.load(tiny_ckpt)
    ws_small = Workspace(x_min=-1.2, x_max=1.2, y_min=-1.2, y_max=1.2)
    small = OrthoMap(np.zeros((80, 80, 3), np.uint8), np.zeros((80, 80), np.float32), workspace=ws_small)
    with pytest.raises(Stage1Error, match=r"rgb must be .*\(160, 160, 3\).*80, 80, 3\)"):
        pol.predict(small, (0, 0, 0))
    h = np.zeros((1, 160, 160), np.float32)
    h[0, 3, 4] = np.nan
    with pytest.raises(Stage1Error, match="NaN"):
        pol.predict_batch(np.zeros((1, 160, 160, 3), np.uint8), h, np.zeros((1, 3)))
    with pytest.raises(Stage1Error, match="outside the workspace"):
        pol.predict(_ortho(), (3.0, 0.0, 0.0))
    with pytest.raises(Stage1Error, match="finite"):
        pol.predict(_ortho(), (np.nan, 0.0, 0.0))
    with pytest.raises(Stage1Error, match="OrthoMap"):
        pol.predict(np.zeros((160, 160, 4)), (0, 0, 0))


def test_wrong_checkpoint_names_both(tiny_ckpt, tmp_path):
    with pytest.raises(Stage1Error, match=r"architecture 'equivariant' but 'unet'"):
        Stage1Policy.load(tiny_ckpt, arch="unet")
    other = Workspace(pixel=0.06)
    with pytest.raises(Stage1Error, match=r"160x160 @ 0.03 m.*80x80 @ 0.06 m"):
        Stage1Policy.load(tiny_ckpt, workspace=other)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(Stage1Error, match="not a stage-1 checkpoint"):
        Stage1Policy.load(junk)
    with pytest.raises(FileNotFoundError):
        Stage1Policy.load(tmp_path / "missing.pt")


def test_config_validation():
    with pytest.raises(ValueError, match="odd"):
        Stage1Config(crop=10)
    with pytest.raises(ValueError, match="arch"):
        Stage1Config(arch="resnet")
    with pytest.raises(ValueError, match="divisible"):
        Stage1Config(widths=[1, 1, 1, 1, 1, 1, 1], downsample=2).model_shape()


def test_fft_correlation_equals_direct_conv():
    from vbm.policy.nets import correlate

    g = torch.Generator().manual_seed(3)
    phi, kern = torch.randn(2, 3, 20, 24, generator=g), torch.randn(2, 4, 3, 7, 7, generator=g)
    out = correlate(phi, kern)
    ref = torch.stack([torch.nn.functional.conv2d(phi[b : b + 1], kern[b], padding=3)[0] for b in range(2)])
    assert out.shape == (2, 4, 20, 24)
    assert (out - ref).abs().max() < 1e-4
