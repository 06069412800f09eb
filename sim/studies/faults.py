"""The fault suite (``vbm-eval faults``): the stack's processes on loopback, attacked and broken on purpose.

Each case returns a :class:`Case`: what should happen, what did, and whether that is a pass. The cases:

* ``flood``: 500 goals in 1 s from a third session (stale and malformed ones) at a robot process
  (``vbm-robot --sim``): every one answered, none executed after its deadline, the planner's own goals
  acked in <= 100 ms meanwhile, the robot alive, its peak memory reported;
* ``secure_injection``: in secure mode (``vbm-certs``), intruders with the viewer's certificate and with
  another name of the same CA inject goals, forge statuses for a goal the planner sent, ask for a reset and
  flood 500 goals: 0 executed, 0 believed, 0 answered; the planner's goals all delivered over TLS;
* ``robot_killed``: the robot process killed (SIGKILL) while it drives: the planner knows within 2 s; a
  new robot process takes the next goal;
* ``planner_killed``: ``vbm-run --record`` killed (SIGKILL) after two finished episodes: the recording
  replays what it holds, ``--repair`` makes it readable by the mcap library with every message kept;
* ``planner_lost``: ``vbm-run`` killed (SIGKILL) while its goal drives: the robot, watching the planner's
  liveliness token, stops within 0.5 s and the goal fails ``planner_lost``;
* ``robot_restarted``: the robot killed after its first goal of four, a new robot process up 2 s later: the
  run waits for it and makes all its decisions (the goal the robot died under may end ``robot_offline``, or
  succeeded when it died just after it: a CI run met the first);
* ``bad_messages``: robot poses in another frame, with a malformed stamp, or far outside the workspace are
  ``bad_pose`` decisions; 200 malformed status and pose messages are counted, logged at most once per key per
  second, and raise nothing;
* ``cancel_flood``: 10k cancels for goals the robot does not hold leave no state and reject no later goal;
* ``camera_hangs``: a camera that holds its token but never answers costs the timeout twice, then at most
  ``cameras.unhealthy_grace_s`` more per decision;
* ``damaged_chunk``: one flipped bit in chunk 2 of a recording: ``--repair`` keeps >= 90 % of the messages;
* ``camera_dies``: one of two cameras vanishes mid-capture: the other's view arrives, the dead one is
  named with a reason, nothing hangs;
* ``corrupt_recordings``: truncations at 10 / 50 / 90 %, flipped bytes, a malformed JSON message, wrong
  field types, an MCAP of another program, an empty and a random file: ``vbm-replay`` gives no traceback;
* ``bad_cli``: over 100 bad command lines across every command: no traceback, a non-zero exit.

``fast=True`` runs the in-process cases only (the tests run those: ``tests/test_faults.py``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbm.common.config import RunSettings, ZenohSettings
from vbm.execution.messages import ACCEPTED, NAVIGATING, SUCCEEDED, Goal, Status
from vbm.execution.transport import PlannerLink
from vbm.execution.zconfig import loopback_settings, open_session
from vbm.sim.bench.loopback import session_pair, wait_until
from vbm.sim.robot.server import SimRobotServer, reset_sim_robot
from vbm.sim.world.baselines import nbs
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.scene import sample_scene

SEED = 3  # the scene the robot cases use


@dataclass
class Case:
    name: str
    expected: str
    observed: str
    ok: bool
    detail: dict = field(default_factory=dict)


def _robot_process(endpoint: str, *extra: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "vbm.sim.robot.cli", "--sim", "--endpoint", endpoint, "--seed", str(SEED), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _peak_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


# ------------------------------------------------------------------------------------------ cases
def flood(fast: bool = False, n: int = 500) -> Case:
    """See module doc. ``fast``: the robot in this process (no peak memory)."""
    s = loopback_settings()
    proc = robot = rs = None
    scene = sample_scene(SceneConfig(), SEED)
    with open_session(s, "planner") as ps, PlannerLink(ps, s.keys) as pl:
        try:
            if fast:
                rs = open_session(s, "robot")
                robot = SimRobotServer(rs, s.keys).start()
                robot.load(scene)
            else:
                proc = _robot_process(s.endpoint)
            if not pl.wait_robot(60.0):
                return Case("flood", "robot online", "the robot did not come online", False)
            reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=20.0)
            heard: list[Status] = []
            intruder = open_session(s.model_copy(update={"mode": "client"}), "client")  # the planner routes for it
            sub = intruder.declare_subscriber(
                s.keys.status, lambda smp: heard.append(Status.decode(smp.payload.to_bytes()))
            )
            pose = nbs(scene).pose
            past = time.time_ns() - 10**9
            acks, t0 = [], time.perf_counter()
            for i in range(n):
                if i % 5 == 4:
                    intruder.put(s.keys.goal, b'{"type": "goal", "id": "flood-%d", "x": [' % i)  # malformed
                else:
                    intruder.put(s.keys.goal, Goal(f"flood-{i}", *pose, deadline_ns=past).encode())
                if i % 100 == 50:  # the planner's own goal, in the middle of the flood
                    ack = pl.send_goal(Goal(f"own-{i}", *pose), ack_timeout=1.0, retries=0)
                    acks.append(ack)
                    if ack.accepted:
                        pl.wait_result(f"own-{i}", 10.0)
                time.sleep(max(0.0, t0 + (i + 1) / n - time.perf_counter()))  # n goals in 1 s
            flood_s = time.perf_counter() - t0

            def answered() -> int:  # flood goals with a status (a malformed one's status has no id)
                ids = {st.goal_id for st in heard if (st.goal_id or "").startswith("flood-")}
                return len(ids) + sum(st.goal_id is None for st in heard)

            wait_until(lambda: answered() >= 0.8 * n, timeout=10.0)
            time.sleep(0.5)
            executed = [st for st in heard if st.state == ACCEPTED and (st.goal_id or "").startswith("flood-")]
            ack_ms = [1000 * a.ack_s for a in acks if a.ack_s is not None]
            alive = proc.poll() is None if proc else True
            rss = _peak_rss_mb(proc.pid) if proc else None
            sub.undeclare()
            intruder.close()
        finally:
            if robot is not None:
                robot.stop()
            if rs is not None:
                rs.close()
            if proc is not None:
                proc.kill()
                proc.wait(10)
    own_ok = len(ack_ms) == len(acks) and all(a.accepted for a in acks) and max(ack_ms, default=1e9) <= 100.0
    ok = not executed and own_ok and alive and answered() >= 0.95 * n
    return Case(
        "flood",
        f"{n} goals in 1 s: none executed past its deadline; own goals acked <= 100 ms; robot alive",
        f"{len(executed)} executed, {answered()} of {n} answered in {flood_s:.2f} s; own goals "
        f"{sum(a.accepted for a in acks)}/{len(acks)} accepted, ack max {max(ack_ms, default=float('nan')):.1f} ms; "
        f"robot {'alive' if alive else 'DEAD'}" + (f", peak RSS {rss:.0f} MB" if rss else ""),
        ok,
        {"executed": len(executed), "answered": answered(), "ack_ms": ack_ms, "peak_rss_mb": rss},
    )


def secure_injection(n_flood: int = 500) -> Case:
    """See module doc."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    from vbm.common.config import load_config
    from vbm.execution.secure import make_leaf, role_files, tls_options
    from vbm.execution.zconfig import free_port

    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    files = role_files(tmp, "sim", 0, f"tls/127.0.0.1:{free_port()}")
    ca = x509.load_pem_x509_certificate((tmp / "ca.pem").read_bytes())
    ca_key = serialization.load_pem_private_key((tmp / "ca.key").read_bytes(), None)
    make_leaf(tmp, "someone", ca, ca_key, [])
    pz = load_config(files["planner"]).zenoh
    keys = pz.keys
    scene = sample_scene(SceneConfig(), SEED)
    executed = believed = answered = 0
    delivered = sent = 0
    with open_session(pz, "planner") as ps, open_session(load_config(files["robot"]).zenoh, "robot") as rs:
        robot = SimRobotServer(rs, keys).start()
        try:
            with PlannerLink(ps, keys) as pl:
                if not pl.wait_robot(10.0):
                    return Case("secure_injection", "robot online over TLS", "no robot", False)
                reset_sim_robot(ps, keys, scene, timeout=3.0, retry_s=10.0)
                pose = nbs(scene).pose
                for cn in ("viewer", "someone"):
                    opts = {k: str(tmp / v) if isinstance(v, str) else v for k, v in tls_options(cn, False).items()}
                    with open_session(ZenohSettings(mode="client", endpoint=pz.endpoint, options=opts), "client") as s:
                        time.sleep(0.3)
                        before = robot.handled
                        own = f"own-{cn}"
                        pl.board.expect(own)
                        s.put(keys.status, Status(own, ACCEPTED).encode())
                        s.put(keys.status, Status(own, SUCCEEDED).encode())
                        for i in range(n_flood):
                            s.put(keys.goal, Goal(f"evil-{cn}-{i}", *pose).encode())
                        answered += sum(r.ok is not None for r in s.get(keys.sim_reset, payload=b"{}", timeout=1.0))
                        time.sleep(0.5)
                        executed += robot.handled - before
                        believed += len(pl.board.history(own))
                for i in range(10):
                    sent += 1
                    ack = pl.send_goal(Goal(f"ok-{i}", *pose), ack_timeout=2.0)
                    delivered += bool(ack.accepted and pl.wait_result(f"ok-{i}", 10.0).status.state == SUCCEEDED)
        finally:
            robot.stop()
    ok = executed == 0 and believed == 0 and answered == 0 and delivered == sent
    return Case(
        "secure_injection",
        "intruders (viewer cert, other name of the CA): 0 goals executed, 0 statuses believed, 0 resets; "
        "planner goals all delivered",
        f"{executed} executed of {2 * n_flood} injected, {believed} forged statuses believed, {answered} resets "
        f"answered; planner goals {delivered}/{sent} delivered over TLS",
        ok,
        {"executed": executed, "believed": believed, "answered": answered, "delivered": delivered, "sent": sent},
    )


