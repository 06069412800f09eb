"""Stage-2 commands: ``vbm-train stage2``, ``vbm-eval plan`` and ``vbm-eval stage2-curve``.

Heavy imports (torch, torch_geometric, pybullet) happen inside the commands.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.mapping.cli_common import friendly, machine, write_json


def _stage1(spec: str):
    """'oracle' -> OracleStage1 (true A_valid); 'shipped' -> the shipped model; else a checkpoint path."""
    if spec == "oracle":
        from vbm.policy.evaluate_plan import OracleStage1

        return OracleStage1()
    from vbm.policy.model import Stage1Policy

    return Stage1Policy.load(None if spec == "shipped" else Path(spec))


def _episodes(data: Path, scenes: int, stage1: str, progress: bool, skip: int = 0) -> list:
    """Episodes from the first ``scenes`` samples (after ``skip``) of a datagen folder."""
    from tqdm import tqdm

    from vbm.policy.evaluate_plan import OracleStage1
    from vbm.policy.stage2_train import make_episode
    from vbm.sim.config import SceneConfig
    from vbm.sim.datagen import load_dataset, read_shard

    man, shards = load_dataset(data)
    ws = SceneConfig(**man["config"]).workspace
    s1 = _stage1(stage1)
    out, seen = [], 0
    bar = tqdm(total=scenes, desc="episodes", disable=not progress)
    for path in shards:
        for smp in read_shard(path, ws):
            seen += 1
            if seen <= skip:
                continue
            if isinstance(s1, OracleStage1):
                prob = smp.a_valid.astype(np.float32)
            else:
                from vbm.mapping.orthomap import OrthoMap

                prob = s1.predict(OrthoMap(rgb=smp.rgb, height=smp.height, workspace=ws), smp.robot)
            ep = make_episode(smp, prob, ws)
            if ep is not None:
                out.append(ep)
            bar.update(1)
            if seen - skip >= scenes:
                bar.close()
                return out
    bar.close()
    return out


def register_train(app: typer.Typer) -> None:
    @app.command("stage2")
    @friendly
    def train_stage2(
        data: Annotated[Path, typer.Option(help="datagen folder (vbm-datagen --out)")],
        out: Annotated[Path, typer.Option(help="checkpoint to write")],
        interactions: Annotated[int, typer.Option(min=1, help="one-step episodes (decisions)")] = 20000,
        scenes: Annotated[int, typer.Option(min=2, help="training scenes taken from --data")] = 2000,
        val: Annotated[int, typer.Option(min=1, help="held-out scenes (after the training ones) for the report")] = 200,
        stage1: Annotated[str, typer.Option(help="candidates from: oracle | shipped | CKPT path")] = "oracle",
        advantage: Annotated[str, typer.Option(help="paper | signed | none (no greedy baseline)")] = "signed",
        lr: Annotated[float, typer.Option(min=0.0)] = 1e-4,
        batch: Annotated[int, typer.Option(min=1, help="episodes per gradient step")] = 8,
        seed: int = 0,
        json_out: Annotated[Path | None, typer.Option("--json")] = None,
        quiet: bool = False,
    ) -> None:
        """Train the stage-2 GNN with REINFORCE (greedy baseline, log-scaled advantage).

        Example: vbm-train stage2 --data data/train15k --out policy/models/stage2_gnn.pt --interactions 20000
        """
        import torch

        from vbm.policy import stage2_train as S
        from vbm.policy.gnn import save_checkpoint

        if advantage not in S.ADVANTAGES:
            raise ValueError(f"--advantage must be one of {S.ADVANTAGES}, got {advantage!r}")
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        eps = _episodes(data, scenes + val, stage1, not quiet)
        if len(eps) < 2:
            raise ValueError(f"{data}: fewer than 2 usable scenes")
        train_eps, val_eps = eps[: max(1, len(eps) - val)], eps[max(1, len(eps) - val) :] or eps[-1:]
        t1 = time.perf_counter()
        net, curve = S.train(train_eps, interactions, seed, advantage, lr, batch, progress=not quiet)
        t2 = time.perf_counter()
        report = S.evaluate(net, val_eps)
        meta = {
            "command": "vbm-train " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
            "interactions": interactions,
            "train_scenes": len(train_eps),
            "val_scenes": len(val_eps),
            "stage1": stage1,
            "advantage": advantage,
            "lr": lr,
            "batch": batch,
            "seed": seed,
            "episode_prep_s": t1 - t0,
            "train_s": t2 - t1,
            "machine": machine(),
            "success_last100": float(np.mean(curve[-100:])),
            "val": report,
        }
        save_checkpoint(out, net, meta)
        typer.echo(
            f"wrote {out}: {interactions} interactions in {t2 - t1:.0f} s; held-out greedy success "
            f"{100 * report['success_rate']:.1f} %, valid {100 * report['valid_rate']:.1f} %, "
            f"cost/NBS median {report['cost_ratio_median']}"
        )
        write_json(json_out, meta)


def register(app: typer.Typer) -> None:
    @app.command("plan")
    @friendly
    def plan_cmd(
        scenes: Annotated[int, typer.Option(min=1)] = 100,
        seed: Annotated[int, typer.Option(help="first scene seed (use seeds never used in training)")] = 100000,
        methods: Annotated[
            str, typer.Option(help="comma list of fbp,pbs,nbs,vbm,vbm-hybrid")
        ] = "fbp,pbs,nbs,vbm,vbm-hybrid",
        stage1: Annotated[str, typer.Option(help="shipped | oracle (true A_valid: stage 2 alone) | CKPT")] = "shipped",
        stage2: Annotated[Path | None, typer.Option(help="stage-2 checkpoint (default: the shipped one)")] = None,
        no_astar: Annotated[bool, typer.Option("--no-astar", help="skip timing NBS with A* per candidate")] = False,
        json_out: Annotated[Path | None, typer.Option("--json")] = None,
        plot: Annotated[Path | None, typer.Option(help="PNG: six scenes, candidates and choices")] = None,
        quiet: bool = False,
    ) -> None:
        """The paper's Table I for every method on the same scenes, with executes and optimal rates.

        Example: vbm-eval plan --scenes 100 --seed 100000 --json out/plan.json --plot out/plan.png
        """
        from vbm.policy.evaluate_plan import evaluate_plan, format_plan_table, save_plan_plot
        from vbm.sim.config import SceneConfig

        ms = [m.strip() for m in methods.split(",") if m.strip()]
        s1 = _stage1(stage1) if any(m.startswith("vbm") for m in ms) else None
        t0 = time.perf_counter()
        summary, records, plots = evaluate_plan(scenes, seed, ms, s1, stage2, not no_astar, progress=not quiet)
        summary.update({"seed": seed, "wall_s": time.perf_counter() - t0, "machine": machine(), "methods": ms})
        typer.echo(format_plan_table(summary, ms))
        write_json(json_out, {**summary, "per_scene": records})
        if plot is not None and plots:
            plot.parent.mkdir(parents=True, exist_ok=True)
            save_plan_plot(plot, plots, SceneConfig().workspace)
            typer.echo(f"wrote {plot}")

    @app.command("stage2-curve")
    @friendly
    def curve_cmd(
        data: Annotated[Path, typer.Option(help="datagen folder")],
        png: Annotated[Path, typer.Option(help="learning-curve picture")],
        seeds: Annotated[int, typer.Option(min=1)] = 5,
        interactions: Annotated[int, typer.Option(min=100)] = 3000,
        scenes: Annotated[int, typer.Option(min=2)] = 1000,
        variants: Annotated[str, typer.Option(help="comma list of paper,signed,none")] = "paper,signed,none",
        stage1: str = "oracle",
        lr: Annotated[float, typer.Option(min=0.0)] = 1e-3,
        json_out: Annotated[Path | None, typer.Option("--json")] = None,
        quiet: bool = False,
    ) -> None:
        """The paper's learning-curve figure: success over the last 100 interactions, mean and min/max over seeds.

        Example: vbm-eval stage2-curve --data data/train15k --png out/stage2_curve.png --seeds 5
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import torch

        from vbm.policy import stage2_train as S

        torch.set_num_threads(1)
        eps = _episodes(data, scenes, stage1, not quiet)
        res = {}
        fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
        for v in [x.strip() for x in variants.split(",") if x.strip()]:
            curves = []
            for s in range(seeds):
                _, c = S.train(eps, interactions, s, v, lr=lr, progress=not quiet)
                c = np.asarray(c, float)
                curves.append(np.convolve(c, np.ones(100) / 100, mode="valid"))
            a = np.stack(curves)
            x = np.arange(100, interactions + 1)
            ax.plot(x, a.mean(0), label=v)
            ax.fill_between(x, a.min(0), a.max(0), alpha=0.2)
            res[v] = {
                "final_mean": float(a[:, -1].mean()),
                "final_min": float(a[:, -1].min()),
                "final_max": float(a[:, -1].max()),
            }
            typer.echo(
                f"{v}: success over the last 100 interactions at {interactions}: mean "
                f"{100 * res[v]['final_mean']:.1f} % (min {100 * res[v]['final_min']:.1f}, max "
                f"{100 * res[v]['final_max']:.1f}) over {seeds} seeds"
            )
        ax.set_xlabel("interactions")
        ax.set_ylabel("success, last 100 interactions")
        ax.set_ylim(0, 1)
        ax.legend()
        ax.set_title(f"stage 2 REINFORCE, {seeds} seeds (mean, min/max), candidates: {stage1}")
        fig.tight_layout()
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png)
        plt.close(fig)
        typer.echo(f"wrote {png}")
        write_json(
            json_out,
            {
                "variants": res,
                "seeds": seeds,
                "interactions": interactions,
                "scenes": len(eps),
                "stage1": stage1,
                "lr": lr,
                "machine": machine(),
            },
        )
