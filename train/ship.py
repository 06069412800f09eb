"""Slim a training checkpoint to what inference needs, stamped with its robot:
``python -m vbm.train.ship TRAIN.pt SHIPPED.pt [--robot NAME|YAML]``.

Stage 1: keeps the config, the exported plain-torch weights, the training record (data, epochs, time, command,
loss history, and ``init``: the record of the checkpoint it was started from) and the robot it was trained for;
drops the e2cnn training weights and the optimiser. Stage 2 (a GNN checkpoint): keeps it whole.

The robot stamp (:func:`vbm.policy.model_robot.robot_stamp`): a checkpoint that carries one keeps it (``--robot``
naming another is refused: the weights were trained for that robot); one without a stamp (made before models
carried their robot) gets ``--robot``'s (default: the preset, ``husky_panda``, which every such model was trained
for). The weights are copied unchanged; re-export the ONNX files afterwards (``python -m vbm.train.export_onnx``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from vbm.common.robot_description import DEFAULT_ROBOT, RobotDescriptionError, load_description
from vbm.policy.gnn import CHECKPOINT_KIND
from vbm.policy.model import read_checkpoint
from vbm.policy.model_robot import robot_stamp

KEEP = ("format", "config", "exported", "train", "history", "command", "init", "robot")
USAGE = "usage: python -m vbm.train.ship TRAIN.pt SHIPPED.pt [--robot NAME|YAML]"


def _stamped(old: dict | None, robot: str | None, src: Path) -> dict:
    """The stamp to ship: the checkpoint's own, or ``robot``'s for one without."""
    if isinstance(old, dict) and "hash" in old:
        if robot is not None and load_description(robot).hash != old["hash"]:
            raise ValueError(
                f"--robot: {src} was trained for robot {old.get('name')} ({old['hash']}), not {robot}; "
                "a stamp does not change what the weights learnt"
            )
        return old
    return robot_stamp(load_description(robot or DEFAULT_ROBOT))


def ship(src: Path, dst: Path, robot: str | None = None) -> dict:
    """Write the shipped form of checkpoint ``src`` (stage 1 or the GNN) to ``dst``; returns what was written."""
    src = Path(src)
    raw = torch.load(src, map_location="cpu", weights_only=False) if src.exists() else None
    if isinstance(raw, dict) and raw.get("kind") == CHECKPOINT_KIND:
        slim = {**raw, "meta": {**raw["meta"], "robot": _stamped(raw["meta"].get("robot"), robot, src)}}
    else:
        data = read_checkpoint(src)
        slim = {k: data[k] for k in KEEP if k in data}
        slim["robot"] = _stamped(data.get("robot"), robot, src)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(slim, tmp)
    tmp.replace(dst)
    return slim


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    robot = None
    if "--robot" in argv:
        i = argv.index("--robot")
        if i + 1 >= len(argv):
            print(f"{USAGE}\nerror: --robot needs a value", file=sys.stderr)
            raise SystemExit(2)
        robot = argv[i + 1]
        del argv[i : i + 2]
    if len(argv) != 2 or argv[0] in ("-h", "--help"):
        print(USAGE, file=sys.stderr)
        raise SystemExit(0 if argv[:1] in (["-h"], ["--help"]) else 2)
    try:
        out = ship(Path(argv[0]), Path(argv[1]), robot)
    except (ValueError, FileNotFoundError, RobotDescriptionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    stamp = out.get("robot") or out["meta"]["robot"]
    print(f"wrote {argv[1]} ({Path(argv[1]).stat().st_size / 1e6:.2f} MB), robot {stamp['name']} ({stamp['hash']})")


if __name__ == "__main__":
    main()