def robot_killed() -> Case:
    """See module doc."""
    s = loopback_settings()
    scene = sample_scene(SceneConfig(), SEED)
    with open_session(s, "planner") as ps, PlannerLink(ps, s.keys) as pl:
        proc = _robot_process(s.endpoint, "--drive-speed", "0.05")
        try:
            if not pl.wait_robot(60.0):
                return Case("robot_killed", "robot online", "the robot did not come online", False)
            reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=20.0)
            pose = nbs(scene).pose
            ok_ack = pl.send_goal(Goal("doomed", *pose), ack_timeout=2.0).accepted
            pl.board.wait("doomed", {NAVIGATING}, 5.0)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
            t0 = time.perf_counter()
            res = pl.wait_result("doomed", timeout=20.0)
            seen_s = time.perf_counter() - t0
            proc = _robot_process(s.endpoint)
            back = pl.wait_robot(60.0)
            after = None
            if back:
                reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=20.0)
                ack = pl.send_goal(Goal("after-restart", *pose), ack_timeout=2.0)
                after = pl.wait_result("after-restart", 10.0).status if ack.accepted else ack.status
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)
    offline = res.status is None and res.reason.startswith("robot_offline")
    ok = ok_ack and offline and seen_s <= 2.0 and after is not None and after.state == SUCCEEDED
    return Case(
        "robot_killed",
        "kill -9 while driving: robot_offline within 2 s; a restarted robot takes the next goal",
        f"{res.reason.split(':')[0] or res.status} after {seen_s:.2f} s; after restart: "
        f"{after.state if after else 'no robot'}",
        ok,
        {"seen_s": seen_s},
    )


