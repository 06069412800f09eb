"""``vbm-eval live``: a live run's decisions (``vbm-run --json``, simulated world) scored as Table I scores a
planner: each episode's first goal against the truth of its room (A_valid, the navigation costs, NBS's cost).

The live loop itself only knows whether the robot grasped; how good the chosen pose was needs the simulator's
truth, so the score lives here and reads the run's JSON afterwards.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, fail, friendly, machine, write_json
from vbm.sim.world.config import sim_config


def first_goal(episode: dict) -> list[float] | None:
    """The pose of an episode's first goal (x, y, yaw), or None when it sent none."""
    attempts = episode.get("attempts") or []
    return list(attempts[0]["pose"]) if attempts and attempts[0].get("pose") is not None else None


def score_run(run: dict, cfg=None, progress: bool = False) -> dict:
    """Score a ``vbm-run`` summary's episodes: per episode the first goal's validity, its truth navigation cost
    against NBS's (the lowest over A_valid), and success as in Table I (valid and within the tolerance of
    :func:`vbm.train.stage2.is_success`); summary rates and the path ratios."""
    from tqdm import tqdm

    from vbm.sim.studies.evaluate import TIGHT_MM, prepare_scene
    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.config import SceneConfig
    from vbm.train.stage2 import is_success

    episodes = run.get("episodes")
    if not isinstance(episodes, list) or not episodes:
        raise ValueError("the run has no episodes (expected the JSON of vbm-run --json)")
    if run.get("world") not in (None, "sim"):
        raise ValueError(f"only runs in the simulated world can be scored against its truth, not {run['world']!r}")
    cfg = cfg or SceneConfig()
    ws = cfg.workspace
    rows = []
    with SimWorld() as world:
        for e in tqdm(episodes, desc="score", unit="episode", disable=not progress):
            seed = int(e["seed"])
            truth = prepare_scene(world, cfg, seed)
            pose = first_goal(e)
            row = {"seed": seed, "pose": pose, "grasped": bool(e.get("success")), "goals": len(e.get("attempts") or [])}
            if isinstance(truth, str):
                rows.append({**row, "excluded": truth})
                continue
            row["nbs_cost_m"] = truth.nbs_cost
            row["success_margin_mm"] = truth.margin_mm(ws)  # how tight the room is (vbm-eval plan's)
            if pose is None:
                rows.append({**row, "valid": False, "cost_m": math.inf, "optimal": False})
                continue
            valid, cost = truth.pose_cost(ws.pose_to_index(np.array(pose, dtype=np.float64)), ws)
            rows.append({**row, "valid": valid, "cost_m": cost, "optimal": is_success(valid, cost, truth.nbs_cost)})
    used = [r for r in rows if "excluded" not in r]
    ratios = [r["cost_m"] / r["nbs_cost_m"] for r in used if math.isfinite(r["cost_m"]) and r["nbs_cost_m"] > 0]
    return {
        "episodes": len(rows),
        "episodes_used": len(used),
        "success_rate": float(np.mean([r["optimal"] and r["grasped"] for r in used])) if used else None,
        "first_goal_valid_rate": float(np.mean([r["valid"] for r in used])) if used else None,
        "grasp_rate": float(np.mean([r["grasped"] for r in used])) if used else None,
        "path_ratio_to_nbs_median": float(np.median(ratios)) if ratios else None,
        "path_ratio_to_nbs_mean": float(np.mean(ratios)) if ratios else None,
        "success_tolerance": "first goal valid, cost <= max(1.02 * NBS, NBS + 0.0425 m), and grasped",
        "tight_mm": TIGHT_MM,
        "tight_episodes": sum(r["success_margin_mm"] < TIGHT_MM for r in used),
        "per_episode": rows,
    }


def format_live(s: dict) -> str:
    pct = lambda v: "-" if v is None else f"{100 * v:.1f} %"  # noqa: E731
    num = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    lines = [f"{'seed':>8} {'NBS m':>7} {'cost m':>7} {'ratio':>6} {'valid':>5} {'ok':>3} {'goals':>5} {'margin':>6}"]
    for r in s["per_episode"]:
        if "excluded" in r:
            lines.append(f"{r['seed']:>8} excluded: {r['excluded']}")
            continue
        ratio = r["cost_m"] / r["nbs_cost_m"] if math.isfinite(r["cost_m"]) and r["nbs_cost_m"] > 0 else math.inf
        lines.append(
            f"{r['seed']:>8} {r['nbs_cost_m']:7.3f} {r['cost_m']:7.3f} {ratio:6.3f} {'yes' if r['valid'] else 'no':>5} "
            f"{'yes' if r['optimal'] and r['grasped'] else 'no':>3} {r['goals']:>5} {r['success_margin_mm']:>4g} mm"
        )
    lines.append(
        f"{s['episodes_used']} of {s['episodes']} episodes: success (as Table I) {pct(s['success_rate'])}, first goal "
        f"valid {pct(s['first_goal_valid_rate'])}, grasped {pct(s['grasp_rate'])}, cost / NBS median "
        f"{num(s['path_ratio_to_nbs_median'])}, mean {num(s['path_ratio_to_nbs_mean'])}"
    )
    lines.append(
        f"tight rooms (no successful pose that stays so with the boxes or the object {s['tight_mm']:g} mm off; the "
        f"margin column): {s['tight_episodes']} of {s['episodes_used']}"
    )
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    @app.command("live")
    @friendly
    def live_cmd(
        run: Annotated[Path, typer.Argument(help="the JSON of a vbm-run in the simulated world (vbm-run --json)")],
        config: ConfigOpt = None,
        dump_config: DumpOpt = False,
        json_out: Annotated[Path | None, typer.Option("--json", help="write the scores here")] = None,
        quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
    ) -> None:
        """Score a live run's decisions as Table I does: each episode's first goal against its room's truth.

        Example: vbm-run --map sim-rig --episodes 20 --seed 500300 --json out/live.json &&
        vbm-eval live out/live.json --json out/live_score.json

        --config: the scene family the run's rooms came from (its scene section), if not the default.
        """
        if not run.is_file():
            fail(f"no run summary at {run} (write one with vbm-run --json)")
        try:
            data = json.loads(run.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            fail(f"{run} is not a JSON file: {exc}")
        if not isinstance(data, dict):
            fail(f"{run} is not a vbm-run summary (expected a JSON object)")
        try:
            s = score_run(data, sim_config(config, dump_config)[1], progress=not quiet)
        except (ValueError, KeyError, TypeError) as exc:
            fail(f"{run}: {exc}")
        typer.echo(format_live(s))
        write_json(json_out, {**s, "run": str(run), "planner": data.get("planner"), "machine": machine()})
