"""Stage 1 under torchrun: 2 CPU processes (gloo) take the steps of 1 process at the same global batch, rank 0
writes a checkpoint vbm-eval reads, and a killed run resumes from it."""

import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch
from typer.testing import CliRunner

from vbm.policy.model import Stage1Config
from vbm.sim.datagen.scenes import generate
from vbm.sim.world.config import SceneConfig
from vbm.train.model import build

TINY = ["--widths", "2,2,2,2", "--dim", "2", "--crop", "9", "--batch", "4", "--val", "1", "--lr", "1e-3", "--quiet"]
# conv biases right in front of a batch norm: their gradient is 0 in exact arithmetic, so Adam turns float noise
# (summation order, thread count) into steps of +-lr; every other weight has a real gradient
PRE_NORM_BIAS = re.compile(r"\.module\.[03]\.bias$")
TOL = 1e-6  # max abs weight difference after 2 Adam steps at lr 1e-3 (measured: 3e-8)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp") / "d"
    generate(out, scenes=9, seed=300, cfg=SceneConfig(), workers=1, shard_size=3, progress=False)
    return out  # 8 training scenes + 1 held out: 2 steps of 4 per epoch


def _torchrun(args: list[str], **kw) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += ["-m", "vbm.sim.datagen.train_cli", "stage1", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, **kw)


def _finish(proc: subprocess.Popen) -> str:
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    return out


def _train(args: list[str]):
    from vbm.sim.datagen.train_cli import app

    res = CliRunner().invoke(app, ["stage1", *args])
    assert res.exit_code == 0, res.output
    return res.output


def _weights(path) -> dict:
    ck = torch.load(path, weights_only=False)
    names = [n for n, _ in build(Stage1Config(**ck["config"])).named_parameters()]
    return {n: ck["train_state"][n] for n in names if not PRE_NORM_BIAS.search(n)}


def _max_diff(a: dict, b: dict) -> float:
    return max((a[k] - b[k]).abs().max().item() for k in a)


def test_two_processes_take_the_steps_of_one_at_the_same_global_batch(data, tmp_path):
    two, one, whole = tmp_path / "two.pt", tmp_path / "one.pt", tmp_path / "whole.pt"
    proc = _torchrun(["--data", str(data), "--out", str(two), "--epochs", "1", *TINY])
    _train(["--data", str(data), "--out", str(one), "--epochs", "1", "--accum", "2", *TINY])
    _train(["--data", str(data), "--out", str(whole), "--epochs", "1", *TINY])
    out = _finish(proc)
    assert "2 processes, 2 scenes each per step" in out and out.count("wrote") == 1  # rank 0 alone logs
    ck = torch.load(two, weights_only=False)
    assert ck["train"]["processes"] == 2 and ck["progress"]["step"] == 2
    # the same steps as one process putting each batch of 4 through in the same 2 parts ...
    assert _max_diff(_weights(two), _weights(one)) < TOL
    # ... and not those of one process normalising the whole batch at once (the comparison can fail)
    assert _max_diff(_weights(two), _weights(whole)) > 100 * TOL

    from vbm.sim.studies.cli import app

    res = CliRunner().invoke(app, ["stage1", "--ckpt", str(two), "--data", str(data), "--quiet"])
    assert res.exit_code == 0 and "IoU" in res.output, res.output


def test_a_killed_run_resumes_from_rank_0s_checkpoint(data, tmp_path):
    ck = tmp_path / "run.pt"
    args = ["--data", str(data), "--out", str(ck), "--ckpt-every", "1", *TINY]
    proc = _torchrun([*args, "--epochs", "1000"], start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while not (ck.exists() and torch.load(ck, weights_only=False)["progress"]["step"] >= 3):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[0]
            time.sleep(0.2)
    finally:  # torchrun's agent stops its workers on SIGTERM (a SIGKILL would orphan them)
        os.killpg(proc.pid, signal.SIGTERM)
        proc.communicate(timeout=60)
    step = torch.load(ck, weights_only=False)["progress"]["step"]
    epoch = torch.load(ck, weights_only=False)["progress"]["epoch"]
    # resumed on one process putting each batch through in the same 2 parts (the steps the 2 processes take)
    out = _train([*args, "--epochs", str(epoch + 1), "--accum", "2"])
    assert f"resuming {ck}" in out, out
    after = torch.load(ck, weights_only=False)["progress"]
    assert after["epoch"] == epoch + 1 and after["step"] >= step


def test_a_batch_that_does_not_split_is_refused(data, tmp_path):
    from vbm.sim.datagen.train_cli import app

    bad = [a if a != "4" else "3" for a in TINY]
    res = CliRunner().invoke(
        app, ["stage1", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--accum", "2", *bad]
    )
    assert res.exit_code == 2 and "--batch 3" in res.output, res.output


def test_stage2_on_two_processes_writes_one_checkpoint_the_planner_loads(data, tmp_path):
    from vbm.policy.gnn import load_checkpoint

    ck = tmp_path / "gnn.pt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += ["-m", "vbm.sim.datagen.train_cli", "stage2", "--data", str(data), "--out", str(ck)]
    cmd += ["--interactions", "16", "--batch", "4", "--scenes", "6", "--val", "2", "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.count("wrote") == 1, res.stdout
    net, meta = load_checkpoint(ck)
    assert meta["processes"] == 2 and meta["interactions"] == 16 and 0.0 <= meta["success_last100"] <= 1.0
