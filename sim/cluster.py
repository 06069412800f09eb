"""Shards of simulator work as Ray tasks (the ``cluster`` extra): datagen shards, evaluation shards.

``--ray local`` starts Ray on this machine with as many CPUs as ``--workers``; ``--ray auto`` joins the cluster this
node belongs to; ``--ray HOST:PORT`` or ``--ray ray://HOST:10001`` joins a remote one. Each shard is one task,
retried (``retries`` times) when its worker process dies or it raises; results come back as tasks finish, so the
callers order them (by shard index) before writing anything, and the same seeds give the same files and JSON as
the local process pool. The task functions are the ones the local pool runs (module-level, so Ray's workers
import them from the installed package); a worker keeps its pybullet world between tasks.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from typing import Annotated, Any

import typer

RETRIES = 3  # attempts after the first, per shard
RAY_HELP = (
    "run the shards as Ray tasks: 'local' (Ray on this machine, --workers CPUs), 'auto' (this node's cluster), "
    "or a cluster address (HOST:PORT, ray://HOST:10001); needs the cluster extra"
)
RayOpt = Annotated[str | None, typer.Option(help=RAY_HELP, metavar="local|auto|ADDRESS")]


def _ray():
    try:
        import ray
    except ImportError:  # pragma: no cover - the extra is installed in the test environment
        raise ValueError("--ray needs Ray: pip install 'vbm-stack[cluster]'") from None
    return ray


@contextlib.contextmanager
def session(address: str, cpus: int) -> Iterator[None]:
    """Ray for the duration of the block: started here (``local``, ``cpus`` CPUs, shut down after) or joined."""
    ray = _ray()
    if not address:
        raise ValueError("--ray needs an address: local, auto, HOST:PORT or ray://HOST:PORT")
    if address not in ("local", "auto"):
        _reachable(address)  # Ray itself retries an unreachable head for minutes
    owned = not ray.is_initialized()
    if owned:
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address == "local":
            kw["num_cpus"] = cpus
        else:
            kw["address"] = address
        try:
            ray.init(**kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ValueError(f"--ray {address}: cannot reach a Ray cluster ({str(exc).splitlines()[0]})") from None
    try:
        yield
    finally:
        if owned:
            ray.shutdown()


def _reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse (one line) a ``[ray://]HOST:PORT`` address that does not take a TCP connection within ``timeout_s``."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--ray {address}: give local, auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(f"--ray {address}: cannot reach a Ray cluster there ({exc.strerror or exc})") from None


def run(
    fn: Callable[[Any], Any],
    jobs: Iterable[Any],
    retries: int = RETRIES,
    on_result: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``fn(job)`` for every job as a Ray task (inside :func:`session`); returns the results in completion order
    and calls ``on_result`` on each as it arrives (a progress bar). A task whose worker dies or that raises is
    run again, up to ``retries`` times; after that its error ends the run."""
    ray = _ray()
    task = ray.remote(max_retries=retries, retry_exceptions=True)(fn)
    pending = [task.remote(job) for job in jobs]
    out = []
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        try:
            res = ray.get(done[0])
        except ray.exceptions.RayError as exc:
            raise RuntimeError(f"a shard failed {retries + 1} times: {str(exc).splitlines()[0]}") from None
        out.append(res)
        if on_result is not None:
            on_result(res)
    return out


def seed_shards(seed: int, scenes: int, size: int) -> list[tuple[int, int, int]]:
    """(index, first seed, scenes) of every shard of the seeds ``seed .. seed + scenes - 1``, ``size`` a shard."""
    return [(i, first, min(size, seed + scenes - first)) for i, first in enumerate(range(seed, seed + scenes, size))]


def run_shards(fn: Callable[[Any], Any], jobs: list[tuple], address: str, cpus: int, desc: str, progress: bool = True):
    """Evaluation shards on Ray (:func:`session`, :func:`run`) behind one progress bar: each job is a tuple
    ``(index, scenes, ...)`` and ``fn`` returns a tuple that starts with that index; the results come back sorted
    by it (seed order)."""
    from tqdm import tqdm

    scenes = {job[0]: job[1] for job in jobs}
    bar = tqdm(total=sum(scenes.values()), desc=f"{desc} (ray)", unit="scene", disable=not progress)
    with session(address, cpus):
        res = run(fn, jobs, on_result=lambda r: bar.update(scenes[r[0]]))
    bar.close()
    return sorted(res, key=lambda r: r[0])
