"""Plain-torch networks of stage 1: the U-Net skeleton, the Transporter head and the robot crop.

Nothing here imports e2cnn: the equivariant model is built in :mod:`policy.equivariant` from e2cnn blocks
that plug into the same skeleton, and ``export()`` swaps them for the plain ``Conv2d/BatchNorm2d/ReLU``
blocks defined here, so inference needs torch alone.

Orientation channels (the one convention the rest of the code relies on)
-----------------------------------------------------------------------
The query is a crop of the scene around the robot's centre, **resampled in the robot frame**: crop column
``j`` runs along the robot's heading (forward = right), crop row ``i`` along its left side (left = up), so
the robot faces right in every crop whatever its yaw ``psi``. Output channel ``k`` correlates the key
features with the query features rotated counter-clockwise by ``theta_k = 2*pi*k/K``, i.e. with the robot
turned to heading ``theta_k`` in the world frame. So channel ``k`` scores base poses with **world yaw
theta_k** (the A_valid bins of :mod:`mapping.workspace`), which is the robot's current heading turned by
``theta_k - psi``. Consequence (tested): rotating the room (scene and robot pose) by 90 deg CCW rotates every
output map by ``np.rot90(., 1)`` and moves channel ``k`` to channel ``k + 2``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vbm.policy.stage1_spec import fft_size as _fft_size

N_GROUP = 8  # C8: the rotation group of the equivariant model; one regular field is N_GROUP channels


def channels(widths: list[int]) -> list[int]:
    """Plain channel counts of an equivariant U-Net's levels (N_GROUP per regular field), for its export."""
    return [N_GROUP * w for w in widths]


# ------------------------------------------------------------------------------------------ U-Net


def conv_block(cin: int, cout: int) -> nn.Sequential:
    """Conv3x3-BN-ReLU twice; the same layout (and state-dict keys) as an exported e2cnn block."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1),
        nn.BatchNorm2d(cout),
        nn.ReLU(),
        nn.Conv2d(cout, cout, 3, padding=1),
        nn.BatchNorm2d(cout),
        nn.ReLU(),
    )


class UNet(nn.Module):
    """A U-Net over given blocks: ``enc[i]`` at 1/2^i resolution, ``dec[i]`` fuses level i+1 into level i.

    Down: max pooling, up: bilinear (see :func:`_down`/:func:`_up`; both commute with 90 deg rotations and
    act pointwise on the channels, so they keep e2cnn regular fields equivariant). Even inputs must be
    divisible by 2^(levels-1); odd ones (the query crop) work at any size.
    """

    def __init__(self, enc: list[nn.Module], dec: list[nn.Module], head: nn.Module):
        super().__init__()
        if len(dec) != len(enc) - 1:
            raise ValueError("a U-Net needs one decoder block per encoder level but the deepest")
        self.enc = nn.ModuleList(enc)
        self.dec = nn.ModuleList(dec)
        self.head = head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        h = x
        for i, block in enumerate(self.enc):
            h = block(h if i == 0 else _down(h))
            skips.append(h)
        h = skips.pop()
        for i in reversed(range(len(self.dec))):
            skip = skips.pop()
            h = self.dec[i](torch.cat([_up(h, skip.shape[-2:]), skip], dim=1))
        return self.head(h)


def _down(h: torch.Tensor) -> torch.Tensor:
    """Halve: 2x2 max pool on even sizes; on odd sizes a 3x3 stride-2 pool centred on the even pixels
    (n -> (n+1)/2). Both commute with 90 deg rotations of a square map."""
    if h.shape[-1] % 2 == 0 and h.shape[-2] % 2 == 0:
        return F.max_pool2d(h, 2)
    return F.max_pool2d(h, 3, stride=2, padding=1)


def _up(h: torch.Tensor, size) -> torch.Tensor:
    """Back to ``size``: bilinear x2 (even target) or corner-aligned bilinear (odd target), the inverses of
    :func:`_down`'s grids."""
    if size[0] % 2 == 0 and size[1] % 2 == 0:
        return F.interpolate(h, scale_factor=2, mode="bilinear", align_corners=False)
    return F.interpolate(h, size=tuple(size), mode="bilinear", align_corners=True)


