"""The live map-and-plan loop: per decision, map -> plan -> validate -> send -> follow status -> re-plan.

It needs no simulator: any robot that speaks the key layout (:mod:`vbm.common.keys`) works. One decision
(:meth:`LiveLoop.decide`):

1. robot pose: the latest on ``<ns>/<robot>/pose`` (waited for up to ``pose_timeout_s``), unless a world
   driver gives it (the simulator's episodes reset the robot and know its start pose);
2. map: :meth:`MapSource.capture` (per-stage timings of the source, e.g. ``map`` for ``sim-ortho``); a
   source that cannot make a map this time ends the decision as ``no_map`` (the loop goes on);
3. ``plan``: :meth:`Planner.plan` -> ranked candidates (a :class:`PlanningError`, e.g. no object on the
   map, ends the decision as ``no_plan``);
4. for each candidate, best first, up to ``max_attempts`` goals: ``validate`` on the map (finite, inside
   the workspace, no obstacle under the footprint), send, wait for the ack (``ack``, with timeout and
   retries), wait for the end (``execute``); rejected or failed -> next candidate; no ack, robot gone or
   no end in time -> the decision ends with that reason (nothing hangs);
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

import numpy as np

from vbm.execution.messages import SUCCEEDED, Goal
from vbm.execution.settings import RunSettings
from vbm.execution.transport import PlannerLink
from vbm.execution.validate import check_basic, check_on_map
from vbm.mapping.source import MapSource, MapSourceError
from vbm.policy.planner import PlanInputs, Planner, PlanningError, pose_tuple

STAGES = ("reset", "map", "query", "capture", "average", "fuse", "project", "plan", "validate", "e2e", "ack", "execute")


class LoopError(RuntimeError):
    """The loop cannot go on (robot not online, no robot pose, the world could not set up the room)."""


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
    ):
        self.link = link
        self.source = source
        self.planner = planner
        self.run = run or RunSettings()
        self.rec = recorder or NullRecorder()
        self.latest: PlanInputs | None = None
        self.last_plan = None
        self.frames: list[tuple] = []  # (decision record, ortho, plan) for pictures
        self._pose_after = 0.0  # perf_counter time of the last goal's end: the next pose must be newer
        if serve_plans:
            link.serve_plans(self._serve_plan)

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
        deadline = time.perf_counter() + self.run.pose_timeout_s
        while True:
            p = self.link.board.wait_pose(self._pose_after, min(0.1, self.run.pose_timeout_s))
            if p is not None:
                return tuple(float(v) for v in p.pose)
            if self.link.board.alive is False:
                raise LoopError("the robot went offline")
            if time.perf_counter() > deadline:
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
    ) -> dict:
        """One decision (see module doc); returns its record.

        Args:
            index: the decision's number (the episode, in the simulator's runs).
            robot_pose: (x, y, yaw) where the robot is, if the caller knows; else read from the pose key.
            scene: the world's true state (a dict) for planners that read it (``needs_true_state``).
            seed: the world's seed for the record, if any.
            prep_s: seconds the world took to set up the room (recorded as the ``reset`` stage).
        """
        run, lat = self.run, {}
        rec: dict = {"episode": index, "seed": seed, "success": False, "attempts": [], "latency_s": lat}
        t0 = time.perf_counter()
        if prep_s is not None:
            lat["reset"] = prep_s
        self.rec.episode_start(index, seed, scene)
        if robot_pose is None:
            robot_pose = self.current_pose()
        robot_pose = pose_tuple(robot_pose)
        self.rec.robot_pose(robot_pose)

        try:
            frame = self.source.capture()
        except MapSourceError as exc:
            rec.update(outcome="no_map", reason=str(exc).splitlines()[0], goals_acked=0)
            rec["wall_s"] = time.perf_counter() - t0 + (prep_s or 0.0)
            self.rec.outcome(rec)
            return rec
        t_frame = frame.t_last_input if frame.t_last_input is not None else time.perf_counter()
        ortho_ns = time.time_ns()
        lat.update(frame.timings)
        if self.planner.needs_true_state and scene is None:
            raise LoopError(f"planner {self.planner.name!r} needs the true state of a simulated world (--world sim)")
        inputs = PlanInputs(frame.ortho, robot_pose, scene if self.planner.needs_true_state else None)
        self.latest = inputs
        self.rec.map_frame(index, frame, ortho_ns)
        try:
            plan = self.planner.plan(inputs, run.n_candidates)
        except PlanningError as exc:
            rec.update(outcome="no_plan", reason=str(exc).splitlines()[0], goals_acked=0, map_source=frame.source)
            rec["wall_s"] = time.perf_counter() - t0 + (prep_s or 0.0)
            self.rec.outcome(rec)
            return rec
        lat["plan"] = plan.time_s
        self.last_plan = plan
        self.rec.plan(index, inputs, plan, self.planner, run.n_candidates, ortho_ns, frame.source, self.source.name)
        rec.update(
            method=plan.method,
            map_source=frame.source,
            n_valid=plan.n_valid,
            chosen=plan.chosen,
            start=list(robot_pose),
        )
        if not len(plan.poses):
            rec.update(outcome="no_candidate", reason="the planner found no valid, reachable base pose")
            return self._finish(rec, frame, plan)

        t_val = 0.0
        for i, cand in enumerate(plan.poses):
            if sum("goal_id" in a for a in rec["attempts"]) >= run.max_attempts:
                break  # candidates the map check skipped do not count: only goals sent do
            tv = time.perf_counter()
            why = check_on_map(cand, frame.ortho, robot_pose)
            t_val += time.perf_counter() - tv
            if why:
                rec["attempts"].append({"candidate": i, "pose": cand.tolist(), "skipped": why})
                continue
            wait_ns = int(1e9 * run.ack_timeout_s * (run.ack_retries + 1))  # how long the planner waits for the ack
            goal = Goal(
                f"e{index}-c{i}-{secrets.token_hex(16)}",  # 128 random bits: statuses are trusted only for goals sent
                *(float(v) for v in cand),
                frame_id=self.link.keys.world_frame,
                episode=index,
                deadline_ns=time.time_ns() + wait_ns,
            )
            if "e2e" not in lat:
                lat["validate"] = t_val
                lat["e2e"] = time.perf_counter() - t_frame
            self.rec.goal(goal)
            ack = self.link.send_goal(goal, run.ack_timeout_s, run.ack_retries)
            att = {"candidate": i, "goal_id": goal.id, "pose": list(goal.pose), "tries": ack.tries}
            rec["attempts"].append(att)
            if ack.status is None:
                self._give_up(goal.id)
                att.update(ack=None, reason=ack.reason)
                rec.update(outcome=ack.reason.split(":")[0], reason=ack.reason)
                break
            att.update(ack=ack.status.state, ack_s=ack.ack_s)
            lat.setdefault("ack", ack.ack_s)
            if not ack.accepted:
                att["reason"] = ack.status.reason
                self._log_statuses(goal.id)
                continue
            res = self.link.wait_result(goal.id, run.result_timeout_s)
            self._pose_after = time.perf_counter()
            lat.setdefault("execute", res.wait_s)
            self._log_statuses(goal.id)
            if self.link.board.pose is not None:
                self.rec.robot_pose(self.link.board.pose.pose)
            if res.status is None:
                self._give_up(goal.id)
                att.update(final=None, reason=res.reason)
                rec.update(outcome=res.reason.split(":")[0], reason=res.reason)
                break
            att.update(final=res.status.state, reason=res.status.reason, detail=res.status.detail)
            if res.status.state == SUCCEEDED:
                rec.update(
                    success=True,
                    outcome="succeeded",
                    reason="",
                    pose=list(goal.pose),
                    path_length_m=res.status.detail.get("path_length_m"),
                )
                break
        if "outcome" not in rec:
            last = rec["attempts"][-1] if rec["attempts"] else {}
            rec.update(outcome="failed", reason=last.get("reason") or last.get("skipped", "no attempt left"))
        rec["goals_acked"] = sum(1 for a in rec["attempts"] if a.get("ack"))
        rec["wall_s"] = time.perf_counter() - t0 + (prep_s or 0.0)
        return self._finish(rec, frame, plan)

    def _log_statuses(self, goal_id: str) -> None:
        for st, _ in self.link.board.history(goal_id):
            self.rec.status(st)

    def _finish(self, rec: dict, frame, plan) -> dict:
        rec.setdefault("goals_acked", 0)
        self.rec.outcome(rec)
        self.frames.append((rec, frame.ortho, plan))
        return rec


def summarise(records: list[dict], method: str, source: str) -> dict:
    """The JSON summary of a run (``episodes`` is the per-episode list)."""
    with_cand = [r for r in records if r.get("outcome") != "no_candidate"]
    lat: dict = {}
    for stage in STAGES:
        vals = [r["latency_s"][stage] for r in records if r["latency_s"].get(stage) is not None]
        if vals:
            a = np.asarray(vals)
            lat[stage] = {
                "median": float(np.median(a)),
                "p90": float(np.percentile(a, 90)),
                "max": float(a.max()),
                "n": len(vals),
            }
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
