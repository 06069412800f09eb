"""Evaluations on simulated scenes: the paper's Table I for the baselines, and the oracle agreement.

The one Table I evaluator, used by ``vbm-eval baselines`` (:func:`evaluate_baselines`) and ``vbm-eval plan``
(:func:`vbm.sim.studies.plan_eval.evaluate_plan`): a scene's truth (:func:`prepare_scene`), the baselines run on
it (:func:`run_baseline`), a method's pose scored against it (:func:`score_pose`), and the table's rows
(:func:`table_header`, :func:`table_row`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from vbm.sim.world.config import SceneConfig
from vbm.train.stage2 import is_success, success_cost_bound

METHODS = ("fbp", "pbs", "nbs")


def _stats(values: list[float]) -> dict:
    a = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if len(a) == 0:
        return {"mean": None, "std": None, "median": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a)), "n": int(len(a))}


MARGIN_LEVELS_MM = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0)  # how far a map may be off, its successful poses still so
TIGHT_MM = 3.0  # a room whose successful poses are all tighter: a camera map's sides lie 1.5 mm out at the median and
# 4.7 mm at p95 (BENCHMARKS, issue 27 part 13), its object 1-3 mm off with true extrinsics (part 14), and the reach
# check asks 3 mm of the object's place (vbm.policy.nbs_map.REACH_ROBUST_M): such a room is won by chance alone


@dataclass
class Truth:
    """Ground truth of one scene loaded in a world: A_valid, navigation graph, costs from the start."""

    scene: object  # SceneState
    irm: object  # IRM
    mask: np.ndarray  # (K, H, W) bool A_valid
    graph: object  # NavGraph
    dist: np.ndarray  # (H, W) path length from the robot, m
    nbs_cost: float  # lowest cost over A_valid, m

    def pose_cost(self, kvu, ws) -> tuple[bool, float]:
        """A (k, v, u) grid pose -> (in A_valid, path length to it from the robot in m; inf off the grid)."""
        k, v, u = (int(i) for i in kvu)
        if not bool(ws.inside(np.array([v, u]))):
            return False, math.inf
        return bool(self.mask[k, v, u]), float(self.dist[v, u])

    def successful(self) -> np.ndarray:
        """(K, H, W) bool: the poses Table I counts a success: in A_valid and within the tolerance of NBS's cost
        (:func:`vbm.train.stage2.success_cost_bound`)."""
        return self.mask & (self.dist <= success_cost_bound(self.nbs_cost))[None]

    def margin_mm(self, ws, ok: np.ndarray | None = None) -> float | None:
        """How tight the room is: :func:`success_margin_mm` of its successful poses (``ok``: :meth:`successful`,
        as computed) against its boxes and its object."""
        ok = self.successful() if ok is None else ok
        return success_margin_mm(ws.index_to_pose(np.argwhere(ok)), self.scene.box_rects, self.irm, self.scene.cube[:2])


def success_margin_mm(poses: np.ndarray, rects: np.ndarray, irm=None, object_xy=None) -> float | None:
    """The largest of ``MARGIN_LEVELS_MM`` by which a map may be off with some pose of ``poses`` ((N, 3) x, y,
    yaw; world, m / rad: a room's successful poses) still successful: the robot's footprint clears every rectangle
    of ``rects`` ((M, 5) cx, cy, yaw, hx, hy: the true boxes) by that much
    (:func:`vbm.policy.robot.footprint_collides`), and (with ``irm``, its ``lookup`` of the object in the pose's
    frame) the arm reaches the object at ``object_xy`` ((2,) m) moved that far along +-x and +-y, as the planner's
    reach check asks it to (:func:`vbm.policy.nbs_map.reach_check`). 0.0 where no pose keeps the first level;
    None with no pose."""
    from vbm.common.geometry import world_to_body
    from vbm.policy.robot import footprint_collides

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if not len(poses):
        return None
    kept = 0.0
    for level in MARGIN_LEVELS_MM:
        m = level / 1000.0
        ok = ~footprint_collides(poses, rects, m)
        for d in ((m, 0.0), (-m, 0.0), (0.0, m), (0.0, -m)) if irm is not None else ():
            ok &= irm.lookup(world_to_body(poses, np.asarray(object_xy, dtype=np.float64) + d))
        poses = poses[ok]
        if not len(poses):
            break
        kept = level
    return kept


def prepare_scene(world, cfg: SceneConfig, seed: int) -> Truth | str:
    """Draw scene ``seed``, load it into ``world`` and compute its ground truth; a scene without a valid
    (or without a reachable valid) pose gives the reason ``"no_valid_pose"`` / ``"no_reachable_pose"``."""
    from vbm.sim.world.irm import irm_for
    from vbm.sim.world.navigation import nav_graph
    from vbm.sim.world.oracle import a_valid
    from vbm.sim.world.scene import sample_scene

    ws = cfg.workspace
    sc = sample_scene(cfg, seed)
    world.load(sc)
    irm = irm_for(sc.grasp_height)
    mask = a_valid(sc, ws, irm)
    if not mask.any():
        return "no_valid_pose"
    graph = nav_graph(sc, ws)
    rv, ru = (int(i) for i in ws.world_to_pix(np.array(sc.robot[:2])))
    dist = graph.dijkstra((rv, ru))
    kvu = np.argwhere(mask)
    cost = dist[kvu[:, 1], kvu[:, 2]]
    if not np.isfinite(cost).any():
        return "no_reachable_pose"
    return Truth(sc, irm, mask, graph, dist, float(cost.min()))


def run_baseline(name: str, world, truth: Truth, ws):
    """A baseline's :class:`~vbm.sim.world.baselines.Choice` on a prepared scene: ``fbp`` (drives and runs the
    full check in ``world``), ``pbs`` (on the truth's graph), ``nbs`` (one Dijkstra pass), ``nbs_astar`` (NBS with
    one A* per candidate cell)."""
    from vbm.sim.world.baselines import fbp, nbs, pbs

    sc, irm = truth.scene, truth.irm
    if name == "fbp":
        return fbp(sc, world, ws)
    if name == "pbs":
        return pbs(sc, ws, irm, truth.graph)
    if name == "nbs":
        return nbs(sc, ws, irm)
    if name == "nbs_astar":
        return nbs(sc, ws, irm, use_astar=True)
    raise ValueError(f"unknown baseline {name!r}; choose from fbp, pbs, nbs, nbs_astar")


def score_pose(
    world, truth: Truth, ws, pose, kvu=None, path_length_m: float | None = None, checked: bool = False
) -> dict:
    """A method's chosen ``pose`` (x, y, yaw, or None) scored against the scene's truth (loaded in ``world``).

    ``kvu``: its grid index (None: the cell and yaw bin the pose lies in); ``path_length_m``: the method's own
    measure of its drive (FBP: the whole drive from pose to pose; None: the truth's path length from the robot
    to the pose); ``checked``: the method ran the full pybullet check on the pose itself and it passed (FBP), so
    it is not run again.

    Returns ``{"path_length_m", "optimal", "executes"}``: the path length (inf without a pose); ``optimal``: the
    pose is in A_valid and the truth's path cost to it is within the success tolerance of NBS's
    (:func:`vbm.train.stage2.is_success`); ``executes``: the path is finite and the full check passes (run only
    then)."""
    if pose is None:
        return {"path_length_m": math.inf, "optimal": False, "executes": False}
    if kvu is None:
        kvu = tuple(int(i) for i in ws.pose_to_index(np.array(pose)))
    valid, cost = truth.pose_cost(kvu, ws)
    optimal = is_success(valid, cost, truth.nbs_cost)
    if path_length_m is not None:
        cost = path_length_m
    executes = math.isfinite(cost) and (checked or bool(world.check_pose(pose)["ok"]))
    return {"path_length_m": cost, "optimal": optimal, "executes": executes}


def table_header(records: list[dict], excluded: dict) -> dict:
    """Table I's scene counts: scenes used, excluded (no valid / no reachable pose) and why."""
    return {
        "scenes_used": len(records),
        "scenes_excluded": int(sum(excluded.values())),
        "excluded_reasons": excluded,
    }