def planner_killed() -> Case:
    """See module doc."""
    from mcap.reader import make_reader

    from vbm.logs.repair import repair_recording
    from vbm.logs.replay import read_recording, replay

    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    rec = tmp / "run.mcap"
    cmd = [sys.executable, "-m", "vbm.execution.run_cli", "--episodes", "50", "--seed", "5", "--record", str(rec)]
    proc = subprocess.Popen(cmd + ["--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
            try:
                if rec.exists() and len(read_recording(rec).outcomes) >= 2:
                    break
            except Exception:  # noqa: BLE001 - nothing readable yet
                pass
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    got = read_recording(rec)
    fixed = tmp / "fixed.mcap"
    info = repair_recording(rec, fixed)
    with open(fixed, "rb") as f:
        n_lib = sum(1 for _ in make_reader(f).iter_messages())
    rep = replay(fixed)
    finished = len(got.outcomes)
    ok = finished >= 2 and n_lib == got.messages and rep["matched"] >= finished and not got.complete
    return Case(
        "planner_killed",
        "kill -9 mid-recording: every finished episode kept; --repair readable by the mcap library",
        f"{finished} finished episodes, {got.messages} messages read; repaired file: {n_lib} messages via "
        f"make_reader, {rep['matched']}/{rep['decisions']} decisions reproduced",
        ok,
        {"messages": got.messages, "repaired": info["messages"]},
    )


def planner_lost() -> Case:
    """See module doc."""
    s = loopback_settings()
    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    cfg = tmp / "c.yaml"
    cfg.write_text("run:\n  result_timeout_s: 60\n")
    args = ("--config", str(cfg), "--episodes", "1", "--seed", "11", "--quiet")
    proc = vbm_run_process(s.endpoint, tmp / "vbm-run.log", *args)
    rs = robot = None
    try:
        rs = open_session(s, "robot")
        robot = SimRobotServer(rs, s.keys, drive_speed_m_s=0.05).start()  # a goal drives for seconds
        if not wait_until(lambda: robot.running is not None, timeout=120.0):
            return Case("planner_lost", "a goal running", "vbm-run sent no goal", False)
        gid = robot.running
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGKILL)
        t0 = time.perf_counter()
        wait_until(lambda: bool(robot._seen.get(gid)) and robot._seen[gid][-1].is_final, timeout=10.0)
        took = time.perf_counter() - t0
        last = robot._seen[gid][-1]
    finally:
        if robot is not None:
            robot.stop()
        if rs is not None:
            rs.close()
        proc.kill()
        proc.wait(10)
    ok = last.is_final and last.reason_code == "planner_lost" and took < 0.5
    return Case(
        "planner_lost",
        "kill -9 of vbm-run while its goal drives: the robot stops within 0.5 s, the goal fails planner_lost",
        f"goal {last.state} ({last.reason_code}) {1000 * took:.0f} ms after the kill",
        ok,
        {"stop_ms": 1000 * took},
    )


def vbm_run_process(endpoint: str, log: Path, *args: str) -> subprocess.Popen:
    """``vbm-run --robot external --world sim --planner nbs-map`` as its own process on ``endpoint``."""
    cmd = [sys.executable, "-m", "vbm.execution.run_cli", "--robot", "external", "--world", "sim"]
    cmd += ["--endpoint", endpoint, "--planner", "nbs-map", *args]
    with open(log, "w") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, text=True)


