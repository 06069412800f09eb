"""What every command shares: one-line errors instead of tracebacks, the machine line, JSON output."""

from __future__ import annotations

import functools
import json
import platform
from pathlib import Path
from typing import Annotated

import typer

from vbm.common.config import ConfigError, dump_config, load_config
from vbm.common.robot_description import use_robot


def fail(msg: str, code: int = 2) -> None:
    """Print ``error: msg`` to stderr and exit with ``code``."""
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


OUTPUT_FILES = {"json_out": "--json", "plot": "--plot"}  # file outputs of every command, checked before work


def friendly(fn, extra_errors: tuple[type[BaseException], ...] = ()):
    """Turn known user errors (bad config, missing file, bad value) into one-line messages and exit code 2;
    the output files a command takes (:data:`OUTPUT_FILES`) are checked writable before it starts."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            for name, flag in OUTPUT_FILES.items():
                if isinstance(kwargs.get(name), Path):
                    check_writable(kwargs[name], flag)
            return fn(*args, **kwargs)
        except (ConfigError, FileNotFoundError, ValueError, *extra_errors) as exc:
            fail(str(exc))

    return wrapper


def machine() -> str:
    """The machine line written into every benchmark's JSON."""
    import os

    return f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"


def write_json(path: Path | None, data: dict) -> None:
    """Write ``data`` as indented JSON (floats for numpy scalars) and say so; None: do nothing."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=float))
    typer.echo(f"wrote {path}")


def serve_until(duration: float = 0.0) -> None:
    """Block a serving process until Ctrl-C / SIGTERM or, with ``duration`` > 0, that many seconds."""
    import signal
    import threading
    import time

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    t0 = time.monotonic()
    while not stop.wait(0.2):
        if duration and time.monotonic() - t0 > duration:
            return


def check_writable(path: Path | None, what: str = "output") -> None:
    """Fail early, with one line, if ``path`` cannot be written (before minutes of work are spent).

    Creates the parent folder if needed; leaves no file behind.
    Raises:
        ValueError: the path is a folder, or its folder cannot be created or written.
    """
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder, not a file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        existed = path.exists()
        with open(path, "ab"):
            pass
        if not existed:  # another process checking the same path at once (the ranks of a DDP run) may have
            path.unlink(missing_ok=True)  # removed it already
    except OSError as exc:
        raise ValueError(f"cannot write {what} {path}: {exc.strerror or exc}") from None


def run_app(app: typer.Typer, prog_name: str) -> None:
    """Run a typer app as a command: typer's own usage errors (a bad option value, an out-of-range number,
    an unknown option) become one line on stderr, ``PROG: error: ... (see PROG --help)``, exit code 2,
    instead of a multi-line box."""
    import sys

    # click's exception classes as typer has them (typer >= 0.2x vendors click; older typer re-exports it)
    usage_error = typer.BadParameter.__base__
    click_exception = usage_error.__base__
    try:
        rv = app(prog_name=prog_name, standalone_mode=False)
    except usage_error as exc:
        msg = " ".join(exc.format_message().split())
        typer.echo(f"{prog_name}: error: {msg} (see {prog_name} --help)", err=True)
        sys.exit(2)
    except typer.Abort:
        typer.echo(f"{prog_name}: interrupted", err=True)
        sys.exit(130)
    except click_exception as exc:
        typer.echo(f"{prog_name}: error: {' '.join(exc.format_message().split())}", err=True)
        sys.exit(exc.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)


ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="YAML of the config tree, any of its sections (--dump-config prints them all)"),
]
DumpOpt = Annotated[bool, typer.Option("--dump-config", help="print the effective config tree as YAML and exit")]


def effective_config(path: Path | None, overrides: dict | None = None, dump: bool = False, extra=None):
    """The command's config tree: ``path`` with the command's flags (``overrides``, dotted keys) on top; with
    ``dump``, print it as YAML and exit 0 (``extra(cfg) -> cfg`` fills sections a command validates itself, e.g.
    the simulator's ``scene``, before printing).

    Raises:
        ConfigError: unreadable file, unknown key or bad value (one line naming the key).
    """
    cfg = load_config(path, overrides)
    use_robot(cfg.robot.description)  # the process plans for the tree's robot (vbm.common.robot_description)
    if dump:
        typer.echo(dump_config(extra(cfg) if extra else cfg), nl=False)
        raise typer.Exit(0)
    return cfg
