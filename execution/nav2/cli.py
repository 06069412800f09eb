"""``vbm-nav2``: be the robot of our key layout for a ROS 2 robot running Nav2 (:mod:`vbm.execution.nav2.adapter`)."""

from __future__ import annotations

import math
import signal
import threading
import time
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, effective_config

app = typer.Typer(add_completion=False)


@app.command()
def nav2(
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    robot: Annotated[str | None, typer.Option(help="the robot's name in our key layout (zenoh.robot)")] = None,
    endpoint: Annotated[
        str | None, typer.Option(help="zenoh endpoint of the planner (zenoh.endpoint); the bridge connects there too")
    ] = None,
    namespace: Annotated[
        str | None, typer.Option(help="the bridge's ROS namespace, without slashes (robot.nav2.ros_namespace)")
    ] = None,
    action: Annotated[str | None, typer.Option(help="NavigateToPose action name (robot.nav2.action)")] = None,
    pose: Annotated[str | None, typer.Option(help="amcl_pose | tf: where the robot's pose comes from")] = None,
    distro: Annotated[str | None, typer.Option(help="humble | jazzy: the robot's ROS 2 distro")] = None,
    duration: Annotated[float, typer.Option(min=0.0, help="seconds to run (0: until Ctrl-C or SIGTERM)")] = 0.0,
) -> None:
    """The adapter between the planner's key layout and Nav2's NavigateToPose, as zenoh-bridge-ros2dds carries it.

    Examples:

      vbm-nav2 --robot bot1 --endpoint tcp/192.168.1.10:7447          # Nav2 bridged with namespace '/'

      vbm-nav2 --robot bot1 --namespace bot1 --pose tf --distro jazzy  # bridge namespace /bot1, pose from TF

      vbm-nav2 --config secure/robot.yaml                                # mutual TLS (vbm-certs init)
    """
    from vbm.common.config import ConfigError
    from vbm.execution.nav2.adapter import Nav2Adapter
    from vbm.execution.zconfig import SessionError, client_mode, open_session

    overrides = {"zenoh.robot": robot, "zenoh.endpoint": endpoint, "robot.nav2.ros_namespace": namespace}
    overrides |= {"robot.nav2.action": action, "robot.nav2.pose": pose, "robot.nav2.distro": distro}
    try:
        cfg = effective_config(config, overrides, dump_config)
        session = open_session(client_mode(cfg.zenoh), "robot")
    except (ConfigError, SessionError, ValueError) as exc:
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    rs = cfg.robot
    adapter = Nav2Adapter(session, cfg.zenoh.keys, rs.nav2, rs.map_frame, rs.map_from_world, rs.on_planner_lost)
    adapter.start()
    typer.echo(
        f"vbm-nav2: robot '{cfg.zenoh.robot}' <-> {adapter.ak.send_goal} ({rs.nav2.distro}, pose from "
        f"{rs.nav2.pose}, frame {rs.map_frame}); zenoh {cfg.zenoh.endpoint}",
        err=True,
    )
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        deadline = time.monotonic() + duration if duration > 0 else math.inf
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        adapter.stop()
        session.close()
    typer.echo(
        f"vbm-nav2 stopped after {adapter.handled} goals ({adapter.bad.total} bad messages: {adapter.bad.by_key})",
        err=True,
    )


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-nav2")


if __name__ == "__main__":
    main()