def robot_restarted() -> Case:
    """See module doc."""
    s = loopback_settings()
    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    cfg, out, log = tmp / "c.yaml", tmp / "run.json", tmp / "vbm-run.log"
    cfg.write_text("run:\n  robot_wait_s: 60\n")
    proc = vbm_run_process(s.endpoint, log, "--config", str(cfg), "--episodes", "4", "--seed", "20", "--json", str(out))
    sessions, robots = [], []
    try:
        for _ in range(2):
            sessions.append(open_session(s, "robot"))
            robots.append(SimRobotServer(sessions[-1], s.keys).start())
            if len(robots) == 1:
                if not wait_until(lambda: robots[0].handled >= 1, timeout=120.0):
                    return Case("robot_restarted", "a first goal", "vbm-run sent no goal", False)
                robots[0].crash()
                sessions[0].close()
                time.sleep(2.0)
        code = proc.wait(180)
    finally:
        proc.kill()
        for r in robots:
            r.stop()
        for ss in sessions[1:]:
            ss.close()
    d = json.loads(out.read_text()) if out.exists() else {}
    outcomes = [r["outcome"] for r in d.get("episodes", [])]
    # the goal the robot died under may end robot_offline (killed mid-goal) or succeeded (killed just after it);
    # every other decision is made as without the fault (one of these rooms has no pose for nbs-map: no_candidate)
    lost = [o for o in outcomes if o not in ("succeeded", "no_candidate")]
    waited = "waiting up to 60 s for it to come back" in log.read_text()
    ok = code == 0 and d.get("n_episodes") == 4 and d.get("stopped") is None and lost in ([], ["robot_offline"])
    ok = ok and outcomes.count("succeeded") >= 2 and waited
    return Case(
        "robot_restarted",
        "the robot killed after its first goal, a new one up 2 s later: the run makes all 4 decisions",
        f"exit {code}, {d.get('n_episodes')} decisions ({d.get('outcomes')}), waited for the robot: {waited}",
        ok,
        {"outcomes": d.get("outcomes")},
    )


def bad_messages() -> Case:
    """See module doc."""
    import logging

    from vbm.execution.loop import LiveLoop
    from vbm.execution.messages import RobotPose
    from vbm.policy.nbs_map import NbsMapPlanner

    class NoMap:
        name, label = "none", "no map (never reached: a bad pose ends the decision first)"

        def capture(self):
            raise AssertionError("a bad pose must end the decision before the map")

    class Count(logging.Handler):
        def __init__(self):
            super().__init__(logging.WARNING)
            self.lines, self.tracebacks = 0, 0

        def emit(self, record):
            self.lines += "bad message" in record.getMessage()
            self.tracebacks += record.exc_info is not None

    cases = [
        (RobotPose(0.5, 0.5, 0.0, frame_id="odom").encode(), "frame_id must be 'map'"),
        (b'{"type": "pose", "v": 1, "x": 0, "y": 0, "yaw": 0, "stamp_ns": "soon"}', "stamp_ns"),
        (RobotPose(1e300, 0.0, 0.0).encode(), "outside the workspace"),
        (RobotPose(9.0, 0.0, 0.0).encode(), "more than 1.0 m outside"),
    ]
    junk = [b"\xff\xfe", b"[1, 2]", b'{"type": "pose", "x": "1"}', b'{"type": "status", "state": 3}']
    handler = Count()
    logging.getLogger("vbm.execution.transport").addHandler(handler)
    outcomes = []
    with session_pair() as (s, ps, rs):
        token = rs.liveliness().declare_token(s.keys.alive)
        pub = rs.declare_publisher(s.keys.pose)
        try:
            with PlannerLink(ps, s.keys) as pl:
                run = RunSettings(pose_timeout_s=0.5)
                loop = LiveLoop(pl, NoMap(), NbsMapPlanner(), run, serve_plans=False)
                loop.wait_robot()
                for i, (payload, says) in enumerate(cases):
                    stop = threading.Event()
                    t = threading.Thread(target=_repeat, args=(pub, payload, stop), daemon=True)
                    t.start()
                    r = loop.decide(i)
                    stop.set()
                    t.join()
                    outcomes.append(r.outcome == "bad_pose" and says in r.reason)
                n0, lines0 = pl.board.bad_messages, handler.lines
                for i in range(100):
                    pub.put(junk[i % 4])
                    rs.put(s.keys.status, junk[(i + 3) % 4])
                counted = wait_until(lambda: pl.board.bad_messages - n0 >= 200, timeout=10.0)
                pub.put(RobotPose(0.1, -0.2, 0.3).encode())
                again = wait_until(lambda: pl.board.pose is not None and pl.board.pose.x == 0.1, timeout=5.0)
        finally:
            pub.undeclare()
            token.undeclare()
            logging.getLogger("vbm.execution.transport").removeHandler(handler)
    logged = handler.lines - lines0
    ok = all(outcomes) and counted and again and 1 <= logged <= 4 and handler.tracebacks == 0
    return Case(
        "bad_messages",
        "bad poses (frame odom, malformed stamp, 1e300, 9 m out) are bad_pose decisions; 200 malformed status and "
        "pose messages counted, logged <= once per key per second, no traceback; a good pose is believed again",
        f"bad_pose decisions {sum(outcomes)}/{len(outcomes)}; counted 200: {counted}; {logged} log lines, "
        f"{handler.tracebacks} tracebacks; good pose believed: {again}",
        ok,
    )


