"""``vbm-nav2-standin``: a stand-in for a Nav2 robot behind zenoh-bridge-ros2dds, to try ``vbm-nav2`` without one.

It speaks what the bridge gives a ROS 2 Nav2 on zenoh (:mod:`vbm.execution.nav2.wire`): the NavigateToPose action
(:class:`vbm.execution.nav2.server.ActionServer`), ``amcl_pose`` (PoseWithCovarianceStamped) and ``tf``
(map -> odom -> base_link), all in CDR. The robot is a point that drives in a straight line to each goal at
``speed`` m/s and turns on the spot, publishing feedback (distance remaining, ETA) as Nav2's navigator does.
``--mode`` picks what the server does with goals:

* ``succeed``: accept, drive, succeed (the default);
* ``reject``: reject every goal at send_goal;
* ``abort``: accept, drive half way, abort (Jazzy: error code 9000 UNKNOWN);
* ``slow``: like succeed, but answer send_goal after ``--delay`` seconds (a loaded navigator);
* ``die``: accept, drive, and exit the process half way (a navigator that crashes mid-goal).

``--log FILE`` writes every goal request it got (JSON lines: frame, pose, behaviour tree, the verdict).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from vbm.common.cli import ConfigOpt, DumpOpt, effective_config, run_app
from vbm.common.config import ConfigError
from vbm.common.frames import BASE_FRAME, ODOM_FRAME
from vbm.common.geometry import se2_matrix
from vbm.common.keys import ActionKeys
from vbm.common.rosmsg import encode_tf
from vbm.execution.nav2 import wire
from vbm.execution.nav2.server import ActionServer
from vbm.execution.zconfig import SessionError, client_mode, open_session

MODES = ("succeed", "reject", "abort", "slow", "die")
log = logging.getLogger(__name__)
app = typer.Typer(add_completion=False)


class StandInRobot:
    """The stand-in's robot and executor (see module doc); ``start()`` / ``stop()``."""

    def __init__(
        self,
        session,
        keys: ActionKeys,
        mode: str = "succeed",
        speed: float = 2.0,
        delay_s: float = 0.0,
        start=(0.0, 0.0, 0.0),
        distro: str = "humble",
        map_frame: str = "map",
        pose_period_s: float = 0.1,
        goal_log: Path | None = None,
    ):
        import zenoh

        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.keys, self.mode, self.speed, self.delay_s = keys, mode, float(speed), float(delay_s)
        self.map_frame, self.pose_period_s = map_frame, pose_period_s
        self.pose = tuple(float(v) for v in start)
        self.goal_log = goal_log
        self._cancel: dict[bytes, threading.Event] = {}
        self._busy = threading.Lock()  # one goal drives at a time; a new one preempts (as Nav2 does)
        self._stop = threading.Event()
        cdr = zenoh.Encoding.APPLICATION_CDR
        self._amcl = session.declare_publisher(keys.amcl_pose, encoding=cdr)
        self._tf = session.declare_publisher(keys.tf, encoding=cdr)
        self.server = ActionServer(session, keys, self._on_goal, self._on_cancel, distro, self._on_accepted)
        self._thread = threading.Thread(target=self._publish_poses, name="nav2-standin-pose", daemon=True)

    def start(self) -> StandInRobot:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for ev in list(self._cancel.values()):
            ev.set()
        self.server.close()
        for p in (self._amcl, self._tf):
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass

    # ------------------------------------------------------------------------------- action executor
    def _on_goal(self, req: wire.GoalRequest) -> bool:
        ok = self.mode != "reject" and req.frame_id == self.map_frame
        if self.goal_log is not None:
            with self.goal_log.open("a") as f:
                row = {"frame_id": req.frame_id, "pose": list(req.pose), "behavior_tree": req.behavior_tree}
                f.write(json.dumps({**row, "stamp_ns": req.stamp_ns, "accepted": ok}) + "\n")
        if self.mode == "slow":
            time.sleep(self.delay_s)
        return ok

    def _on_accepted(self, req: wire.GoalRequest) -> None:
        for ev in list(self._cancel.values()):  # a new goal preempts the running one
            ev.set()
        ev = self._cancel[req.goal_id] = threading.Event()
        threading.Thread(target=self._drive, args=(req, ev), name="nav2-standin-goal", daemon=True).start()

    def _on_cancel(self, goal_id: bytes) -> bool:
        ev = self._cancel.get(goal_id)
        if ev is None:
            return False
        ev.set()
        return True

    def _drive(self, req: wire.GoalRequest, cancel: threading.Event) -> None:
        with self._busy:
            srv, gid = self.server, req.goal_id
            srv.set_status(gid, wire.STATUS_EXECUTING)
            x0, y0, _ = self.pose
            x1, y1, yaw1 = req.pose
            dist = math.hypot(x1 - x0, y1 - y0)
            t_total = dist / self.speed if self.speed > 0 else 0.0
            stop_at = 0.5 if self.mode in ("abort", "die") else 1.0
            t0 = time.perf_counter()
            while True:
                frac = min(1.0, (time.perf_counter() - t0) / t_total) if t_total > 0 else 1.0
                self.pose = (x0 + frac * (x1 - x0), y0 + frac * (y1 - y0), yaw1 if frac >= 1.0 else self.pose[2])
                left = (1.0 - frac) * dist
                srv.feedback(
                    gid,
                    self.pose,
                    self.map_frame,
                    left,
                    left / self.speed if self.speed else 0.0,
                    time.perf_counter() - t0,
                )
                if frac >= stop_at:
                    break
                if cancel.wait(0.05):
                    srv.finish(gid, wire.STATUS_CANCELED)
                    self._cancel.pop(gid, None)
                    return
            self._cancel.pop(gid, None)
            if self.mode == "die":
                log.warning("nav2 stand-in: dying mid-goal (--mode die)")
                os._exit(3)
            if self.mode == "abort":
                srv.finish(gid, wire.STATUS_ABORTED, 9000, "stand-in: aborted half way (--mode abort)")
            else:
                srv.finish(gid, wire.STATUS_SUCCEEDED)

    # ------------------------------------------------------------------------------- localisation
    def _publish_poses(self) -> None:
        while not self._stop.wait(self.pose_period_s):
            now = time.time_ns()
            x, y, yaw = self.pose
            try:
                self._amcl.put(wire.encode_pose_cov(self.pose, self.map_frame, now))
                self._tf.put(encode_tf(self.map_frame, ODOM_FRAME, np.eye(4), now))  # odometry without drift
                self._tf.put(encode_tf(ODOM_FRAME, BASE_FRAME, se2_matrix((x, y, yaw)), now))
            except Exception:  # noqa: BLE001 - a closing session must not raise here
                if self._stop.is_set():
                    return
                log.exception("nav2 stand-in: pose publication failed")


