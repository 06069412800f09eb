"""``vbm-eval faults``: the fault suite (:mod:`vbm.sim.studies.faults`) as a command: one row per case, JSON, exit 1
on any failure."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, check_writable, effective_config, friendly, machine, write_json


def register(app: typer.Typer) -> None:
    @app.command("faults")
    @friendly
    def faults_cmd(
        json_out: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
        only: Annotated[str | None, typer.Option(help="comma-separated case names (default: all)")] = None,
        fast: Annotated[
            bool, typer.Option(help="in-process cases only, robot in this process (what tests run)")
        ] = False,
        config: ConfigOpt = None,
        dump_config: DumpOpt = False,
    ) -> None:
        """Run the fault cases on loopback (robot and planner killed, floods, intruders with and without
        secure mode, a camera dying mid-capture, corrupt recordings, bad command lines).

        Example: vbm-eval faults --json out/faults.json

        The cases set up their own sessions (free loopback ports) and rooms: --config is read and checked, and
        --dump-config prints it, but no case takes its settings from it.
        """
        effective_config(config, None, dump_config)
        from vbm.sim.studies.faults import ALL, FAST, run_case

        check_writable(json_out, "--json")
        names = [n.strip() for n in only.split(",")] if only else list(FAST if fast else ALL)
        unknown = [n for n in names if n not in ALL]
        if unknown:
            raise ValueError(f"--only: unknown case(s) {', '.join(unknown)}; cases: {', '.join(ALL)}")
        rows = []
        for name in names:
            case = run_case(name, fast)
            rows.append(case)
            typer.echo(f"{'PASS' if case.ok else 'FAIL'}  {case.name:20s} {case.observed}")
            typer.echo(f"      {'':20s} expected: {case.expected}")
        n_ok = sum(c.ok for c in rows)
        typer.echo(f"{n_ok}/{len(rows)} cases pass")
        write_json(json_out, {"cases": [dataclasses.asdict(c) for c in rows], "passed": n_ok, "machine": machine()})
        if n_ok != len(rows):
            raise typer.Exit(1)