def _repeat(pub, payload: bytes, stop: threading.Event) -> None:
    while not stop.is_set():
        pub.put(payload)
        time.sleep(0.02)


def cancel_flood() -> Case:
    """See module doc."""
    from vbm.execution.messages import dumps

    with session_pair() as (s, ps, rs):
        robot = SimRobotServer(rs, s.keys).start()
        try:
            with PlannerLink(ps, s.keys) as pl:
                pl.wait_robot(5.0)
                scene = sample_scene(SceneConfig(), SEED)
                reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=10.0)
                for i in range(10_000):
                    robot._on_cancel(dumps({"type": "cancel", "goal_id": f"later-{i}"}))
                kept = len(robot._cancelled) + len(robot._queued)
                ack = pl.send_goal(Goal("later-7", *nbs(scene).pose), ack_timeout=2.0)
                done = ack.accepted and pl.wait_result("later-7", 30.0).status.state == SUCCEEDED
                robot._cancelled.add("stale-entry")
                reset_sim_robot(ps, s.keys, scene, timeout=3.0, retry_s=10.0)
                cleared = not robot._cancelled
        finally:
            robot.stop()
    return Case(
        "cancel_flood",
        "10k cancels for unknown goal ids keep no state and poison nothing; a reset clears the cancelled set",
        f"{kept} ids kept; a later goal with one of those ids ran to success: {done}; reset cleared: {cleared}",
        kept == 0 and done and cleared,
    )