@app.command()
def standin(
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    endpoint: Annotated[str | None, typer.Option(help="zenoh endpoint to connect to (zenoh.endpoint)")] = None,
    mode: Annotated[str, typer.Option(help=" | ".join(MODES))] = "succeed",
    speed: Annotated[float, typer.Option(min=0.0, help="drive speed, m/s (0: at once)")] = 2.0,
    delay: Annotated[float, typer.Option(min=0.0, help="--mode slow: seconds before answering send_goal")] = 1.0,
    start: Annotated[str, typer.Option(help="start pose in the map frame: x,y,yaw")] = "0,0,0",
    goal_log: Annotated[Path | None, typer.Option("--log", help="write the goal requests here (JSON lines)")] = None,
    duration: Annotated[float, typer.Option(help="seconds to run (0: until Ctrl-C)")] = 0.0,
) -> None:
    """A Nav2 stand-in on zenoh: NavigateToPose, amcl_pose and tf as zenoh-bridge-ros2dds carries them.

    Examples:

      vbm-nav2-standin --endpoint tcp/127.0.0.1:7447            # then: vbm-nav2 --endpoint tcp/127.0.0.1:7447

      vbm-nav2-standin --mode abort --log goals.jsonl           # every goal aborted half way; goals logged
    """
    try:
        if mode not in MODES:
            raise ValueError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
        try:
            pose = tuple(float(v) for v in start.split(","))
        except ValueError:
            pose = ()
        if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
            raise ValueError(f"--start must be x,y,yaw (3 finite numbers), got {start!r}")
        cfg = effective_config(config, {"zenoh.endpoint": endpoint}, dump_config)
        n2 = cfg.robot.nav2
        keys = ActionKeys(n2.action, n2.ros_namespace)
        session = open_session(client_mode(cfg.zenoh), "client")
    except (ConfigError, SessionError, ValueError) as exc:
        typer.echo(f"error: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None
    robot = StandInRobot(
        session, keys, mode, speed, delay, pose, n2.distro, cfg.robot.map_frame, goal_log=goal_log
    ).start()
    typer.echo(f"nav2 stand-in ({mode}, {n2.distro}) serving {keys.send_goal} on {cfg.zenoh.endpoint}", err=True)
    try:
        deadline = time.monotonic() + duration if duration > 0 else math.inf
        while time.monotonic() < deadline:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        robot.stop()
        session.close()
    typer.echo(f"nav2 stand-in stopped after {len(robot.server.received)} goal requests", err=True)


def main() -> None:
    run_app(app, "vbm-nav2-standin")


if __name__ == "__main__":
    main()
