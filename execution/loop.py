"""The live map-and-plan loop: per episode, map -> plan -> validate -> send -> wait for the robot -> log.

One episode (simulated room):

1. ``reset``: draw the scene for the episode's seed, load it into the map source and into the simulated
   robot (``sim/reset`` queryable; the reply is the robot's start pose);
2. map: :meth:`MapSource.capture` (per-stage timings of the source, e.g. ``map`` for ``sim-ortho``);
3. ``plan``: :meth:`Planner.plan` -> ranked candidates;
4. for each candidate, best first, up to ``max_attempts`` goals: ``validate`` on the map (finite, inside
   the workspace, no obstacle under the footprint), send, wait for the ack (``ack``, with timeout and
   retries), wait for the end (``execute``); rejected or failed -> next candidate; no ack, robot gone or
   no end in time -> the episode ends with that reason (nothing hangs);
5. log everything (MCAP recorder) and flush.

``e2e`` is the end-to-end latency from the last map input (``MapFrame.t_last_input``, the last camera
frame; for sources without one, the end of capture) to the first goal sent.
The loop also serves ``<ns>/planner/plan``: any process can ask for a plan on the current map.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from vbm.execution.messages import SUCCEEDED, Goal
from vbm.execution.pipeline import MapSource, PlanInputs, Planner, pose_tuple
from vbm.execution.settings import RunSettings
from vbm.execution.transport import PlannerLink
from vbm.execution.validate import check_on_map
from vbm.logs.recorder import NullRecorder
from vbm.sim.config import SceneConfig

STAGES = ("reset", "map", "capture", "average", "fuse", "project", "plan", "validate", "e2e", "ack", "execute")


class LoopError(RuntimeError):
    """The loop cannot run (robot not online, sim robot not answering)."""


class LiveLoop:
    """Runs episodes against a robot on a :class:`PlannerLink` (see module doc)."""

    def __init__(
        self,
        link: PlannerLink,
        source: MapSource,
        planner: Planner,
        run: RunSettings | None = None,
        scene_cfg: SceneConfig | None = None,
        recorder=None,
        serve_plans: bool = True,
    ):
        self.link = link
        self.source = source
        self.planner = planner
        self.run = run or RunSettings()
        self.scene_cfg = scene_cfg or SceneConfig()
        self.rec = recorder or NullRecorder()
        self.latest: PlanInputs | None = None
        self.last_plan = None
        self.frames: list[tuple] = []  # (episode record, ortho, plan) for pictures
        if serve_plans:
            link.serve_plans(self._serve_plan)

    # ----------------------------------------------------------------------------- plan service
    def _serve_plan(self, req: dict) -> dict:
        inp = self.latest
        if inp is None:
            raise RuntimeError("no map yet: the loop has not captured one")
        if "robot_pose" in req:
            inp = dataclasses.replace(inp, robot_pose=pose_tuple(req["robot_pose"]))
        plan = self.planner.plan(inp, int(req.get("n", self.run.n_candidates)))
        return {
            "method": plan.method,
            "pose": plan.chosen,
            "candidates": plan.decision()["poses"],
            "n_valid": plan.n_valid,
            "time_s": plan.time_s,
        }

    # ----------------------------------------------------------------------------- episodes
    def wait_robot(self) -> None:
        if not self.link.wait_robot(self.run.robot_timeout_s):
            raise LoopError(
                f"no robot online at {self.link.keys.alive} within {self.run.robot_timeout_s:.0f} s "
                f"(start one with `vbm-robot --sim`, or run with --robot embedded)"
            )

    def _reset(self, scene) -> tuple[float, float, float]:
        from vbm.execution.simrobot import reset_sim_robot

        deadline = time.perf_counter() + self.run.reset_timeout_s
        while True:  # the robot's queryable may still be propagating right after it came online
            try:
                return reset_sim_robot(self.link.session, self.link.keys, scene, timeout=2.0)
            except TimeoutError:
                if time.perf_counter() > deadline:
                    raise LoopError(
                        f"the simulated robot did not answer {self.link.keys.sim_reset} "
                        f"within {self.run.reset_timeout_s:.0f} s"
                    ) from None
                if self.link.board.alive is False:
                    raise LoopError("the robot went offline") from None

    def run_episode(self, episode: int, seed: int) -> dict:
        from vbm.sim.scene import sample_scene

        run, lat = self.run, {}
        rec: dict = {"episode": episode, "seed": seed, "success": False, "attempts": [], "latency_s": lat}
        t0 = time.perf_counter()
        scene = sample_scene(self.scene_cfg, seed)
        self.rec.episode_start(episode, seed, scene)
        self.source.load(scene)
        robot_pose = self._reset(scene)
        lat["reset"] = time.perf_counter() - t0
        self.rec.robot_pose(robot_pose)

        frame = self.source.capture()
        t_frame = frame.t_last_input if frame.t_last_input is not None else time.perf_counter()
        ortho_ns = time.time_ns()
        lat.update(frame.timings)
        inputs = PlanInputs(frame.ortho, robot_pose, scene if self.planner.needs_true_state else None)
        self.latest = inputs
        plan = self.planner.plan(inputs, run.n_candidates)
        lat["plan"] = plan.time_s
        self.last_plan = plan
        self.rec.map_frame(episode, frame, ortho_ns)
        self.rec.plan(episode, inputs, plan, self.planner, run.n_candidates, ortho_ns, frame.source, self.source.name)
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
            goal = Goal(f"e{episode}-c{i}", *(float(v) for v in cand), episode=episode)
            if "e2e" not in lat:
                lat["validate"] = t_val
                lat["e2e"] = time.perf_counter() - t_frame
            self.rec.goal(goal)
            ack = self.link.send_goal(goal, run.ack_timeout_s, run.ack_retries)
            att = {"candidate": i, "goal_id": goal.id, "pose": list(goal.pose), "tries": ack.tries}
            rec["attempts"].append(att)
            if ack.status is None:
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
            lat.setdefault("execute", res.wait_s)
            self._log_statuses(goal.id)
            if self.link.board.pose is not None:
                self.rec.robot_pose(self.link.board.pose.pose)
            if res.status is None:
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
        rec["wall_s"] = time.perf_counter() - t0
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
