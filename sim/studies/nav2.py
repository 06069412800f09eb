"""``vbm-eval nav2``: the live loop through ``vbm-nav2`` against a Nav2 robot, as three processes.

* ``--robot sim`` (default): ``vbm-robot --sim --nav2`` (the simulated robot behind NavigateToPose, amcl_pose
  and tf in the bridge's CDR; with ``--map cameras`` it also serves the 8 simulated cameras), ``vbm-nav2``, and
  ``vbm-run --robot external --world sim``: one unseen room per episode, planned on the chosen map.
* ``--robot standin``: ``vbm-nav2-standin`` (the scripted Nav2 stand-in), ``vbm-nav2``, and ``vbm-run --robot
  external --world none`` on a saved map (``--map file:ORTHO.npz``).

It reports how many base goals Nav2 reached (navigation only: a goal ends at the base pose), what the others
ended in, each goal's frame as it reached the server, the latencies, and whether ``vbm-replay --check``
re-plans every decision exactly.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import friendly, machine, write_json


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def run_study(
    out: Path,
    rooms: int = 10,
    seed: int = 5000,
    map_source: str = "sim-ortho",
    robot: str = "sim",
    start: str = "0,0,0",
    timeout_s: float = 600.0,
) -> dict:
    """Start the three processes, run ``rooms`` decisions, check the replay; -> the summary dict."""
    from vbm.execution.zconfig import free_port

    out.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    logs = {n: (out / f"{n}.log").open("w") for n in ("robot", "adapter", "run")}
    goals_log = out / "goals.jsonl"
    goals_log.unlink(missing_ok=True)
    run_json, rec = out / "run.json", out / "run.mcap"
    args = ["--robot", "external", "--endpoint", ep, "--episodes", str(rooms), "--json", str(run_json)]
    args += ["--record", str(rec), "--map", map_source, "--quiet"]
    if robot == "sim":
        cmd = [_bin("vbm-robot"), "--sim", "--nav2", "--endpoint", ep]
        if map_source == "cameras":
            cmd += ["--cameras", "8"]
            args += ["--calib", str(_true_calib(out / "calib_true.yaml"))]
        args += ["--world", "sim", "--seed", str(seed)]
    else:
        cmd = [_bin("vbm-nav2-standin"), "--endpoint", ep, "--start", start, "--log", str(goals_log)]
        args += ["--world", "none"]
    procs = [subprocess.Popen(cmd, stdout=logs["robot"], stderr=subprocess.STDOUT)]
    procs.append(
        subprocess.Popen([_bin("vbm-nav2"), "--endpoint", ep], stdout=logs["adapter"], stderr=subprocess.STDOUT)
    )
    t0 = time.perf_counter()
    try:
        rc = subprocess.run(
            [_bin("vbm-run"), *args], stdout=logs["run"], stderr=subprocess.STDOUT, timeout=timeout_s
        ).returncode
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
    wall = time.perf_counter() - t0
    summary = json.loads(run_json.read_text()) if run_json.exists() else {"error": "vbm-run wrote no JSON"}
    replay = subprocess.run([_bin("vbm-replay"), str(rec), "--check"], capture_output=True, text=True)
    eps = summary.get("episodes", [])
    finals = [a.get("final") or a.get("ack") or a.get("reason", "")[:20] for e in eps for a in e.get("attempts", [])]
    tracebacks = sum("Traceback" in (out / f"{n}.log").read_text() for n in ("robot", "adapter", "run"))
    in_order, n_goals = _statuses_in_order(rec)
    return {
        "robot": robot,
        "map": map_source,
        "rooms": rooms,
        "seed": seed,
        "vbm_run_exit": rc,
        "base_goals_reached": sum(1 for e in eps if e.get("outcome") == "succeeded"),
        "outcomes": summary.get("outcomes"),
        "goals_sent": summary.get("goals_sent"),
        "goal_ends": {s: finals.count(s) for s in sorted(set(finals))},
        "goals_statuses_in_order": f"{in_order}/{n_goals}",
        **_goal_requests(goals_log),
        "latency_s": summary.get("latency_s"),
        "replay_check_exit": replay.returncode,
        "replay_check": (replay.stdout.strip().splitlines() or [""])[-1],
        "tracebacks_in_logs": tracebacks,
        "wall_s": wall,
        "machine": machine(),
    }


def _statuses_in_order(rec: Path) -> tuple[int, int]:
    """Per goal of the recording's ``/vbm/status``: the ack first, then progress, one final status last;
    -> (goals whose statuses came in that order, goals)."""
    from mcap.reader import make_reader

    seq: dict[str, list[str]] = {}
    if not rec.exists():
        return 0, 0
    with rec.open("rb") as f:
        for _s, _c, msg in make_reader(f).iter_messages(topics=["/vbm/status"]):
            st = json.loads(msg.data)
            seq.setdefault(st.get("goal_id") or "", []).append(st.get("state", ""))
    finals = {"succeeded", "failed"}

    def legal(states: list[str]) -> bool:
        if states[0] == "rejected":
            return len(states) == 1
        body = states[1:-1]
        return states[0] == "accepted" and states[-1] in finals and all(s in ("navigating", "grasping") for s in body)

    return sum(legal(v) for v in seq.values()), len(seq)


def _goal_requests(path: Path) -> dict:
    """What the Nav2 stand-in got (its ``--log``): requests, and those that are valid NavigateToPose goals in
    frame ``map`` (finite pose); {} without a log (the simulated robot keeps none)."""
    if not path.exists():
        return {}
    reqs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    ok = [r for r in reqs if r.get("frame_id") == "map" and all(math.isfinite(v) for v in r.get("pose", [math.nan]))]
    return {"nav2_goal_requests": len(reqs), "nav2_goals_valid_in_map": len(ok)}


def _true_calib(path: Path) -> Path:
    """The simulated rig's true extrinsics as a calib file (what ``vbm-robot --sim --calib-out`` writes)."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.sim.rig.render import RigConfig, rig_poses

    rig = RigConfig()
    save_calib(path, {c: CameraCalib(rig.intrinsics, T) for c, T in rig_poses(rig).items()}, source="truth")
    return path