def camera_hangs() -> Case:
    """See module doc."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.common.config import Config
    from vbm.common.workspace import DEFAULT_WORKSPACE
    from vbm.execution.cameras.link import CameraServer, request_views
    from vbm.execution.cameras.source import CamerasSource

    intr = _toy_intrinsics()
    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    calib = tmp / "calib.yaml"
    save_calib(calib, {c: CameraCalib(intr, np.eye(4)) for c in ("cam0", "hung")})
    cfg = Config.model_validate({"cameras": {"calib": str(calib), "n_frames": 5, "view_timeout_s": 3.0}})
    walls = []
    with session_pair() as (s, ps, rs):
        cam = CameraServer(rs, s.keys, _WallCamera("cam0", intr), preview_hz=0).start()
        token = rs.liveliness().declare_token(s.keys.cam_alive("hung"))
        held = []  # the queries it took stay open without a reply: a hung driver
        hung = rs.declare_queryable(s.keys.cam_view("hung"), held.append)
        try:
            wait_until(lambda: request_views(ps, s.keys, ["cam0"], 1, 0.5)["cam0"].view is not None, 10.0)
            src = CamerasSource(DEFAULT_WORKSPACE, cfg)
            src.attach(ps, s.keys)
            for _ in range(5):
                t0 = time.perf_counter()
                try:
                    src.capture()
                except Exception:  # noqa: BLE001 - the toy views need not make a map
                    pass
                walls.append(time.perf_counter() - t0)
        finally:
            held.clear()
            hung.undeclare()
            token.undeclare()
            cam.stop()
    ok = walls[0] > 2.9 and walls[1] > 2.9 and max(walls[2:]) < 1.5 and src.misses["cam0"] == 0
    return Case(
        "camera_hangs",
        "a camera that holds its token but never answers costs the 3 s timeout twice, then <= 1 s more per decision",
        "decision times " + ", ".join(f"{w:.2f} s" for w in walls),
        ok,
        {"walls_s": walls},
    )


def _toy_intrinsics():
    from vbm.common.camera import Intrinsics

    return Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)


class _WallCamera:
    """A camera that sees a flat wall 2 m away at 30 fps."""

    def __init__(self, name: str, intr):
        self.id, self.intrinsics, self.k = name, intr, 0

    def frames(self, n):
        from vbm.common.camera import RGBDFrame

        for _ in range(n):
            time.sleep(1 / 30)
            self.k += 1
            depth = np.full(self.intrinsics.shape, 2.0, np.float32)
            yield RGBDFrame(self.id, self.k / 30, np.full((*self.intrinsics.shape, 3), 128, np.uint8), depth)

    def close(self):
        pass


def damaged_chunk() -> Case:
    """See module doc."""
    from mcap.reader import make_reader

    from vbm.execution.run_cli import app as run_app
    from vbm.logs.repair import repair_recording

    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    cfg, rec, fixed = tmp / "c.yaml", tmp / "run.mcap", tmp / "fixed.mcap"
    cfg.write_text("record:\n  chunk_size: 4096\n")
    res = _invoke(run_app, ["--config", str(cfg), "--episodes", "3", "--seed", "5", "--record", str(rec), "--quiet"])
    if res.exit_code != 0:
        return Case("damaged_chunk", "a recording", f"vbm-run failed: {res.output[-200:]}", False)
    with open(rec, "rb") as f:
        reader = make_reader(f)
        total = sum(1 for _ in reader.iter_messages())
        chunks = sorted(reader.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(rec.read_bytes())
    c = chunks[1]  # the second chunk: a bit in the middle of its compressed data
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0x10
    rec.write_bytes(bytes(data))
    info = repair_recording(rec, fixed)
    with open(fixed, "rb") as f:
        kept = sum(1 for _ in make_reader(f).iter_messages())
    ok = kept >= 0.9 * total and kept == info["messages"]
    return Case(
        "damaged_chunk",
        "one flipped bit in chunk 2 of a recording: --repair keeps >= 90 % of the messages, readable by the mcap "
        "library",
        f"kept {kept} of {total} messages ({len(chunks)} chunks); the report says {info['messages']} kept",
        ok,
        {"kept": kept, "total": total},
    )


def _invoke(app, args: list[str]):
    from typer.testing import CliRunner

    return CliRunner().invoke(app, args)


def camera_dies() -> Case:
    """See module doc."""
    from vbm.common.camera import Intrinsics, RGBDFrame
    from vbm.execution.cameras.link import CameraServer, request_views

    intr = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)

    class Wall:
        def __init__(self, name):
            self.id, self.intrinsics = name, intr

        def frames(self, n):
            for k in range(n):
                time.sleep(1 / 30)
                yield RGBDFrame(self.id, k / 30, np.full((48, 64, 3), 90, np.uint8), np.full((48, 64), 2.0, np.float32))

        def close(self):
            pass

    with session_pair() as (s, ps, cs):
        dying = open_session(s, "camera")
        try:
            time.sleep(0.3)
            good = CameraServer(cs, s.keys, Wall("cam0"), preview_hz=0).start()
            bad = CameraServer(dying, s.keys, Wall("cam1"), preview_hz=0).start()
            time.sleep(0.3)
            t0 = time.perf_counter()
            killer = __import__("threading").Timer(0.3, dying.close)  # the process vanishes mid-capture
            killer.start()
            got = request_views(ps, s.keys, ["cam0", "cam1"], 30, timeout=4.0)
            wall = time.perf_counter() - t0
            good.stop()
            bad._stop.set()
        finally:
            try:
                dying.close()
            except Exception:  # noqa: BLE001 - already closed by the timer
                pass
    ok = got["cam0"].view is not None and got["cam1"].view is None and "cam1" in (got["cam1"].error or "")
    return Case(
        "camera_dies",
        "one camera of two vanishes mid-capture: the other's view arrives; the dead one is named; no hang",
        f"cam0 {'view' if got['cam0'].view is not None else 'NO VIEW'}; cam1: {got['cam1'].error}; {wall:.1f} s",
        ok and wall < 6.0,
    )


def corrupt_recordings() -> Case:
    """See module doc."""
    from typer.testing import CliRunner

    from vbm.execution.run_cli import app as run_app
    from vbm.logs.replay_cli import app as replay_app

    tmp = Path(tempfile.mkdtemp(prefix="vbm-faults-"))
    good = tmp / "good.mcap"
    res = CliRunner().invoke(run_app, ["--episodes", "2", "--seed", "5", "--record", str(good), "--quiet"])
    if res.exit_code != 0:
        return Case("corrupt_recordings", "a recording to corrupt", f"vbm-run failed: {res.output[-200:]}", False)
    data = good.read_bytes()
    rng = np.random.default_rng(0)
    corpus = {f"truncated {p} %": data[: len(data) * p // 100] for p in (10, 50, 90)}
    flipped = bytearray(data)
    for i in rng.integers(len(data) // 4, len(data), 20):
        flipped[i] ^= 0xFF
    corpus["20 flipped bytes"] = bytes(flipped)
    bad_json = tmp / "bad_json.mcap"
    rewrite_messages(
        good, bad_json, lambda topic, blob, i: b'{"episode": ' if topic == "/vbm/decision" and i == 1 else blob
    )
    corpus["bad JSON in a message"] = bad_json.read_bytes()
    wrong = tmp / "wrong_types.mcap"
    rewrite_messages(
        good, wrong, lambda t, blob, i: b'{"episode": 0, "workspace": 5}' if t == "/vbm/plan_inputs" else blob
    )
    corpus["wrong field types"] = wrong.read_bytes()
    corpus["empty"] = b""
    corpus["random bytes"] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    corpus["MCAP magic, then junk"] = data[:8] + b"\x01" * 1000
    from mcap.writer import Writer

    other = tmp / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_message(w.register_channel("/chatter", "json", 0), 1, b'{"data": 1}', 1)
        w.finish()
    corpus["another program's MCAP"] = other.read_bytes()
    rows, tracebacks = {}, 0
    for name, blob in corpus.items():
        path = tmp / "case.mcap"
        path.write_bytes(blob)
        r = CliRunner().invoke(replay_app, [str(path), "--check"])
        crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
        tracebacks += crashed
        rows[name] = {"exit": r.exit_code, "traceback": crashed}
    ok = tracebacks == 0 and all(v["exit"] != 0 for v in rows.values())
    return Case(
        "corrupt_recordings",
        f"{len(corpus)} damaged files: vbm-replay --check never a traceback, never exit 0",
        f"{tracebacks} tracebacks; exits " + ", ".join(f"{k}: {v['exit']}" for k, v in rows.items()),
        ok,
        rows,
    )


def rewrite_messages(src: Path, dst: Path, edit=None, config_json: str | None = None) -> None:
    """Copy a recording with the mcap library's writer, passing each message through
    ``edit(topic, data, index_on_topic) -> bytes`` and replacing the config metadata's JSON: damaged files
    made the way a bug (not a disk) would make them."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    counts: dict[str, int] = {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        summary = r.get_summary()
        sids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in summary.schemas.items()}
        cids = {
            cid: w.register_channel(c.topic, c.message_encoding, sids.get(c.schema_id, 0), dict(c.metadata))
            for cid, c in summary.channels.items()
        }
        for m in r.iter_metadata():
            meta = dict(m.metadata)
            if m.name == "config" and config_json is not None:
                meta["json"] = config_json
            w.add_metadata(m.name, meta)
        for _, channel, msg in r.iter_messages(log_time_order=False):
            i = counts[channel.topic] = counts.get(channel.topic, -1) + 1
            data = edit(channel.topic, msg.data, i) if edit else msg.data
            w.add_message(cids[channel.id], msg.log_time, data, msg.publish_time)
        w.finish()


