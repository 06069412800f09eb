"""The shipped models as ONNX graphs for ONNX Runtime: ``python -m vbm.train.export_onnx``.

Without arguments it exports the shipped checkpoints (``policy/models/stage1_equivariant.pt`` and
``policy/models/stage2_gnn.pt``) beside themselves; ``--stage1 CKPT`` / ``--stage2 CKPT`` export others (a
shipped stage-1 checkpoint: :mod:`vbm.train.ship`), ``--no-stage1`` / ``--no-stage2`` skip one. The parts and
what runs between them are :mod:`vbm.policy.runtime`'s (module doc); after writing them it runs them on
ONNX Runtime against torch on ``--check`` fixed-seed random inputs and refuses (exit 1, files removed) when
the largest difference exceeds ``--tol``. So the order after training is train -> ship -> export:

    python -m vbm.train.ship out/stage1_look2.pt policy/models/stage1_equivariant.pt
    python -m vbm.train.export_onnx

Each file's ONNX metadata holds the model's config, the SHA-256 of its checkpoint (the planner refuses a stale
export), this command, the torch and ONNX versions and the differences measured here. Needs torch, and the
``onnx`` package to write the metadata (the ``train`` extra); the planner needs only ``onnxruntime``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vbm.policy.gnn import DenseStage2, load_checkpoint
from vbm.policy.model import Stage1Policy, model_inputs, refined, upsample
from vbm.policy.nets import PlainStage1, query_rotations
from vbm.policy.runtime import (
    SHIPPED_STAGE2,
    STAGE1_PARTS,
    STAGE2_PARTS,
    OnnxStage1,
    OnnxStage2,
    export_path,
    file_sha256,
)
from vbm.policy.stage1_spec import SHIPPED

OPSET = 20  # AffineGrid (the query's 45 deg rotation) is opset 20
TOL_STAGE1 = 1e-4  # largest |p_onnx - p_torch| accepted on stage 1's [0, 1] maps (a broken export is off by > 1e-2)
TOL_STAGE2 = 1e-4  # ... on the GNN's scene embedding and its likelihoods


# ------------------------------------------------------------------------------------------------- parts


class Stage1Nets(nn.Module):
    """(B, 4, H, W) full-resolution scene, (B, 3) robot poses -> what runs before the correlation: the key
    features ``phi`` and the flipped, scaled query features per orientation ``kern`` (Transporter), or the
    coarse ``logits`` (U-Net). The same ops as :class:`vbm.policy.nets.Transporter`'s forward up to
    :func:`vbm.policy.nets.correlate`'s FFTs."""

    def __init__(self, policy: Stage1Policy):
        super().__init__()
        self.model, self.cfg = policy.model, policy.cfg

    def forward(self, scene: torch.Tensor, robot: torch.Tensor):
        s, q = model_inputs(scene, robot, self.cfg)
        m = self.model
        if isinstance(m, PlainStage1):
            return m(s, q)
        phi = m.key(s)
        psi = m.query(q) * m.mask
        kern = query_rotations(psi, m.n_rot) / math.sqrt(phi.shape[1] * float(m.mask.sum()))
        return phi, kern.flip(-2, -1)


class Stage1Head(nn.Module):
    """(B, K, h, w) coarse correlation (or a U-Net's logits), (B, 4, H, W) scene -> (B, K, H, W) in [0, 1]: the
    bias (Transporter), the upsampling, the refinement head and the sigmoid."""

    def __init__(self, policy: Stage1Policy):
        super().__init__()
        self.model, self.cfg = policy.model, policy.cfg
        self.add_bias = not isinstance(policy.model, PlainStage1)

    def forward(self, coarse: torch.Tensor, scene: torch.Tensor) -> torch.Tensor:
        if self.add_bias:
            coarse = coarse + self.model.bias
        return torch.sigmoid(refined(self.model, upsample(coarse, self.cfg), scene))


