"""Stage-2 training episodes from the simulator: one decision per datagen scene, rewarded by the oracle.

Candidates come from stage 1 (or from the oracle's A_valid, for training before a stage-1 model exists);
each is refined in its block (:func:`vbm.policy.candidates.refine`) and rewarded

    r = 1 * [no collision] + 1 * [IK ok] - 1 * nav_cost     (nav_cost in m, capped at COST_CAP)

where collision and IK come from the oracle's fast masks at the chosen pose (they agree with the full
pybullet check on 99.85 % of poses, BENCHMARKS.md) and nav_cost from the simulator's planner (Dijkstra on
the true costmap). The REINFORCE loop that learns from them is :mod:`vbm.train.stage2`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vbm.common.geometry import world_to_body
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.candidates import THRESHOLD, refine, select_candidates
from vbm.policy.hybrid import cost_map_from_ortho
from vbm.policy.plan import candidate_threshold, map_checks
from vbm.policy.robot import footprint_collides, footprint_inside
from vbm.sim.world.irm import irm_for
from vbm.sim.world.navigation import cost_to_all
from vbm.sim.world.scene import SceneState
from vbm.train.stage2 import Episode

COST_CAP = 10.0  # m, the cost of an unreachable pose


def make_episode(
    sample, prob: np.ndarray, ws: Workspace = DEFAULT_WORKSPACE, map_cost: bool = False, threshold: float = THRESHOLD
) -> Episode | None:
    """Candidates + rewards for one datagen :class:`vbm.sim.datagen.scenes.Sample` and a (K, H, W) stage-1 map (poses
    >= ``threshold``); with ``map_cost`` the node features hold each candidate's path length on the map-made
    costmap (as :class:`vbm.policy.plan.Policy` gives them to a GNN trained so)."""
    from vbm.policy.gnn import image_features, node_features

    scene = SceneState.from_dict(sample.scene)
    robot = np.asarray(scene.robot)
    mdist = None
    if map_cost:  # as the planner does: blocks by their cheapest pose on the map-made costmap
        mdist = cost_map_from_ortho(OrthoMap(rgb=sample.rgb, height=sample.height, workspace=ws), robot)
    cands = select_candidates(prob, ws, threshold=threshold, cost=mdist)
    if len(cands) == 0 or not sample.a_valid.any():
        return None
    if mdist is None:
        kvu = np.stack([refine(cands, i, robot[:2], ws) for i in range(len(cands))])
    else:
        kvu = cands.kvu
    poses = ws.index_to_pose(kvu)
    free = footprint_inside(poses, ws) & ~footprint_collides(poses, scene.box_rects)
    ik = irm_for(scene.grasp_height).lookup(world_to_body(poses, np.array(scene.cube[:2])))
    dist = cost_to_all(scene, ws)
    cost = dist[kvu[:, 1], kvu[:, 2]]
    reward = free.astype(float) + ik.astype(float) - np.minimum(cost, COST_CAP)
    av = np.argwhere(sample.a_valid)
    nbs = float(dist[av[:, 1], av[:, 2]].min())
    if not math.isfinite(nbs):
        return None
    mc = None if mdist is None else mdist[kvu[:, 1], kvu[:, 2]]
    cf, rf = node_features(poses, cands.scores, robot, mc)
    return Episode(sample.seed, cf, rf, image_features(sample.height, robot, ws), reward, cost, free & ik, kvu, nbs)


def folder_episodes(
    data: Path,
    scenes: int,
    stage1: str,
    progress: bool,
    skip: int = 0,
    footprint: bool = True,
    map_cost: bool = False,
) -> list[Episode]:
    """Episodes from the first ``scenes`` samples (after ``skip``) of a datagen folder; ``stage1`` is a
    :func:`vbm.sim.studies.plan_eval.stage1_from_spec` spec (oracle | shipped | checkpoint path). With a learned
    stage 1 and ``footprint`` the candidates pass the planner's checks first (:class:`vbm.policy.plan.Policy`
    ``check_footprint`` and ``check_reach``), so stage 2 learns on what it will be given."""
    from tqdm import tqdm

    from vbm.sim.datagen.scenes import load_dataset, read_shard
    from vbm.sim.studies.plan_eval import OracleStage1, stage1_from_spec
    from vbm.sim.world.config import SceneConfig

    man, shards = load_dataset(data)
    ws = SceneConfig(**man["config"]).workspace
    s1 = stage1_from_spec(stage1)
    out, seen = [], 0
    bar = tqdm(total=scenes, desc="episodes", disable=not progress)
    for path in shards:
        for smp in read_shard(path, ws):
            seen += 1
            if seen <= skip:
                continue
            th = THRESHOLD
            if isinstance(s1, OracleStage1):
                prob = smp.a_valid.astype(np.float32)
            else:  # as the planner sees them: stage 1, then the footprint check on the map
                om = OrthoMap(rgb=smp.rgb, height=smp.height, workspace=ws)
                prob = s1.predict(om, smp.robot)
                if footprint:  # the checked map is 0 outside its region, >= its threshold inside
                    prob, _ = map_checks(om, smp.robot, prob)
                    th = candidate_threshold()
            ep = make_episode(smp, prob, ws, map_cost, th)
            if ep is not None:
                out.append(ep)
            bar.update(1)
            if seen - skip >= scenes:
                bar.close()
                return out
    bar.close()
    return out
