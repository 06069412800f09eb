"""C8-equivariant U-Net blocks (e2cnn) for training, and their export to plain torch.

Imported only to build or train the equivariant model; inference loads the exported plain-torch weights
(:func:`policy.nets.plain_unet` shapes) and never imports e2cnn.

Field types: the input is ``cin`` trivial fields (RGB and height are scalars under rotation), level i has
``widths[i]`` regular fields of C8 (8 channels each), the output ``cout`` trivial fields (the features the
Transporter correlates; invariant channels, so rotating a feature map spatially rotates the features).
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from vbm.policy.nets import N_GROUP, UNet

warnings.filterwarnings("ignore", message="indexing with dtype torch.uint8", category=UserWarning)


def _gspace():
    from e2cnn import gspaces

    return gspaces.Rot2dOnR2(N_GROUP)


class EqBlock(nn.Module):
    """An e2cnn module on plain tensors (wraps/unwraps GeometricTensor) so it plugs into :class:`UNet`."""

    def __init__(self, module, in_type):
        super().__init__()
        self.module = module
        self.in_type = in_type

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from e2cnn import nn as enn

        return self.module(enn.GeometricTensor(x, self.in_type)).tensor

    def export(self) -> nn.Module:
        return self.module.export()


def _conv_bn_relu2(tin, tout) -> list:
    """Conv3x3-BN-ReLU twice (e2cnn modules; exports to :func:`policy.nets.conv_block`'s layout)."""
    from e2cnn import nn as enn

    return [
        enn.R2Conv(tin, tout, 3, padding=1),
        enn.InnerBatchNorm(tout),
        enn.ReLU(tout),
        enn.R2Conv(tout, tout, 3, padding=1),
        enn.InnerBatchNorm(tout),
        enn.ReLU(tout),
    ]


def _block(tin, tout):
    from e2cnn import nn as enn

    return EqBlock(enn.SequentialModule(*_conv_bn_relu2(tin, tout)), tin)


def equivariant_unet(cin: int, widths: list[int], cout: int) -> UNet:
    """Equivariant U-Net: ``cin`` trivial -> regular fields ``widths`` per level -> ``cout`` trivial."""
    from e2cnn import nn as enn

    g = _gspace()
    t_in = enn.FieldType(g, cin * [g.trivial_repr])
    t = [enn.FieldType(g, w * [g.regular_repr]) for w in widths]
    enc = [_block(t_in if i == 0 else t[i - 1], t[i]) for i in range(len(widths))]
    dec = [_block(t[i + 1] + t[i], t[i]) for i in range(len(widths) - 1)]  # cat([up, skip]) order
    head = EqBlock(enn.R2Conv(t[0], enn.FieldType(g, cout * [g.trivial_repr]), 3, padding=1), t[0])
    return UNet(enc, dec, head)


def equivariant_refine(n_rot: int, cin: int, fields: int) -> EqBlock:
    """C8-equivariant full-resolution refinement head (see :func:`policy.nets.refined`).

    Input: the K = 8 upsampled logit maps as one regular field (rotating the room by 45 deg moves channel k
    to k + 1, which is how C8 acts on a regular field) plus ``cin`` trivial scene channels; two
    Conv-BN-ReLU at ``fields`` regular fields; output one regular field (K corrections), last conv zero so
    training starts from the coarse logits.
    """
    from e2cnn import nn as enn

    if n_rot != N_GROUP:
        raise ValueError(f"the equivariant refinement head needs K = {N_GROUP} orientations, got {n_rot}")
    g = _gspace()
    t_in = enn.FieldType(g, [g.regular_repr] + cin * [g.trivial_repr])
    t_mid = enn.FieldType(g, fields * [g.regular_repr])
    t_out = enn.FieldType(g, [g.regular_repr])
    last = enn.R2Conv(t_mid, t_out, 3, padding=1)
    with torch.no_grad():
        last.weights.zero_()
        if last.bias is not None:
            last.bias.zero_()
    return EqBlock(enn.SequentialModule(*_conv_bn_relu2(t_in, t_mid), last), t_in)


def export_unet(net: UNet) -> UNet:
    """Plain-torch copy of an equivariant U-Net (eval-mode numerics; same state-dict layout as plain_unet)."""
    was = net.training
    net.eval()
    with torch.no_grad():
        enc = [b.export() for b in net.enc]
        dec = [b.export() for b in net.dec]
        head = net.head.export()
    net.train(was)
    out = UNet(enc, dec, head)
    out.eval()
    return out


def export_head(head: EqBlock) -> nn.Module:
    """Plain-torch copy (eval mode) of an equivariant refinement head."""
    was = head.training
    head.eval()
    with torch.no_grad():
        out = head.export()
    head.train(was)
    return out.eval()
