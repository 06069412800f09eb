"""The paper's Table I for every method on the same scenes: FBP, PBS, NBS (true state) and the visual
methods VBM (stage 1 + GNN) and VBM-hybrid (stage 1 + map-made costmap), planning from the ortho map.

Definitions (all on the same scenes, scenes without a reachable valid pose excluded and counted; the scoring
and the rows are the one Table I evaluator's: :func:`vbm.sim.studies.evaluate.score_pose`,
:func:`~vbm.sim.studies.evaluate.table_row`):

* ``optimal``: the chosen pose is valid (in the oracle's A_valid) and its navigation cost is within
  2 % or one diagonal cell (0.0425 m) of NBS's cost, the minimum over A_valid.
* ``executes``: the full pybullet check passes at the chosen pose (IK for the cube + no contact).
* ``success_rate``: for the visual methods, as in the paper, = optimal AND executes; for FBP/PBS/NBS (true
  state), = executes, as in ``vbm-eval baselines``. ``optimal_rate`` and ``executes_rate`` are reported
  for every method.
* planning time: ortho map in, pose out (stage 1 + candidates + stage 2) for the visual methods.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from vbm.common.config import PolicySettings
from vbm.policy.candidates import WIDEN
from vbm.policy.plan import REGION_THRESHOLD
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.oracle import a_valid

log = logging.getLogger(__name__)

ALL_METHODS = ("fbp", "pbs", "nbs", "vbm", "vbm-hybrid")
MAP_SOURCES = ("analytic", "sim-rig")  # what the visual planners plan on (the scores use the truth)


class OracleStage1:
    """Stage-1 stand-in that returns the true A_valid (upper bound: measures stage 2 alone)."""

    def __init__(self):
        self.mask = None

    def set_scene(self, scene, ws) -> None:
        self.mask = a_valid(scene, ws).astype(np.float32)

    def predict(self, ortho, robot_pose) -> np.ndarray:
        return self.mask


def stage1_from_spec(spec: str):
    """'policy' -> None (the planner's own: ``policy.stage1_model``, by default the robot's model, else
    ``stage1_faster``); 'oracle' -> OracleStage1 (true A_valid); 'shipped' -> ``stage1_equivariant`` (the
    default before ``policy.stage1_model``); else a checkpoint path."""
    if spec == "policy":
        return None
    if spec == "oracle":
        return OracleStage1()
    from vbm.policy.model import Stage1Policy

    return Stage1Policy.load(None if spec == "shipped" else Path(spec))


def evaluate_plan(
    scenes: int,
    seed: int,
    methods: list[str],
    stage1=None,
    stage2_path=None,
    astar: bool = True,
    cfg: SceneConfig | None = None,
    progress: bool = True,
    keep: int = 6,
    infeasible: bool = False,
    reach_check: bool = True,
    widen: int = WIDEN,
    detail: bool = True,
    region: float = REGION_THRESHOLD,
    map_source: str = "analytic",
    extrinsics: str = "refined",
    runtime: str = "auto",
    policy: PolicySettings | None = None,
    mapping=None,
    calib_seed: int | None = None,
    calib_objects: bool = False,
) -> tuple[dict, list[dict], list]:
    """Returns (summary, per-scene records, up to ``keep`` scenes' plot data).

    ``map_source``: the visual planners plan on the simulator's exact render (``analytic``) or on the map the
    simulated 8-camera rig makes of the same room (``sim-rig``: :class:`vbm.sim.rig.mapper.SimRigMapper`, the
    live loop's ``--map sim-rig``, calibrated once with ``extrinsics`` on room ``calib_seed``, None: ``seed``, from
    a capture of its own, so a shard of a run maps each room as the whole run does; where the rig's alignment on
    the robot is refused, the first room mapped calibrates again, and a room refused there is left out,
    ``calibration_refused``; ``calib_objects``: the simulator's four calibration boxes,
    :data:`vbm.sim.rig.mapper.SIM_CALIB_OBJECTS`, stand in the calibration room, the next room from ``calib_seed``
    where they fit); the scores always use the truth.
    ``runtime``: ``policy.runtime`` of the learned planners (auto, onnx, torch). ``policy``: the rest of the tree's
    ``policy`` section (the arguments above override its fields); ``mapping``: the tree's ``mapping`` section for
    the camera maps (:class:`vbm.common.config.MappingConfig`; None: the defaults).

    ``infeasible``: the scenes without a valid pose are planned on too; the summary's ``infeasible`` holds, per
    visual method, ``scenes``, ``proposed`` (a pose came out) and ``proposed_failing`` (it fails the full
    pybullet check), and ``failing_seeds``. ``detail``: the maps carry their detail crop around the object
    (:func:`vbm.sim.world.ortho.render_ortho`).
    """
    from tqdm import tqdm

    from vbm.calib.align import AlignError
    from vbm.policy.plan import Policy
    from vbm.sim.studies.evaluate import (
        METHODS,
        prepare_scene,
        run_baseline,
        score_pose,
    )
    from vbm.sim.world.bullet import SimWorld
    from vbm.sim.world.ortho import render_ortho

    bad = [m for m in methods if m not in ALL_METHODS]
    if bad:
        raise ValueError(f"unknown method(s) {bad}; choose from {','.join(ALL_METHODS)}")
    if map_source not in MAP_SOURCES:
        raise ValueError(f"map source must be one of {', '.join(MAP_SOURCES)}, got {map_source!r}")
    cfg = cfg or SceneConfig()
    ws = cfg.workspace
    mapper = None
    if map_source == "sim-rig":
        from vbm.sim.rig.mapper import SIM_CALIB_OBJECTS, SimRigMapper

        objects = SIM_CALIB_OBJECTS if calib_objects else None
        mapper = SimRigMapper(ws, extrinsics=extrinsics, mapping=mapping, calib_objects=objects)
        calib_room = _calibrate_first(mapper, cfg, seed if calib_seed is None else calib_seed)

    def make_map(world, scene):
        """The room's map; None where the rig's alignment on the robot is refused at this room (the next room
        calibrates the rig again, as a user would in another arrangement)."""
        if mapper is None:
            return render_ortho(world, ws, detail=detail)
        mapper.load(scene)
        try:
            om = mapper.capture()[0]
        except AlignError as e:
            log.warning("seed %s: %s; this room is left out, the next one calibrates again", scene.seed, e)
            return None
        if not detail:
            om.detail = None
        return om

    oracle = isinstance(stage1, OracleStage1)
    settings = (policy or PolicySettings()).model_copy(
        update={"check_reach": reach_check, "widen_cells": widen, "region_threshold": region, "runtime": runtime}
    )
    planners = {}
    if "vbm" in methods:
        planners["vbm"] = Policy(stage1=stage1, stage2_path=stage2_path, selector="gnn", settings=settings)
    if "vbm-hybrid" in methods:
        s1 = planners["vbm"].stage1 if stage1 is None and "vbm" in planners else stage1
        planners["vbm-hybrid"] = Policy(stage1=s1, selector="hybrid", settings=settings)
    records, plots = [], []
    excluded = {"no_valid_pose": 0, "no_reachable_pose": 0, "calibration_refused": 0}
    visual = [m for m in methods if m.startswith("vbm")]
    infe = {m: {"scenes": 0, "proposed": 0, "proposed_failing": 0, "failing_seeds": []} for m in visual}
    with SimWorld() as world:
        for s in tqdm(range(seed, seed + scenes), desc="plan", disable=not progress, unit="scene"):
            truth = prepare_scene(world, cfg, s)
            if isinstance(truth, str):
                excluded[truth] += 1
                om = make_map(world, world.scene) if infeasible and truth == "no_valid_pose" else None
                if om is not None:
                    if oracle:
                        stage1.set_scene(world.scene, ws)
                    for m in visual:
                        p = planners[m].plan(om, world.scene.robot)
                        infe[m]["scenes"] += 1
                        if p.chosen is not None:
                            infe[m]["proposed"] += 1
                            if not world.check_pose(p.chosen)["ok"]:
                                infe[m]["proposed_failing"] += 1
                                infe[m]["failing_seeds"].append(s)
                continue
            sc, mask, nbs_cost = truth.scene, truth.mask, truth.nbs_cost
            om = make_map(world, sc)
            if om is None:
                excluded["calibration_refused"] += 1
                continue
            if oracle:
                stage1.set_scene(sc, ws)
            ok = truth.successful()
            rec: dict = {"seed": s, "nbs_cost_m": nbs_cost, "success_margin_mm": truth.margin_mm(ws, ok)}
            for m in methods:
                own = None  # the path length scored: the truth's, but FBP's own (the whole drive from pose to pose)
                if m in METHODS:
                    ch = run_baseline(m, world, truth, ws)
                    pose, t, kvu, extra = ch.pose, ch.planning_time_s, None, {}
                    own = ch.path_length_m if m == "fbp" else None
                else:
                    p = planners[m].plan(om, sc.robot, keep_map=True)
                    pose, t, kvu = p.chosen, p.timings["total_s"], p.chosen_kvu
                    extra = {"timings": p.timings, "candidates": int(len(p.candidates)), "reason": p.reason}
                    extra.update(_ceilings(p, ws, ok))
                    if len(plots) < keep:
                        rec.setdefault("_plan", {})[m] = p
                score = score_pose(world, truth, ws, pose, kvu, own, checked=m == "fbp")  # FBP ran the full check
                rec[m] = {"pose": pose, "planning_time_s": t, **score, **extra}
            if astar and "nbs" in methods:
                rec["nbs_astar_time_s"] = run_baseline("nbs_astar", world, truth, ws).planning_time_s
            if len(plots) < keep:
                plots.append((sc, om, mask, rec.pop("_plan", {}), {m: rec[m]["pose"] for m in methods}))
            rec.pop("_plan", None)
            records.append(rec)
    if mapper is not None:
        mapper.close()
    boxes = ", 4 calibration boxes" if calib_objects else ""
    label = map_source if mapper is None else f"sim-rig (8 RGB-D cameras, extrinsics {extrinsics}{boxes})"
    summary = summarise_plan(records, excluded, infe if infeasible else None, methods, label, oracle, astar)
    if mapper is not None:  # how the rig was calibrated (on the room asked for, or the first mapped), as stated
        on = mapper.calibrated_on or {"room": calib_room, "calib_objects": False}
        summary["calibration"] = {
            "room": on["room"],
            "calib_objects": on["calib_objects"],
            "stated_sigma_m": None if not mapper.sigma else max(mapper.sigma.values()),
            "warnings": list(mapper.warnings),
        }
    summary["stage1"] = stage1_label(planners, oracle)
    return summary, records, plots


def stage1_label(planners: dict, oracle: bool) -> str:
    """What ran as stage 1: the oracle, or the checkpoint file of the planners' model and its runtime."""
    if oracle:
        return "oracle A_valid"
    for pol in planners.values():
        path = getattr(pol.stage1, "path", None)
        if path is not None:
            return f"{Path(path).name} ({getattr(pol.stage1, 'runtime', '?')})"
    return "stage-1 model"


def summarise_plan(
    records: list[dict],
    excluded: dict,
    infe: dict | None,
    methods: list[str],
    map_label: str,
    oracle: bool,
    astar: bool,
) -> dict:
    """Table I's summary from the per-scene records (of one run, or of shards merged in seed order)."""
    from vbm.sim.studies.evaluate import TIGHT_MM, _stats, table_header, table_row

    out: dict = {
        "map": map_label,
        **table_header(records, excluded),
        "stage1": "oracle A_valid" if oracle else "stage-1 model",
        "success_tolerance": "cost <= max(1.02 * NBS, NBS + 0.0425 m) and valid",
    }
    if infe is not None:
        out["infeasible"] = infe
    for m in methods:
        rs = [r[m] for r in records]
        visual = m.startswith("vbm")
        ex, opt = [r["executes"] for r in rs], [r["optimal"] for r in rs]
        succ = [o and e for o, e in zip(opt, ex, strict=True)] if visual else ex
        out[m] = table_row(rs, succ, ex, opt)
        if visual and rs:
            ratios = [
                r["path_length_m"] / max(rec["nbs_cost_m"], 1e-9)
                for r, rec in zip(rs, records, strict=True)
                if math.isfinite(r["path_length_m"]) and rec["nbs_cost_m"] > 0
            ]
            out[m]["path_ratio_to_nbs_median"] = float(np.median(ratios)) if ratios else None
            out[m]["path_ratio_to_nbs_mean"] = float(np.mean(ratios)) if ratios else None
            # the best any selector could do on the same poses (truth costs): the ceiling of stage 2
            out[m]["ceiling"] = {
                "region": float(np.mean([r["success_in_region"] for r in rs])),
                "candidates": float(np.mean([r["success_in_candidates"] for r in rs])),
            }
    margin = np.array([r["success_margin_mm"] for r in records if r.get("success_margin_mm") is not None])
    if len(margin):  # how tight the rooms' successful poses are (the truth's boxes and object)
        out["success_margin"] = {
            "median_mm": float(np.median(margin)),
            "tight_mm": TIGHT_MM,
            "tight_rooms": int(np.sum(margin < TIGHT_MM)),
            "tight_share": float(np.mean(margin < TIGHT_MM)),
        }
    if astar and "nbs" in methods and records:
        t_a = np.array([r["nbs_astar_time_s"] for r in records])
        out["nbs_astar"] = {"planning_time_s": _stats(list(t_a))}
        for m in methods:
            if m.startswith("vbm"):
                t_m = np.array([r[m]["planning_time_s"] for r in records])
                out[m]["speedup_vs_nbs_astar_median"] = float(np.median(t_a / t_m))
    return out


def _plan_shard(job: tuple) -> tuple[int, dict, list[dict], list]:
    """One Ray task of :func:`evaluate_plan_sharded`: (index, scenes, first seed, stage-1 spec, robot
    description, keyword arguments) -> (index, summary, records, plots)."""
    from vbm.common.robot_description import use_robot

    index, scenes, seed, stage1_spec, robot, kw = job
    use_robot(robot)
    s1 = stage1_from_spec(stage1_spec) if stage1_spec is not None else None
    summary, records, plots = evaluate_plan(scenes, seed, stage1=s1, progress=False, **kw)
    return index, summary, records, plots


OBJECT_ROOMS = 100  # rooms drawn from the calibration seed in search of one the calibration boxes fit in


def _calibrate_first(mapper, cfg: SceneConfig, seed: int) -> int | None:
    """Calibrate the simulated rig on room ``seed`` (the next drawable one within 10, and with the mapper's
    calibration boxes, the next where they fit within ``OBJECT_ROOMS``: 0-12 rooms on, from 30 seeds tried),
    as a user calibrates once before mapping rooms; a refused alignment leaves the first room mapped to calibrate
    (logged). Returns the room's seed (None: none)."""
    from vbm.calib.align import AlignError
    from vbm.sim.rig.mapper import CalibObjectsDoNotFit
    from vbm.sim.world.scene import SceneError, sample_scene

    tries = OBJECT_ROOMS if getattr(mapper, "calib_objects", None) else 10
    for s in range(seed, seed + tries):
        try:
            scene = sample_scene(cfg, s)
        except SceneError:
            continue
        try:
            mapper.calibrate_on(scene)
        except CalibObjectsDoNotFit as e:
            log.info("calibration room %s: %s; the next room", s, e)
            continue
        except AlignError as e:
            log.warning("calibration room %s: %s; the first room mapped calibrates instead", s, e)
            return None
        return s
    log.warning("no calibration room within %d of %s; the first room mapped calibrates", tries, seed)
    return None


def evaluate_plan_sharded(
    ray: str, workers: int, shard: int, scenes: int, seed: int, stage1_spec: str | None, progress: bool = True, **kw
) -> tuple[dict, list[dict], list]:
    """:func:`evaluate_plan` with the scenes cut into shards of ``shard`` seeds, one Ray task each
    (:mod:`vbm.sim.cluster`); the records are merged in seed order and summarised as one run (the plots come
    from the first shard). ``stage1_spec``: as ``vbm-eval plan --stage1`` (each task loads it)."""
    from vbm.common.robot_description import active_robot
    from vbm.sim import cluster

    keep = kw.pop("keep", 6)
    kw.setdefault("calib_seed", seed)  # every shard's rig calibrates on the run's first room
    jobs = [
        (i, n, first, stage1_spec, active_robot().source, {**kw, "keep": keep if i == 0 else 0})
        for i, first, n in cluster.seed_shards(seed, scenes, shard)
    ]
    res = cluster.run_shards(_plan_shard, jobs, ray, workers, "plan", progress)
    records = [rec for r in res for rec in r[2]]
    excluded = {k: sum(r[1]["excluded_reasons"][k] for r in res) for k in res[0][1]["excluded_reasons"]}
    infe = None
    if kw.get("infeasible"):
        infe = {
            m: {k: _merge([r[1]["infeasible"][m][k] for r in res]) for k in v}
            for m, v in res[0][1]["infeasible"].items()
        }
    methods = kw["methods"]
    oracle = stage1_spec == "oracle"
    summary = summarise_plan(records, excluded, infe, methods, res[0][1]["map"], oracle, kw.get("astar", True))
    summary["stage1"] = res[0][1].get("stage1", summary["stage1"])
    if "calibration" in res[0][1]:  # every shard calibrated on the same room
        summary["calibration"] = res[0][1]["calibration"]
    return summary, records, res[0][3]


def _merge(values: list):
    """Counts add up, seed lists join in shard order."""
    return [x for v in values for x in v] if isinstance(values[0], list) else sum(values)


def _ceilings(p, ws, ok: np.ndarray) -> dict:
    """Whether any selector could have succeeded on this decision's poses: some pose of the checked region
    (``success_in_region``: what the costmap rule picks from) or of the thinned candidates
    (``success_in_candidates``: what the GNN picks from) is among ``ok`` ((K, H, W) bool: valid and within the
    success tolerance of NBS's cost, the truth's, :func:`vbm.train.stage2.success_cost_bound`)."""
    region = p.stage1_map is not None and bool((ok & (p.stage1_map > 0)).any())
    kvu = ws.pose_to_index(np.asarray(p.candidates, dtype=np.float64).reshape(-1, 3)).reshape(-1, 3)
    kvu = kvu[ws.inside(kvu[:, 1:])]
    cands = bool(ok[kvu[:, 0], kvu[:, 1], kvu[:, 2]].any()) if len(kvu) else False
    return {"success_in_region": region, "success_in_candidates": cands}


def format_plan_table(summary: dict, methods: list[str]) -> str:
    def ms(d: dict, f: str) -> str:
        return "-" if d["mean"] is None else f"{d['mean']:{f}} +- {d['std']:{f}}"

    rows = [("Method", "Planning time (s)", "Path length (m)", "Success (%)", "Optimal (%)", "Executes (%)")]
    for m in methods:
        d = summary[m]
        pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
        rows.append(
            (
                m.upper() if not m.startswith("vbm") else m,
                ms(d["planning_time_s"], ".3f"),
                ms(d["path_length_m"], ".2f"),
                pct(d["success_rate"]),
                pct(d["optimal_rate"]),
                pct(d["executes_rate"]),
            )
        )
    if "nbs_astar" in summary:
        rows.append(("NBS (A* per cand.)", ms(summary["nbs_astar"]["planning_time_s"], ".3f"), "", "", "", ""))
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    lines.append(
        f"scenes used {summary['scenes_used']}, excluded {summary['scenes_excluded']}; "
        f"stage 1: {summary['stage1']}; success tolerance: {summary['success_tolerance']}"
        + (f"; visual planners on: {summary['map']}" if "map" in summary else "")
    )
    for m, d in summary.get("infeasible", {}).items():
        lines.append(
            f"{m} on {d['scenes']} scenes without a valid pose: proposed {d['proposed']}, failing the full check "
            f"{d['proposed_failing']}"
        )
    for m in methods:
        c = summary[m].get("ceiling")
        if c is not None:
            lines.append(
                f"{m}: a successful pose was in its checked region in {100 * c['region']:.1f} % of scenes, among "
                f"its candidates in {100 * c['candidates']:.1f} % (the best any selector could do)"
            )
    tight = summary.get("success_margin")
    if tight is not None:
        lines.append(
            f"tight rooms: {tight['tight_rooms']} of {summary['scenes_used']} ({100 * tight['tight_share']:.1f} %) "
            f"have no successful pose that stays so with the boxes or the object {tight['tight_mm']:g} mm off (the "
            "truth's); a camera map's sides lie 1-5 mm out and its object 1-3 mm, so those are won by chance alone"
        )
    for m in methods:
        d = summary[m]
        if "speedup_vs_nbs_astar_median" in d:
            lines.append(
                f"{m}: {d['speedup_vs_nbs_astar_median']:.1f}x faster than NBS with A* per candidate "
                f"(median per scene); path / NBS path median {d['path_ratio_to_nbs_median']:.3f}"
            )
    return "\n".join(lines)


def save_plan_plot(path, plots: list, ws) -> None:
    """The paper's qualitative figure: ortho image, candidates (yellow arrows), choice (green), NBS (blue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(plots)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), dpi=90, squeeze=False)
    ext = [ws.x_min, ws.x_max, ws.y_min, ws.y_max]
    for ax, (sc, om, _mask, plans, poses) in zip(axes.ravel(), plots, strict=False):
        ax.imshow(om.rgb, extent=ext, origin="upper", interpolation="nearest")
        p = plans.get("vbm") or plans.get("vbm-hybrid")
        if p is not None:
            for x, y, yaw in p.candidates:
                ax.arrow(x, y, 0.15 * np.cos(yaw), 0.15 * np.sin(yaw), color="gold", width=0.008, head_width=0.05)
        # NBS widest and underneath, so an identical VBM choice stays visible on top of it
        for label, colour, width in (("nbs", "royalblue", 0.045), ("vbm-hybrid", "cyan", 0.03), ("vbm", "lime", 0.016)):
            if poses.get(label) is None:
                continue
            x, y, yaw = poses[label]
            ax.arrow(
                x,
                y,
                0.35 * np.cos(yaw),
                0.35 * np.sin(yaw),
                color=colour,
                width=width,
                head_width=3 * width + 0.03,
                label=label,
            )
        ax.set_xlim(ws.x_min, ws.x_max)
        ax.set_ylim(ws.y_min, ws.y_max)
        ax.set_title(f"scene {sc.seed}", fontsize=9)
        ax.legend(loc="lower left", fontsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.suptitle("candidates (yellow), VBM choice (green), hybrid (cyan), NBS (blue); arrow tail = base centre")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