class Stage2Embed(nn.Module):
    """(1, 2, H, W) image features -> (64,) the scene embedding mu(d)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net.embed(image)


# ----------------------------------------------------------------------------------------------- writing


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str], dynamic: dict):
    import warnings

    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on shape-dependent Python branches (fixed grid)
        torch.onnx.export(
            module.eval(),
            args,
            str(path),
            dynamo=False,
            opset_version=OPSET,
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=dynamic,
            do_constant_folding=True,
        )


def _stamp(path: Path, props: dict) -> None:
    """Write ``props`` (str -> str) into the ONNX file's metadata."""
    import onnx

    model = onnx.load(str(path))
    del model.metadata_props[:]
    for k, v in props.items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))


def _common(ckpt: Path, kind: str, part: str, command: str) -> dict:
    import onnx
    import onnxruntime

    return {
        "vbm.kind": f"{kind}.{part}",
        "vbm.source": ckpt.name,
        "vbm.source_sha256": file_sha256(ckpt),
        "vbm.command": command,
        "vbm.versions": json.dumps(
            {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}
        ),
    }


def random_stage1_inputs(cfg, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` fixed-seed stage-1 inputs: (n, H, W, 3) uint8 colours, (n, H, W) heights (m; box-like patches on a
    floor), (n, 3) robot poses inside the workspace."""
    rng = np.random.default_rng(seed)
    ws = cfg.workspace
    H, W = ws.shape
    rgb = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    height = np.zeros((n, H, W), np.float32)
    for b in range(n):
        for _ in range(6):
            v, u = rng.integers(0, H - 20), rng.integers(0, W - 20)
            height[b, v : v + rng.integers(5, 20), u : u + rng.integers(5, 20)] = rng.uniform(0.05, 1.2)
    m = 0.5
    robot = np.stack(
        [rng.uniform(ws.x_min + m, ws.x_max - m, n), rng.uniform(ws.y_min + m, ws.y_max - m, n), rng.uniform(-4, 4, n)],
        axis=1,
    )
    return rgb, height, robot


def export_stage1(ckpt: Path, command: str, check: int = 8, tol: float = TOL_STAGE1) -> dict:
    """Write ``NAME.nets.onnx`` and ``NAME.head.onnx`` of stage-1 checkpoint ``ckpt``; returns the check's record
    (``max_abs``: the largest |p_onnx - p_torch| over ``check`` inputs). Raises ValueError beyond ``tol``."""
    ckpt = Path(ckpt)
    pol = Stage1Policy.load(ckpt, robot_check=False)  # any robot's model exports
    cfg = pol.cfg
    H, W = cfg.workspace.shape
    scene = torch.zeros(1, 4, H, W)
    robot = torch.zeros(1, 3)
    nets, head = Stage1Nets(pol), Stage1Head(pol)
    with torch.no_grad():
        out = nets(scene, robot)
    transporter = isinstance(out, tuple)
    names = ["phi", "kern"] if transporter else ["logits"]
    batch = {"scene": {0: "B"}, "robot": {0: "B"}, **{k: {0: "B"} for k in names}}
    paths = {p: export_path(ckpt, p) for p in STAGE1_PARTS}
    _export(nets, (scene, robot), paths["nets"], ["scene", "robot"], names, batch)
    with torch.no_grad():
        coarse = torch.zeros(1, cfg.workspace.n_rot, *cfg.model_shape())
    _export(
        head,
        (coarse, scene),
        paths["head"],
        ["coarse", "scene"],
        ["prob"],
        {"coarse": {0: "B", 2: "h", 3: "w"}, "scene": {0: "B", 2: "H", 3: "W"}, "prob": {0: "B", 2: "H", 3: "W"}},
    )  # any size: the planner runs it on the cells within the arm's reach (OnnxStage1.predict_window)
    meta = {k: pol.meta[k] for k in ("train", "command", "robot") if k in pol.meta}
    props = {"vbm.config": cfg.model_dump_json(), "vbm.meta": json.dumps(meta, default=str)}
    for part, path in paths.items():
        _stamp(path, {**_common(ckpt, "stage1", part, command), **props})
    record = check_stage1(pol, OnnxStage1.load(ckpt), check)
    if record["max_abs"] > tol:
        for p in paths.values():
            p.unlink()
        raise ValueError(f"stage 1's export differs from torch by {record['max_abs']:.3g} > {tol} (files removed)")
    for part, path in paths.items():
        _stamp(path, {**_common(ckpt, "stage1", part, command), **props, "vbm.check": json.dumps(record)})
    return record


def check_stage1(torch_pol, onnx_pol, n: int, seed: int = 0) -> dict:
    """Both runtimes on ``n`` fixed-seed inputs (:func:`random_stage1_inputs`), one scene at a time: the largest
    |difference| of the maps, and the number of cells on the two sides of 0.5 in one and not the other."""
    rgb, height, robot = random_stage1_inputs(torch_pol.cfg, n, seed)
    worst, flips, win_worst = 0.0, 0, 0.0
    for b in range(n):
        a = torch_pol.predict_batch(rgb[b : b + 1], height[b : b + 1], robot[b : b + 1])
        o = onnx_pol.predict_batch(rgb[b : b + 1], height[b : b + 1], robot[b : b + 1])
        worst = max(worst, float(np.abs(a - o).max()))
        flips += int(((a >= 0.5) != (o >= 0.5)).sum())
        v0, v1, u0, u1 = random_window(torch_pol.cfg.workspace.shape, np.random.default_rng(seed + b))
        w = onnx_pol.predict_batch(rgb[b : b + 1], height[b : b + 1], robot[b : b + 1], (v0, v1, u0, u1))
        win_worst = max(win_worst, float(np.abs(w[..., v0:v1, u0:u1] - a[..., v0:v1, u0:u1]).max()))
    worst = max(worst, win_worst)
    return {"inputs": n, "seed": seed, "max_abs": worst, "max_abs_window": win_worst, "flips_at_0.5": flips}


def random_window(shape: tuple[int, int], rng: np.random.Generator) -> tuple[int, int, int, int]:
    """A window ``(v0, v1, u0, u1)`` of a grid of ``shape`` (H, W) cells, odd ends included (some touch the
    border): the head's crop must give the whole map's values on it."""
    h, w = shape
    v0, u0 = int(rng.integers(0, h // 2)), int(rng.integers(0, w // 2))
    return v0, int(rng.integers(v0 + 1, h + 1)), u0, int(rng.integers(u0 + 1, w + 1))


def random_stage2_inputs(node_dim: int, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` fixed-seed GNN inputs: ((2, 160, 160) image features, (N, D) candidates, (D,) robot), N in 1..64."""
    from vbm.policy.features import node_features

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k = 1 if i == 0 else int(rng.integers(2, 65))
        poses = np.stack([rng.uniform(-2, 2, k), rng.uniform(-2, 2, k), rng.uniform(-3.1, 3.1, k)], axis=1)
        robot = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3.1, 3.1))
        cost = rng.uniform(0.5, 4.0, k) if node_dim == 9 else None
        if cost is not None and k > 2:
            cost[rng.integers(0, k)] = np.inf
        cf, rf = node_features(poses, rng.uniform(0.1, 1.0, k), robot, cost)
        img = np.stack([rng.uniform(0, 0.6, (160, 160)), rng.uniform(0, 1, (160, 160))]).astype(np.float32)
        out.append((img, cf, rf))
    return out


def check_stage2(torch_s2, onnx_s2, n: int, seed: int = 0) -> dict:
    """Both runtimes (:class:`vbm.policy.gnn.TorchStage2`, :class:`vbm.policy.runtime.OnnxStage2`) on ``n``
    fixed-seed graphs: the largest |difference| of mu, of the likelihoods and of the argmax."""
    worst_mu, worst_p, argmax = 0.0, 0.0, 0
    for img, cf, rf in random_stage2_inputs(torch_s2.node_dim, n, seed):
        mt, mo = torch_s2.embed(img), onnx_s2.embed(img)
        worst_mu = max(worst_mu, float(np.abs(mt.numpy() - mo).max()))
        pt, po = torch_s2.likelihood(cf, rf, mt), onnx_s2.likelihood(cf, rf, mo)
        worst_p = max(worst_p, float(np.abs(pt - po).max()))
        argmax += int(np.argmax(pt) != np.argmax(po))
    return {"graphs": n, "seed": seed, "max_abs_mu": worst_mu, "max_abs_likelihood": worst_p, "argmax_differs": argmax}


def export_stage2(ckpt: Path, command: str, check: int = 32, tol: float = TOL_STAGE2) -> dict:
    """Write ``NAME.embed.onnx`` and ``NAME.select.onnx`` of GNN checkpoint ``ckpt`` (the GAT layers as
    :class:`vbm.policy.gnn.DenseStage2`); returns the check's record. Raises ValueError beyond ``tol``."""
    from vbm.policy.gnn import TorchStage2

    ckpt = Path(ckpt)
    net, meta = load_checkpoint(ckpt)
    d = net.node_dim
    paths = {p: export_path(ckpt, p) for p in STAGE2_PARTS}
    _export(Stage2Embed(net), (torch.zeros(1, 2, 160, 160),), paths["embed"], ["image"], ["mu"], {})
    args = (torch.rand(5, d), torch.rand(d), torch.rand(net.inp_c.out_features))
    dyn = {"cand": {0: "N"}, "logits": {0: "N"}}
    _export(DenseStage2(net), args, paths["select"], ["cand", "robot", "mu"], ["logits"], dyn)
    keep = {"node_dim": net.node_dim, "cost_skip": net.cost_skip, "command": meta.get("command")}
    if "robot" in meta:  # the robot it was trained for (vbm.policy.model_robot)
        keep["robot"] = meta["robot"]
    props = {"vbm.meta": json.dumps(keep, default=str)}
    for part, path in paths.items():
        _stamp(path, {**_common(ckpt, "stage2", part, command), **props})
    record = check_stage2(TorchStage2(net, meta, ckpt), OnnxStage2.load(ckpt), check)
    worst = max(record["max_abs_mu"], record["max_abs_likelihood"])
    if worst > tol:
        for p in paths.values():
            p.unlink()
        raise ValueError(f"the GNN's export differs from torch by {worst:.3g} > {tol} (files removed)")
    for part, path in paths.items():
        _stamp(path, {**_common(ckpt, "stage2", part, command), **props, "vbm.check": json.dumps(record)})
    return record


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(
        prog="python -m vbm.train.export_onnx",
        description=__doc__.split("\n\n")[0],
        epilog="example (after python -m vbm.train.ship): python -m vbm.train.export_onnx; one model: "
        "python -m vbm.train.export_onnx --no-stage1 --stage2 policy/models/stage2_gnn.pt",
    )
    ap.add_argument("--stage1", type=Path, default=SHIPPED, help="stage-1 checkpoint (default: the shipped one)")
    ap.add_argument("--stage2", type=Path, default=SHIPPED_STAGE2, help="GNN checkpoint (default: the shipped one)")
    ap.add_argument("--no-stage1", action="store_true", help="do not export stage 1")
    ap.add_argument("--no-stage2", action="store_true", help="do not export the GNN")
    ap.add_argument("--check", type=int, default=8, help="fixed-seed inputs of the check against torch (stage 1)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    command = " ".join(["python -m vbm.train.export_onnx", *argv])
    try:
        for name, skip, ckpt, fn, n in (
            ("stage 1", args.no_stage1, args.stage1, export_stage1, args.check),
            ("stage 2", args.no_stage2, args.stage2, export_stage2, 4 * args.check),
        ):
            if skip:
                continue
            t0 = time.perf_counter()
            record = fn(ckpt, command, n)
            parts = STAGE1_PARTS if fn is export_stage1 else STAGE2_PARTS
            files = [export_path(ckpt, p) for p in parts]
            sizes = ", ".join(f"{f} ({f.stat().st_size / 1e6:.2f} MB)" for f in files)
            dt = time.perf_counter() - t0
            print(f"{name}: wrote {sizes} in {dt:.1f} s; check against torch: {json.dumps(record)}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"export_onnx: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