def bad_cli_inputs() -> list[tuple[str, list[str]]]:
    """Over 100 bad command lines: (module, args)."""
    bad_values = ["-1", "0", "x", "1e999", "nan", ""]
    bad_seeds = ["-1", "x", "1.5", "", "1e3"]
    cases: list[tuple[str, list[str]]] = []
    run = "vbm.execution.run_cli"
    for opt in ("--episodes", "--n-candidates"):
        cases += [(run, [opt, v]) for v in bad_values]
    cases += [(run, ["--seed", v]) for v in bad_seeds]
    cases += [
        (run, ["--config", "/nonexistent.yaml"]),
        (run, ["--config", "/etc"]),
        (run, ["--record", "/proc/x/y.mcap", "--episodes", "1"]),
        (run, ["--json", "/proc/x/y.json", "--episodes", "1"]),
        (run, ["--planner", "no-such-planner", "--episodes", "1"]),
        (run, ["--map", "no-such-map", "--episodes", "1"]),
        (run, ["--map", "cameras", "--episodes", "1"]),
        (run, ["--endpoint", "bogus", "--episodes", "1"]),
        (run, ["--endpoint", "tcp/", "--episodes", "1"]),
        (run, ["--robot", "ext", "--episodes", "1"]),
        (run, ["--calib", "/nonexistent.yaml", "--map", "cameras", "--episodes", "1"]),
    ]
    rep = "vbm.logs.replay_cli"
    cases += [(rep, a) for a in ([], ["/nonexistent.mcap"], ["/etc"], ["/etc/hostname"], ["/dev/null", "--check"])]
    cases += [(rep, ["/etc/hostname", "--json", "/proc/x/y"]), (rep, ["/etc/hostname", "--repair", "/etc/hostname"])]
    cases += [(rep, ["/dev/zero"]), (rep, ["/etc/hostname", "--export-ros2", "/proc/x"])]
    cases += [(rep, ["/etc/hostname", "--export-ros2", "/tmp/vbm-faults-bag", "--repair", "/tmp/vbm-faults.mcap"])]
    cal = "vbm.calib.cli"
    for opt in ("--frames", "--rounds", "--timeout"):
        cases += [(cal, [opt, v]) for v in bad_values]
    cases += [(cal, ["--seed", v]) for v in bad_seeds]
    cases += [
        (cal, ["--perturb", "x"]),
        (cal, ["--perturb", "1,2,3"]),
        (cal, ["--perturb", "-1,2"]),
        (cal, ["--method", "nope"]),
        (cal, ["--init", "nope"]),
        (cal, ["--source", "nope"]),
        (cal, ["--source", "mcap"]),
        (cal, ["--source", "mcap", "/nonexistent.mcap"]),
        (cal, ["--source", "cameras"]),
        (cal, ["--source", "cameras", "--calib-init", "/nonexistent.yaml"]),
        (cal, ["--source", "cameras", "--calib-init", "/etc/hostname"]),
    ]
    cam = "vbm.execution.cameras.cli"
    cases += [
        (cam, []),
        (cam, ["nope", "--camera", "cam0"]),
        (cam, ["realsense"]),
        (cam, ["realsense", "--camera", "a/b"]),
        (cam, ["realsense", "--camera", "cam0", "--file", "/nonexistent.bag"]),
        (cam, ["orbbec", "--camera", "cam0", "--file", "/nonexistent.bag"]),
        (cam, ["sim", "--camera", "cam99"]),
        (cam, ["sim", "--camera", "cam0", "--option", "seed=x"]),
        (cam, ["sim", "--camera", "cam0", "--option", "nokey"]),
        (cam, ["sim", "--camera", "cam0", "--depth-encoding", "8UC1"]),
        (cam, ["sim", "--camera", "cam0", "--preview-hz", "-1"]),
        (cam, ["sim", "--camera", "cam0", "--width", "0"]),
    ]
    rob = "vbm.sim.robot.cli"
    cases += [
        (rob, []),
        (rob, ["--sim", "--cameras", "-1"]),
        (rob, ["--sim", "--cameras", "99"]),
        (rob, ["--sim", "--perturb", "x"]),
        (rob, ["--sim", "--robot", "a b"]),
        (rob, ["--sim", "--endpoint", "nope"]),
        (rob, ["--sim", "--config", "/nonexistent.yaml"]),
        (rob, ["--sim", "--preview-hz", "x"]),
    ]
    certs = "vbm.execution.certs_cli"
    cases += [
        (certs, []),
        (certs, ["init"]),
        (certs, ["init", "/tmp/vbm-faults-certs"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tcp/1.2.3.4:7447"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tls/"]),
        (certs, ["init", "/proc/x", "--endpoint", "tls/1.2.3.4:7447"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tls/1.2.3.4:7447", "--cameras", "-2"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tls/1.2.3.4:7447", "--robot", "a/b"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tls/1.2.3.4:99999"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tls/1.2.3.4:0"]),
        (certs, ["init", "/tmp/vbm-faults-certs", "--endpoint", "tls/1.2.3.4:7447", "--namespace", "a b"]),
    ]
    ev = "vbm.sim.studies.cli"
    cases += [(ev, []), (ev, ["nope"]), (ev, ["plan", "--scenes", "-1"]), (ev, ["stage1", "--scenes", "x"])]
    cases += [(ev, ["baselines", "--scenes", "0"]), (ev, ["oracle", "--poses", "-3"])]
    tr = "vbm.sim.datagen.train_cli"
    cases += [(tr, []), (tr, ["stage1"]), (tr, ["stage1", "--data", "/nonexistent", "--out", "/proc/x/m.pt"])]
    cases += [(tr, ["stage2", "--data", "/nonexistent", "--out", "/tmp/m.pt", "--advantage", "nope"])]
    return cases


