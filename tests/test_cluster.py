"""Shards on Ray (``--ray local``, 2 CPUs): the same bytes as the local process pool, a killed worker's shard
is run again, an unreachable cluster is a one-line error."""

import json
import os
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

ray = pytest.importorskip("ray")

from vbm.sim import cluster  # noqa: E402


@pytest.fixture(scope="module")
def ray_up():
    """One Ray on this machine (2 CPUs) for the module: every --ray local below joins it, its workers keep their
    pybullet worlds (as on a cluster) and the start-up is paid once."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def _datagen(out: Path, *extra: str):
    from vbm.sim.studies.tables import datagen_app

    args = ["--out", str(out), "--scenes", "5", "--seed", "4100", "--shard-size", "2", "--workers", "2", "--quiet"]
    res = CliRunner().invoke(datagen_app, [*args, *extra])
    assert res.exit_code == 0, res.output
    return json.loads((out / "manifest.json").read_text())


def test_ray_datagen_writes_the_local_pools_bytes(tmp_path, ray_up):
    pool, on_ray = tmp_path / "pool", tmp_path / "ray"
    a = _datagen(pool)
    b = _datagen(on_ray, "--ray", "local")
    assert b["last_run"]["ray"] == "local" and a["last_run"]["ray"] is None
    strip = lambda m: {k: v for k, v in m.items() if k != "last_run"}  # noqa: E731 - wall time, workers, ray
    assert strip(a) == strip(b) and len(a["shards"]) == 3
    for s in a["shards"]:
        assert (pool / s["file"]).read_bytes() == (on_ray / s["file"]).read_bytes(), s["file"]


def _dies_once(job: tuple[str, int]) -> int:
    """Job ``i`` of 4; job 2 kills its worker process the first time (a crashed or evicted worker)."""
    folder, i = job
    mark = Path(folder) / f"died_{i}"
    if i == 2 and not mark.exists():
        mark.write_text("x")
        os._exit(1)
    return i * i


def test_a_killed_workers_shard_is_run_again(tmp_path, ray_up):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test file
    seen = []
    with cluster.session("local", 2):
        out = cluster.run(_dies_once, [(str(tmp_path), i) for i in range(4)], on_result=seen.append)
    assert sorted(out) == [0, 1, 4, 9] and sorted(seen) == sorted(out)
    assert (tmp_path / "died_2").exists()  # it did die once


def test_an_unreachable_cluster_is_a_one_line_error(tmp_path):
    from vbm.sim.studies.tables import datagen_app

    res = CliRunner().invoke(datagen_app, ["--out", str(tmp_path / "d"), "--scenes", "1", "--ray", "127.0.0.1:1"])
    assert res.exit_code == 2 and "--ray 127.0.0.1:1" in res.output and "Traceback" not in res.output, res.output


TIMING = ("time", "timings", "wall_s", "speedup", "machine", "ray")  # wall-clock fields differ between any two runs


def _untimed(o):
    if isinstance(o, dict):
        return {k: _untimed(v) for k, v in o.items() if not any(t in k for t in TIMING)}
    return [_untimed(v) for v in o] if isinstance(o, list) else o


@pytest.mark.parametrize(
    "args",
    [
        ["plan", "--scenes", "3", "--seed", "777000", "--methods", "nbs,vbm-hybrid", "--no-astar"],
        ["stage1", "--scenes", "3", "--seed", "777000"],
    ],
    ids=["plan", "stage1"],
)
def test_ray_evaluation_gives_the_local_json(args, tmp_path, ray_up):
    from vbm.sim.studies.cli import app

    local, on_ray = tmp_path / "local.json", tmp_path / "ray.json"
    res = CliRunner().invoke(app, [*args, "--json", str(local), "--quiet"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, [*args, "--json", str(on_ray), "--quiet", "--ray", "local", "--shard-size", "2"])
    assert res.exit_code == 0, res.output
    a, b = (json.loads(p.read_text()) for p in (local, on_ray))
    assert len(a["per_scene"]) == len(b["per_scene"]) >= 2
    assert _untimed(a) == _untimed(b)