def table_row(rs: list[dict], success: list[bool], executes: list[bool], optimal: list[bool] | None = None) -> dict:
    """One method's row of Table I from its per-scene records ``rs`` (each with ``planning_time_s`` and
    ``path_length_m``): planning time over every scene, path length over the scenes where its pose ``executes``,
    the rate of ``success``; given ``optimal``, also the optimal and executes rates (None without scenes)."""
    row = {
        "planning_time_s": _stats([r["planning_time_s"] for r in rs]),
        "path_length_m": _stats([r["path_length_m"] for r, e in zip(rs, executes, strict=True) if e]),
        "success_rate": float(np.mean(success)) if rs else None,
    }
    if optimal is not None:
        row["optimal_rate"] = float(np.mean(optimal)) if rs else None
        row["executes_rate"] = float(np.mean(executes)) if rs else None
    return row


def evaluate_baselines(
    scenes: int, seed: int, cfg: SceneConfig | None = None, astar: bool = True, progress: bool = True
) -> tuple[dict, list[dict]]:
    """Run FBP, PBS, NBS (Dijkstra; and A* per candidate if ``astar``) on scenes ``seed .. seed+scenes-1``.

    A scene is excluded when no pose of A_valid is reachable by navigation (as in the paper, where scenes
    with no valid base pose are left out). Success: the chosen pose passes the full pybullet check
    (IK + no collision) and a path to it exists.

    Returns:
        (summary dict as written by ``--json``, per-scene records).
    """
    from tqdm import tqdm

    from vbm.sim.world.bullet import SimWorld

    cfg = cfg or SceneConfig()
    ws = cfg.workspace
    records: list[dict] = []
    excluded = {"no_valid_pose": 0, "no_reachable_pose": 0}
    with SimWorld() as world:
        for s in tqdm(range(seed, seed + scenes), desc="scenes", disable=not progress, unit="scene"):
            truth = prepare_scene(world, cfg, s)
            if isinstance(truth, str):
                excluded[truth] += 1
                continue
            rec = {"seed": s, "candidates": int(truth.mask.sum()), "nbs_cost_m": truth.nbs_cost}
            names = list(METHODS) + (["nbs_astar"] if astar else [])
            choices = {name: run_baseline(name, world, truth, ws) for name in names}
            for name, ch in choices.items():
                # each method's own path length; FBP already ran the full check on its pose
                score = score_pose(world, truth, ws, ch.pose, None, ch.path_length_m, checked=name == "fbp")
                rec[name] = {
                    "pose": ch.pose,
                    "path_length_m": score["path_length_m"],
                    "planning_time_s": ch.planning_time_s,
                    "success": score["executes"],
                    "tries": ch.tries,
                }
            records.append(rec)
    summary = summarise(records, excluded, astar)
    return summary, records


