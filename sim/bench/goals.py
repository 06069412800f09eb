"""Goal delivery benchmark: publication of a goal -> the robot's ack, over zenoh on loopback (tcp/127.0.0.1).

Two robots, each in its own zenoh session (same process, so the clocks agree):

* ``echo``: acks straight from the zenoh callback (transport only);
* ``sim``: the simulated robot (:mod:`vbm.sim.robot.server`): its worker thread decodes, validates the goal
  against the scene and acks, then executes (IK check) before the next goal is sent.

    python -m vbm.sim.bench.goals --goals 200 --json out/bench_ack.json
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from vbm.common.stats import latency_stats
from vbm.execution.messages import ACCEPTED, Goal, Status
from vbm.execution.transport import PlannerLink, RobotLink
from vbm.sim.bench.loopback import session_pair

app = typer.Typer(add_completion=False)


def _stats(v: list[float]) -> dict:
    return latency_stats(v, scale=1000.0, suffix="_ms")


def bench_echo(n: int) -> dict:
    with session_pair() as (s, ps, rs):
        link = None

        def on_goal(payload: bytes) -> None:
            link.publish_status(Status(Goal.decode(payload).id, ACCEPTED))

        link = RobotLink(rs, s.keys, on_goal)
        try:
            with PlannerLink(ps, s.keys) as pl:
                assert pl.wait_robot(5.0)
                time.sleep(0.2)
                lat = []
                for i in range(n):
                    ack = pl.send_goal(Goal(f"b{i}", 0.0, 0.0, 0.0), ack_timeout=2.0, retries=0)
                    lat.append(ack.ack_s)
        finally:
            link.close()
    return _stats(lat)


def bench_sim(n: int, seed: int = 0) -> dict:
    from vbm.policy.planner import PlanInputs
    from vbm.sim.robot.server import SimRobotServer, reset_sim_robot
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.planners import NbsTruthPlanner
    from vbm.sim.world.scene import sample_scene

    sc = sample_scene(SceneConfig(), seed)
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        try:
            with PlannerLink(ps, s.keys) as pl:
                assert pl.wait_robot(5.0)
                reset_sim_robot(ps, s.keys, sc, timeout=3.0, retry_s=10.0)
                plan = NbsTruthPlanner().plan(PlanInputs(render_ortho(robot.world), sc.robot, sc), n)
                lat, results = [], []
                for i in range(n):
                    pose = plan.poses[i % len(plan.poses)]
                    ack = pl.send_goal(Goal(f"s{i}", *(float(v) for v in pose)), ack_timeout=2.0, retries=0)
                    lat.append(ack.ack_s)
                    res = pl.wait_result(f"s{i}", 10.0)
                    results.append(res.status.state if res.status else res.reason)
        finally:
            robot.stop()
    return {**_stats(lat), "succeeded": results.count("succeeded")}


@app.command()
def main(
    goals: Annotated[int, typer.Option(min=10)] = 200,
    json_out: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """Median goal -> ack latency over zenoh on loopback (echo robot and simulated robot)."""
    from vbm.common.cli import machine

    out = {"goals": goals, "echo": bench_echo(goals), "sim": bench_sim(goals), "machine": machine()}
    for name in ("echo", "sim"):
        d = out[name]
        typer.echo(
            f"{name:<5} goal -> ack: median {d['median_ms']:.2f} ms, p90 {d['p90_ms']:.2f} ms, "
            f"max {d['max_ms']:.2f} ms over {d['n']} goals"
        )
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(out, indent=1))
        typer.echo(f"wrote {json_out}")


if __name__ == "__main__":
    app()
