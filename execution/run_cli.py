"""``vbm-run``: the live map-and-plan loop over zenoh.

``--robot external`` (a real robot, or ``vbm-robot --sim``, at the configured endpoint): one decision after
another, each on the robot's latest pose from ``<ns>/<robot>/pose``; no simulator is needed. ``--world sim``
makes every decision an episode of the simulator (a new room per seed, the robot reset into it);
``--robot embedded`` runs the world's robot in this process (the planner's zenoh session listens on a
free loopback port and the robot connects to it), which is the README's demo.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False)

STAGE_COLS = ("reset", "map", "query", "plan", "e2e", "ack", "execute")


def _ms(v) -> str:
    return "-" if v is None else f"{1000 * v:.1f}"


def _line(r: dict) -> str:
    lat = r["latency_s"]
    stages = "  ".join(f"{s} {_ms(lat.get(s))}" for s in STAGE_COLS)
    extra = f" path {r['path_length_m']:.2f} m" if r.get("path_length_m") is not None else ""
    why = f" ({r['reason'][:70]})" if r.get("reason") else ""
    seed = "-" if r.get("seed") is None else r["seed"]
    return (
        f"episode {r['episode']:>3} seed {seed:>4}: {r['outcome']:<14} goals {len(r['attempts'])}"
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

    from vbm.mapping.plots import draw_scene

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
        seed = "" if rec.get("seed") is None else f" (seed {rec['seed']})"
        ax.set_title(f"ep {rec['episode']}{seed}: {rec['outcome']}", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


@app.command()
def run(
    config: Annotated[
        Path | None, typer.Option(help="YAML with zenoh / run / workspace / scene / sim sections")
    ] = None,
    episodes: Annotated[int, typer.Option(min=1, help="decisions to make (with a world: episodes, one room each)")] = 5,
    seed: Annotated[int, typer.Option(help="world: room seed of the first episode (then +1 each)")] = 0,
    record: Annotated[Path | None, typer.Option(help="write an MCAP recording here")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary JSON here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: ortho map, candidates and choice per decision")] = None,
    robot: Annotated[
        str, typer.Option(help="external (a robot on the network) | embedded (the world's robot here)")
    ] = ("embedded"),
    world: Annotated[
        str | None,
        typer.Option(
            help="world driver that sets up the room before each decision: sim | none (default: sim "
            "with --robot embedded, none with --robot external)"
        ),
    ] = None,
    endpoint: Annotated[
        str | None, typer.Option(help="zenoh endpoint to listen on (default: free loopback port)")
    ] = None,
    planner: Annotated[str | None, typer.Option(help="planner name (default from config: vbm)")] = None,
    map_source: Annotated[
        str | None,
        typer.Option("--map", help="map source: sim-ortho (default from config) | sim-rig | cameras (over zenoh)"),
    ] = None,
    calib: Annotated[Path | None, typer.Option(help="calib file of the cameras (--map cameras)")] = None,
    trigger: Annotated[
        bool, typer.Option(help="make each decision when a message arrives on <ns>/planner/trigger (any payload)")
    ] = False,
    quiet: Annotated[bool, typer.Option(help="only the summary")] = False,
) -> None:
    """Map, plan, send the goal over zenoh, wait for the robot, log; per-stage latency and outcome per decision.

    Examples:

      vbm-run --episodes 5 --seed 0 --record out/demo.mcap --json out/demo.json --plot out/demo.png

      vbm-run --robot external --endpoint tcp/192.168.1.10:7447 --map MY_SOURCE --planner vbm --episodes 1

      vbm-run --robot external --map MY_SOURCE --planner vbm --trigger --episodes 100   # on request

      vbm-run --robot external --map cameras --calib calib.yaml --planner vbm --episodes 1
    """
    from vbm.common import registry
    from vbm.common.cli import check_writable, machine
    from vbm.common.config import ConfigError
    from vbm.execution.loop import LiveLoop, LoopError, summarise
    from vbm.execution.settings import load_file
    from vbm.execution.transport import PlannerLink
    from vbm.execution.zconfig import SessionError, free_port, open_session
    from vbm.logs.recorder import McapRecorder

    if robot not in ("embedded", "external"):
        typer.echo(f"error: --robot must be embedded or external, got {robot!r}", err=True)
        raise typer.Exit(2)
    world_name = world if world is not None else ("sim" if robot == "embedded" else "none")
    if world_name == "none" and robot == "embedded":
        typer.echo("error: --robot embedded needs a world that provides the robot (--world sim)", err=True)
        raise typer.Exit(2)
    t_start = time.perf_counter()
    opened: list = []
    stopped = None
    records: list[dict] = []
    try:
        for path, what in ((record, "--record"), (json_out, "--json"), (plot, "--plot")):
            check_writable(path, what)
        cfg = load_file(config)
        zs, rs = cfg.zenoh, cfg.run
        if planner:
            rs = rs.model_copy(update={"planner": planner})
        if map_source:
            rs = rs.model_copy(update={"map_source": map_source})
        if calib:
            rs = rs.model_copy(update={"calib": calib})
        if endpoint:
            zs = type(zs).model_validate({**zs.model_dump(), "endpoint": endpoint})
        elif robot == "embedded" and (config is None or "endpoint" not in (cfg.zenoh.model_fields_set)):
            zs = zs.with_endpoint(f"tcp/127.0.0.1:{free_port()}")
        cfg = cfg.model_copy(update={"zenoh": zs, "run": rs})
        ws = cfg.workspace
        the_world = None
        if world_name != "none":
            the_world = registry.make("world", world_name)
            the_world.configure(cfg)
        the_planner = registry.make("planner", rs.planner, ws)
        if the_planner.needs_true_state and the_world is None:
            raise ValueError(f"planner {rs.planner!r} reads the true state of a simulated room: add --world sim")
        source = registry.make("map_source", rs.map_source, ws)
        opened.append(source)
        ps = open_session(zs, "planner")
        opened.append(ps)
        if robot == "embedded":
            rsess = open_session(zs, "robot")
            opened.append(rsess)
            opened.append(the_world.embedded_robot(rsess, cfg))
        link = PlannerLink(ps, zs.keys, publish_ros_goal=zs.publish_ros_goal)
        opened.append(link)
        if hasattr(source, "attach"):
            source.attach(ps, zs.keys, rs)
        recorder = None
        if record is not None:
            recorder = McapRecorder(
                record,
                world_frame=zs.world_frame,
                config={
                    "zenoh": zs.model_dump(mode="json"),
                    "run": rs.model_dump(mode="json"),
                    "workspace": ws.model_dump(),
                    "scene": dict(cfg.scene),
                    "world": world_name,
                    "episodes": episodes,
                    "seed": seed,
                    "robot": robot,
                    "planner_label": the_planner.label,
                    "map_source": source.label,
                },
            )
            opened.append(recorder)
        loop = LiveLoop(link, source, the_planner, rs, recorder)
        typer.echo(
            f"planner: {the_planner.label}; map: {source.label}; world: {world_name}; zenoh {zs.endpoint}, "
            f"robot '{zs.robot}'"
        )
        loop.wait_robot()
        requests = threading.Semaphore(0)
        if trigger:
            link.on_trigger(lambda _payload: requests.release())
            typer.echo(f"waiting for a message on {zs.keys.trigger} before each decision")
        try:
            for i in range(episodes):
                while trigger and not requests.acquire(timeout=0.2):
                    if link.board.alive is False:
                        raise LoopError("the robot went offline")
                if the_world is not None:
                    setup = the_world.prepare(loop, i, seed + i)
                    r = loop.decide(i, setup.robot_pose, setup.scene, setup.seed, setup.prep_s)
                else:
                    r = loop.decide(i)
                records.append(r)
                if not quiet:
                    typer.echo(_line(r))
        except LoopError as exc:  # e.g. the robot went away between decisions: keep what was done
            stopped = f"stopped after {len(records)} of {episodes} decisions: {str(exc).splitlines()[0]}"
        except KeyboardInterrupt:
            stopped = f"interrupted after {len(records)} of {episodes} decisions"
    except (ConfigError, SessionError, LoopError, ValueError) as exc:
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
    summary["world"] = world_name
    summary["stopped"] = stopped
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
    from vbm.common.cli import run_app

    run_app(app, "vbm-run")


if __name__ == "__main__":
    main()