def summarise(records: list[dict], excluded: dict, astar: bool) -> dict:
    """The baselines' Table I (:func:`table_header`, :func:`table_row`: success = executes) and the A* check."""
    out: dict = table_header(records, excluded)
    names = list(METHODS) + (["nbs_astar"] if astar else [])
    for name in names:
        rs = [r[name] for r in records]
        ok = [r["success"] for r in rs]
        out[name] = table_row(rs, ok, ok)
    if astar and records:
        # the two NBS variants must agree on the cost (same graph, exact searches)
        diff = [abs(r["nbs"]["path_length_m"] - r["nbs_astar"]["path_length_m"]) for r in records]
        out["nbs"]["planning_time_astar_s"] = out["nbs_astar"]["planning_time_s"]
        out["nbs"]["astar_dijkstra_max_cost_diff_m"] = float(max(diff))
        t_a = np.array([r["nbs_astar"]["planning_time_s"] for r in records])
        t_d = np.array([r["nbs"]["planning_time_s"] for r in records])
        out["nbs"]["astar_over_dijkstra_time_ratio_median"] = float(np.median(t_a / t_d))
    return out


def format_table(summary: dict) -> str:
    """The paper's Table I as text."""

    def ms(d: dict, f: str) -> str:
        return "-" if d["mean"] is None else f"{d['mean']:{f}} +- {d['std']:{f}}"

    rows = [("Method", "Planning time (s)", "Path length (m)", "Success (%)")]
    labels = {"fbp": "FBP", "pbs": "PBS", "nbs": "NBS (Dijkstra)", "nbs_astar": "NBS (A* per cand.)"}
    for name, label in labels.items():
        if name not in summary:
            continue
        m = summary[name]
        rows.append(
            (
                label,
                ms(m["planning_time_s"], ".3f"),
                ms(m["path_length_m"], ".2f"),
                "-" if m["success_rate"] is None else f"{100 * m['success_rate']:.1f}",
            )
        )
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    lines.append(
        f"scenes used: {summary['scenes_used']}, excluded (no valid/reachable pose): "
        f"{summary['scenes_excluded']} {summary['excluded_reasons']}"
    )
    if "astar_dijkstra_max_cost_diff_m" in summary.get("nbs", {}):
        lines.append(
            f"NBS A* vs Dijkstra: max cost difference {summary['nbs']['astar_dijkstra_max_cost_diff_m']:.2e} m, "
            f"time ratio (median) {summary['nbs']['astar_over_dijkstra_time_ratio_median']:.1f}x"
        )
    return "\n".join(lines)


