"""``vbm-replay FILE.mcap [--check] [--json FILE]``: re-run planning from a recording and compare decisions
(or, one at a time: ``--dump-config``, ``--export-ros2 DIR``, ``--export-map DIR``, ``--repair OUT``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False)
ExportMapOpt = Annotated[
    Path | None,
    typer.Option(
        help="instead: write every recorded decision's ortho map (detail crop included) to this folder, one "
        "file per decision (DIR/ortho_e003.npz: vbm-run --map file:DIR/ortho_e003.npz plans on it)"
    ),
]


@app.command()
def replay_cmd(
    file: Annotated[Path, typer.Argument(help="an MCAP file written by vbm-run --record")],
    check: Annotated[bool, typer.Option(help="exit 1 on any difference or unreadable part")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the report here")] = None,
    export_ros2: Annotated[
        Path | None, typer.Option(help="instead: write the recording as a ROS 2 bag (rosbag2, MCAP) in this new folder")
    ] = None,
    distro: Annotated[
        str | None,
        typer.Option(
            help="--export-ros2: the ROS 2 whose rosbag2 reads the bag: humble (default; metadata version 5, which "
            "every distro from Humble on reads) or jazzy (version 9 with type hashes; Humble cannot read it)"
        ),
    ] = None,
    export_map: ExportMapOpt = None,
    repair: Annotated[
        Path | None,
        typer.Option(
            help="instead: write every readable record of a torn or damaged recording to this valid MCAP "
            "(exit 0: every record kept; 1: written, but some records were lost, the report says which)"
        ),
    ] = None,
    dump_config: Annotated[
        bool, typer.Option("--dump-config", help="print the config tree the recording was made with (YAML) and exit")
    ] = False,
) -> None:
    """Replay every decision of a recording with the recorded inputs and the recorded config tree; decisions
    must match exactly.

    Examples:

      vbm-replay out/demo.mcap --check

      vbm-replay out/demo.mcap --dump-config   (the tree it ran with: vbm-run --config it to run it again)

      vbm-replay out/demo.mcap --export-ros2 out/demo_ros2   (then: ros2 bag play out/demo_ros2)

      vbm-replay out/demo.mcap --export-ros2 out/demo_jazzy --distro jazzy   (as Jazzy's rosbag2 writes it)

      vbm-replay out/demo.mcap --export-map out/maps   (then: vbm-run --map file:out/maps/ortho_e000.npz ...)

      vbm-replay torn.mcap --repair fixed.mcap   (writer killed, or a corrupt chunk)

    --repair skips a corrupt chunk and keeps the rest; the report counts what was lost.

    Exit codes: 0 done (--repair: every record of FILE kept);
    1 --check found a difference or an unreadable part,
    or --repair had to drop records (OUT still holds all the rest),
    or --export-map found a decision whose map it could not rebuild, or none at all;
    2 bad input.
    """
    _one_job(check, json_out, dump_config=dump_config, repair=repair, export_ros2=export_ros2, export_map=export_map)
    if distro is not None and export_ros2 is None:
        _fail("--distro applies to --export-ros2 (the ROS 2 that reads the bag)")
    if dump_config:
        return _dump(file)
    if repair is not None:
        return _repair(file, repair, json_out)
    if export_ros2 is not None:
        return _export(file, export_ros2, distro)
    if export_map is not None:
        return _export_map(file, export_map, json_out)
    rep = _replay(file)
    _print_report(rep)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(rep, indent=1, default=float))
        typer.echo(f"wrote {json_out}")
    missing = rep["episodes_without_decision"]
    bad = rep["skipped"] or rep["stopped"] or rep["lost"]
    if check and (rep["matched"] != rep["decisions"] or rep["decisions"] == 0 or bad or missing):
        raise typer.Exit(1)


def _one_job(check: bool, json_out: Path | None, **jobs) -> None:
    """At most one of the jobs besides a replay (``--dump-config``, ``--repair``, ...), not with ``--check``, and
    ``--json`` only for a replay's, a repair's or a map export's report (written: checked before any work)."""
    from vbm.common.cli import check_writable

    given = ["--" + name.replace("_", "-") for name, on in jobs.items() if on not in (None, False)]
    if len(given) > 1:
        _fail(f"{' and '.join(given)} are separate jobs; give one of them")
    if check and given:
        _fail(f"--check applies to a replay, not to {given[0]}")
    if json_out is not None and given and given[0] not in ("--repair", "--export-map"):
        _fail(f"--json writes a replay's, a repair's or a map export's report, not one of {given[0]}")
    try:
        check_writable(json_out, "--json")
    except ValueError as exc:
        _fail(str(exc))


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _dump(file: Path) -> None:
    """The recording's config tree as YAML (defaults for a recording made before the tree was stored)."""
    from vbm.common.config import dump_config
    from vbm.logs.replay import ReplayError, read_recording, recorded_tree

    try:
        typer.echo(dump_config(recorded_tree(read_recording(file))), nl=False)
    except ReplayError as exc:
        _fail(str(exc))


def _repair(file: Path, out: Path, json_out: Path | None = None) -> None:
    from vbm.common.cli import check_writable
    from vbm.logs.repair import repair_recording

    try:
        check_writable(out, "--repair")
        rep = repair_recording(file, out)
    except ValueError as exc:
        _fail(str(exc))
    except OSError as exc:
        _fail(f"--repair: {exc.strerror or exc} ({exc.filename or out})")
    state = "was complete" if rep["complete"] else f"was torn ({rep['stopped']})"
    total = rep["messages_total"]
    kept = f"{rep['messages']}" + ("" if total is None else f" of {total}")
    typer.echo(f"wrote {out}: {kept} messages on {rep['channels']} channels; {file} {state}")
    n_lost = rep["messages_lost"]
    if rep["bytes_lost"] or n_lost != 0:
        n, more = rep["chunks_lost"], rep["chunks_lost_unknown"]
        chunks = f"{n} chunk" + ("" if n == 1 and not more else "s") + (" or more" if more else "")
        if more and not n:
            chunks = "an unknown number of chunks"
        typer.echo(
            f"lost: {chunks} ({rep['bytes_lost']} bytes), "
            + ("an unknown number of messages" if n_lost is None else f"{n_lost} messages"),
            err=True,
        )
    if rep["damaged"]:
        for line in rep["lost"][:10]:
            typer.echo(f"warning: {line}", err=True)
        if len(rep["lost"]) > 10:
            typer.echo(f"warning: ... and {len(rep['lost']) - 10} more lost parts", err=True)
    if json_out is not None:
        json_out.write_text(json.dumps(rep, indent=1))
        typer.echo(f"wrote {json_out}")
    if rep["damaged"]:
        raise typer.Exit(1)


def _export(file: Path, out: Path, distro: str | None) -> None:
    from vbm.logs.export_ros2 import DEFAULT_DISTRO, check_distro
    from vbm.logs.export_ros2 import export_ros2 as export
    from vbm.logs.replay import ReplayError, check_file

    try:
        distro = check_distro(DEFAULT_DISTRO if distro is None else distro.strip().lower())
        check_file(file)
        rep = export(file, out, distro)
    except (ReplayError, ValueError) as exc:
        _fail(str(exc))
    skipped = sum(rep["skipped"].values())
    typer.echo(
        f"wrote {out}: {rep['messages']} messages on {len(rep['topics'])} topics ({skipped} skipped), "
        f"rosbag2 metadata version {rep['version']} for ROS 2 {rep['distro']}"
    )


def _export_map(file: Path, out: Path, json_out: Path | None) -> None:
    """Every recorded decision's ortho map -> ``out/ortho_eNNN.npz`` (:mod:`vbm.logs.export_map`)."""
    from vbm.logs.export_map import export_maps
    from vbm.logs.replay import ReplayError

    try:
        rep = export_maps(file, out)
    except (ReplayError, ValueError) as exc:
        _fail(str(exc))
    except OSError as exc:
        _fail(f"--export-map: {exc.strerror or exc} ({exc.filename or out})")
    for m in rep["maps"]:
        crop = "" if m["detail"] is None else f" + detail crop {m['detail'][0]} x {m['detail'][1]}"
        typer.echo(f"wrote {m['path']}: episode {m['episode']}, {m['shape'][0]} x {m['shape'][1]} cells{crop}")
    typer.echo(f"{len(rep['maps'])} maps written to {out}")
    for why in rep["skipped"]:
        typer.echo(f"warning: not exported: {why}", err=True)
    for why in [*rep["lost"], *([rep["stopped"]] if rep["stopped"] else [])][:10]:
        typer.echo(f"warning: {why}; exported what was readable", err=True)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(rep, indent=1, default=float))
        typer.echo(f"wrote {json_out}")
    if rep["skipped"] or not rep["maps"]:
        if not rep["maps"]:
            typer.echo(f"warning: {file} holds no decision with a map: nothing exported", err=True)
        raise typer.Exit(1)


