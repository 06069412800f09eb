"""A narrower stage 1 cut from a shipped one, to fine-tune: ``python -m vbm.train.prune``.

The planner's time goes mostly to stage 1's convolutions (BENCHMARKS.md), whose cost grows with the square of
the U-Nets' widths. This keeps, in every block of the key and query U-Nets, the regular C8 fields (8 channels
each) whose batch norm scales them most (``|gamma|``), ``--keep`` of them (at least one), and drops the rest: the
filters between the kept fields are sub-blocks of the equivariant filter, so the cut model is still exactly
equivariant (:mod:`vbm.train.unship` recovers its e2cnn coefficients with a re-export error of about 1e-7). The
refinement head, the correlation's scale and the bias are kept whole. The cut model is a worse one: fine-tune it
(README.md, "A faster stage 1").

    python -m vbm.train.prune policy/models/stage1_families.pt out/half.pt --keep 0.5
    python -m vbm.train.unship out/half.pt out/half_train.pt
    vbm-train stage1 --init out/half_train.pt --widths 1,2,4,8 ...     # the cut widths
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from vbm.policy.model import Stage1Config, Stage1Error, read_checkpoint

FIELD = 8  # channels of a regular C8 field
NETS = ("key", "query")
BN_KEYS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def cut_widths(widths: list[int], keep: float) -> list[int]:
    """The fields kept per level: ``round(w * keep)``, at least 1."""
    return [max(1, int(round(w * keep))) for w in widths]


def _channels(fields: list[int]) -> torch.Tensor:
    return torch.cat([torch.arange(FIELD * f, FIELD * f + FIELD) for f in fields])


def _strongest(sd: dict, bn: str, k: int) -> torch.Tensor:
    """The channels of the ``k`` fields whose batch norm ``bn`` has the largest mean ``|gamma|`` (in order)."""
    g = sd[f"{bn}.weight"].abs().reshape(-1, FIELD).mean(dim=1)
    return _channels(sorted(torch.argsort(g, descending=True)[:k].tolist()))


def _block(sd: dict, out: dict, name: str, k: int, inp: torch.Tensor | None) -> torch.Tensor:
    """Cut one Conv-BN-ReLU-Conv-BN-ReLU block ``name`` to ``k`` fields at both convolutions, its input to the
    channels ``inp`` (None: all); returns the channels it keeps at its output."""
    mid, last = _strongest(sd, f"{name}.1", k), _strongest(sd, f"{name}.4", k)
    for conv, bn, o, i in ((".0", ".1", mid, inp), (".3", ".4", last, mid)):
        w = sd[f"{name}{conv}.weight"][o]
        out[f"{name}{conv}.weight"] = (w if i is None else w[:, i]).clone()
        out[f"{name}{conv}.bias"] = sd[f"{name}{conv}.bias"][o].clone()
        for key in BN_KEYS:
            v = sd[f"{name}{bn}.{key}"]
            out[f"{name}{bn}.{key}"] = v.clone() if key == "num_batches_tracked" else v[o].clone()
    return last


def prune_state(sd: dict, widths: list[int], new: list[int]) -> dict:
    """The exported (plain-torch) state dict ``sd`` of an equivariant model of ``widths`` cut to ``new`` fields
    per level (each <= its old width). Per U-Net: ``enc.l`` takes the kept channels of ``enc.l-1``; ``dec.l``
    takes ``[up(h), skip]`` (the order of :class:`vbm.policy.nets.UNet`): the kept channels of the level below
    (``enc.L-1`` or ``dec.l+1``) and of ``enc.l``; the head takes those of ``dec.0``."""
    if len(new) != len(widths) or any(n < 1 or n > w for n, w in zip(new, widths, strict=True)):
        raise Stage1Error(f"cannot cut widths {widths} to {new}")
    out = {k: v.clone() for k, v in sd.items() if k.split(".")[0] not in NETS}
    levels = len(widths)
    for net in NETS:
        skips, inp = [], None
        for lv in range(levels):
            inp = _block(sd, out, f"{net}.enc.{lv}", new[lv], inp)
            skips.append(inp)
        h, h_width = skips[-1], widths[-1] * FIELD
        for lv in reversed(range(levels - 1)):
            h = _block(sd, out, f"{net}.dec.{lv}", new[lv], torch.cat([h, h_width + skips[lv]]))
            h_width = widths[lv] * FIELD
        out[f"{net}.head.weight"] = sd[f"{net}.head.weight"][:, h].clone()
        out[f"{net}.head.bias"] = sd[f"{net}.head.bias"].clone()
    return out


def prune(src: Path, keep: float, dst: Path | None = None) -> dict:
    """-> a shipped checkpoint (the fields of ``src``) with its key and query U-Nets cut to ``keep`` of their
    fields (:func:`cut_widths`, :func:`prune_state`).

    Raises:
        Stage1Error: not a shipped equivariant checkpoint, or ``keep`` not in (0, 1].
    """
    if not 0.0 < keep <= 1.0:
        raise Stage1Error(f"--keep must be in (0, 1], got {keep}")
    ck = read_checkpoint(src)
    cfg = Stage1Config(**ck["config"])
    if cfg.arch != "equivariant" or "exported" not in ck:
        raise Stage1Error(f"{src}: need a shipped equivariant model, got {cfg.arch}")
    new = cut_widths(cfg.widths, keep)
    out = dict(ck)
    out["exported"] = prune_state(ck["exported"], cfg.widths, new)
    out["config"] = cfg.model_copy(update={"widths": new}).model_dump(mode="json")
    n_old = sum(v.numel() for v in ck["exported"].values())
    out["pruned_from"] = {"checkpoint": str(src), "widths": cfg.widths, "keep": keep, "exported_weights": n_old}
    out["command"] = f"python -m vbm.train.prune {src} {dst or 'OUT.pt'} --keep {keep}"
    out["train"], out["history"] = None, None  # nothing trained this state: its training is the source's (init)
    out["init"] = {"checkpoint": str(src), **{k: ck.get(k) for k in ("command", "train", "init")}}
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="python -m vbm.train.prune",
        description="Cut a shipped equivariant stage 1 to fewer fields per level (then unship and fine-tune).",
        epilog="example: python -m vbm.train.prune policy/models/stage1_families.pt out/half.pt --keep 0.5",
    )
    ap.add_argument("src", type=Path, help="a shipped equivariant stage-1 checkpoint")
    ap.add_argument("dst", type=Path, help="where to write the cut model (a shipped checkpoint)")
    ap.add_argument("--keep", type=float, default=0.5, help="share of the fields kept per level (default 0.5)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    a = ap.parse_args(argv)
    try:
        data = prune(a.src, a.keep, a.dst)
    except (Stage1Error, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    a.dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(data, a.dst)
    n_old = data["pruned_from"]["exported_weights"]
    n_new = sum(v.numel() for v in data["exported"].values())
    res = {"out": str(a.dst), **data["pruned_from"], "cut_widths": data["config"]["widths"]}
    res.update(exported_weights=n_new, exported_weights_before=n_old)
    if a.json:
        print(json.dumps(res))
    else:
        print(f"wrote {a.dst}: widths {res['widths']} -> {res['cut_widths']}, exported weights {n_old} -> {n_new}")


if __name__ == "__main__":
    main()
