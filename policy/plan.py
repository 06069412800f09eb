"""The policy as one function: ``plan(ortho_map, robot_pose) -> Decision``.

Stage 1 (the shipped equivariant Transporter by default) proposes a (K, H, W) feasibility map. The planner
widens its region by two cells (:func:`policy.candidates.widen`), takes it down to 0.1 and cuts it back with
its own checks on the map (:func:`map_checks`): the arm reaches the object the map shows (its IRM, robust to
the error of the object's position: found on the map's 5 mm detail crop if it has one) and the base footprint
is clear (boxes fitted to the map tested exactly, other occupied and unknown cells cell by cell, the robot's
own cells cleared). The poses left are thinned (:mod:`policy.candidates`);
stage 2 chooses one:

* ``gnn``: the graph attention network trained with REINFORCE (:mod:`policy.gnn`), argmax of its
  likelihoods; a GNN that sees the map-made cost gets each block's cheapest pose as its candidate, else the
  chosen block is refined to its pose closest to the robot;
* ``hybrid``: the cheapest candidate on a costmap made from the ortho map itself (:mod:`policy.hybrid`).

The costmap and the GNN's scene embedding depend on the map alone, so they are made on a second thread while
stage 1 runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbm.mapping.orthomap import OrthoMap
from vbm.policy.candidates import THRESHOLD, WIDEN, widen
from vbm.policy.nbs_map import reach_check
from vbm.policy.robot import clear_poses_fitted, map_occupancy, self_mask, stamp_self

SHIPPED_STAGE2 = Path(__file__).parent / "models" / "stage2_gnn.pt"
SELECTORS = ("gnn", "hybrid")


class PlanError(ValueError):
    """Bad input to the planner (message names the problem)."""


@dataclass
class Decision:
    """A planning decision.

    Attributes:
        pose: chosen (x, y, yaw) world pose, or None with ``reason`` set.
        kvu: its grid index (k, v, u) or None.
        candidates: (N, 3) world poses of the (thinned) candidates.
        scores: (N,) stage-1 values of the candidates; ``selection``: (N,) stage-2 scores (GNN likelihoods,
            or minus the map-made nav cost for ``hybrid``).
        timings: seconds per stage (stage1, candidates, stage2, total).
        selector: "gnn" or "hybrid".
    """

    pose: tuple[float, float, float] | None
    kvu: tuple[int, int, int] | None
    candidates: np.ndarray
    scores: np.ndarray
    selection: np.ndarray
    timings: dict = field(default_factory=dict)
    selector: str = "gnn"
    reason: str | None = None
    stage1_map: np.ndarray | None = None
    ranking: np.ndarray | None = None  # (M, 3) kvu, best first (the choice, then the next ones to try)
    ranking_scores: np.ndarray | None = None  # (M,) GNN likelihood (higher better) or map cost in m (lower better)
    note: str | None = None  # a check the planner could not make on this map (e.g. no object found for the reach)


SENSOR_CLEARANCE = 0.015  # m: on a map from sensors (one with unknown cells) the footprint is grown by this


def clearance_for(ortho: OrthoMap) -> float:
    """Extra clearance (m) of the footprint check on this map: 0 on a map with every cell known (the simulator's
    exact render), :data:`SENSOR_CLEARANCE` on a map with unknown cells (a camera map: its extrinsics are good
    to about 1.5 cm, so its boxes sit where the map puts them, up to a few centimetres from where they are)."""
    return 0.0 if ortho.fully_known else SENSOR_CLEARANCE


REGION_THRESHOLD = 0.1  # with the reach check made, stage 1's widened poses down to this value are checked


def candidate_threshold(region_threshold: float = REGION_THRESHOLD) -> float:
    """The threshold for :func:`vbm.policy.candidates.select_candidates` on a map from :func:`map_checks`, which
    is 0 outside its region and at least ``region_threshold`` (or ``THRESHOLD``, stage 1's own) inside."""
    return min(region_threshold, THRESHOLD)


def map_checks(
    ortho: OrthoMap,
    robot_pose,
    prob: np.ndarray,
    footprint: bool = True,
    reach: bool = True,
    widen_cells: int = WIDEN,
    clearance: float | None = None,
    threshold: float = REGION_THRESHOLD,
) -> tuple[np.ndarray, str | None]:
    """The planner's own checks of a (K, H, W) stage-1 map on the ortho map it was made from.

    With the reach check made, the region is stage 1's map widened by ``widen_cells``
    (:func:`vbm.policy.candidates.widen`) and taken down to ``threshold``: the reach check then draws the border
    (stage 1 is least sure there, and the cheapest pose lies on it). Without it (``reach`` off, or no object on
    the map) the region is stage 1's own, >= ``THRESHOLD``: the footprint alone would leave poses out of reach.
    Poses from which the arm does not reach the object the map shows (``reach``,
    :func:`vbm.policy.nbs_map.reach_check`) and poses whose base footprint is not clear on the map
    (``footprint``: the boxes fitted to the map tested exactly, other cells cell by cell, the footprint grown by
    ``clearance`` m (None: :func:`clearance_for`), the robot's own cells cleared:
    :func:`vbm.policy.robot.clear_poses_fitted`) are set to 0, and so is every pose outside the region.

    Returns the map (> 0 exactly on the poses kept, each with its stage-1 value, widened) and a note on a check
    that could not be made (else None)."""
    zero = np.float32(0.0)
    note, region = None, None
    if reach:
        wide = widen(prob, widen_cells)
        checked, note = reach_check(ortho, wide, threshold)
        if note is None:  # the reach check was made: it draws the border
            region = np.where(wide >= threshold, checked, zero)
    if region is None:  # stage 1's own border
        region = np.where(prob >= THRESHOLD, prob, zero)
    prob = region.astype(prob.dtype, copy=False)
    if footprint:
        hidden = self_mask(robot_pose, ortho.workspace)
        occ = map_occupancy(ortho, robot_pose, own=hidden)
        clearance = clearance_for(ortho) if clearance is None else clearance
        ok = clear_poses_fitted(occ, ortho.workspace, where=prob > 0, hidden=hidden, clearance=clearance)
        prob = np.where(ok, prob, zero).astype(prob.dtype)
    return prob, note


class Policy:
    """Holds the loaded models; :meth:`plan` is pure given its inputs (deterministic)."""

    def __init__(
        self,
        stage1=None,
        stage2_path: Path | None = None,
        selector: str = "gnn",
        torch_threads: int | None = 1,
        check_footprint: bool = True,
        stamp_self: bool = True,
        check_reach: bool = True,
        widen_cells: int = WIDEN,
        clearance: float | None = None,
        region_threshold: float = REGION_THRESHOLD,
    ):
        """``torch_threads``: intra-op threads for inference (process-wide; None leaves torch's default).
        One thread is fastest for these small models on a busy 2-core machine (GNN: 9 ms vs 80 ms median).
        ``check_footprint``: keep only stage-1 poses whose base footprint is clear on the map (occupied and
        unknown cells, the robot's own cells cleared, boxes fitted to the map tested exactly:
        :func:`vbm.policy.robot.clear_poses_fitted`).
        ``stamp_self``: draw the robot into the map at its pose as the training maps show it
        (:func:`vbm.policy.robot.stamp_self`; camera maps show its meshes, on which stage 1 fails).
        ``check_reach``: keep only poses from which the arm reaches the object the map shows (the green cube
        and the shipped IRM: :func:`vbm.policy.nbs_map.reach_check`); without an object on the map the poses
        stay and the decision's ``note`` says the reach was not checked.
        ``widen_cells``: stage 1's poses are widened by this many cells before the checks
        (:func:`vbm.policy.candidates.widen`; 0 = stage 1's own border).
        ``clearance``: m the footprint check grows the base by on top of its own margins; None: by the map
        (:func:`clearance_for`: 0 on a map with every cell known, ``SENSOR_CLEARANCE`` on one from sensors).
        Set it for a map source whose registration you know better or worse.
        ``region_threshold``: with the reach check made, widened stage-1 poses down to this value are checked
        (:func:`map_checks`; ``THRESHOLD`` = 0.5 keeps only the poses stage 1 is sure of)."""
        if not (np.isfinite(region_threshold) and 0.0 < region_threshold <= 1.0):
            raise PlanError(f"region_threshold must be in (0, 1], got {region_threshold!r}")
        self.region_threshold = float(region_threshold)
        if clearance is not None and not (np.isfinite(clearance) and 0.0 <= clearance <= 0.5):
            raise PlanError(f"clearance must be in [0, 0.5] m, got {clearance!r}")
        self.widen_cells = widen_cells
        self.clearance = clearance
        self._executor, self._executor_pid = None, None
        self.check_footprint = check_footprint
        self.check_reach = check_reach
        self.stamp_self = stamp_self
        if torch_threads is not None:
            import torch

            torch.set_num_threads(torch_threads)
        if selector not in SELECTORS:
            raise PlanError(f"selector must be one of {SELECTORS}, got {selector!r}")
        self.selector = selector
        if stage1 is None:
            from vbm.policy.model import Stage1Policy

            stage1 = Stage1Policy.load()
        self.stage1 = stage1
        self.stage2 = None
        if selector == "gnn":
            from vbm.policy.gnn import load_checkpoint

            path = Path(stage2_path) if stage2_path else SHIPPED_STAGE2
            if not path.exists():
                raise PlanError(
                    f"no stage-2 checkpoint at {path}; train one (vbm-train stage2) or use --selector hybrid"
                )
            self.stage2, self.stage2_meta = load_checkpoint(path)

    def _pool(self):
        """One worker thread for what depends on the map alone (the costmap, the GNN's scene embedding)."""
        import os

        # a forked child inherits the pool object but not its thread: it makes its own
        if self._executor is None or self._executor_pid != os.getpid():
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vbm-plan")
            self._executor_pid = os.getpid()
        return self._executor

    def _embed(self, img: np.ndarray):
        """The GNN's scene embedding of (2, H, W) image features (on the pool's thread; grad mode is per thread)."""
        import torch

        with torch.no_grad():
            return self.stage2.embed(torch.from_numpy(img)[None])

    def plan(self, ortho: OrthoMap, robot_pose, keep_map: bool = False, rank: int = 1) -> Decision:
        """Plan one decision; ``rank`` > 1 also returns the next best poses (for re-planning on failure)."""
        import torch

        from vbm.policy.candidates import refine, select_candidates
        from vbm.policy.gnn import NODE_DIM_COST, image_features, node_features
        from vbm.policy.hybrid import cost_map_from_ortho, select_hybrid

        if not isinstance(ortho, OrthoMap):
            raise PlanError(f"expected an OrthoMap, got {type(ortho).__name__}")
        robot = np.asarray(robot_pose, dtype=np.float64).reshape(-1)
        if robot.shape != (3,) or not np.isfinite(robot).all():
            raise PlanError(f"robot pose must be finite (x, y, yaw), got {robot.tolist()}")
        ws = ortho.workspace
        t0 = time.perf_counter()
        if self.stamp_self:
            ortho = stamp_self(ortho, robot)
        needs_cost = self.selector == "hybrid" or self.stage2.node_dim == NODE_DIM_COST
        # the costmap and the GNN's embedding do not depend on stage 1: made on a second thread meanwhile
        costs = self._pool().submit(cost_map_from_ortho, ortho, robot) if needs_cost else None
        mu = None
        if self.selector == "gnn":
            mu = self._pool().submit(self._embed, image_features(ortho.height * ortho.known, robot, ws))
        prob = self.stage1.predict(ortho, robot)
        t1 = time.perf_counter()
        proposed = int((prob >= 0.5).sum())
        # no confident pose into obstacles (the map must show the footprint clear) or out of the arm's reach
        prob, note = map_checks(
            ortho,
            robot,
            prob,
            self.check_footprint,
            self.check_reach,
            self.widen_cells,
            self.clearance,
            self.region_threshold,
        )
        dist = None if costs is None else costs.result()
        # a GNN that sees each candidate's map-made cost: blocks by their cheapest pose (no refinement);
        th = candidate_threshold(self.region_threshold)
        cands = select_candidates(prob, ws, threshold=th, cost=dist if self.selector == "gnn" else None)
        t2 = time.perf_counter()
        empty = np.zeros(0)
        if len(cands) == 0:
            why = "stage 1 proposes no feasible pose"
            if proposed:
                checks = "put the base footprint on obstacles, unknown cells or outside the workspace"
                if self.check_reach and note is None:
                    checks += ", or are out of the arm's reach of the object"
                why = f"no feasible pose: all {proposed} poses stage 1 proposes {checks} on this map"
            return Decision(
                None,
                None,
                cands.poses,
                cands.scores,
                empty,
                _timings(t0, t1, t2, t2),
                self.selector,
                reason=why,
                stage1_map=prob if keep_map else None,
                note=note,
            )
        if self.selector == "hybrid":
            kvu, cost, dist = select_hybrid(cands.mask, ortho, robot, dist)
            sel = -dist[cands.kvu[:, 1], cands.kvu[:, 2]]
            reason = None if kvu is not None else "no candidate is reachable on the map-made costmap"
            order = [i for i in np.argsort(-sel, kind="stable") if np.isfinite(sel[i])]
            nxt = [i for i in order if kvu is None or tuple(cands.kvu[i]) != tuple(kvu)][: rank - (kvu is not None)]
            first = [kvu] if kvu is not None else []
            ranking = np.array(first + [cands.kvu[i] for i in nxt], dtype=np.int64).reshape(-1, 3)
            rank_scores = np.array(([cost] if kvu is not None else []) + [-sel[i] for i in nxt], dtype=np.float64)
        else:
            map_cost = None if dist is None else dist[cands.kvu[:, 1], cands.kvu[:, 2]]
            cf, rf = node_features(cands.poses, cands.scores, robot, map_cost)
            with torch.no_grad():
                logits = self.stage2(torch.from_numpy(cf), torch.from_numpy(rf), None, mu.result())
            sel = torch.softmax(logits, 0).numpy()
            order = np.argsort(-sel, kind="stable")[:rank]
            if dist is None:
                ranking = np.stack([refine(cands, int(i), robot[:2], ws) for i in order]).astype(np.int64)
            else:  # the cheapest pose of each block already
                ranking = cands.kvu[order].astype(np.int64)
            rank_scores = sel[order].astype(np.float64)
            kvu = ranking[0]
            reason = None
        t3 = time.perf_counter()
        pose = None if kvu is None else tuple(float(v) for v in ws.index_to_pose(np.asarray(kvu)))
        return Decision(
            pose,
            None if kvu is None else tuple(int(i) for i in kvu),
            cands.poses,
            cands.scores,
            sel,
            _timings(t0, t1, t2, t3),
            self.selector,
            reason,
            prob if keep_map else None,
            ranking,
            rank_scores,
            note,
        )


def _timings(t0: float, t1: float, t2: float, t3: float) -> dict:
    return {"stage1_s": t1 - t0, "candidates_s": t2 - t1, "stage2_s": t3 - t2, "total_s": t3 - t0}


_POLICIES: dict[tuple, Policy] = {}


def plan(ortho_map: OrthoMap, robot_pose, selector: str = "gnn") -> Decision:
    """Plan with the shipped checkpoints (loaded once per process)."""
    key = (selector,)
    if key not in _POLICIES:
        _POLICIES[key] = Policy(selector=selector)
    return _POLICIES[key].plan(ortho_map, robot_pose)
