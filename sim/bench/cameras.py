"""Capture benchmark: 8 averaged views x N frames from the simulated cameras over zenoh, all cameras at once
versus one after another, in the same run (the cameras pace their frames at the rig's 30 fps).

    python -m vbm.sim.bench.cameras --frames 50 --repeats 3 --json out/bench_cameras.json

Prints a table (median wall seconds per capture of all views) and writes JSON. The first capture after a
scene change also renders the views (pybullet, about 0.4 s per 640 x 480 camera); it is timed apart.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False)


@app.command()
def main(
    frames: Annotated[int, typer.Option(min=1, max=600, help="frames averaged per view")] = 50,
    cameras: Annotated[int, typer.Option(min=1, max=32, help="simulated cameras")] = 8,
    repeats: Annotated[int, typer.Option(min=1, help="captures per mode")] = 3,
    seed: Annotated[int, typer.Option(help="scene seed")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
) -> None:
    """Median capture time of all views, parallel vs sequential (see module doc).

    Example: python -m vbm.sim.bench.cameras --frames 50 --repeats 3 --json out/bench_cameras.json
    """
    from vbm.common.cli import machine, write_json
    from vbm.execution.cameras.link import request_views
    from vbm.sim.bench.loopback import session_pair
    from vbm.sim.rig.cameras import serve_rig
    from vbm.sim.rig.render import RigConfig
    from vbm.sim.robot.server import SimRobotServer, reset_sim_robot
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    rig = RigConfig()
    names = [f"cam{i}" for i in range(cameras)]
    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        cams = serve_rig(rs, s.keys, robot, cameras, rig, preview_hz=0)
        try:
            reset_sim_robot(ps, s.keys, sample_scene(SceneConfig(), seed), timeout=3.0, retry_s=10.0)
            t0 = time.perf_counter()
            first = request_views(ps, s.keys, names, frames, timeout=120.0)
            t_first = time.perf_counter() - t0
            bad = [r.error for r in first.values() if r.error]
            if bad:
                raise typer.Exit(f"error: {bad[0]}")
            par, seq = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                request_views(ps, s.keys, names, frames, timeout=120.0)
                par.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                for n in names:
                    request_views(ps, s.keys, [n], frames, timeout=120.0)
                seq.append(time.perf_counter() - t0)
        finally:
            for c in cams:
                c.stop()
            robot.stop()
    out = {
        "cameras": cameras,
        "frames": frames,
        "fps": rig.fps,
        "resolution": [rig.width, rig.height],
        "floor_s": frames / rig.fps,
        "first_with_render_s": t_first,
        "parallel_s": par,
        "sequential_s": seq,
        "parallel_median_s": statistics.median(par),
        "sequential_median_s": statistics.median(seq),
        "speedup": statistics.median(seq) / statistics.median(par),
        "machine": machine(),
    }
    size = f"{rig.width} x {rig.height}"
    typer.echo(f"{cameras} views x {frames} frames at {rig.fps:.0f} fps (floor {out['floor_s']:.2f} s), {size}")
    typer.echo(f"  first capture (renders the views too): {t_first:.2f} s")
    typer.echo(f"  parallel   median {out['parallel_median_s']:.2f} s  {[round(v, 2) for v in par]}")
    typer.echo(f"  sequential median {out['sequential_median_s']:.2f} s  {[round(v, 2) for v in seq]}")
    typer.echo(f"  parallel is {out['speedup']:.2f}x faster (same run)")
    write_json(json_out, out)


if __name__ == "__main__":
    app()
