"""A training state recovered from a shipped stage-1 model, to fine-tune it: ``python -m vbm.train.unship``.

A shipped checkpoint (:mod:`vbm.train.ship`) keeps only the exported plain-torch weights: every e2cnn
``R2Conv`` expanded into an ordinary filter, every ``InnerBatchNorm`` as a BatchNorm over the fields'
channels. The expansion is linear in the conv's basis coefficients, so the coefficients are the least-squares
solution of ``expand(w) = filter`` (conjugate gradients on the normal equations, with autograd for the
transpose); the batch norms' per-field statistics are the per-channel ones of any channel of the field. The
result is checked: exported again, it must reproduce the shipped weights (``max_error``).

    python -m vbm.train.unship policy/models/stage1_equivariant.pt out/stage1_from_shipped.pt
    vbm-train stage1 --init out/stage1_from_shipped.pt ...     # the same architecture, fine-tuned
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from vbm.policy.model import Stage1Config, Stage1Error, read_checkpoint
from vbm.train.model import build, export_model

_CACHED = (".filter", ".expanded_bias")


def _solve(expand, w0: torch.Tensor, target: torch.Tensor, iters: int = 500, tol: float = 1e-12) -> torch.Tensor:
    """Least squares ``min |expand(w) - target|^2`` for a linear ``expand`` (CG on the normal equations)."""

    def A(w):
        return expand(w).reshape(-1)

    def At(v):
        with torch.enable_grad():
            w = torch.zeros_like(w0, requires_grad=True)
            (g,) = torch.autograd.grad(A(w), w, v)
        return g

    b = At(target.reshape(-1).to(w0.dtype))
    x = torch.zeros_like(w0)
    r = b.clone()
    p = r.clone()
    rs = r @ r
    for _ in range(iters):
        Ap = At(A(p).detach())
        alpha = rs / (p @ Ap)
        x = x + alpha * p
        r = r - alpha * Ap
        rs_new = r @ r
        if rs_new <= tol * (b @ b):
            break
        p = r + (rs_new / rs) * p
        rs = rs_new
    return x.detach()


def _exported_name(path: str) -> str:
    """The exported module path of a training module (EqBlock -> its module's export, SequentialModule ->
    nn.Sequential)."""
    return path.replace(".module.", ".").removesuffix(".module")


def unship(src: Path) -> tuple[dict, float]:
    """-> (a training checkpoint's fields: config, train_state, train, ...; the largest absolute difference of
    its re-export against the shipped weights).

    Raises:
        Stage1Error: not an equivariant shipped checkpoint, or the recovery does not reproduce it.
    """
    from e2cnn import nn as enn

    ck = read_checkpoint(src)
    cfg = Stage1Config(**ck["config"])
    if cfg.arch != "equivariant" or "exported" not in ck:
        raise Stage1Error(f"{src}: need a shipped equivariant model, got {cfg.arch}")
    shipped = ck["exported"]
    model = build(cfg).double()  # the least squares in double precision
    model.train()
    with torch.no_grad():
        for path, mod in model.named_modules():
            name = _exported_name(path)
            if isinstance(mod, enn.R2Conv):
                W = shipped[f"{name}.weight"].double()

                def expand(w, mod=mod):
                    return mod.basisexpansion(w)

                mod.weights.copy_(_solve(expand, mod.weights.detach(), W))
                if mod.bias is not None:
                    E = mod.bias_expansion.double()  # (channels, fields)
                    sol = torch.linalg.lstsq(E, shipped[f"{name}.bias"].double()[:, None]).solution[:, 0]
                    mod.bias.copy_(sol)
            elif isinstance(mod, enn.InnerBatchNorm):
                for attr in dir(mod):
                    if not attr.startswith("batch_norm_"):
                        continue
                    bn = getattr(mod, attr)
                    n = bn.num_features
                    for key in ("weight", "bias", "running_mean", "running_var"):
                        v = shipped[f"{name}.{key}"].double().reshape(n, -1)
                        getattr(bn, key).copy_(v[:, 0])
                    bn.num_batches_tracked.copy_(shipped[f"{name}.num_batches_tracked"])
        if "bias" in shipped and hasattr(model, "bias"):
            model.bias.copy_(shipped["bias"])
    model.float()
    again = export_model(model, cfg).state_dict()
    err = max(float((again[k].double() - shipped[k].double()).abs().max()) for k in shipped if k in again)
    missing = [k for k in shipped if k not in again]
    if missing or err > 1e-4:
        raise Stage1Error(
            f"{src}: recovery does not reproduce the shipped weights (max error {err:.2e}, missing {missing[:3]})"
        )
    state = {k: v for k, v in model.state_dict().items() if not k.endswith(_CACHED)}
    out = {
        "format": ck.get("format"),
        "config": ck["config"],
        "train_state": state,
        "exported": shipped,
        "train": ck.get("train"),
        "history": ck.get("history"),
        "command": ck.get("command"),
        "init": ck.get("init"),
        "robot": ck.get("robot"),  # the robot it was trained for (vbm.policy.model_robot)
        "unshipped_from": str(src),
    }
    return out, err


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv in (["-h"], ["--help"]):
        print(__doc__)
        return
    if len(argv) != 2:
        print("usage: python -m vbm.train.unship SHIPPED.pt TRAIN.pt", file=sys.stderr)
        raise SystemExit(2)
    try:
        data, err = unship(Path(argv[0]))
    except (Stage1Error, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    Path(argv[1]).parent.mkdir(parents=True, exist_ok=True)
    torch.save(data, argv[1])
    print(f"wrote {argv[1]}: training state recovered, re-export max error {err:.2e}")


if __name__ == "__main__":
    main()