def _table(r: dict) -> str:
    lat = r.get("latency_s") or {}
    rows = [
        f"vbm-eval nav2: robot {r['robot']}, map {r['map']}, {r['rooms']} decisions from seed {r['seed']}",
        f"  base goals reached   {r['base_goals_reached']}/{r['rooms']}   outcomes {r['outcomes']}",
        f"  goals sent           {r['goals_sent']}   their ends {r['goal_ends']}   statuses in order "
        f"{r['goals_statuses_in_order']}",
        f"  vbm-replay --check   exit {r['replay_check_exit']}: {r['replay_check'][:90]}",
        f"  tracebacks in logs   {r['tracebacks_in_logs']}   wall {r['wall_s']:.1f} s",
    ]
    if "nav2_goal_requests" in r:
        n_ok, n_req = r["nav2_goals_valid_in_map"], r["nav2_goal_requests"]
        rows.append(f"  at the Nav2 server   {n_ok}/{n_req} valid in frame map")
    for stage in ("plan", "e2e", "ack", "execute"):
        if stage in lat:
            rows.append(f"  {stage:<8} median {1000 * lat[stage]['median']:8.1f} ms")
    return "\n".join(rows)


def register(app: typer.Typer) -> None:
    @app.command("nav2")
    @friendly
    def nav2_cmd(
        out: Annotated[Path, typer.Option(help="folder for the logs, recording and JSON")] = Path("out/nav2"),
        rooms: Annotated[int, typer.Option(min=1, help="decisions (with --robot sim: rooms, one per decision)")] = 10,
        seed: Annotated[int, typer.Option(help="first room's seed (--robot sim)")] = 5000,
        map_source: Annotated[str, typer.Option("--map", help="sim-ortho | cameras | file:ORTHO.npz")] = "sim-ortho",
        robot: Annotated[str, typer.Option(help="sim (vbm-robot --sim --nav2) | standin (vbm-nav2-standin)")] = "sim",
        start: Annotated[str, typer.Option(help="--robot standin: its start pose x,y,yaw")] = "0,0,0",
        json_out: Annotated[Path | None, typer.Option("--json", help="write the result here")] = None,
    ) -> None:
        """The loop through vbm-nav2 as three processes (see module doc).

        Examples:

          vbm-eval nav2 --rooms 10 --map cameras --json out/nav2_cameras.json

          vbm-eval nav2 --robot standin --map file:tests/data/ortho_seed0.npz --rooms 5 --start=-1.755,-0.621,0.781
        """
        if robot not in ("sim", "standin"):
            raise ValueError(f"--robot must be sim or standin, got {robot!r}")
        if robot == "standin" and not map_source.startswith("file:"):
            raise ValueError("--robot standin has no room to map: give a saved map (--map file:ORTHO.npz)")
        r = run_study(out, rooms, seed, map_source, robot, start)
        typer.echo(_table(r))
        write_json(json_out, r)
