"""Benchmark: the policy's map-side checks (``Policy(check_footprint=..., check_reach=...)``), same scenes.

    python -m vbm.sim.bench.footprint --feasible 100 --seed 4242 --infeasible 75 --dense-seed 600000 \\
        --json out/bench_footprint.json

Two scene sets, analytic ortho maps, the shipped stage 1 (or ``--stage1 CKPT``), both selectors (``gnn``,
``hybrid``), three levels of checking: ``none``, ``footprint`` (the base footprint clear on the map) and
``footprint+reach`` (also the arm's reach of the object the map shows, the default):

* **no valid pose** (dense clutter: 9-14 obstacles, drawn from ``--dense-seed`` on until ``--infeasible``
  scenes without any valid pose are found): how often the planner still proposes a pose, and how many of
  those fail the full pybullet check (IK + contacts) -- the false alarms;
* **default scenes** with a valid pose: how often the chosen pose passes the full check, and how often the
  checks leave the planner with nothing where it had a valid pose without them -- the cost in missed poses.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False)
CHECKS = {"footprint+reach": (True, True), "footprint": (True, False), "none": (False, False)}
VARIANTS = [(sel, c) for sel in ("gnn", "hybrid") for c in CHECKS]


def _name(sel: str, checks: str) -> str:
    return f"{'vbm' if sel == 'gnn' else 'vbm-hybrid'} {checks}"


@app.command()
def main(
    feasible: Annotated[int, typer.Option(min=0, help="default scenes (with a valid pose)")] = 100,
    seed: Annotated[int, typer.Option(help="first default scene seed")] = 4242,
    infeasible: Annotated[int, typer.Option(min=0, help="dense scenes without a valid pose to find")] = 75,
    dense_seed: Annotated[int, typer.Option(help="first dense scene seed")] = 600000,
    max_dense: Annotated[int, typer.Option(min=1, help="give up after this many dense scenes")] = 1500,
    stage1: Annotated[str, typer.Option(help="'shipped' or a stage-1 checkpoint")] = "shipped",
    json_out: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    quiet: bool = False,
) -> None:
    """The planner's checks at three levels on the same scenes (see module doc).

    Example: python -m vbm.sim.bench.footprint --feasible 100 --infeasible 75 --json out/bench_footprint.json
    """
    from tqdm import tqdm

    from vbm.common.cli import check_writable, machine, write_json
    from vbm.common.config import PolicySettings
    from vbm.policy.model import Stage1Policy
    from vbm.policy.plan import Policy
    from vbm.sim.studies.evaluate import prepare_scene
    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import SceneError, sample_scene

    check_writable(json_out, "--json")
    s1 = Stage1Policy.load(None if stage1 == "shipped" else Path(stage1))
    policies = {
        v: Policy(
            stage1=s1,
            selector=v[0],
            settings=PolicySettings(check_footprint=CHECKS[v[1]][0], check_reach=CHECKS[v[1]][1]),
        )
        for v in VARIANTS
    }
    world = SimWorld()
    stats = {
        _name(*v): {"infeasible_proposed": 0, "infeasible_fail": 0, "ok": 0, "none": 0, "bad": 0} for v in VARIANTS
    }
    stats_missed = {_name(*v): 0 for v in VARIANTS if v[1] != "none"}
    t0 = time.perf_counter()

    def decide(scene_robot, om):
        out = {}
        for v, pol in policies.items():
            d = pol.plan(om, scene_robot)
            out[v] = None if d.chosen is None else bool(world.check_pose(d.chosen)["ok"])
        return out

    dense = SceneConfig(n_obstacles=(9, 14))
    found, tried = 0, 0
    bar = tqdm(total=infeasible, desc="dense scenes without a valid pose", disable=quiet or not infeasible)
    while found < infeasible and tried < max_dense:
        s = dense_seed + tried
        tried += 1
        try:
            truth = prepare_scene(world, dense, s)
        except SceneError:  # so dense that no room could be drawn: not a scene
            continue
        if truth != "no_valid_pose":
            continue
        found += 1
        bar.update(1)
        robot = sample_scene(dense, s).robot
        for v, ok in decide(robot, render_ortho(world, dense.workspace)).items():
            if ok is not None:
                stats[_name(*v)]["infeasible_proposed"] += 1
                stats[_name(*v)]["infeasible_fail"] += not ok
    bar.close()
    cfg = SceneConfig()
    used = 0
    for s in tqdm(range(seed, seed + feasible), desc="default scenes", disable=quiet or not feasible):
        truth = prepare_scene(world, cfg, s)
        if isinstance(truth, str):
            continue
        used += 1
        got = decide(truth.scene.robot, render_ortho(world, cfg.workspace))
        for v, ok in got.items():
            st = stats[_name(*v)]
            st["ok" if ok else ("none" if ok is None else "bad")] += 1
            if v[1] != "none" and ok is None and got[(v[0], "none")]:
                stats_missed[_name(*v)] += 1
    world.close()
    rows = []
    typer.echo(
        f"{found} dense scenes without a valid pose (of {tried} drawn from {dense_seed}); "
        f"{used} default scenes from {seed}"
    )
    typer.echo(
        f"{'planner':26s} {'no-pose: proposed':>18s} {'of them fail':>13s} {'valid chosen':>13s} "
        f"{'nothing':>8s} {'invalid':>8s} {'missed':>7s}"
    )
    for v in VARIANTS:
        n, st = _name(*v), stats[_name(*v)]
        missed = stats_missed.get(n)
        typer.echo(
            f"{n:26s} {st['infeasible_proposed']:>12d} / {found:<4d} {st['infeasible_fail']:>13d} "
            f"{st['ok']:>8d} / {used:<3d} {st['none']:>8d} {st['bad']:>8d} {'-' if missed is None else missed:>7}"
        )
        rows.append({"planner": n, **st, "missed_valid": missed})
    out = {
        "infeasible_scenes": found,
        "dense_tried": tried,
        "dense_seed": dense_seed,
        "default_scenes": used,
        "seed": seed,
        "stage1": stage1,
        "rows": rows,
        "time_s": time.perf_counter() - t0,
        "machine": machine(),
    }
    write_json(json_out, out)


if __name__ == "__main__":
    app()
