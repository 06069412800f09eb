"""Slim a training checkpoint to what inference needs: ``python -m vbm.train.ship TRAIN.pt SHIPPED.pt``.

Keeps the config, the exported plain-torch weights and the training record (data, epochs, time, command,
loss history, and ``init``: the record of the checkpoint it was started from); drops the e2cnn training
weights and the optimiser.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from vbm.policy.model import read_checkpoint

KEEP = ("format", "config", "exported", "train", "history", "command", "init")


def ship(src: Path, dst: Path) -> dict:
    data = read_checkpoint(src)
    slim = {k: data[k] for k in KEEP if k in data}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(slim, dst)
    return slim


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m vbm.train.ship TRAIN.pt SHIPPED.pt", file=sys.stderr)
        raise SystemExit(2)
    ship(Path(argv[0]), Path(argv[1]))
    print(f"wrote {argv[1]} ({Path(argv[1]).stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
