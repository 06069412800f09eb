"""The costmap's shortest paths in a child process (policy.costmap_process): the same numbers as the thread's,
and the thread's whenever the child cannot answer."""

import numpy as np
import pytest

from vbm.policy.navigation import path_costs
from vbm.policy.path_worker import PathWorker, request


def _occ(seed: int, shape=(60, 70)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    occ = np.zeros(shape, bool)
    for _ in range(6):
        v, u = rng.integers(0, shape[0] - 8), rng.integers(0, shape[1] - 8)
        occ[v : v + rng.integers(2, 8), u : u + rng.integers(2, 8)] = True
    return occ


@pytest.fixture
def worker():
    w = PathWorker()
    assert w.wait_ready(60.0), w._failed
    yield w
    w.close()


def test_child_gives_the_threads_numbers(worker):
    for seed in range(4):
        occ = _occ(seed)
        occ[28:33, 33:38] = False  # a free start
        want = path_costs(occ, 0.03, 0.09, (30, 35))
        got = worker.submit(occ, 0.03, 0.09, (30, 35)).result()
        assert got.dtype == np.float64 and got.shape == occ.shape
        np.testing.assert_array_equal(got, want)
        assert np.isfinite(got).sum() > 100 and got[30, 35] == 0.0
    assert worker.alive


def test_answers_made_here_when_the_child_cannot(worker):
    occ = _occ(7)
    want = path_costs(occ, 0.03, 0.2, (5, 5))
    first = worker.submit(occ, 0.03, 0.2, (5, 5))
    second = worker.submit(occ, 0.03, 0.2, (5, 5))  # takes the pipe over: the first is answered here
    np.testing.assert_array_equal(first.result(), want)
    np.testing.assert_array_equal(second.result(), want)
    off = worker.submit(occ, 0.03, 0.2, (-1, 5)).result()  # a start off the grid: all unreachable, made here
    assert np.isinf(off).all()
    assert worker.alive
    worker._proc.kill()  # the child dies between requests ...
    worker._proc.wait()
    np.testing.assert_array_equal(worker.submit(occ, 0.03, 0.2, (5, 5)).result(), want)
    assert not worker.alive and "Error" in worker._failed  # ... once: the thread makes every answer from now on
    np.testing.assert_array_equal(worker.submit(occ, 0.03, 0.2, (5, 5)).result(), want)


def test_ctrl_c_is_the_parents(worker):
    """SIGINT (a terminal's Ctrl-C reaches the whole process group) leaves the child serving."""
    import os
    import signal
    import time

    os.kill(worker._proc.pid, signal.SIGINT)
    time.sleep(0.3)
    occ = _occ(2)
    np.testing.assert_array_equal(worker.submit(occ, 0.03, 0.09, (4, 4)).result(), path_costs(occ, 0.03, 0.09, (4, 4)))
    assert worker.alive and worker._proc.poll() is None


def test_child_killed_with_an_answer_on_its_way(worker):
    occ = _occ(3, (120, 120))
    want = path_costs(occ, 0.03, 0.2, (60, 60))
    pending = worker.submit(occ, 0.03, 0.2, (60, 60))
    worker._proc.kill()
    np.testing.assert_array_equal(pending.result(), want)
    assert not worker.alive


def test_request_without_worker_is_made_at_once():
    occ = _occ(1)
    np.testing.assert_array_equal(request(occ, 0.03, 0.2, (2, 3)).result(), path_costs(occ, 0.03, 0.2, (2, 3)))


def test_planner_decides_the_same_with_and_without_the_child(world):
    from vbm.common.config import PolicySettings
    from vbm.common.workspace import DEFAULT_WORKSPACE
    from vbm.policy.path_worker import shared_worker
    from vbm.policy.plan import Policy
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    assert shared_worker().wait_ready(60.0)
    on, off = Policy(), Policy(settings=PolicySettings(costmap_process=False))
    for seed in (3, 11):
        scene = sample_scene(SceneConfig(), seed)
        world.load(scene)
        om, robot = render_ortho(world, DEFAULT_WORKSPACE), np.array(scene.robot)
        a, b = on.plan(om, robot, rank=3), off.plan(om, robot, rank=3)
        assert a.chosen is not None and np.array_equal(a.kvu, b.kvu)
        np.testing.assert_array_equal(a.candidates, b.candidates)
    assert shared_worker().alive


def test_a_forked_process_gets_its_own_child():
    """A process forked after the first plan does not share its parent's pipe (nor end its child)."""
    import multiprocessing as mp

    from vbm.policy.path_worker import shared_worker

    parent = shared_worker()
    assert parent.wait_ready(60.0)
    occ = _occ(5)
    want = path_costs(occ, 0.03, 0.09, (1, 1))

    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_in_fork, args=(q, occ))
    p.start()
    got, child_pid = q.get(timeout=60)
    p.join(30)
    np.testing.assert_array_equal(got, want)
    assert child_pid != parent._proc.pid and p.exitcode == 0
    assert parent.alive  # the fork's exit closed nothing of the parent's
    np.testing.assert_array_equal(parent.submit(occ, 0.03, 0.09, (1, 1)).result(), want)


def _in_fork(q, occ):
    from vbm.policy.path_worker import shared_worker

    w = shared_worker()
    w.wait_ready(60.0)
    q.put((w.submit(occ, 0.03, 0.09, (1, 1)).result(), w._proc.pid))
