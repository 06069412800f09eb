"""The live map-and-plan loop: per decision, map -> plan -> validate -> send -> follow status -> re-plan.

It needs no simulator: any robot that speaks the key layout (:mod:`vbm.common.keys`) works. One decision
(:meth:`LiveLoop.decide`):

1. robot pose: the latest on ``<ns>/<robot>/pose`` (waited for up to ``pose_timeout_s``), unless a world
   driver gives it (the simulator's episodes reset the robot and know its start pose);
2. map: :meth:`MapSource.capture` (per-stage timings of the source, e.g. ``map`` for ``sim-ortho``); a
   source that cannot make a map this time ends the decision as ``no_map`` (the loop goes on);
3. ``plan``: :meth:`Planner.plan` -> ranked candidates, for the target of the decision (the latest on
   ``<ns>/planner/target``, else ``--target``, else None: the planner finds the green cube by colour;
   :mod:`vbm.execution.target`); a :class:`PlanningError` ends the decision with its code: ``no_plan`` (e.g.
   no object on the map), ``no_target`` (the target is not on anything), ``unreachable`` (no pose reaches it);
4. for each candidate, best first, up to ``max_attempts`` goals: ``validate`` on the map (finite, inside
   the workspace, no obstacle under the footprint), send (the goal carries the plan's target), wait for the
   ack (``ack``, with timeout and retries), wait for the end (``execute``); rejected or failed -> next
   candidate; no ack, robot gone or no end in time -> the decision ends with that reason (nothing hangs);
5. log everything (recorder) and flush.

``e2e`` is the end-to-end latency from the last map input (``MapFrame.t_last_input``, the last camera
frame; for sources without one, the end of capture) to the first goal sent.
A **world** (:mod:`vbm.execution.world`) may set up the room before each decision (the simulator's
episodes: draw a scene, load it into the map source and the robot); the loop does not know what it does.
The loop also serves ``<ns>/planner/plan``: any process can ask for a plan on the current map.
"""

from __future__ import annotations

import dataclasses
import secrets
import time

from vbm.common.config import RunSettings
from vbm.common.stats import latency_stats
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.execution.messages import SUCCEEDED, Goal
from vbm.execution.records import UNSET, Attempt, DecisionRecord
from vbm.execution.target import TargetBoard, TargetListener
from vbm.execution.transport import PlannerLink
from vbm.execution.validate import check_basic, check_on_map, check_robot_pose
from vbm.mapping.source import MapSource, MapSourceError
from vbm.policy.planner import PlanInputs, Planner, PlanningError, Target, pose_tuple

STAGES = ("reset", "map", "query", "capture", "average", "fuse", "project", "plan", "validate", "e2e", "ack", "execute")
SHOWN_STAGES = ("reset", "map", "query", "plan", "e2e", "ack", "execute")  # the ones a decision's line shows


class LoopError(RuntimeError):
    """The loop cannot go on (robot not online, no robot pose, the world could not set up the room)."""


class RobotOffline(LoopError):
    """The robot's liveliness token went away between or before decisions: the run waits for it to come back
    (``run.robot_wait_s``) and then makes the same decision again."""


class BadPose(LoopError):
    """The robot's pose cannot be believed (bad messages only, or a pose far outside the workspace): the decision
    is ``bad_pose`` and the loop goes on."""


class WorldError(LoopError):
    """The world could not set up the room for one decision (e.g. a bad reset reply): the decision is recorded
    as ``reset_failed`` and the loop goes on."""


class NullRecorder:
    """Records nothing (the recorder interface of :class:`vbm.logs.recorder.McapRecorder`)."""

    path = None

    def __getattr__(self, name):
        return lambda *a, **k: None


