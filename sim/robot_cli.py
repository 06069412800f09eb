"""``vbm-robot --sim``: the simulated robot as a process, on the zenoh link of :mod:`vbm.execution.transport`."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False)


@app.command()
def robot(
    sim: Annotated[bool, typer.Option("--sim", help="run the simulated robot (pybullet Husky + Panda)")] = False,
    config: Annotated[Path | None, typer.Option(help="YAML with zenoh / run / scene sections")] = None,
    endpoint: Annotated[
        str | None, typer.Option(help="planner endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    ] = None,
    name: Annotated[str | None, typer.Option("--robot", help="robot name (zenoh key chunk)")] = None,
    drive_speed: Annotated[float | None, typer.Option(help="m/s; 0 teleports")] = None,
    duration: Annotated[float, typer.Option(help="exit after this many seconds (0: run until Ctrl-C)")] = 0.0,
) -> None:
    """Serve goals on vbm/<robot>/goal and report status, pose and liveliness.

    Example: vbm-robot --sim   (then, in another shell: vbm-run --robot external --world sim)
    """
    from vbm.execution.settings import load_file
    from vbm.execution.zconfig import SessionError, open_session
    from vbm.mapping.config import ConfigError
    from vbm.sim.episodes import sim_settings
    from vbm.sim.robot_server import SimRobotServer

    if not sim:
        typer.echo(
            "error: only --sim is available; a ROS 2 robot takes the goal from /goal_pose through "
            "zenoh-bridge-ros2dds (see README)",
            err=True,
        )
        raise typer.Exit(2)
    try:
        cfg = load_file(config)
        zs = cfg.zenoh
        if endpoint:
            zs = zs.with_endpoint(endpoint)
        if name:
            zs = zs.model_copy(update={"robot": name})
        zs = type(zs).model_validate(zs.model_dump())
        settings = sim_settings(cfg)
        session = open_session(zs, "robot")
    except (ConfigError, SessionError, ValueError) as exc:
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    speed = settings.drive_speed_m_s if drive_speed is None else drive_speed
    server = SimRobotServer(session, zs.keys, cfg.workspace, drive_speed_m_s=speed).start()
    typer.echo(f"sim robot '{zs.robot}' online: goals on {zs.keys.goal}, connecting to {zs.endpoint}", err=True)
    t0 = time.monotonic()
    try:
        while not stop.wait(0.2):
            if duration and time.monotonic() - t0 > duration:
                break
    finally:
        server.stop()
        session.close()
    typer.echo(f"sim robot '{zs.robot}' stopped after {server.handled} goals", err=True)


def main() -> None:
    app(prog_name="vbm-robot")


if __name__ == "__main__":
    main()
