"""``vbm-camera DRIVER --camera NAME``: one camera as a process on zenoh
(:class:`~vbm.execution.cameras.link.CameraServer`); ``vbm-camera DRIVER --list``: the attached devices.

Drivers are registered camera sources (kind ``camera_driver`` of :mod:`vbm.common.registry`, called as
``factory(name, serial=..., file=..., width=..., height=..., fps=..., options=...)``): ``realsense`` (librealsense:
a device by ``--serial`` or a recording by ``--file``), ``orbbec`` (Orbbec SDK v2: a device by ``--serial`` or
an SDK ``.bag`` recording by ``--file``), ``sim`` (one camera of the simulated room; needs the ``sim``
extra). The process serves the preview topics (in the layout ``--layout`` names, default the config's
``cameras.layouts[NAME]`` / ``cameras.layout``), the averaged view queryable and a liveliness token until
Ctrl-C or ``--duration``.

Device controls (:mod:`vbm.execution.cameras.controls`): a driver's ``options_model`` checks the
``--option NAME=VALUE`` pairs before the device is opened (a bad name or value: one line, exit 2), and its
``list_devices()`` gives ``--list`` (exit 0 with devices, 1 with none, 2 when the SDK is not installed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, effective_config, fail

app = typer.Typer(add_completion=False)
LAYOUTS = ("vbm", "realsense2_camera", "orbbec_camera")  # vbm.common.keys.CAMERA_LAYOUTS, named for --help


@app.command()
def camera(
    driver: Annotated[str, typer.Argument(help="camera driver: realsense, orbbec or sim")],
    name: Annotated[
        str | None, typer.Option("--camera", help="camera name (the calib file's id, a key chunk); not with --list")
    ] = None,
    list_devices: Annotated[
        bool, typer.Option("--list", help="print the attached devices (serial, model, firmware, USB) and exit")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="with --list: print the devices as JSON")] = False,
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
    layout: Annotated[
        str | None,
        typer.Option(
            help="preview topics in this driver's layout: vbm (NAME/color/image_raw ...), realsense2_camera "
            "(camera/NAME/color/image_raw, .../aligned_depth_to_color/image_raw), orbbec_camera; default: the "
            "config's cameras.layouts[NAME] or cameras.layout (vbm)"
        ),
    ] = None,
    duration: Annotated[float, typer.Option(min=0.0, help="exit after this many seconds (0: until Ctrl-C)")] = 0.0,
    option: Annotated[
        list[str] | None,
        typer.Option(help="driver option NAME=VALUE (repeatable), e.g. realsense: emitter=off; sim: seed=4"),
    ] = None,
) -> None:
    """Serve one camera: preview topics, the averaged-view queryable vbm/cams/NAME/view, liveliness. Or list
    the devices a driver sees (--list).

    Examples:

      vbm-camera realsense --list   (serial, model, firmware, USB type; --json for scripts)

      vbm-camera realsense --camera cam0 --serial 123456789012 --endpoint tcp/192.168.1.10:7447

      vbm-camera realsense --camera cam0 --option visual_preset="High Accuracy" --option exposure=8500

      vbm-camera realsense --camera cam0 --file cam0.db3   (a librealsense recording, looped)

      vbm-camera orbbec --camera cam3 --serial AY3A1320012 --option laser=off --option exposure=auto

      vbm-camera realsense --camera cam0 --layout realsense2_camera   (preview on camera/cam0/color/image_raw ...)

      vbm-camera sim --camera cam2 --option seed=4   (camera 2 of the simulated room of scene seed 4)

    Driver options, --option NAME=VALUE (a live device only; checked before the device opens, then against its ranges):

      realsense visual_preset: Default, High Accuracy, High Density, Medium Density, Hand, Edge Enhancement, Custom, ...

      realsense emitter: on/off; laser_power: 0..360 mW; exposure: auto, or 1..200000 us (the stereo module's)

      orbbec depth_work_mode, preset: a name the device has (a preset e.g. Default, High Accuracy, Hand)

      orbbec laser, ldp (laser distance protection): on/off; laser_power: a level; exposure: auto, or device units

      sim seed: the scene; noise_seed: the depth noise
    """
    if list_devices:
        raise typer.Exit(_list(driver, as_json))
    if as_json:
        fail("--json goes with --list (vbm-camera DRIVER --list --json)")
    if name is None and not dump_config:
        fail("--camera NAME is needed (or --list to see the devices)")
    if depth_encoding not in ("32FC1", "16UC1"):
        fail(f"--depth-encoding must be 32FC1 or 16UC1, got {depth_encoding!r}")
    if layout is not None and layout not in LAYOUTS:
        fail(f"--layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    device = {"serial": serial, "file": file, "width": width, "height": height, "fps": fps}
    source, session, cfg, topics = _open(driver, name, config, dump_config, endpoint, layout, option, device)
    _serve(driver, name, source, session, cfg.zenoh, topics, preview_hz, depth_encoding, duration)


def _open(driver, name, config, dump_config, endpoint, layout, option, device):
    """Config, topics, the driver's options checked, then the device and the session: (source, session, config,
    topics). Every known failure is one line and exit 2 (nothing left open)."""
    from vbm.common.camera import CameraError
    from vbm.common.config import ConfigError
    from vbm.common.keys import check_chunk
    from vbm.common.registry import factory
    from vbm.execution.zconfig import SessionError, open_session

    source = session = None
    try:
        if name is not None:
            check_chunk(name, "camera name")
        cfg = _config(config, dump_config, endpoint, name, layout)
        zs = cfg.zenoh
        zs.keys.check_camera(name)
        topics = cfg.cameras.topics(name)
        make = factory("camera_driver", driver)
        kw = _driver_options(make, driver, option)  # before the device is opened
        source = _make(make, driver, name, device, kw)
        session = open_session(zs, "camera")
    except (ConfigError, SessionError, CameraError, ValueError) as exc:
        if source is not None:
            source.close()
        fail(str(exc).splitlines()[0] if str(exc).strip() else exc.__class__.__name__)
    return source, session, cfg, topics


def _config(config, dump_config, endpoint, name, layout):
    """The config tree with the flags on top; ``--layout`` becomes ``cameras.layouts[NAME]`` (so ``--dump-config``
    shows it; set as the whole mapping: a camera name may hold a '.')."""
    overrides = {"zenoh.endpoint": endpoint}
    if layout is None or name is None:
        return effective_config(config, overrides, dump_config)
    base = effective_config(config, overrides)
    layouts = {**base.cameras.model_dump(mode="json")["layouts"], name: layout}
    return effective_config(config, {**overrides, "cameras.layouts": layouts}, dump_config)


def _driver_options(make, driver: str, option: list[str] | None) -> dict:
    """The ``options=`` keyword for the driver: its ``options_model`` checked from the ``--option`` pairs (one-line
    OptionError naming the option and what it allows), or the plain pairs for a driver without a model."""
    from vbm.execution.cameras.controls import parse_pairs

    pairs = parse_pairs(option)
    if not pairs:
        return {}
    model = getattr(make, "options_model", None)
    return {"options": model.from_pairs(pairs) if model is not None else pairs}


def _make(make, driver: str, name: str, device: dict, kw: dict):
    if getattr(make, "options_model", None) is not None:
        return make(name, **device, **kw)
    try:
        return make(name, **device, **kw)
    except TypeError:
        if not kw:
            raise
        raise ValueError(f"camera driver {driver!r} takes no --option") from None


def _serve(driver, name, source, session, zs, topics, preview_hz, depth_encoding, duration) -> None:
    from vbm.common.cli import serve_until
    from vbm.execution.cameras.link import CameraServer

    server = CameraServer(
        session, zs.keys, source, preview_hz=preview_hz, depth_encoding=depth_encoding, topics=topics
    ).start()
    intr = source.intrinsics
    applied = getattr(source, "applied_options", None)
    typer.echo(
        f"camera {name} ({driver}, {intr.width} x {intr.height}) online: view on {zs.keys.cam_view(name)}, preview "
        f"on {zs.keys.cam_topic(name, 'color', topics)} ({topics.layout} layout)"
        + (f", options {', '.join(applied)}" if applied else "")
        + f", connecting to {zs.endpoint}",
        err=True,
    )
    try:
        serve_until(duration)
    finally:
        server.stop()
        source.close()
        session.close()
    typer.echo(f"camera {name} stopped after {server.views_served} views", err=True)


def _list(driver: str, as_json: bool) -> int:
    """Print the driver's devices; the exit code: 0 devices found, 1 none, 2 the SDK missing or failing."""
    import json

    from vbm.common.camera import CameraError
    from vbm.common.registry import factory
    from vbm.execution.cameras.controls import device_table

    try:
        lister = getattr(factory("camera_driver", driver), "list_devices", None)
        if lister is None:
            raise ValueError(f"camera driver {driver!r} has no device list (--list)")
        devices = list(lister())
    except (CameraError, ValueError) as exc:
        fail(str(exc).splitlines()[0])
    if as_json:
        typer.echo(json.dumps({"driver": driver, "count": len(devices), "devices": [d.as_dict() for d in devices]}))
    elif devices:
        typer.echo(device_table(devices))
    if not devices:
        typer.echo(f"no {driver} device found: is one connected (and its udev rules installed)?", err=True)
        return 1
    return 0


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-camera")


if __name__ == "__main__":
    main()
