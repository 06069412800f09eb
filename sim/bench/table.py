"""``make bench``'s one table: Table I on the analytic map, on each weak scene family, on camera maps with each
extrinsics, and the planning time against NBS on the truth, each row with the command that made it.

    python -m vbm.sim.bench.table --out out/bench            # the full table (about an hour on 2 cores)
    python -m vbm.sim.bench.table --quick --out out/quick    # 5 scenes a row: a smoke run of every row
    python -m vbm.sim.bench.table --rows analytic,yaw45 --ray local --workers 2

Every row is a ``vbm-eval plan`` command, run as a user would run it (its own process; ``--ray`` passed on), its
JSON kept in ``--out``; the table is printed and written as ``table.json`` / ``table.md``. The seeds are fixed
and were not used in training or in tuning (the test scenes: 100000+ are Table I's, these start at 930000).
The families are the YAML files beside this module (``sim/bench/families/``), as ``vbm-eval plan --config``
takes them. With ``--ray``, a camera-map row calibrates the simulated rig once per shard (on the shard's first
room) instead of once per run, so its figures differ from the same row run locally.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

FAMILIES = Path(__file__).parent / "families"


def _family(name: str) -> tuple[str, str]:
    """``--config`` of a shipped family file, relative to the working directory where it lies below it."""
    path = FAMILIES / name
    try:
        return "--config", str(path.relative_to(Path.cwd()))
    except ValueError:
        return "--config", str(path)


METHODS = "nbs,vbm,vbm-hybrid"


@dataclass(frozen=True)
class Row:
    """One row: a name, what it measures, and its ``vbm-eval plan`` arguments (scenes and seed apart)."""

    name: str
    what: str
    scenes: int
    seed: int
    args: tuple[str, ...] = ()


ROWS = (
    Row("analytic", "default distribution, exact render", 60, 930000),
    Row("yaw45", "table yaw fixed at 45 deg", 30, 931000, _family("table_yaw45.yaml")),
    Row("yaw0", "table yaw fixed at 0 deg", 30, 932000, _family("table_yaw0.yaml")),
    Row("small-table", "small table (1.2 x 0.6 m)", 30, 933000, _family("small_table.yaml")),
    Row("clutter", "6-8 obstacles", 30, 934000, _family("clutter_6_8.yaml")),
    Row(
        "clutter-large",
        "8-10 obstacles of 0.4-0.6 m",
        30,
        935000,
        _family("clutter_8_10_large.yaml"),
    ),
    Row("rig-refined", "camera maps, mocap start + refinement", 20, 936000, ("--map", "sim-rig")),
    Row(
        "rig-aligned",
        "camera maps, mocap start + refinement + the robot as reference (the live loop's)",
        20,
        936000,
        ("--map", "sim-rig", "--extrinsics", "aligned"),
    ),
    Row(
        "rig-boxes",
        "camera maps, mocap start + 4 calibration boxes + refinement + the robot as reference",
        20,
        936000,
        ("--map", "sim-rig", "--extrinsics", "aligned", "--calib-objects"),
    ),
    Row(
        "rig-charuco",
        "camera maps, ChArUco start + refinement",
        20,
        936000,
        ("--map", "sim-rig", "--extrinsics", "charuco"),
    ),
    Row("rig-truth", "camera maps, true extrinsics", 20, 936000, ("--map", "sim-rig", "--extrinsics", "truth")),
)


def command(
    row: Row,
    scenes: int,
    json_path: Path,
    ray: str | None,
    workers: int,
    stage1: str | None = None,
    seed_shift: int = 0,
) -> list[str]:
    """The row's ``vbm-eval plan`` command line (as a list); ``stage1``: its ``--stage1`` (None: the planner's
    own, ``policy.stage1_model``), ``seed_shift``: added to the row's first seed (fresh scenes for a new
    measurement)."""
    seed = str(row.seed + seed_shift)
    cmd = ["vbm-eval", "plan", "--scenes", str(scenes), "--seed", seed, "--methods", METHODS, "--no-astar"]
    cmd += [*row.args, *(("--stage1", stage1) if stage1 else ()), "--json", str(json_path), "--quiet"]
    if ray:
        cmd += ["--ray", ray, "--workers", str(workers)]
    return cmd


def summarise(row: Row, res: dict, cmd: list[str], wall_s: float) -> dict:
    """The table's fields of one row from its ``vbm-eval plan`` JSON."""

    def rate(m: str, k: str):
        v = res.get(m, {}).get(k)
        return None if v is None else round(100 * v, 1)

    def ms(m: str):
        t = res.get(m, {}).get("planning_time_s", {})
        return None if not t or t.get("median") is None else round(1000 * t["median"], 1)

    return {
        "row": row.name,
        "what": row.what,
        "scenes": res.get("scenes_used"),
        "vbm_success": rate("vbm", "success_rate"),
        "hybrid_success": rate("vbm-hybrid", "success_rate"),
        "vbm_executes": rate("vbm", "executes_rate"),
        "nbs_success": rate("nbs", "success_rate"),
        "vbm_ms": ms("vbm"),
        "nbs_ms": ms("nbs"),
        "vbm_over_nbs_time": (round(ms("vbm") / ms("nbs"), 2) if ms("vbm") and ms("nbs") else None),
        "tight_share": (None if "success_margin" not in res else round(100 * res["success_margin"]["tight_share"], 1)),
        "wall_s": round(wall_s, 1),
        "command": shlex.join(cmd),
    }


