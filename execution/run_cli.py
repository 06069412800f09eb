"""``vbm-run``: the live map-and-plan loop over zenoh (the README's demo).

By default everything runs in this process on 127.0.0.1: the planner's zenoh session listens on a free
loopback port and an embedded simulated robot connects to it (its own zenoh session and pybullet world).
``--robot external`` waits for a robot started elsewhere (``vbm-robot --sim``) at the configured endpoint.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False)

STAGE_COLS = ("reset", "map", "plan", "e2e", "ack", "execute")


def _ms(v) -> str:
    return "-" if v is None else f"{1000 * v:.1f}"


def _line(r: dict) -> str:
    lat = r["latency_s"]
    stages = "  ".join(f"{s} {_ms(lat.get(s))}" for s in STAGE_COLS)
    extra = f" path {r['path_length_m']:.2f} m" if r.get("path_length_m") is not None else ""
    why = f" ({r['reason'][:70]})" if r.get("reason") else ""
    return (
        f"episode {r['episode']:>3} seed {r['seed']:>4}: {r['outcome']:<14} goals {len(r['attempts'])}"
        f"{extra}{why} | ms: {stages}"
    )


def _table(summary: dict) -> str:
    rows = [f"planner: {summary['planner']}   map: {summary['map_source']}"]
    sr = summary["success_rate"]
    n_cand = summary["n_episodes"] - summary["episodes_no_candidate"]
    rows.append(
        f"success {'-' if sr is None else f'{100 * sr:.1f} %'} over {n_cand}"
        f" episodes with a candidate ({summary['episodes_no_candidate']} without); goals sent "
        f"{summary['goals_sent']}, acked {summary['goals_acked']}; outcomes {summary['outcomes']}"
    )
    rows.append("latency (ms)   median      p90      max")
    for stage, d in summary["latency_s"].items():
        rows.append(f"  {stage:<10} {1000 * d['median']:>8.2f} {1000 * d['p90']:>8.2f} {1000 * d['max']:>8.2f}")
    return "\n".join(rows)


def save_plot(path: Path, frames: list, title: str) -> None:
    """Fig. 1-like panels: ortho image, candidates (yellow), choice (green), failed tries (red), start (white)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from vbm.sim.plots import draw_scene

    frames = frames[:6]
    n = len(frames)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.8 * rows), dpi=100, squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (rec, om, plan) in zip(axes.flat, frames, strict=False):
        draw_scene(ax, om, plan.mask, {"robot": rec.get("start")})
        for att in rec["attempts"]:
            if "goal_id" not in att:
                continue
            x, y, yaw = att["pose"]
            ok = att.get("final") == "succeeded"
            colour = "lime" if ok else "red"
            ax.annotate(
                "",
                xy=(x + 0.45 * np.cos(yaw), y + 0.45 * np.sin(yaw)),
                xytext=(x, y),
                arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 2.5},
            )
            ax.plot([x], [y], "o", color=colour, ms=5)
        ax.set_title(f"ep {rec['episode']} (seed {rec['seed']}): {rec['outcome']}", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


@app.command()
def run(
    config: Annotated[Path | None, typer.Option(help="YAML with zenoh / run / scene sections")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="number of episodes (scenes)")] = 5,
    seed: Annotated[int, typer.Option(help="scene seed of the first episode (then +1 each)")] = 0,
    record: Annotated[Path | None, typer.Option(help="write an MCAP recording here")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary JSON here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: ortho map, candidates and choice per episode")] = None,
    robot: Annotated[str, typer.Option(help="embedded (sim robot in this process) | external")] = "embedded",
    endpoint: Annotated[
        str | None, typer.Option(help="zenoh endpoint to listen on (default: free loopback port)")
    ] = None,
    planner: Annotated[str | None, typer.Option(help="planner name (default from config: nbs)")] = None,
    map_source: Annotated[
        str | None, typer.Option("--map", help="map source: sim-ortho (default from config) | sim-rig (camera path)")
    ] = None,
    quiet: Annotated[bool, typer.Option(help="only the summary")] = False,
) -> None:
    """Map, plan, send the goal over zenoh, wait for the robot, log; per-stage latency and outcome per episode.

    Example: vbm-run --episodes 5 --seed 0 --record out/demo.mcap --json out/demo.json --plot out/demo.png
    """
    from vbm.execution.loop import LiveLoop, LoopError, summarise
    from vbm.execution.pipeline import make_planner, make_source
    from vbm.execution.settings import load_file
    from vbm.execution.simrobot import SimRobotServer
    from vbm.execution.transport import PlannerLink
    from vbm.execution.zconfig import SessionError, free_port, open_session
    from vbm.logs.recorder import McapRecorder
    from vbm.mapping.config import ConfigError
    from vbm.sim.scene import SceneError

    if robot not in ("embedded", "external"):
        typer.echo(f"error: --robot must be embedded or external, got {robot!r}", err=True)
        raise typer.Exit(2)
    t_start = time.perf_counter()
    opened: list = []
    stopped = None
    try:
        cfg = load_file(config)
        zs, rs = cfg.zenoh, cfg.run
        if planner:
            rs = rs.model_copy(update={"planner": planner})
        if map_source:
            rs = rs.model_copy(update={"map_source": map_source})
        if endpoint:
            zs = type(zs).model_validate({**zs.model_dump(), "endpoint": endpoint})
        elif robot == "embedded" and (config is None or "endpoint" not in (cfg.zenoh.model_fields_set)):
            zs = zs.with_endpoint(f"tcp/127.0.0.1:{free_port()}")
        ws = cfg.scene.workspace
        the_planner = make_planner(rs.planner, ws)
        source = make_source(rs.map_source, ws)
        opened.append(source)
        ps = open_session(zs, "planner")
        opened.append(ps)
        if robot == "embedded":
            rsess = open_session(zs, "robot")
            opened.append(rsess)
            opened.append(SimRobotServer(rsess, zs.keys, ws, drive_speed_m_s=rs.drive_speed_m_s).start())
        link = PlannerLink(ps, zs.keys, publish_ros_goal=zs.publish_ros_goal)
        opened.append(link)
        recorder = None
        if record is not None:
            recorder = McapRecorder(
                record,
                {
                    "zenoh": zs.model_dump(),
                    "run": rs.model_dump(),
                    "scene": cfg.scene.model_dump(),
                    "episodes": episodes,
                    "seed": seed,
                    "robot": robot,
                    "planner_label": the_planner.label,
                    "map_source": source.label,
                },
            )
            opened.append(recorder)
        loop = LiveLoop(link, source, the_planner, rs, cfg.scene, recorder)
        typer.echo(f"planner: {the_planner.label}; map: {source.label}; zenoh {zs.endpoint}, robot '{zs.robot}'")
        loop.wait_robot()
        records: list[dict] = []
        try:
            for i in range(episodes):
                r = loop.run_episode(i, seed + i)
                records.append(r)
                if not quiet:
                    typer.echo(_line(r))
        except LoopError as exc:  # e.g. the robot went away between episodes: keep what was done
            stopped = f"stopped after {len(records)} of {episodes} episodes: {str(exc).splitlines()[0]}"
        except KeyboardInterrupt:
            stopped = f"interrupted after {len(records)} of {episodes} episodes"
    except (ConfigError, SessionError, SceneError, LoopError, ValueError) as exc:
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    finally:
        for obj in reversed(opened):
            try:
                (obj.stop if hasattr(obj, "stop") else obj.close)()
            except Exception:  # noqa: BLE001 - best effort shutdown
                pass
    summary = summarise(records, the_planner.label, source.label)
    summary.update(seed=seed, wall_s=time.perf_counter() - t_start, robot=robot, endpoint=zs.endpoint)
    summary["stopped"] = stopped
    from vbm.mapping.cli_common import machine

    summary["machine"] = machine()
    typer.echo(_table(summary))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(summary, indent=1, default=float))
        typer.echo(f"wrote {json_out}")
    if record is not None:
        typer.echo(f"wrote {record}")
    if plot is not None and loop.frames:
        sr = summary["success_rate"]
        save_plot(
            plot,
            loop.frames,
            f"vbm-run: planner {the_planner.label}, map {rs.map_source}; candidates yellow, choice green, "
            f"failed red; success {'-' if sr is None else f'{100 * sr:.0f} %'}",
        )
        typer.echo(f"wrote {plot}")
    if stopped:
        typer.echo(f"error: {stopped}", err=True)
        raise typer.Exit(1)


def main() -> None:
    app(prog_name="vbm-run")


if __name__ == "__main__":
    main()