def evaluate_oracle(
    scenes: int, seed: int, poses_per_scene: int = 40, cfg: SceneConfig | None = None, progress: bool = True
) -> dict:
    """Agreement of the fast A_valid mask with the full pybullet check.

    Per scene, half the sampled poses are drawn from A_valid (if any) and half from poses within 1.5 m of
    the cube (mostly invalid), so both kinds of error are measured.
    """
    from tqdm import tqdm

    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.irm import irm_for
    from vbm.sim.world.oracle import a_valid
    from vbm.sim.world.scene import sample_scene

    cfg = cfg or SceneConfig()
    ws = cfg.workspace
    rng = np.random.default_rng(seed)
    n = agree = tp = fp = fn = tn = 0
    disagreements = []
    t0 = time.perf_counter()
    with SimWorld() as world:
        for s in tqdm(range(seed, seed + scenes), desc="oracle", disable=not progress, unit="scene"):
            sc = sample_scene(cfg, s)
            world.load(sc)
            mask = a_valid(sc, ws, irm_for(sc.grasp_height))
            pos = np.argwhere(mask)
            picks = []
            if len(pos):
                picks += [pos[i] for i in rng.integers(0, len(pos), poses_per_scene // 2)]
            while len(picks) < poses_per_scene:
                r, a = rng.uniform(0.0, 1.5), rng.uniform(-np.pi, np.pi)
                vu = ws.world_to_pix(np.array(sc.cube[:2]) + r * np.array([np.cos(a), np.sin(a)]))
                if ws.inside(vu):
                    picks.append(np.array([rng.integers(ws.n_rot), *vu]))
            for kvu in picks:
                fast = bool(mask[tuple(kvu)])
                full = world.check_pose(tuple(ws.index_to_pose(kvu)))
                n += 1
                agree += fast == full["ok"]
                tp += fast and full["ok"]
                fp += fast and not full["ok"]
                fn += (not fast) and full["ok"]
                tn += (not fast) and not full["ok"]
                if fast != full["ok"] and len(disagreements) < 20:
                    disagreements.append(
                        {
                            "seed": s,
                            "kvu": [int(i) for i in kvu],
                            "fast": fast,
                            "ik_ok": full["ik_ok"],
                            "collision_free": full["collision_free"],
                        }
                    )
    return {
        "poses": n,
        "agreement": agree / max(n, 1),
        "true_pos": tp,
        "false_pos": fp,
        "false_neg": fn,
        "true_neg": tn,
        "scenes": scenes,
        "time_s": time.perf_counter() - t0,
        "disagreements": disagreements,
    }
