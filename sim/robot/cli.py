"""``vbm-robot --sim``: the simulated robot as a process, on the zenoh link of :mod:`vbm.execution.transport`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, effective_config

app = typer.Typer(add_completion=False)


@app.command()
def robot(
    sim: Annotated[
        bool,
        typer.Option("--sim", help="run the simulated robot (pybullet; robot.description: Husky + Panda by default)"),
    ] = False,
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    endpoint: Annotated[
        str | None, typer.Option(help="planner endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    ] = None,
    name: Annotated[str | None, typer.Option("--robot", help="robot name (zenoh key chunk)")] = None,
    drive_speed: Annotated[float | None, typer.Option(help="m/s; 0 teleports")] = None,
    duration: Annotated[float, typer.Option(help="exit after this many seconds (0: run until Ctrl-C)")] = 0.0,
    cameras: Annotated[
        int, typer.Option(min=0, max=32, help="also serve this many simulated cameras of the room (cam0, cam1, ...)")
    ] = 0,
    preview_hz: Annotated[float, typer.Option(min=0.0, help="camera preview rate (0: none)")] = 2.0,
    mocap_out: Annotated[
        Path | None, typer.Option(help="write the cameras' perturbed 'mocap' poses here (a calib file)")
    ] = None,
    calib_out: Annotated[Path | None, typer.Option(help="write the cameras' true poses here (a calib file)")] = None,
    calib_objects_out: Annotated[
        Path | None,
        typer.Option(
            help="--cameras --seed: four calibration boxes stand in the room loaded at start (the one vbm-calibrate "
            "calibrates on; the rooms vbm-run loads later come without them, as a user takes them away), and their "
            "file is written here for vbm-calibrate --calib-objects"
        ),
    ] = None,
    perturb: Annotated[str, typer.Option(help="mocap error: metres,degrees per camera")] = "0.05,3",
    seed: Annotated[
        int | None,
        typer.Option(help="load this seed's scene at start (a room for vbm-calibrate; default: empty until reset)"),
    ] = None,
    board: Annotated[
        Path | None,
        typer.Option(
            help="--cameras: a ChArUco board lies on the floor in every view (a board file; the bare floor "
            "when no scene is loaded), for vbm-calibrate --source cameras --init charuco"
        ),
    ] = None,
    lens: Annotated[
        str | None,
        typer.Option(help="--cameras: lens distortion of every camera, k1,k2[,p1,p2,k3] (plumb_bob; e.g. -0.05,0.06)"),
    ] = None,
    layout: Annotated[
        str,
        typer.Option(
            help="--cameras: vbm (our camera processes: view queryable, token) | realsense2_camera | orbbec_camera "
            "(as the official ROS 2 driver: every frame on its topics, 16UC1 depth, no queryable, no token)"
        ),
    ] = "vbm",
    nav2: Annotated[
        bool,
        typer.Option(
            "--nav2",
            help="speak Nav2 instead of our keys: NavigateToPose, amcl_pose and tf as zenoh-bridge-ros2dds carries "
            "them (then run vbm-nav2); navigation only",
        ),
    ] = False,
    robot_description: Annotated[
        str | None,
        typer.Option("--robot-description", help="robot.description: a shipped robot or a YAML path (husky_panda)"),
    ] = None,
) -> None:
    """Serve goals on vbm/<robot>/goal and report status, pose and liveliness; with --cameras, also the
    simulated cameras of the room, on the keys and queryables of real camera processes.

    Examples:

      vbm-robot --sim   (then, in another shell: vbm-run --robot external --world sim)

      vbm-robot --sim --cameras 8 --seed 0 --mocap-out m.yaml   (then: vbm-calibrate --source cameras
      --calib-init m.yaml --out c.yaml; vbm-run --robot external --world sim --map cameras --calib c.yaml)

      vbm-robot --sim --cameras 8 --seed 0 --mocap-out m.yaml --calib-objects-out objects.yaml   (then:
      vbm-calibrate --source cameras --calib-init m.yaml --calib-objects objects.yaml --align-robot --out c.yaml)

      vbm-robot --sim --nav2   (a simulated Nav2 robot; then: vbm-nav2, and vbm-run --robot external --world sim)
    """
    from vbm.common.cli import serve_until
    from vbm.common.config import ConfigError, load_board
    from vbm.common.keys import camera_layout
    from vbm.execution.zconfig import SessionError, client_mode, open_session
    from vbm.sim.robot.server import SimRobotServer
    from vbm.sim.world.config import scene_of, with_scene_defaults
    from vbm.sim.world.episodes import sim_settings

    if not sim:
        typer.echo(
            "error: only --sim is available here; a ROS 2 robot with Nav2 is driven through zenoh-bridge-ros2dds "
            "by vbm-nav2 (see README, 'A Nav2 robot from zero')",
            err=True,
        )
        raise typer.Exit(2)
    try:
        cfg = effective_config(
            config,
            {"zenoh.endpoint": endpoint, "zenoh.robot": name, "robot.description": robot_description},
            dump_config,
            extra=with_scene_defaults,
        )
        zs = cfg.zenoh
        settings = sim_settings(cfg)
        pert = _perturb(perturb)  # checked before anything starts
        spec = load_board(board) if board is not None else None
        topics = camera_layout(layout)  # a bad preset: one line
        distortion = _lens(lens)
        scene = None
        if seed is not None:
            from vbm.sim.world.scene import sample_scene

            scene = sample_scene(scene_of(cfg), seed)
        if calib_objects_out is not None:
            scene = _with_calib_objects(scene, cameras, cfg)
        session = open_session(client_mode(zs) if nav2 else zs, "robot")  # the planner routes it to vbm-nav2
    except (ConfigError, SessionError, ValueError) as exc:
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    speed = settings.drive_speed_m_s if drive_speed is None else drive_speed
    if nav2:
        from vbm.common.keys import ActionKeys
        from vbm.sim.robot.nav2 import SimNav2Server

        n2, rs = cfg.robot.nav2, cfg.robot
        server = SimNav2Server(
            session,
            zs.keys,
            ActionKeys(n2.action, n2.ros_namespace),
            n2.distro,
            rs.map_frame,
            rs.map_from_world,
            ws=cfg.workspace,
            drive_speed_m_s=speed,
        )
    else:
        server = SimRobotServer(
            session, zs.keys, cfg.workspace, drive_speed_m_s=speed, on_planner_lost=cfg.robot.on_planner_lost
        )
    if scene is not None:
        server.load(scene)
    server.start()
    cams = []
    if cameras:
        from vbm.calib.calibfile import CameraCalib, save_calib
        from vbm.sim.rig.cameras import serve_rig
        from vbm.sim.rig.render import RigConfig, perturb_pose, rig_poses

        rig = RigConfig(n_cameras=max(cameras, RigConfig().n_cameras), **distortion)
        drv = {} if layout == "vbm" else {"driver": True, "topics": topics, "depth_encoding": "16UC1"}
        cams = serve_rig(session, zs.keys, server, cameras, rig, board=spec, preview_hz=preview_hz, **drv)
        true = dict(list(rig_poses(rig).items())[:cameras])
        if calib_objects_out:
            from vbm.calib.objects import save_objects
            from vbm.sim.rig.mapper import SIM_CALIB_OBJECTS

            save_objects(calib_objects_out, list(SIM_CALIB_OBJECTS))
        if calib_out:
            save_calib(calib_out, {c: CameraCalib(rig.intrinsics, T) for c, T in true.items()}, source="truth")
        if mocap_out:
            m, deg = pert
            rng = np.random.default_rng([7919, 0])
            poses = {c: perturb_pose(T, m, deg, rng) for c, T in true.items()}
            save_calib(mocap_out, {c: CameraCalib(rig.intrinsics, T) for c, T in poses.items()}, source="mocap")
        typer.echo(f"serving {cameras} simulated cameras: {', '.join(true)}", err=True)
    where = server.akeys.send_goal if nav2 else zs.keys.goal
    typer.echo(f"sim robot '{zs.robot}' online: goals on {where}, connecting to {zs.endpoint}", err=True)
    try:
        serve_until(duration)
    finally:
        for c in cams:
            c.stop()
        server.stop()
        session.close()
    typer.echo(f"sim robot '{zs.robot}' stopped after {server.handled} goals", err=True)


def _with_calib_objects(scene, cameras: int, cfg):
    """The start room with the simulator's calibration boxes standing in it (ValueError, one line, where there
    are no cameras, no room, or the boxes do not fit: it names the next seeds where they do)."""
    from vbm.sim.rig.mapper import SIM_CALIB_OBJECTS, CalibObjectsDoNotFit, check_calib_objects_fit, with_calib_objects
    from vbm.sim.world.config import scene_of
    from vbm.sim.world.scene import SceneError, sample_scene

    if not cameras or scene is None:
        raise ValueError("--calib-objects-out needs --cameras and --seed (the room the rig calibrates on)")
    try:
        check_calib_objects_fit(scene, SIM_CALIB_OBJECTS)
    except CalibObjectsDoNotFit as exc:
        fits = []
        for s in range(scene.seed + 1, scene.seed + 200):
            try:
                check_calib_objects_fit(sample_scene(scene_of(cfg), s), SIM_CALIB_OBJECTS)
                fits.append(str(s))
            except (CalibObjectsDoNotFit, SceneError):
                continue
            if len(fits) == 3:
                break
        raise ValueError(f"--calib-objects-out: {exc}; they fit in rooms {', '.join(fits) or 'none near'}") from None
    return with_calib_objects(scene, SIM_CALIB_OBJECTS)


def _lens(text: str | None) -> dict[str, float]:
    """``--lens k1,k2[,p1,p2,k3]`` -> RigConfig's distortion fields ({} for none)."""
    if text is None:
        return {}
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 5) or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"--lens must be k1,k2 or k1,k2,p1,p2,k3 (finite numbers), got {text!r}")
    from pydantic import ValidationError

    from vbm.sim.rig.render import RigConfig

    d = dict(zip(("k1", "k2", "p1", "p2", "k3"), vals, strict=False))
    try:
        RigConfig(**d)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ValueError(f"--lens {err['loc'][0]}: {err['msg']}") from None
    return d


def _perturb(text: str) -> tuple[float, float]:
    try:
        m, deg = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--perturb must be 'metres,degrees', got {text!r}") from None
    return m, deg


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-robot")


if __name__ == "__main__":
    main()