class LiveLoop:
    """Runs decisions against a robot on a :class:`PlannerLink` (see module doc)."""

    def __init__(
        self,
        link: PlannerLink,
        source: MapSource,
        planner: Planner,
        run: RunSettings | None = None,
        recorder=None,
        serve_plans: bool = True,
        workspace: Workspace = DEFAULT_WORKSPACE,
        target: Target | None = None,
        listen_target: bool = True,
        live_tf=None,
    ):
        """``target``: the object to grasp until one arrives on ``<ns>/planner/target`` (None: the planner's
        colour detector); ``listen_target``: subscribe to that key (on the link's session); ``live_tf``: a
        :class:`vbm.execution.tf_live.LiveTF` told of each map's cameras and each goal (None: no live TF)."""
        self.link = link
        self.source = source
        self.planner = planner
        self.run = run or RunSettings()
        self.ws = workspace  # where a robot pose can be (check_robot_pose)
        self.rec = recorder or NullRecorder()
        self.tf = live_tf or NullRecorder()
        self.latest: PlanInputs | None = None
        self.last_plan = None
        self.frames: list[tuple] = []  # (decision record, ortho, plan) for pictures
        self._pose_after = 0.0  # perf_counter time of the last goal's end: the next pose must be newer
        session = getattr(link, "session", None)
        if listen_target and session is not None:
            self.targets: TargetBoard = TargetListener(session, link.keys, target)
        else:
            self.targets = TargetBoard(target, link.keys.world_frame)
        if serve_plans:
            link.serve_plans(self._serve_plan)

    def close(self) -> None:
        """Stop listening for targets (the link and its session are closed by their owner)."""
        if isinstance(self.targets, TargetListener):
            self.targets.close()

    def _give_up(self, goal_id: str) -> None:
        """The planner stops waiting for a goal: tell the robot to cancel it (a robot that is gone, or never
        got it, loses nothing)."""
        try:
            self.link.cancel(goal_id)
        except Exception:  # noqa: BLE001 - a closed session must not end the episode's bookkeeping
            pass

    # ----------------------------------------------------------------------------- plan service
    def _serve_plan(self, req: dict) -> dict:
        inp = self.latest
        if inp is None:
            raise RuntimeError("no map yet: the loop has not captured one")
        if "robot_pose" in req:
            why = check_basic(req["robot_pose"], inp.ortho.workspace) or check_on_map(
                req["robot_pose"],
                inp.ortho,
                inp.robot_pose,  # the robot's own cells (where it is now) cleared
            )
            if why:
                raise ValueError(f"plan request: robot_pose: {why}")
            inp = dataclasses.replace(inp, robot_pose=pose_tuple(req["robot_pose"]))
        n = req.get("n", self.run.n_candidates)
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 1000:
            raise ValueError(f"plan request: n must be an integer in 1..1000, got {n!r}")
        plan = self.planner.plan(inp, n)
        if plan.chosen is None:
            raise ValueError(
                f"plan request: no valid, reachable base pose from robot_pose {inp.robot_pose} on the current map"
            )
        return {
            "method": plan.method,
            "pose": plan.chosen,
            "candidates": plan.decision()["poses"],
            "n_valid": plan.n_valid,
            "time_s": plan.time_s,
            "target": None if plan.target is None else plan.target.to_dict(),
        }

    # ----------------------------------------------------------------------------- decisions
    def wait_robot(self) -> None:
        if not self.link.wait_robot(self.run.robot_timeout_s):
            raise LoopError(
                f"no robot online at {self.link.keys.alive} within {self.run.robot_timeout_s:.0f} s "
                f"(start one with `vbm-robot --sim`, or run with --robot embedded)"
            )

    def current_pose(self) -> tuple[float, float, float]:
        """The robot's pose from ``<ns>/<robot>/pose``: one received after its last goal ended (a pose sent
        before the final status may arrive after it), waiting up to ``pose_timeout_s``."""
        t_start = time.perf_counter()
        deadline = t_start + self.run.pose_timeout_s
        while True:
            p = self.link.board.wait_pose(self._pose_after, min(0.1, self.run.pose_timeout_s))
            if p is not None:
                return tuple(float(v) for v in p.pose)
            if self.link.board.alive is False:
                raise RobotOffline("the robot went offline")
            if time.perf_counter() > deadline:
                t_bad, why = self.link.board.last_bad.get(self.link.keys.pose, (0.0, ""))
                if t_bad >= t_start:
                    raise BadPose(f"bad_pose: no believable pose within {self.run.pose_timeout_s:.0f} s: {why}")
                raise LoopError(
                    f"no robot pose on {self.link.keys.pose} within {self.run.pose_timeout_s:.0f} s "
                    "(the robot must publish its localisation there)"
                )

    def decide(
        self,
        index: int,
        robot_pose=None,
        scene: dict | None = None,
        seed: int | None = None,
        prep_s: float | None = None,
    ) -> DecisionRecord:
        """One decision (see module doc); returns its record.

        Args:
            index: the decision's number (the episode, in the simulator's runs).
            robot_pose: (x, y, yaw) where the robot is, if the caller knows; else read from the pose key.
            scene: the world's true state (a dict) for planners that read it (``needs_true_state``).
            seed: the world's seed for the record, if any.
            prep_s: seconds the world took to set up the room (recorded as the ``reset`` stage).
        """
        rec = DecisionRecord(episode=index, seed=seed)
        t0 = time.perf_counter()
        if prep_s is not None:
            rec.latency_s["reset"] = prep_s
        try:
            robot_pose = self.current_pose() if robot_pose is None else robot_pose
        except BadPose as exc:
            return self.failed(index, seed, "bad_pose", str(exc))
        why = check_robot_pose(robot_pose, self.ws)
        if why:
            return self.failed(index, seed, "bad_pose", why)
        robot_pose = pose_tuple(robot_pose)
        self.rec.episode_start(index, seed, scene)
        self._record_pose(robot_pose)
        frame = self._capture(rec)
        if frame is None:
            return self._stop(rec, t0, prep_s)
        plan = self._plan(rec, frame, robot_pose, scene)
        if plan is None:
            return self._stop(rec, t0, prep_s)
        if not len(plan.poses):
            rec.outcome, rec.reason = "no_candidate", "the planner found no valid, reachable base pose"
            return self._finish(rec, frame, plan)
        self._try_candidates(rec, frame, plan, robot_pose)
        if rec.outcome is UNSET:
            last = rec.attempts[-1] if rec.attempts else None
            rec.outcome = "failed"
            rec.reason = (last.reason or last.skipped or "no attempt left") if last else "no attempt left"
        rec.goals_acked = sum(1 for a in rec.attempts if a.ack)
        rec.wall_s = time.perf_counter() - t0 + (prep_s or 0.0)
        return self._finish(rec, frame, plan)

    def failed(self, index: int, seed: int | None, outcome: str, reason: str) -> DecisionRecord:
        """The record of a decision that could not start (e.g. ``reset_failed``), recorded like the others."""
        rec = DecisionRecord(episode=index, seed=seed, outcome=outcome, reason=reason, goals_acked=0, wall_s=0.0)
        self.rec.outcome(rec.to_dict())
        return rec

    def wait_back(self, timeout_s: float) -> bool:
        """After the robot went away: wait up to ``timeout_s`` (inf: without end) for its token to come back."""
        deadline = time.perf_counter() + timeout_s
        while not self.link.wait_robot(min(1.0, max(0.0, deadline - time.perf_counter()))):
            if time.perf_counter() >= deadline:
                return False
        return True

    def _capture(self, rec: DecisionRecord):
        """The map (None: the source could not make one; the record says why)."""
        try:
            frame = self.source.capture()
        except MapSourceError as exc:
            rec.outcome, rec.reason = "no_map", str(exc).splitlines()[0]
            return None
        rec.latency_s.update(frame.timings)
        return frame

    def _record_pose(self, pose) -> None:
        """The robot's pose to the recorder (and live TF), with its odometry where the robot's last pose message
        (the one ``pose`` came from) carried one."""
        last = self.link.board.pose
        odom = last.odom if last is not None and tuple(last.pose) == tuple(pose) else None
        self.rec.robot_pose(pose, odom=odom)

    def _plan(self, rec: DecisionRecord, frame, robot_pose, scene):
        """The planner's ranked candidates on the frame's map, recorded (None: no plan; the record says why)."""
        self._t_frame = frame.t_last_input if frame.t_last_input is not None else time.perf_counter()
        ortho_ns = time.time_ns()
        if self.planner.needs_true_state and scene is None:
            raise LoopError(f"planner {self.planner.name!r} needs the true state of a simulated world (--world sim)")
        target = self.targets.latest()
        inputs = PlanInputs(frame.ortho, robot_pose, scene if self.planner.needs_true_state else None, target)
        self.latest = inputs
        self.rec.map_frame(rec.episode, frame, ortho_ns)
        self.tf.cameras_of(frame)
        n = self.run.n_candidates
        try:
            plan = self.planner.plan(inputs, n)
        except PlanningError as exc:
            rec.outcome, rec.reason, rec.map_source = exc.code, str(exc).splitlines()[0], frame.source
            if target is not None:
                rec.target = {**target.to_dict(), "source": "given"}
            self.rec.plan_failed(rec.episode, inputs, exc, self.planner, n, ortho_ns, frame.source, self.source.name)
            return None
        rec.latency_s["plan"] = plan.time_s
        self.last_plan = plan
        self.rec.plan(rec.episode, inputs, plan, self.planner, n, ortho_ns, frame.source, self.source.name)
        rec.method, rec.map_source, rec.n_valid = plan.method, frame.source, plan.n_valid
        rec.chosen, rec.start = plan.chosen, list(robot_pose)
        if plan.target is not None:
            source = plan.extra.get("target_source", "given" if target is not None else "planner")
            rec.target = {**plan.target.to_dict(), "source": source}
        return plan

    def _try_candidates(self, rec: DecisionRecord, frame, plan, robot_pose) -> None:
        """Best candidate first: check it on the map, send it, follow it; the next one on reject or failure,
        up to ``max_attempts`` goals sent (candidates the map check skips do not count)."""
        t_val = 0.0
        for i, cand in enumerate(plan.poses):
            if rec.goals_sent >= self.run.max_attempts:
                break
            tv = time.perf_counter()
            why = check_on_map(cand, frame.ortho, robot_pose)
            t_val += time.perf_counter() - tv
            if why:
                rec.attempts.append(Attempt(i, cand.tolist(), skipped=why))
                continue
            if "e2e" not in rec.latency_s:
                rec.latency_s["validate"] = t_val
                rec.latency_s["e2e"] = time.perf_counter() - self._t_frame
            if self._send(rec, i, cand, plan.target):
                break

    def _send(self, rec: DecisionRecord, i: int, cand, target: Target | None = None) -> bool:
        """Send candidate ``i`` as a goal (with the plan's ``target``: the object to grasp from it) and follow it
        to its end; -> True when the decision is over (succeeded, or the robot did not answer: nothing is tried
        after that)."""
        run, lat = self.run, rec.latency_s
        wait_ns = int(1e9 * run.ack_timeout_s * (run.ack_retries + 1))  # how long the planner waits for the ack
        goal = Goal(
            f"e{rec.episode}-c{i}-{secrets.token_hex(16)}",  # 128 random bits: statuses are trusted only for goals sent
            *(float(v) for v in cand),
            frame_id=self.link.keys.world_frame,
            episode=rec.episode,
            deadline_ns=time.time_ns() + wait_ns,
            target=target,
        )
        self.rec.goal(goal)
        self.tf.goal(goal)
        ack = self.link.send_goal(goal, run.ack_timeout_s, run.ack_retries)
        att = Attempt(i, list(goal.pose), goal_id=goal.id, tries=ack.tries)
        rec.attempts.append(att)
        if ack.status is None:
            self._give_up(goal.id)
            att.ack, att.reason = None, ack.reason
            rec.outcome, rec.reason = ack.reason.split(":")[0], ack.reason
            return True
        att.ack, att.ack_s = ack.status.state, ack.ack_s
        lat.setdefault("ack", ack.ack_s)
        if not ack.accepted:
            att.reason = ack.status.reason
            self._log_statuses(goal.id)
            return False
        res = self.link.wait_result(goal.id, run.result_timeout_s)
        self._pose_after = time.perf_counter()
        lat.setdefault("execute", res.wait_s)
        self._log_statuses(goal.id)
        if self.link.board.pose is not None:
            self._record_pose(self.link.board.pose.pose)
        if res.status is None:
            self._give_up(goal.id)
            att.final, att.reason = None, res.reason
            rec.outcome, rec.reason = res.reason.split(":")[0], res.reason
            return True
        att.final, att.reason, att.detail = res.status.state, res.status.reason, res.status.detail
        if res.status.state != SUCCEEDED:
            return False
        rec.success, rec.outcome, rec.reason = True, "succeeded", ""
        rec.pose, rec.path_length_m = list(goal.pose), res.status.detail.get("path_length_m")
        return True

    def _log_statuses(self, goal_id: str) -> None:
        for st, _ in self.link.board.history(goal_id):
            self.rec.status(st)

    def _stop(self, rec: DecisionRecord, t0: float, prep_s: float | None) -> DecisionRecord:
        """A decision that ended before any candidate (no map, no plan): recorded, not drawn."""
        rec.goals_acked = 0
        rec.wall_s = time.perf_counter() - t0 + (prep_s or 0.0)
        self.rec.outcome(rec.to_dict())
        return rec

    def _finish(self, rec: DecisionRecord, frame, plan) -> DecisionRecord:
        if rec.goals_acked is UNSET:
            rec.goals_acked = 0
        self.rec.outcome(rec.to_dict())
        self.frames.append((rec, frame.ortho, plan))
        return rec


def summarise(records: list[DecisionRecord], method: str, source: str) -> dict:
    """The JSON summary of a run (``episodes`` is the per-episode list)."""
    records = [r.to_dict() for r in records]
    with_cand = [r for r in records if r.get("outcome") != "no_candidate"]
    lat: dict = {}
    for stage in STAGES:
        vals = [r["latency_s"][stage] for r in records if r["latency_s"].get(stage) is not None]
        if vals:
            lat[stage] = latency_stats(vals)
    n_ok = sum(r["success"] for r in with_cand)
    return {
        "planner": method,
        "map_source": source,
        "n_episodes": len(records),
        "episodes_no_candidate": len(records) - len(with_cand),
        "success_rate": n_ok / len(with_cand) if with_cand else None,
        "first_try_success_rate": (
            sum(r["success"] and r["goals_acked"] == 1 for r in with_cand) / len(with_cand) if with_cand else None
        ),
        "goals_sent": sum(sum(1 for a in r["attempts"] if "goal_id" in a) for r in records),
        "goals_acked": sum(r["goals_acked"] for r in records),
        "latency_s": lat,
        "outcomes": {
            o: sum(r.get("outcome") == o for r in records) for o in sorted({r.get("outcome") for r in records})
        },
        "episodes": records,
    }