COLUMNS = (
    ("row", "row"),
    ("scenes", "scenes"),
    ("vbm_success", "vbm %"),
    ("hybrid_success", "hybrid %"),
    ("vbm_executes", "executes %"),
    ("vbm_ms", "vbm ms"),
    ("nbs_ms", "NBS ms"),
    ("vbm_over_nbs_time", "vbm/NBS time"),
    ("tight_share", "tight rooms %"),  # no successful pose 3 mm clear of the boxes and the reach's edge
)


def markdown(rows: list[dict]) -> str:
    """The table as Markdown, one line per row, its command in the last column."""
    head = "| " + " | ".join(h for _, h in COLUMNS) + " | what | command |"
    sep = "|" + "---|" * (len(COLUMNS) + 2)
    body = [
        "| "
        + " | ".join("" if r[k] is None else str(r[k]) for k, _ in COLUMNS)
        + f" | {r['what']} | `{r['command']}` |"
        for r in rows
    ]
    return "\n".join([head, sep, *body])


app = typer.Typer(add_completion=False)


@app.command()
def main(
    out: Annotated[Path, typer.Option(help="folder for every row's JSON and the table")] = Path("out/bench"),
    rows: Annotated[
        str, typer.Option(help="comma list of rows (default: all): " + ",".join(r.name for r in ROWS))
    ] = "",
    quick: Annotated[bool, typer.Option(help="5 scenes a row (a smoke run of every row)")] = False,
    scenes: Annotated[int | None, typer.Option(min=1, help="scenes per row instead of each row's own count")] = None,
    ray: Annotated[str | None, typer.Option(help="pass --ray to every row (local, auto or an address)")] = None,
    workers: Annotated[int, typer.Option(min=1, help="with --ray local: CPUs")] = 2,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write the table's JSON here")] = None,
    stage1: Annotated[
        str | None,
        typer.Option(
            help="every row's vbm-eval plan --stage1 (a checkpoint, or shipped: stage1_equivariant; default: the "
            "planner's own, policy.stage1_model)"
        ),
    ] = None,
    seed_shift: Annotated[
        int, typer.Option(min=0, help="added to every row's first seed: the same rows on scenes not used before")
    ] = 0,
) -> None:
    """Run the bench rows and print one table (see module doc).

    Example: python -m vbm.sim.bench.table --quick --out out/quick

    Another stage 1 on fresh scenes: python -m vbm.sim.bench.table --stage1 out/s1.pt --seed-shift 40000
    """
    from vbm.common.cli import machine, write_json

    names = [r.strip() for r in rows.split(",") if r.strip()]
    unknown = sorted(set(names) - {r.name for r in ROWS})
    if unknown:
        raise typer.BadParameter(
            f"unknown rows {unknown}; choose from {','.join(r.name for r in ROWS)}", param_hint="--rows"
        )
    picked = [r for r in ROWS if not names or r.name in names]
    out.mkdir(parents=True, exist_ok=True)
    exe = Path(sys.executable).parent
    table = []
    for i, row in enumerate(picked, 1):
        n = 5 if quick else (scenes or row.scenes)
        path = out / f"{row.name}.json"
        cmd = command(row, n, path, ray, workers, stage1, seed_shift)
        typer.echo(f"[{i}/{len(picked)}] {shlex.join(cmd)}", err=True)
        t0 = time.perf_counter()
        res = subprocess.run([str(exe / cmd[0]), *cmd[1:]], capture_output=True, text=True)
        if res.returncode != 0:
            tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["no output"]
            typer.echo(f"row {row.name} failed (exit {res.returncode}): {tail[0]}", err=True)
            raise typer.Exit(1)
        table.append(summarise(row, json.loads(path.read_text()), cmd, time.perf_counter() - t0))
    doc = {
        "rows": table,
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
        "quick": quick,
        "stage1": stage1 or "policy",
        "seed_shift": seed_shift,
    }
    (out / "table.json").write_text(json.dumps(doc, indent=1))
    (out / "table.md").write_text(markdown(table) + "\n")
    write_json(json_out, doc)
    typer.echo(markdown(table))


if __name__ == "__main__":  # pragma: no cover
    from vbm.common.cli import run_app

    run_app(app, "python -m vbm.sim.bench.table")