def bad_cli() -> Case:
    """See module doc. Each command line runs as its own process (what a user sees, exit code included)."""
    cases = bad_cli_inputs()
    tracebacks, zero, slow = [], [], []
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    for module, args in cases:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=120, env=env)
        if "Traceback" in r.stderr or "Traceback" in r.stdout:
            tracebacks.append((module, args, r.stderr.strip().splitlines()[-1:]))
        if r.returncode == 0:
            zero.append((module, args))
        if time.perf_counter() - t0 > 30:
            slow.append((module, args))
    ok = not tracebacks and not zero
    return Case(
        "bad_cli",
        f"{len(cases)} bad command lines: no traceback, a non-zero exit for each",
        f"{len(tracebacks)} tracebacks, {len(zero)} exited 0"
        + (f"; first traceback: {tracebacks[0]}" if tracebacks else "")
        + (f"; first exit 0: {zero[0]}" if zero else ""),
        ok,
        {"n": len(cases), "tracebacks": tracebacks, "exit_zero": zero, "slow": slow},
    )


FAST = (
    "flood",
    "secure_injection",
    "camera_dies",
    "camera_hangs",
    "corrupt_recordings",
    "damaged_chunk",
    "bad_messages",
    "cancel_flood",
)
ALL = (*FAST, "robot_killed", "robot_restarted", "planner_killed", "planner_lost", "bad_cli")


def run_case(name: str, fast: bool) -> Case:
    fn = {
        "flood": lambda: flood(fast=fast),
        "secure_injection": secure_injection,
        "robot_killed": robot_killed,
        "planner_killed": planner_killed,
        "planner_lost": planner_lost,
        "robot_restarted": robot_restarted,
        "bad_messages": bad_messages,
        "cancel_flood": cancel_flood,
        "camera_hangs": camera_hangs,
        "damaged_chunk": damaged_chunk,
        "camera_dies": camera_dies,
        "corrupt_recordings": corrupt_recordings,
        "bad_cli": bad_cli,
    }[name]
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 - a case that crashes is a failed case, reported as such
        return Case(name, "(the case runs)", f"the case crashed: {exc.__class__.__name__}: {exc}", False)
