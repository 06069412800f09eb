"""``vbm-certs init DIR``: secure mode in one command (:mod:`vbm.execution.secure`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, help="Certificates and per-role configs for mTLS + access control.")


@app.callback()
def _root() -> None:
    """Secure mode: a private CA, a certificate and a config file per role."""


@app.command()
def init(
    out: Annotated[Path, typer.Argument(help="folder for the CA, certificates and role configs")],
    endpoint: Annotated[str, typer.Option(help="the planner's TLS endpoint, tls/HOST:PORT")],
    robot: Annotated[str, typer.Option(help="robot name (key chunk)")] = "sim",
    cameras: Annotated[int, typer.Option(min=0, max=64, help="camera certificates cam0 .. camN-1")] = 8,
    namespace: Annotated[str, typer.Option(help="key namespace")] = "vbm",
    force: Annotated[bool, typer.Option(help="replace an existing CA and every certificate")] = False,
    robot_hosts_cameras: Annotated[
        bool,
        typer.Option(help="the robot's certificate may also serve the cameras (vbm-robot --sim --cameras N)"),
    ] = False,
    camera_layout: Annotated[
        str,
        typer.Option(
            help="the cameras' topics: vbm (vbm-camera) | realsense2_camera | orbbec_camera (the official ROS 2 "
            "driver behind a zenoh-bridge-ros2dds with the camK certificate on each camera's host)"
        ),
    ] = "vbm",
) -> None:
    """Make the CA, one certificate per role and DIR/planner.yaml, robot.yaml, camK.yaml, viewer.yaml.

    Example (then copy each role's files to its host, with ca.pem; keep ca.key on the planner's host or
    offline):

      vbm-certs init certs --robot husky --cameras 8 --endpoint tls/192.168.1.10:7447

      vbm-run --config certs/planner.yaml ... ; vbm-robot --sim --config certs/robot.yaml ;
      vbm-camera realsense --camera cam0 --config certs/cam0.yaml ...

    The simulated rig, where the robot process serves the 8 cameras: add --robot-hosts-cameras.
    """
    from vbm.execution.secure import role_files

    try:
        files = role_files(out, robot, cameras, endpoint, namespace, force, robot_hosts_cameras, camera_layout)
    except OSError as exc:
        typer.echo(f"error: cannot write to {out}: {exc.strerror or exc}", err=True)
        raise typer.Exit(2) from None
    except ValueError as exc:
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {out}: CA (ca.pem, ca.key) and {len(files)} roles: {', '.join(files)}")
    for role, path in files.items():
        typer.echo(f"  {role:8s} --config {path}")


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-certs")


if __name__ == "__main__":
    main()
