"""``vbm-run --forever``: decisions without a count limit until SIGINT or SIGTERM, then a clean end (the current
decision finished, the recording closed and replayable, the summary written, exit 0); a second signal abandons
the decision in flight and its goal is cancelled on the robot."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vbm.execution.messages import FAILED
from vbm.execution.zconfig import loopback_settings, open_session
from vbm.logs.replay import read_recording
from vbm.logs.replay_cli import app as replay_app
from vbm.sim.bench.loopback import wait_until
from vbm.sim.robot.server import SimRobotServer


def _start(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path]:
    """``vbm-run ARGS`` as its own process (the nbs-map planner: no model to load), output in a log file."""
    log = tmp_path / "vbm-run.log"
    cmd = [sys.executable, "-m", "vbm.execution.run_cli", "--planner", "nbs-map", *args]
    with open(log, "w") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, text=True), log


def _episode_lines(log: Path) -> list[str]:
    return [ln for ln in log.read_text().splitlines() if ln.startswith("episode ")]


def _ended(proc: subprocess.Popen, log: Path, timeout: float) -> str:
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        pytest.fail(f"vbm-run did not end within {timeout} s of the signal:\n{log.read_text()[-3000:]}")
    text = log.read_text()
    assert code == 0 and "Traceback" not in text, f"exit {code}\n{text[-3000:]}"
    return text


def _check(mcap: Path, n: int) -> None:
    rec = read_recording(mcap)
    assert rec.complete and len(rec.decisions) >= n  # footer written: a valid MCAP file
    res = CliRunner().invoke(replay_app, [str(mcap), "--check"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_forever_runs_until_a_signal_and_ends_cleanly(tmp_path, sig):
    """The embedded demo robot, no count limit: decisions go on past the default 5 until the signal; then exit 0,
    the JSON summary says which signal ended it, and the recording replays exactly."""
    mcap, out = tmp_path / "run.mcap", tmp_path / "run.json"
    proc, log = _start(tmp_path, "--forever", "--record", str(mcap), "--json", str(out))
    try:
        assert wait_until(lambda: len(_episode_lines(log)) >= 6, 30.0, period=0.05), log.read_text()[-3000:]
    finally:
        proc.send_signal(sig)
    text = _ended(proc, log, 15.0)
    assert f"{sig.name}: ending the run after the current decision" in text
    data = json.loads(out.read_text())
    assert data["n_episodes"] >= 6 and data["signal"] == sig.name and data["stopped"] is None
    assert len(data["episodes"]) == data["n_episodes"] == len(_episode_lines(log))
    _check(mcap, data["n_episodes"])


@pytest.fixture
def external_robot():
    """A simulated robot in this process for ``vbm-run --robot external --world sim``; it drives at 5 cm/s
    (``drive_speed_m_s``), so a goal is in flight for seconds."""
    s = loopback_settings()
    rs = open_session(s, "robot")  # connects (with retries) once vbm-run listens
    robot = SimRobotServer(rs, s.keys, drive_speed_m_s=0.05).start()
    yield s, robot
    robot.stop()
    rs.close()


def test_a_second_signal_abandons_the_decision_and_cancels_its_goal(tmp_path, external_robot):
    """SIGTERM while the robot drives: the run waits for the decision; a second signal (SIGINT here) ends the wait
    at once, the goal is cancelled on the robot (it stops: ``failed``, ``cancelled``), no further goal is sent,
    the decision is ``interrupted``, exit 0, and the recording replays."""
    s, robot = external_robot
    mcap, out = tmp_path / "run.mcap", tmp_path / "run.json"
    args = ["--forever", "--robot", "external", "--world", "sim", "--endpoint", s.endpoint]
    proc, log = _start(tmp_path, *args, "--record", str(mcap), "--json", str(out))
    try:
        assert wait_until(lambda: robot.running is not None, 30.0, period=0.01), log.read_text()[-3000:]
        goal = robot.running
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        assert proc.poll() is None and robot.running == goal  # the first signal lets the decision go on
    finally:
        proc.send_signal(signal.SIGINT)
    t0 = time.perf_counter()
    text = _ended(proc, log, 10.0)
    assert time.perf_counter() - t0 < 5.0  # not the drive's end (0.32 m at 5 cm/s)
    assert "abandoning the current decision" in text
    assert wait_until(lambda: any(st.state == FAILED for st in robot._seen.get(goal, [])), 5.0)
    final = [st for st in robot._seen[goal] if st.state == FAILED][0]
    assert final.reason.startswith("cancelled"), final
    assert robot.handled == 1  # nothing sent after it
    data = json.loads(out.read_text())
    ep = data["episodes"][-1]
    assert data["n_episodes"] == 1 and ep["outcome"] == "interrupted" and data["goals_sent"] == 1, ep
    _check(mcap, 1)


def test_forever_with_trigger_decides_on_request_until_a_signal(tmp_path):
    """``--forever --trigger``: one decision per message on the trigger key, and a signal while waiting for the
    next one ends the run at once (exit 0, summary and recording complete)."""
    s = loopback_settings()
    rs = open_session(s, "robot")
    robot = SimRobotServer(rs, s.keys).start()
    mcap, out = tmp_path / "run.mcap", tmp_path / "run.json"
    args = ["--forever", "--trigger", "--robot", "external", "--world", "sim", "--endpoint", s.endpoint]
    proc, log = _start(tmp_path, *args, "--record", str(mcap), "--json", str(out))
    try:
        assert wait_until(lambda: "waiting for a message on" in log.read_text(), 30.0, period=0.05), log.read_text()
        for n in (1, 2):
            rs.put(s.keys.trigger, b"{}")
            assert wait_until(lambda n=n: len(_episode_lines(log)) >= n, 20.0, period=0.02), log.read_text()
        time.sleep(0.3)
        assert len(_episode_lines(log)) == 2  # no request, no decision
        proc.send_signal(signal.SIGTERM)
        _ended(proc, log, 10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        robot.stop()
        rs.close()
    data = json.loads(out.read_text())
    assert data["n_episodes"] == 2 and data["success_rate"] == 1.0 and data["signal"] == "SIGTERM"
    _check(mcap, 2)
