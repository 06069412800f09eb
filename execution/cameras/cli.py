"""``vbm-camera DRIVER --camera NAME``: one camera as a process on zenoh
(:class:`~vbm.execution.cameras.link.CameraServer`).

Drivers are registered camera sources (kind ``camera_driver`` of :mod:`vbm.common.registry`, called as
``factory(name, serial=..., file=..., width=..., height=..., fps=...)``): ``realsense`` (librealsense: a
device by ``--serial`` or a recording by ``--file``), ``orbbec`` (Orbbec SDK v2: a device by ``--serial`` or
an SDK ``.bag`` recording by ``--file``), ``sim`` (one camera of the simulated room; needs the ``sim``
extra). The process serves the preview topics, the averaged
view queryable and a liveliness token until Ctrl-C or ``--duration``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, effective_config

app = typer.Typer(add_completion=False)


@app.command()
def camera(
    driver: Annotated[str, typer.Argument(help="camera driver: realsense, orbbec or sim")],
    name: Annotated[str, typer.Option("--camera", help="camera name (the calib file's id, a key chunk)")],
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    endpoint: Annotated[str | None, typer.Option(help="planner endpoint to connect to (zenoh.endpoint)")] = None,
    serial: Annotated[str | None, typer.Option(help="device serial number (default: the first one found)")] = None,
    file: Annotated[Path | None, typer.Option(help="play a recording instead of a device")] = None,
    width: Annotated[int, typer.Option(min=16, help="image width (devices)")] = 640,
    height: Annotated[int, typer.Option(min=16, help="image height (devices)")] = 480,
    fps: Annotated[int, typer.Option(min=1, help="frame rate (devices)")] = 30,
    preview_hz: Annotated[float, typer.Option(min=0.0, help="preview rate of the image topics (0: none)")] = 2.0,
    depth_encoding: Annotated[str, typer.Option(help="preview depth: 32FC1 (m) or 16UC1 (mm)")] = "32FC1",
    duration: Annotated[float, typer.Option(min=0.0, help="exit after this many seconds (0: until Ctrl-C)")] = 0.0,
    option: Annotated[
        list[str] | None, typer.Option(help="driver option KEY=VALUE (repeatable), e.g. sim: seed=4")
    ] = None,
) -> None:
    """Serve one camera: preview topics, the averaged-view queryable vbm/cams/NAME/view, liveliness.

    Examples:

      vbm-camera realsense --camera cam0 --serial 123456789012 --endpoint tcp/192.168.1.10:7447

      vbm-camera realsense --camera cam0 --file cam0.db3   (a librealsense recording, looped)

      vbm-camera orbbec --camera cam3 --serial AY3A1320012 --endpoint tcp/192.168.1.10:7447

      vbm-camera sim --camera cam2 --option seed=4   (camera 2 of the simulated room of scene seed 4)
    """
    from vbm.common.camera import CameraError
    from vbm.common.cli import serve_until
    from vbm.common.config import ConfigError
    from vbm.execution.cameras.link import CameraServer
    from vbm.execution.zconfig import SessionError, open_session

    if depth_encoding not in ("32FC1", "16UC1"):
        typer.echo(f"error: --depth-encoding must be 32FC1 or 16UC1, got {depth_encoding!r}", err=True)
        raise typer.Exit(2)
    source = session = None
    try:
        zs = effective_config(config, {"zenoh.endpoint": endpoint}, dump_config).zenoh
        zs.keys.check_camera(name)
        source = _open_driver(driver, name, option, serial=serial, file=file, width=width, height=height, fps=fps)
        session = open_session(zs, "camera")
    except (ConfigError, SessionError, CameraError, ValueError) as exc:
        if source is not None:
            source.close()
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    server = CameraServer(session, zs.keys, source, preview_hz=preview_hz, depth_encoding=depth_encoding).start()
    intr = source.intrinsics
    typer.echo(
        f"camera {name} ({driver}, {intr.width} x {intr.height}) online: view on {zs.keys.cam_view(name)}, "
        f"connecting to {zs.endpoint}",
        err=True,
    )
    try:
        serve_until(duration)
    finally:
        server.stop()
        source.close()
        session.close()
    typer.echo(f"camera {name} stopped after {server.views_served} views", err=True)


def _open_driver(driver: str, name: str, option: list[str] | None, **device):
    """The registered camera driver, opened with the device settings and the ``--option KEY=VALUE`` pairs."""
    from vbm.common import registry

    make = registry.factory("camera_driver", driver)
    opts = {}
    for item in option or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--option must be KEY=VALUE, got {item!r}")
        opts[key.strip()] = value.strip()
    kw = {"options": opts} if opts else {}
    try:
        return make(name, **device, **kw)
    except TypeError:
        if not opts:
            raise
        raise ValueError(f"camera driver {driver!r} takes no --option") from None


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-camera")


if __name__ == "__main__":
    main()