def _replay(file: Path) -> dict:
    from vbm.logs.replay import ReplayError, replay

    try:
        return replay(file)
    except ReplayError as exc:
        _fail(str(exc))


def _print_report(rep: dict) -> None:
    for r in rep["results"]:
        if r["match"]:
            typer.echo(f"episode {r['episode']:>3}: match ({r.get('planner')}, chosen {_fmt(r.get('chosen'))})")
        else:
            why = r.get("error") or "; ".join(r.get("diffs", []))
            typer.echo(f"episode {r['episode']:>3}: DIFFERENT: {why}")
    rate = rep["reproduction_rate"]
    typer.echo(
        f"{rep['matched']}/{rep['decisions']} decisions reproduced"
        + ("" if rate is None else f" ({100 * rate:.1f} %)")
        + f"; {rep['messages']} messages; map: {rep['map_replay']}"
    )
    for why in rep["skipped"][:10]:
        typer.echo(f"warning: {why}", err=True)
    if len(rep["skipped"]) > 10:
        typer.echo(f"warning: ... and {len(rep['skipped']) - 10} more unreadable messages", err=True)
    for why in rep["lost"][:10]:
        typer.echo(f"warning: {why}; replayed the rest", err=True)
    if len(rep["lost"]) > 10:
        typer.echo(f"warning: ... and {len(rep['lost']) - 10} more unreadable parts", err=True)
    if rep["stopped"]:
        typer.echo(f"warning: {rep['stopped']}; replayed what was readable", err=True)
    if rep["episodes_without_decision"]:
        typer.echo(f"warning: episodes {rep['episodes_without_decision']} have inputs but no decision", err=True)


def _fmt(p) -> str:
    return "-" if p is None else "(" + ", ".join(f"{v:.3f}" for v in p) + ")"


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-replay")


if __name__ == "__main__":
    main()