def plain_unet(cin: int, chans: list[int], cout: int) -> UNet:
    """Plain U-Net with ``chans[i]`` channels at level i (also the shape of an exported equivariant U-Net)."""
    enc = [conv_block(cin if i == 0 else chans[i - 1], c) for i, c in enumerate(chans)]
    dec = [conv_block(chans[i + 1] + chans[i], chans[i]) for i in range(len(chans) - 1)]
    return UNet(enc, dec, nn.Conv2d(chans[0], cout, 3, padding=1))


# ------------------------------------------------------------------------------------- rotations


def rot90(x: torch.Tensor, k: int) -> torch.Tensor:
    """``torch.rot90(x, k, dims=(-2, -1))`` (counter-clockwise as displayed) as flips and a transpose: the same
    values (a permutation), in ops that ONNX export knows (``aten::rot90`` has no ONNX form)."""
    k %= 4
    if k == 0:
        return x
    if k == 2:
        return x.flip(-2, -1)
    return x.flip(-1).transpose(-2, -1) if k == 1 else x.transpose(-2, -1).flip(-1)


def rotate(x: torch.Tensor, angle: float) -> torch.Tensor:
    """Rotate (..., C, n, n) maps counter-clockwise (as displayed, row 0 on top) by ``angle`` rad about the
    map centre, bilinear, zeros outside. Multiples of 90 deg are exact (``torch.rot90``)."""
    quarter = angle / (math.pi / 2)
    if abs(quarter - round(quarter)) < 1e-9:
        return rot90(x, int(round(quarter)))
    n_h, n_w = x.shape[-2:]
    c, s = math.cos(angle), math.sin(angle)
    # output pixel at (X, Y) (y up, normalised) samples the input at R(-angle) (X, Y); grid is (x right, y down)
    theta = torch.tensor([[c, -s, 0.0], [s, c, 0.0]], dtype=x.dtype, device=x.device)
    flat = x.reshape(-1, *x.shape[-3:])
    grid = F.affine_grid(theta.expand(flat.shape[0], 2, 3), list(flat.shape), align_corners=False)
    out = F.grid_sample(flat, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(x.shape)


def query_rotations(q: torch.Tensor, n_rot: int) -> torch.Tensor:
    """(B, C, n, n) -> (B, K, C, n, n): ``q`` rotated CCW by ``2*pi*k/K``.

    Built as ``rot90^(k // (K/4))`` of a few base rotations so that rotations by 90 deg relate channels
    exactly (channel k+K/4 == rot90(channel k)) even where the base rotation interpolates.
    """
    if n_rot % 4:
        out = [rotate(q, 2 * math.pi * k / n_rot) for k in range(n_rot)]
        return torch.stack(out, dim=1)
    per = n_rot // 4
    base = [rotate(q, 2 * math.pi * r / n_rot) for r in range(per)]
    out = [rot90(base[k % per], k // per) for k in range(n_rot)]
    return torch.stack(out, dim=1)


def disc_mask(n: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(n, n) 1 inside the inscribed disc, 0 outside (rotation-invariant support for the query)."""
    r = torch.arange(n, device=device, dtype=dtype) - (n - 1) / 2
    return ((r[:, None] ** 2 + r[None, :] ** 2) <= (n / 2) ** 2).to(dtype)


# ------------------------------------------------------------------------------------------- crop


def robot_crop(
    scene: torch.Tensor, robot: torch.Tensor, size: int, extent: tuple[float, float, float, float], pixel: float
) -> torch.Tensor:
    """Crop of ``size`` x ``size`` pixels around each robot, resampled in the robot frame (bilinear).

    Args:
        scene: (B, C, H, W) maps on a grid with bounds ``extent = (x_min, x_max, y_min, y_max)`` and cells of
            ``pixel`` m (row 0 at y_max, column 0 at x_min, as in mapping.workspace).
        robot: (B, 3) world poses (x, y, yaw).
    Returns:
        (B, C, size, size): column j is ``(j - (size-1)/2) * pixel`` m ahead of the robot, row i is
        ``((size-1)/2 - i) * pixel`` m to its left (so the robot faces right); zeros outside the map.
    """
    x_min, x_max, y_min, y_max = extent
    B, _, H, W = scene.shape
    dev, dt = scene.device, scene.dtype
    off = (torch.arange(size, device=dev, dtype=dt) - (size - 1) / 2) * pixel
    fwd = off[None, :].expand(size, size)  # by column
    left = -off[:, None].expand(size, size)  # by row
    robot = robot.to(dev, dt)
    c, s = torch.cos(robot[:, 2])[:, None, None], torch.sin(robot[:, 2])[:, None, None]
    x = robot[:, 0, None, None] + c * fwd - s * left
    y = robot[:, 1, None, None] + s * fwd + c * left
    gx = (x - x_min) / (x_max - x_min) * 2 - 1
    gy = (y_max - y) / (y_max - y_min) * 2 - 1
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(scene, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


# ------------------------------------------------------------------------------------- Transporter


class Transporter(nn.Module):
    """Key net Phi on the scene, query net Psi on the robot crop, dense correlation per orientation.

    ``forward(scene, query) -> (B, K, h, w)`` logits at the key's resolution; channel k = world yaw theta_k
    (see the module docstring). The key and query nets output ``dim`` scalar (rotation-invariant) channels,
    so rotating the query's feature map is all it takes to rotate the query.
    """

    def __init__(self, key: nn.Module, query: nn.Module, crop: int, n_rot: int = 8, refine: nn.Module | None = None):
        super().__init__()
        self.key, self.query = key, query
        self.crop, self.n_rot = crop, n_rot
        self.refine = refine  # optional full-resolution head, see :func:`refined`
        self.register_buffer("mask", disc_mask(crop), persistent=False)
        self.bias = nn.Parameter(torch.tensor(-4.0))  # sparse targets: start near p = 0.02

    def forward(self, scene: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        phi = self.key(scene)  # (B, C, h, w)
        psi = self.query(query) * self.mask  # (B, C, n, n)
        B, C, h, w = phi.shape
        kern = query_rotations(psi, self.n_rot)  # (B, K, C, n, n)
        kern = kern / math.sqrt(C * float(self.mask.sum()))
        return correlate(phi, kern) + self.bias


def correlate(phi: torch.Tensor, kern: torch.Tensor) -> torch.Tensor:
    """Dense cross-correlation, zero padded, 'same' size, summed over channels, via FFT.

    ``out[b, k, y, x] = sum_{c, i, j} kern[b, k, c, i, j] * phi[b, c, y + i - r, x + j - r]`` with
    ``r = n // 2`` (odd n): what ``F.conv2d(phi, kern[b], padding=r)`` gives per sample, at a cost nearly
    independent of the kernel size (large query crops are cheap).

    Args:
        phi: (B, C, h, w) key features. kern: (B, K, C, n, n) query features per orientation.
    Returns:
        (B, K, h, w).
    """
    B, C, h, w = phi.shape
    n = kern.shape[-1]
    r = n // 2
    ph, pw = _fft_size(h + n - 1), _fft_size(w + n - 1)
    fp = torch.fft.rfft2(phi, s=(ph, pw))  # (B, C, ph, pw/2+1)
    fk = torch.fft.rfft2(kern.flip(-2, -1), s=(ph, pw))  # convolution with the flipped kernel
    out = torch.fft.irfft2((fp.unsqueeze(1) * fk).sum(2), s=(ph, pw))
    return out[..., r : r + h, r : r + w]


def plain_refine(n_rot: int, cin: int, chans: int) -> nn.Sequential:
    """Full-resolution refinement head: (K upsampled logits + ``cin`` scene channels) -> K logit corrections.

    Conv3x3-BN-ReLU twice at ``chans`` channels, then a Conv3x3 to K (the layout of an exported
    :func:`policy.equivariant.equivariant_refine`).
    """
    return nn.Sequential(*conv_block(n_rot + cin, chans), nn.Conv2d(chans, n_rot, 3, padding=1))


def refined(model: nn.Module, logits: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
    """(B, K, H, W) upsampled logits + (B, C, H, W) full-resolution scene -> refined logits.

    The head adds a correction computed from both, so a model whose last layer is zero gives the coarse logits
    unchanged (how a refinement head starts). Models without a head return ``logits``.
    """
    head = getattr(model, "refine", None)
    if head is None:
        return logits
    return logits + head(torch.cat([logits, scene], dim=1))


class PlainStage1(nn.Module):
    """The ablation: a U-Net from the scene straight to K logit maps (same call signature)."""

    def __init__(self, net: nn.Module, refine: nn.Module | None = None):
        super().__init__()
        self.net = net
        self.refine = refine
        with torch.no_grad():  # the Transporter's prior (p = 0.02), so both start from the same answer
            net.head.bias.fill_(-4.0)

    def forward(self, scene: torch.Tensor, query: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(scene)


def n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
