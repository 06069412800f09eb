"""The robot as the analytic ortho map draws it, sampled once in its base frame: ``robots/NAME/robot_top.npz``.

    python -m vbm.sim.world.robot_template --robot robots/husky_panda.yaml

The analytic renderer (:func:`vbm.sim.world.ortho.render_ortho`, what stage 1 was trained on) shows the robot's
collision model from above; cameras see its visual meshes, and on camera maps stage 1 fails where the robot
looks different (BENCHMARKS.md). The planner knows its own body, so it draws it into every map the way
training saw it (:func:`vbm.policy.robot.stamp_self`), from this table: vertical rays on a ``--step`` grid over
the robot's box (its description's ``base.self_box``) in an empty room, robot at the origin, arm at rest;
height and colour per sample (floor where no ray hits the robot).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.robot_description import DEFAULT_ROBOT, RobotDescription, active_robot, use_robot

app = typer.Typer(add_completion=False)


def robot_top(step: float = 0.005, robot: RobotDescription | None = None) -> dict[str, np.ndarray]:
    """-> {"height": (Ny, Nx) float32 m, "rgb": (Ny, Nx, 3) uint8, "origin": (2,) base-frame x, y of sample
    [0, 0], "step": ()} over the robot's ``base.self_box`` (None: the active description); row j is
    y = origin_y + j step, column i is x = origin_x + i step."""
    from vbm.sim.world.bullet import COLOUR_FLOOR, SimWorld
    from vbm.sim.world.ortho import cast_rays
    from vbm.sim.world.scene import Box, SceneState

    robot = robot or active_robot()
    cx, cy, hx, hy = robot.base.self_box
    xs = np.arange(cx - hx, cx + hx + step / 2, step)
    ys = np.arange(cy - hy, cy + hy + step / 2, step)
    X, Y = np.meshgrid(xs, ys)
    table = Box(2.2, 2.2, 0.0, 0.4, 0.4, 0.5)  # far from the robot: an empty room around it
    scene = SceneState(table=table, cube=(2.2, 2.2, 0.0), cube_size=0.05, robot=(0.0, 0.0, 0.0))
    with SimWorld(robot) as world:
        world.load(scene)
        h, c, body = cast_rays(world, np.stack([X.ravel(), Y.ravel()], axis=1), 2.5)
        own = np.isin(body, [world.robot.base, world.robot.arm])
    h = np.where(own, h, 0.0).astype(np.float32).reshape(X.shape)
    c = np.where(own[:, None], c, np.array(COLOUR_FLOOR, np.uint8)).astype(np.uint8).reshape(*X.shape, 3)
    return {"height": h, "rgb": c, "origin": np.array([xs[0], ys[0]]), "step": np.array(step)}


@app.command()
def main(
    out: Annotated[
        Path | None, typer.Option(help="write the table here (default: the description's look.top_view)")
    ] = None,
    step: Annotated[float, typer.Option(min=0.001, max=0.03, help="sample spacing, m")] = 0.005,
    robot: Annotated[str, typer.Option(help="robot description: a shipped name or a YAML path")] = DEFAULT_ROBOT,
) -> None:
    """Sample the robot's top view as the analytic map draws it (see module doc).

    Example: python -m vbm.sim.world.robot_template --robot robots/husky_panda.yaml
    """
    desc = use_robot(robot)
    out = out if out is not None else desc.file(desc.look.top_view)
    t = robot_top(step, desc)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **t)
    ny, nx = t["height"].shape
    typer.echo(f"wrote {out}: {nx} x {ny} samples, {out.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    app()
