"""The real-world path as separate processes over loopback zenoh, as a user runs it in simulation:

vbm-robot --sim --cameras 8 --seed 3 --mocap-out m.yaml   (the robot and its 8 camera endpoints)
vbm-calibrate --source cameras --calib-init m.yaml --out c.yaml
vbm-run --map cameras --calib c.yaml --robot external --world sim --episodes 2 --record run.mcap
vbm-replay run.mcap --check                               (re-maps from the recorded views)
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

from vbm.execution.zconfig import free_port


def _cli(module: str, *args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def test_robot_cameras_calibration_loop_and_replay_as_separate_processes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mocap, truth, calib = tmp_path / "m.yaml", tmp_path / "truth.yaml", tmp_path / "c.yaml"
    robot = subprocess.Popen(
        [sys.executable, "-m", "vbm.sim.robot.cli", "--sim", "--cameras", "8", "--seed", "3", "--endpoint", endpoint,
         "--mocap-out", str(mocap), "--calib-out", str(truth), "--preview-hz", "0", "--duration", "400"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.time() + 60
        while not (mocap.exists() and truth.exists()) and time.time() < deadline and robot.poll() is None:
            time.sleep(0.2)
        assert mocap.exists(), robot.stderr.read() if robot.poll() is not None else "no mocap file"

        cal = _cli(
            "vbm.calib.cli", "--source", "cameras", "--calib-init", str(mocap), "--endpoint", endpoint,
            "--frames", "10", "--out", str(calib), "--truth", str(truth), "--json", str(tmp_path / "c.json"),
        )  # fmt: skip
        assert cal.returncode == 0, cal.stdout + cal.stderr
        rep = json.loads((tmp_path / "c.json").read_text())
        assert rep["source"] == "cameras" and sorted(rep["frames_kept"]) == [f"cam{i}" for i in range(8)]
        assert rep["initial"]["translation_error_m"]["max"] > 0.049  # the 5 cm / 3 deg mocap start
        assert rep["translation_error_m"]["max"] < 0.03 and rep["rotation_error_deg"]["max"] < 0.5, rep

        cfg = tmp_path / "run.yaml"
        cfg.write_text("cameras:\n  n_frames: 10\n  view_timeout_s: 30\n")
        out, rec = tmp_path / "r.json", tmp_path / "r.mcap"
        run = _cli(
            "vbm.execution.run_cli", "--config", str(cfg), "--robot", "external", "--world", "sim",
            "--endpoint", endpoint, "--map", "cameras", "--calib", str(calib), "--planner", "nbs-map",
            "--episodes", "2", "--seed", "3", "--json", str(out), "--record", str(rec),
        )  # fmt: skip
        assert run.returncode == 0, run.stdout + run.stderr
        data = json.loads(out.read_text())
        assert data["success_rate"] == 1.0, [e.get("reason") for e in data["episodes"]]
        assert data["map_source"].startswith("cameras (8 over zenoh")
    finally:
        robot.terminate()
        robot.wait(20)

    check = _cli("vbm.logs.replay_cli", str(rec), "--check", "--json", str(tmp_path / "rep.json"))
    assert check.returncode == 0, check.stdout + check.stderr
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["maps_remade"] == 2 and rep["maps_matched"] == 2 and rep["matched"] == 2, rep
