"""The policy as one function: ``plan(ortho_map, robot_pose) -> Plan`` (:class:`vbm.policy.planner.Plan`).

Stage 1 (the shipped equivariant Transporter by default) proposes a (K, H, W) feasibility map. The planner
widens its region by two cells (:func:`policy.candidates.widen`), takes it down to 0.1 and cuts it back with
its own checks on the map (:func:`map_checks`): the arm reaches the object (a given target, else the green cube
the map shows; its IRM, robust to the error of the object's position: found on the map's 5 mm detail crop if it
has one) and the base footprint
is clear (boxes fitted to the map tested exactly, other occupied and unknown cells cell by cell, the robot's
own cells cleared). The poses left are thinned (:mod:`policy.candidates`);
stage 2 chooses one:

* ``gnn``: the graph attention network trained with REINFORCE (:mod:`policy.gnn`), argmax of its
  likelihoods; a GNN that sees the map-made cost gets each block's cheapest pose as its candidate, else the
  chosen block is refined to its pose closest to the robot;
* ``hybrid``: the cheapest candidate on a costmap made from the ortho map itself (:mod:`policy.hybrid`).

The poses stage 1 left out that are cheaper on the costmap than its region's cheapest get the same checks and
join the region where they pass (``policy.check_cheaper``; ``extra["cheaper"]`` counts them). Where no pose of
stage 1's region passes the checks (stage 1 proposes none the arm reaches the object from with its footprint
clear), the same checks run on every pose of the grid and the costmap picks (``policy.map_fallback``; the
decision's ``extra["fallback"]`` is "map" and its note says so).

The costmap, the footprint check's boxes and the GNN's scene embedding depend on the map alone, so they are
made on a second thread while stage 1 runs; stage 1's head runs only on the cells from which the arm can reach
the object (``policy.stage1_window``: the same checked map). Both networks run on ONNX Runtime from their
shipped exports, or on torch (``policy.runtime``, :mod:`vbm.policy.runtime`); the planner itself imports no
torch when they run on ONNX Runtime.

A given target (:class:`vbm.policy.planner.Target`) replaces the colour detector in the reach check; one that
is not on anything raises :class:`~vbm.policy.planner.NoTarget`, one that no pose reaches (no candidate left
and no pose of the grid reaches it with its footprint clear) :class:`~vbm.policy.planner.Unreachable`. Stage 1
itself sees only the map: it proposes poses around the object it learnt (the green cube), so a target
elsewhere leaves no candidate (``no_candidate``) unless stage 1 proposes poses near it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vbm.common.config import PolicySettings
from vbm.common.robot_description import active_robot
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.candidates import THRESHOLD, WIDEN, refine, select_candidates, widen
from vbm.policy.features import NODE_DIM_COST, image_features, node_features
from vbm.policy.fine_check import recheck
from vbm.policy.fine_check import veto as fine_veto
from vbm.policy.hybrid import cost_map_from_ortho, cost_map_request, select_hybrid
from vbm.policy.model_robot import check_models
from vbm.policy.navigation import rank_by_cost
from vbm.policy.nbs_map import (
    Located,
    any_pose_reaches,
    locate_target,
    reach_check,
    reach_irm,
    reach_window,
    unreachable,
)
from vbm.policy.path_worker import shared_worker
from vbm.policy.planner import Plan, PlanningError, Target
from vbm.policy.robot import (
    SHADOW_CELLS,
    clear_poses_fitted,
    fit_ahead,
    map_occupancy,
    robot_cells,
    stamp_self_cells,
)
from vbm.policy.runtime import SHIPPED_STAGE2, RuntimeUnavailable, pick_stage1, pick_stage2
from vbm.policy.stage1_spec import SHIPPED as SHIPPED_STAGE1

SELECTORS = ("gnn", "hybrid")
FALLBACK_NOTE = "stage 1 proposed no pose that passes the checks: the cheapest pose the map's own checks keep"
DEFAULT_STAGE1_MODEL = "stage1_faster"  # policy.stage1_model: auto, for a robot without a model of its own
AUTO_BEFORE = "stage1_families"  # what auto ran before stage1_fast (a recording of auto from then replays with it)


LABELS = {
    "gnn": "vbm-net (stage 1 equivariant Transporter + stage 2 GNN)",
    "hybrid": "vbm-net stage 1 + map costmap selection",
}


SENSOR_CLEARANCE = PolicySettings().sensor_clearance  # m: on a map from sensors the footprint is grown by this


CLEARANCE_SIGMAS = PolicySettings().clearance_sigmas  # on a map that states its 1-sigma: the growth, in sigmas
CLEARANCE_FLOOR = PolicySettings().clearance_floor  # on any map from sensors: the least growth, m


def clearance_for(
    ortho: OrthoMap,
    sensor: float = SENSOR_CLEARANCE,
    sigmas: float = CLEARANCE_SIGMAS,
    ragged_sigmas: float | None = None,
    max_sigma: float | None = None,
    floor: float = CLEARANCE_FLOOR,
) -> float:
    """Extra clearance (m) of the footprint check on this map: 0 on a map with every cell known (the simulator's
    exact render); on a map with unknown cells (a camera map, whose boxes sit where its calibration puts them)
    ``sigmas`` (``policy.clearance_sigmas``) times the 1-sigma it states (``OrthoMap.sigma_m``: its worst camera's,
    from the calib file's quality, :mod:`vbm.calib.uncertainty`), or ``sensor`` (``policy.sensor_clearance``)
    where it states none. ``ragged_sigmas`` (``policy.ragged_clearance_sigmas``; None: ``sigmas``): the growth in
    sigmas instead on a map whose boxes are fitted ragged (:func:`ragged_boxes` with ``max_sigma``), whose fit
    already puts their edges past the true ones. ``floor`` (``policy.clearance_floor``): never less than this on a
    map from sensors (the fitted boxes' own error, which no calibration states)."""
    if ortho.fully_known:
        return 0.0
    if ortho.sigma_m is None:
        return max(sensor, floor)
    if ragged_sigmas is not None and ragged_boxes(ortho, max_sigma):
        return max(ragged_sigmas * ortho.sigma_m, floor)
    return max(sigmas * ortho.sigma_m, floor)


def ragged_boxes(ortho: OrthoMap, max_sigma: float | None) -> bool:
    """Whether the footprint check fits ragged rectangles on this map (:func:`vbm.policy.boxes.fit_boxes`): on a
    map from sensors (unknown cells) that states a calibration 1-sigma of at most ``max_sigma`` m
    (``policy.ragged_max_sigma``; None: ``policy.ragged_edges`` off). There the raggedness is the map's own (a
    surface within a voxel of a cell centre raises it); with a worse calibration it is the cameras' disagreement."""
    if max_sigma is None or ortho.fully_known or ortho.sigma_m is None:
        return False
    return ortho.sigma_m <= max_sigma


REGION_THRESHOLD = PolicySettings().region_threshold  # with the reach check made, widened poses down to this: checked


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
    target: Target | Located | None = None,
    ragged: float | None = None,
    prepared: tuple | None = None,
    bleed: float = 0.0,
    fine: bool = True,
    veto: bool = True,
    shadow: int = SHADOW_CELLS,
    corners: bool = True,
    edges: bool = True,
    edge_yaw_faces: bool = True,
) -> tuple[np.ndarray, str | None]:
    """The planner's own checks of a (K, H, W) stage-1 map on the ortho map it was made from.

    With the reach check made, the region is stage 1's map widened by ``widen_cells``
    (:func:`vbm.policy.candidates.widen`) and taken down to ``threshold``: the reach check then draws the border
    (stage 1 is least sure there, and the cheapest pose lies on it). Without it (``reach`` off, or no object on
    the map) the region is stage 1's own, >= ``THRESHOLD``: the footprint alone would leave poses out of reach.
    Poses from which the arm does not reach the object (``target``; None: the green cube the map shows) (``reach``,
    :func:`vbm.policy.nbs_map.reach_check`) and poses whose base footprint is not clear on the map
    (``footprint``: the boxes fitted to the map tested exactly, other cells cell by cell, the footprint grown by
    ``clearance`` m (None: :func:`clearance_for`), the robot's own cells cleared:
    :func:`vbm.policy.robot.clear_poses_fitted`) are set to 0, and so is every pose outside the region.

    ``ragged``: ``policy.ragged_max_sigma`` (None: off): on a camera map calibrated that well, ragged boxes
    (:func:`ragged_boxes`), each taken ``bleed`` m smaller on every side (``policy.ragged_bleed``). ``prepared``:
    what the footprint check needs of the map alone, made before stage 1 ran (:func:`footprint_ahead`; the same
    answer). ``fine`` (``policy.fine_check``): poses the footprint check turns down are tested again on the map's
    fine layer, where it has one (:func:`vbm.policy.fine_check.recheck`); ``veto`` (``policy.fine_veto``): the
    poses it keeps are turned down where their footprint covers a blocked fine centre
    (:func:`vbm.policy.fine_check.veto`). ``shadow`` (``policy.shadow_cells``): the unknown cells this many
    cells around the robot's box are the floor it hides, not obstacles (:func:`vbm.policy.robot.robot_cells`).
    ``corners`` (``policy.ragged_corners``): a ragged box's edge is not pulled onto a row of cells by a free centre
    at its end (:func:`vbm.policy.boxes.fit_components`). ``edges`` (``policy.edge_refine``): a ragged box's sides
    go where the map's edge points say (:func:`vbm.policy.boxes.refine_edges`), each turned onto them first with
    ``edge_yaw_faces`` (``policy.edge_yaw_faces``).

    Returns the map (> 0 exactly on the poses kept, each with its stage-1 value, widened) and a note on a check
    that could not be made (else None)."""
    zero = np.float32(0.0)
    prob, note = _region(ortho, prob, reach, widen_cells, threshold, target)
    if footprint:
        hidden, occ, fitted = prepared or footprint_ahead(
            ortho, robot_pose, ragged, None, bleed, shadow, None, corners, edges, edge_yaw_faces
        )
        clearance = clearance_for(ortho) if clearance is None else clearance
        rag = ragged_boxes(ortho, ragged)
        where = prob > 0
        ok = clear_poses_fitted(
            occ,
            ortho.workspace,
            where,
            hidden,
            clearance=clearance,
            ragged=rag,
            fitted=fitted,
            bleed=bleed,
            corners=corners,
            points=ortho.edge_points if edges else None,
            edge_yaw_faces=edge_yaw_faces,
        )
        if fine and ortho.fine is not None:  # what the 3 cm cells turned down, tested again on the fine layer
            ok = recheck(ok, where, ortho.workspace, ortho.fine, clearance)
        if veto and ortho.fine is not None:  # what they kept, turned down where the fine layer shows a box under it
            ok = fine_veto(ok, ortho.workspace, ortho.fine, robot_pose, sensors=not ortho.fully_known)
        prob = np.where(ok, prob, zero).astype(prob.dtype)
    return prob, note


def _region(ortho: OrthoMap, prob: np.ndarray, reach: bool, widen_cells: int, threshold: float, target):
    """:func:`map_checks`' region: stage 1's (K, H, W) map widened and cut by the reach check (which then draws the
    border), or stage 1's own >= ``THRESHOLD`` without it; and the note on a reach check that could not be made."""
    zero = np.float32(0.0)
    note, region = None, None
    if reach:
        wide = widen(prob, widen_cells)
        checked, note = reach_check(ortho, wide, threshold, target=target)
        if note is None:  # the reach check was made: it draws the border
            region = np.where(wide >= threshold, checked, zero)
    if region is None:  # stage 1's own border
        region = np.where(prob >= THRESHOLD, prob, zero)
    return region.astype(prob.dtype, copy=False), note


def footprint_ahead(
    ortho: OrthoMap,
    robot_pose,
    ragged: float | None,
    window,
    bleed: float = 0.0,
    shadow: int = SHADOW_CELLS,
    own: np.ndarray | None = None,
    corners: bool = True,
    edges: bool = True,
    edge_yaw_faces: bool = True,
) -> tuple:
    """What :func:`map_checks`' footprint check needs of the map alone, for poses inside ``window`` (rows v0:v1,
    columns u0:u1, :func:`vbm.policy.nbs_map.reach_window`; None: anywhere): ((H, W) the robot's own cells,
    (H, W) the occupancy, the boxes fitted to it: :func:`vbm.policy.robot.fit_ahead`). ``ragged``, ``bleed``,
    ``shadow``, ``corners``, ``edges``: as in :func:`map_checks`; ``own``: the robot's cells if already made
    (:func:`vbm.policy.robot.stamp_self_cells` gives them with the stamp: on the stamped map the same cells but
    for its shadow, whose cells stay hidden). Made on the planner's second thread while stage 1 runs."""
    hidden = robot_cells(ortho, robot_pose, shadow) if own is None else own
    occ = map_occupancy(ortho, robot_pose, own=hidden)
    rag = ragged_boxes(ortho, ragged)
    points = ortho.edge_points if edges else None
    return (
        hidden,
        occ,
        fit_ahead(
            occ,
            ortho.workspace,
            window,
            hidden,
            ragged=rag,
            bleed=bleed,
            corners=corners,
            points=points,
            edge_yaw_faces=edge_yaw_faces,
        ),
    )


def _cost_map_with_boxes(ortho: OrthoMap, robot: np.ndarray, fine: bool, worker, ahead: _Ahead):
    """:func:`vbm.policy.hybrid.cost_map_request` with the boxes the footprint check fitted to the whole map
    (``ahead``: its :func:`footprint_ahead`, fitted everywhere): every cell a box reaches into is blocked, as the
    truth's occupancy has it (``policy.costmap_boxes``)."""
    return cost_map_request(ortho, robot, fine, worker, ahead.result()[2].rects)


class _Ahead:
    """Work handed to the planner's second thread that the caller takes back and runs itself when the thread has
    not started it by the time the result is needed (the same result either way, made once: the cheaper poses'
    checks and the fallback ask for it again)."""

    _UNSET = object()

    def __init__(self, pool, fn, *args):
        self.fn, self.args = fn, args
        self.future = pool.submit(fn, *args)
        self._value = self._UNSET

    def result(self):
        if self._value is self._UNSET:
            self._value = self.fn(*self.args) if self.future.cancel() else self.future.result()
        return self._value


def _model_metas(stage1, stage2) -> dict[str, dict | None]:
    """{what: metadata} of the networks loaded from checkpoints (their robot stamps: :mod:`vbm.policy.model_robot`);
    models built in memory and stand-ins without a file are not checked."""
    out = {}
    for what, m in (("stage-1 model", stage1), ("stage-2 GNN", stage2)):
        if m is not None and getattr(m, "path", None) is not None and isinstance(getattr(m, "meta", None), dict):
            out[f"{what} {m.path}"] = m.meta
    return out


class Policy:
    """Holds the loaded models; :meth:`plan` is pure given its inputs (deterministic)."""

    def __init__(
        self,
        stage1=None,
        stage2_path: Path | None = None,
        selector: str = "gnn",
        settings: PolicySettings | None = None,
    ):
        """``stage1``: a stage-1 model with ``predict(ortho, robot)`` (None: the shipped one); ``stage2_path``: the
        GNN checkpoint (None: the shipped one; only for ``selector="gnn"``); ``settings``: the tree's ``policy``
        section (:class:`vbm.common.config.PolicySettings`: the map checks, the widening, the footprint clearance,
        the region threshold, the inference runtime and threads).

        ``policy.runtime`` picks what runs the networks (:mod:`vbm.policy.runtime`): their ONNX exports on ONNX
        Runtime (``auto``, the default, where they are there, else torch with a one-line warning; ``onnx``
        demands them) or the checkpoints on torch (``torch``); a stage-1 model given on torch and loaded from a
        checkpoint is swapped for that checkpoint's export the same way. ``stage1.runtime`` and
        ``stage2.runtime`` say which ran. ``torch_threads`` sets each ONNX Runtime session's intra-op threads
        and, where torch runs, torch's (process-wide); one thread is fastest for these small models on a busy
        2-core machine (GNN: 9 ms vs 80 ms median). Camera maps show the robot's meshes, on which stage 1 fails:
        ``stamp_self`` draws it as the training maps show it (:func:`vbm.policy.robot.stamp_self`). Without an
        object on the map the reach check keeps the poses and the decision's ``note`` says so."""
        st = settings if settings is not None else PolicySettings()
        if not isinstance(st, PolicySettings):
            raise PlanningError(
                f"settings must be a PolicySettings (the config's policy section), not {type(st).__name__}"
            )
        self.settings = st
        self.region_threshold = float(st.region_threshold)
        self.widen_cells = st.widen_cells
        self.clearance = st.clearance
        self.sensor_clearance = st.sensor_clearance
        self.clearance_sigmas = st.clearance_sigmas
        self._executor, self._executor_pid = None, None
        self.check_footprint = st.check_footprint
        self.check_reach = st.check_reach
        self.stamp_self = st.stamp_self
        self.shadow = int(st.shadow_cells)
        if selector not in SELECTORS:
            raise PlanningError(f"selector must be one of {SELECTORS}, got {selector!r}")
        self.selector = selector
        self.label = LABELS[selector]
        threads = st.torch_threads
        own1, own2 = active_robot().model_file("stage1"), active_robot().model_file("stage2")  # the robot's models
        if st.stage1_model == "auto":  # the robot's own, else the shipped model for more scene families
            own1 = own1 or stage1_model_path(DEFAULT_STAGE1_MODEL)
        elif st.stage1_model is not None:  # policy.stage1_model: a model chosen in the tree
            own1 = stage1_model_path(st.stage1_model)
        try:
            if stage1 is None and own1 is not None:
                stage1 = own1  # its export, or torch's checkpoint (policy.runtime)
            self.stage1 = pick_stage1(stage1, st.runtime, threads, _torch_stage1)
            self.stage2 = None
            if selector == "gnn":
                path = Path(stage2_path) if stage2_path else (own2 or SHIPPED_STAGE2)
                if not path.exists():
                    raise PlanningError(
                        f"no stage-2 checkpoint at {path}; train one (vbm-train stage2) or use --selector hybrid"
                    )
                self.stage2 = pick_stage2(path, st.runtime, threads, _torch_stage2)
                self.stage2_meta = self.stage2.meta
        except RuntimeUnavailable as exc:
            raise PlanningError(str(exc)) from None
        self.robot_note = check_models(_model_metas(self.stage1, self.stage2), st.allow_other_robot)
        self.runtimes = {"stage1": getattr(self.stage1, "runtime", "none")}  # what ran each network (Plan.extra)
        if self.stage2 is not None:
            self.runtimes["stage2"] = self.stage2.runtime
        on_torch = [m for m in (self.stage1, self.stage2) if getattr(m, "runtime", None) == "torch"]
        if on_torch and threads is not None:
            import torch

            torch.set_num_threads(threads)

    def _pool(self):
        """One worker thread for what depends on the map alone (the costmap, the GNN's scene embedding)."""
        import os

        # a forked child inherits the pool object but not its thread: it makes its own
        if self._executor is None or self._executor_pid != os.getpid():
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vbm-plan")
            self._executor_pid = os.getpid()
        return self._executor

    def _embed(self, ortho: OrthoMap, robot: np.ndarray, ws):
        """The GNN's scene embedding of the map's image features (:func:`vbm.policy.features.image_features`),
        both made on the pool's thread."""
        return self.stage2.embed(image_features(ortho.height * ortho.known, robot, ws))

    def plan(
        self, ortho: OrthoMap, robot_pose, keep_map: bool = False, rank: int = 1, target: Target | None = None
    ) -> Plan:
        """Plan one decision: a :class:`vbm.policy.planner.Plan` of the ``rank`` best poses (its choice first,
        then the next ones to try on failure; ``scores`` is the rank), with the candidates, stage 2's scores,
        the timings, the object it is for (``target``: the given one, else the green cube found by colour) and
        (``keep_map``) stage 1's checked map and its mask.

        Steps: check the inputs (:func:`_check_inputs`), draw the robot in, the object (:meth:`_object`), start
        the map-only work on the second thread (:meth:`_start_map_work`), stage 1, the planner's checks
        (:meth:`_checks`; then the cheaper poses stage 1 left out, :meth:`_cheaper`, with
        ``policy.check_cheaper``), the thinned candidates (:meth:`_candidates`; none: the map's checks alone,
        :meth:`_fallback`, with ``policy.map_fallback``), then stage 2 (:meth:`_select_hybrid` or
        :meth:`_select_gnn`; the costmap after the fallback), or the reason there is nothing to choose from
        (:meth:`_no_candidate`).

        Raises:
            NoTarget: a given target is not on anything (:func:`vbm.policy.nbs_map.check_target`).
            Unreachable: no pose reaches a given target (no candidate left, and none of the grid's poses reaches
                it with its footprint clear; or no IRM for its height)."""
        robot = _check_inputs(ortho, robot_pose)
        ws = ortho.workspace
        t0 = time.perf_counter()
        own = None
        if self.stamp_self:
            ortho, own = stamp_self_cells(ortho, robot, self.shadow)
        obj = self._object(ortho, target)
        win = reach_window(ortho, obj, self.widen_cells + 1) if self.check_reach and obj is not None else None
        costs, mu, ahead = self._start_map_work(ortho, robot, ws, win, own)
        prob = self._stage1(ortho, robot, win)
        t1 = time.perf_counter()
        prob, proposed, note = self._checks(ortho, robot, prob, obj, ahead)
        dist = None if costs is None else costs.result().result()
        joined = 0
        checked = self._checks_made(obj, note)
        if self.settings.check_cheaper and checked and dist is not None and (prob > 0).any():
            prob, joined = self._cheaper(ortho, robot, prob, obj, ahead, dist)
        cands = self._candidates(prob, ws, dist)
        fallback = len(cands) == 0 and self.settings.map_fallback and checked
        if fallback:  # no pose of stage 1's region passes the checks: the map's checks on every pose in reach
            prob, cands, dist = self._fallback(ortho, robot, prob, obj, ahead, dist)
        t2 = time.perf_counter()
        if len(cands) == 0:
            if target is not None and not any_pose_reaches(ortho, robot, target):
                raise unreachable(target)
            timings = _timings(t0, t1, t2, t2)
            return self._no_candidate(cands, proposed, note, timings, prob if keep_map else None, obj)
        if self.selector == "hybrid" or fallback:
            kvu, sel, ranking, reason = self._select_hybrid(cands, ortho, robot, dist, rank)
        else:
            kvu, sel, ranking = self._select_gnn(cands, robot, ws, dist, mu, rank)
            reason = None
        t3 = time.perf_counter()
        timings = _timings(t0, t1, t2, t3)
        chosen = None if kvu is None else ranking
        if fallback:
            note = "; ".join(n for n in (note, FALLBACK_NOTE) if n)
        fb = "map" if fallback else None
        return self._result(ws, chosen, cands, sel, timings, prob if keep_map else None, reason, note, obj, fb, joined)

    def _cheaper(self, ortho: OrthoMap, robot: np.ndarray, prob: np.ndarray, obj: Located, ahead, dist: np.ndarray):
        """Stage 1's checked region with the poses it left out that are cheaper on the map-made costmap ``dist``
        than its own cheapest, where they pass the same checks (``policy.check_cheaper``): each given the value
        1. Stage 1 can propose one side of a table and miss a cheaper pose on another; after this the cheapest pose
        the planner's checks keep anywhere in the arm's reach is always a candidate. The cells within the arm's
        reach (:func:`vbm.policy.nbs_map.reach_window`) cheaper than the region's cheapest are taken down to the
        poses the arm reaches the object from (one IRM lookup, :func:`vbm.policy.nbs_map.reach_check` without its
        shifts), and those get :func:`map_checks` (the reach check robust again, the footprint).
        Returns (the map, how many poses joined)."""
        best = float(dist[(prob > 0).any(axis=0)].min())
        cells = np.zeros(dist.shape, bool)
        box = reach_window(ortho, obj)
        if box is None:
            return prob, 0
        v0, v1, u0, u1 = box
        # finite by construction (inf is never below best), and outside the region: its poses cost best or more
        cells[v0:v1, u0:u1] = dist[v0:v1, u0:u1] < best
        if not cells.any():
            return prob, 0
        out = np.broadcast_to(cells, prob.shape).astype(np.float32)
        out, _ = reach_check(ortho, out, 0.5, robust_m=0.0, target=obj)
        if not out.any():
            return prob, 0
        out, _ = self._map_checks(ortho, robot, out, obj, ahead, widen_cells=0, threshold=0.5)
        joined = out > 0
        return np.where(joined, np.float32(1.0), prob).astype(prob.dtype, copy=False), int(joined.sum())

    def _checks_made(self, obj: Located | None, note: str | None) -> bool:
        """Whether the region was cut by both checks (an object to reach, found or given: ``note`` None): then the
        same checks can stand for stage 1 elsewhere (:meth:`_cheaper`, :meth:`_fallback`)."""
        return bool(self.check_reach and self.check_footprint) and obj is not None and note is None

    def _fallback(self, ortho: OrthoMap, robot: np.ndarray, prob: np.ndarray, obj: Located, ahead, dist):
        """The decision's poses where stage 1's checked region is empty (``policy.map_fallback``): the planner's
        own checks (:func:`map_checks`, the same reach and footprint checks) on every pose of the grid, each
        given the value 1; the map-made costmap then picks (:meth:`_select_hybrid`). Returns (the (K, H, W)
        checked map, its candidates, the (H, W) costmap)."""
        checked, _, _ = self._checks(ortho, robot, np.ones_like(prob), obj, ahead)
        if dist is None:
            dist = cost_map_from_ortho(ortho, robot, self.settings.costmap_fine)
        th = candidate_threshold(self.region_threshold)
        return checked, select_candidates(checked, ortho.workspace, threshold=th), dist

    def _stage1(self, ortho: OrthoMap, robot: np.ndarray, window) -> np.ndarray:
        """Stage 1's (K, H, W) map. A model that runs on a window (``predict_window``: an ONNX export whose head
        takes any size) with ``policy.stage1_window`` runs its head only on ``window``: the cells the arm reaches
        the object from, grown by the widening (:func:`vbm.policy.nbs_map.reach_window`; None: all). The reach
        check zeroes every pose outside them, so the checked map is the same."""
        on_window = getattr(self.stage1, "predict_window", None)
        if on_window is None or window is None or not self.settings.stage1_window:
            return self.stage1.predict(ortho, robot)
        return on_window(ortho, robot, window)

    def _object(self, ortho: OrthoMap, target: Target | None) -> Located | None:
        """The object the plan is for: a given target checked on the map (:class:`NoTarget` if it is not on
        anything; with the reach check, :class:`Unreachable` if no IRM is shipped for its height: before stage
        1 runs), else the green cube found by colour, or None (no green object: the reach check says so)."""
        if target is None:
            try:
                return locate_target(ortho, None, top_sigmas=self.settings.object_top_sigmas)
            except PlanningError:
                return None
        obj = locate_target(ortho, target)
        if self.check_reach:
            reach_irm(target)
        return obj

    def _result(
        self, ws, ranking, cands, sel, timings: dict, stage1_map, reason, note, obj=None, fallback=None, joined=0
    ) -> Plan:
        """The :class:`Plan`: the ranked poses (best first, as their grid indices give them), or none;
        ``fallback``: "map" where they come from the map's checks alone (:meth:`_fallback`), in its ``extra``, as
        ``joined`` (``extra["cheaper"]``), the cheaper poses stage 1 left out that joined its region
        (:meth:`_cheaper`)."""
        if ranking is None or not len(ranking):
            poses, kvus, n_valid = np.zeros((0, 3)), np.zeros((0, 3), np.int64), 0
        else:
            kvus = np.asarray(ranking, dtype=np.int64).reshape(-1, 3)
            poses = ws.index_to_pose(kvus)
            n_valid = int(len(cands))
        return Plan(
            self.label,
            poses,
            kvus,
            np.arange(len(kvus), dtype=np.float64),  # the rank: the policy's scores live in units per selector
            n_valid,
            None if stage1_map is None else np.asarray(stage1_map) >= 0.5,
            float(timings["total_s"]),
            reason=reason,
            note="; ".join(n for n in (note, self.robot_note) if n) or None,
            timings=timings,
            candidates=cands.poses,
            candidate_scores=cands.scores,
            selection=sel,
            stage1_map=stage1_map,
            target=None if obj is None else obj.target,
            extra={
                "runtime": dict(self.runtimes),
                **({} if obj is None else {"target_source": obj.source}),
                **({} if fallback is None else {"fallback": fallback}),
                **({"cheaper": int(joined)} if joined else {}),
                **({} if self.robot_note is None else {"model_robot": self.robot_note}),
            },
        )

    def _start_map_work(self, ortho: OrthoMap, robot: np.ndarray, ws, window, own=None):
        """What depends on the map alone, handed to the pool's thread while stage 1 runs (:class:`_Ahead`: what
        it has not started when needed, this thread runs): the map-made costmap (for ``hybrid``, or a GNN that
        sees it; else None), what the footprint check needs (:func:`footprint_ahead`, for poses in ``window``;
        else None) and the GNN's scene embedding (else None)."""
        pool = self._pool()
        needs_cost = self.selector == "hybrid" or self.stage2.node_dim == NODE_DIM_COST
        worker = shared_worker() if self.settings.costmap_process and needs_cost else None
        fine, costs, ahead = self.settings.costmap_fine, None, None
        # the costmap with the fitted boxes (a map from sensors): after the fit, of every box of the map
        boxes = needs_cost and self.check_footprint and self.settings.costmap_boxes and self._ragged_map(ortho)
        if worker is not None and not boxes:  # first: the occupancy is quick, the child's search needs the head start
            costs = _Ahead(pool, cost_map_request, ortho, robot, fine, worker)
        if self.check_footprint:  # the checks right after stage 1 need it; else the costmap before it
            ahead = _Ahead(
                pool,
                footprint_ahead,
                ortho,
                robot,
                self._ragged(),
                None if boxes else window,
                self.settings.ragged_bleed,
                self.shadow,
                own,
                self.settings.ragged_corners,
                self.settings.edge_refine,
                self.settings.edge_yaw_faces,
            )
        if boxes:
            costs = _Ahead(pool, _cost_map_with_boxes, ortho, robot, fine, worker, ahead)
        elif needs_cost and costs is None:
            costs = _Ahead(pool, cost_map_request, ortho, robot, fine, None)
        mu = _Ahead(pool, self._embed, ortho, robot, ws) if self.selector == "gnn" else None
        return costs, mu, ahead

    def _ragged_map(self, ortho: OrthoMap) -> bool:
        """Whether the footprint check takes ``ortho``'s boxes as ragged (a map from sensors,
        :func:`vbm.policy.robot.ragged_boxes`)."""
        return bool(ragged_boxes(ortho, self._ragged()))

    def _ragged(self) -> float | None:
        """``policy.ragged_max_sigma``, or None with ``policy.ragged_edges`` off (:func:`ragged_boxes`)."""
        return self.settings.ragged_max_sigma if self.settings.ragged_edges else None

    def _checks(
        self, ortho: OrthoMap, robot: np.ndarray, prob: np.ndarray, obj: Located | None = None, ahead=None
    ) -> tuple[np.ndarray, int, str | None]:
        """Stage 1's map cut back by the planner's own checks (:func:`map_checks`): no confident pose into
        obstacles (the map must show the footprint clear) or out of the arm's reach of the object ``obj``
        (None: found by colour in the check; ``ahead``: the future of :func:`footprint_ahead`). Returns the map,
        how many poses stage 1 proposed (>= 0.5) and the note on a check that could not be made."""
        proposed = int((prob >= 0.5).sum())
        prob, note = self._map_checks(ortho, robot, prob, obj, ahead, self.widen_cells, self.region_threshold)
        return prob, proposed, note

    def _map_checks(self, ortho: OrthoMap, robot: np.ndarray, prob: np.ndarray, obj, ahead, widen_cells, threshold):
        """:func:`map_checks` with this planner's settings (``widen_cells``, ``threshold``: the region's)."""
        return map_checks(
            ortho,
            robot,
            prob,
            self.check_footprint,
            self.check_reach,
            widen_cells,
            self._clearance(ortho),
            threshold,
            obj,
            self._ragged(),
            None if ahead is None else ahead.result(),
            self.settings.ragged_bleed,
            self.settings.fine_check,
            self.settings.fine_veto,
            self.shadow,
            self.settings.ragged_corners,
            self.settings.edge_refine,
            self.settings.edge_yaw_faces,
        )

    def _clearance(self, ortho: OrthoMap) -> float:
        """The footprint check's clearance on this map: ``policy.clearance``, else :func:`clearance_for` with the
        tree's settings."""
        if self.clearance is not None:
            return self.clearance
        st = self.settings
        return clearance_for(
            ortho,
            self.sensor_clearance,
            self.clearance_sigmas,
            st.ragged_clearance_sigmas,
            self._ragged(),
            st.clearance_floor,
        )

    def _candidates(self, prob: np.ndarray, ws, dist: np.ndarray | None):
        """The thinned candidates (:func:`vbm.policy.candidates.select_candidates`); a GNN that sees each
        candidate's map-made cost gets blocks by their cheapest pose (no refinement)."""
        th = candidate_threshold(self.region_threshold)
        return select_candidates(prob, ws, threshold=th, cost=dist if self.selector == "gnn" else None)

    def _no_candidate(self, cands, proposed: int, note: str | None, timings: dict, stage1_map, obj=None) -> Plan:
        """The decision without a pose when no candidate is left, saying why."""
        why = "stage 1 proposes no feasible pose"
        if proposed:
            checks = "put the base footprint on obstacles, unknown cells or outside the workspace"
            if self.check_reach and note is None:
                checks += ", or are out of the arm's reach of the object"
            why = f"no feasible pose: all {proposed} poses stage 1 proposes {checks} on this map"
        return self._result(None, None, cands, np.zeros(0), timings, stage1_map, why, note, obj)

    def _select_hybrid(self, cands, ortho: OrthoMap, robot: np.ndarray, dist: np.ndarray, rank: int):
        """``hybrid``: the cheapest pose of the checked region on the map-made costmap
        (:func:`vbm.policy.hybrid.select_hybrid`), then the next candidates by cost (exact, then index:
        :func:`vbm.policy.navigation.rank_by_cost`). Returns (kvu or None, (N,) minus each candidate's cost,
        (M, 3) ranking, the reason there is no choice or None)."""
        kvu, cost, dist = select_hybrid(cands.mask, ortho, robot, dist)
        sel = -dist[cands.kvu[:, 1], cands.kvu[:, 2]]
        reason = None if kvu is not None else "no candidate is reachable on the map-made costmap"
        order = rank_by_cost(-sel, None, 0.0, None, ties="exact")
        nxt = [i for i in order if kvu is None or tuple(cands.kvu[i]) != tuple(kvu)][: rank - (kvu is not None)]
        first = [kvu] if kvu is not None else []
        ranking = np.array(first + [cands.kvu[i] for i in nxt], dtype=np.int64).reshape(-1, 3)
        return kvu, sel, ranking, reason

    def _select_gnn(self, cands, robot: np.ndarray, ws, dist: np.ndarray | None, mu, rank: int):
        """``gnn``: the candidates by the GNN's likelihood (stable order), each refined to its block's pose closest
        to the robot unless the GNN saw the map-made cost. Returns (kvu, (N,) likelihoods, (M, 3) ranking)."""
        map_cost = None if dist is None else dist[cands.kvu[:, 1], cands.kvu[:, 2]]
        cf, rf = node_features(cands.poses, cands.scores, robot, map_cost)
        sel = self.stage2.likelihood(cf, rf, mu.result())
        order = np.argsort(-sel, kind="stable")[:rank]
        if dist is None:
            ranking = np.stack([refine(cands, int(i), robot[:2], ws) for i in order]).astype(np.int64)
        else:  # the cheapest pose of each block already
            ranking = cands.kvu[order].astype(np.int64)
        return ranking[0], sel, ranking


def stage1_model_path(spec: str) -> Path:
    """``policy.stage1_model`` -> the checkpoint: a bare name (no folder, no suffix) is one shipped in
    ``policy/models`` (``stage1_families`` -> ``policy/models/stage1_families.pt``), anything else a path. A
    missing file is a :class:`PlanningError` naming it and the shipped ones."""
    p, models = Path(spec), SHIPPED_STAGE1.parent
    if p.parent == Path(".") and not p.suffix:
        p = models / f"{spec}.pt"
    if not p.is_file():
        names = sorted(f.stem for f in models.glob("stage1_*.pt"))
        raise PlanningError(f"policy.stage1_model: no checkpoint at {p} (shipped: {', '.join(names)})")
    return p


def _torch_stage1(path: Path):
    """A stage-1 checkpoint on torch (the runtime's fallback, or ``policy.runtime: torch``)."""
    from vbm.policy.model import Stage1Policy

    return Stage1Policy.load(path, robot_check=False)  # Policy checks the robot itself (policy.allow_other_robot)


def _torch_stage2(path: Path):
    """A stage-2 checkpoint on torch (:class:`vbm.policy.gnn.TorchStage2`)."""
    from vbm.policy.gnn import TorchStage2, load_checkpoint

    net, meta = load_checkpoint(path)
    return TorchStage2(net, meta, path)


def _check_inputs(ortho, robot_pose) -> np.ndarray:
    """The robot pose as a (3,) float64 array, after checking the inputs (a :class:`PlanningError` names the
    problem)."""
    if not isinstance(ortho, OrthoMap):
        raise PlanningError(f"expected an OrthoMap, got {type(ortho).__name__}")
    robot = np.asarray(robot_pose, dtype=np.float64).reshape(-1)
    if robot.shape != (3,) or not np.isfinite(robot).all():
        raise PlanningError(f"robot pose must be finite (x, y, yaw), got {robot.tolist()}")
    return robot


def _timings(t0: float, t1: float, t2: float, t3: float) -> dict:
    return {"stage1_s": t1 - t0, "candidates_s": t2 - t1, "stage2_s": t3 - t2, "total_s": t3 - t0}


_POLICIES: dict[tuple, Policy] = {}


def plan(ortho_map: OrthoMap, robot_pose, selector: str = "gnn") -> Plan:
    """Plan with the shipped checkpoints (loaded once per process)."""
    key = (selector,)
    if key not in _POLICIES:
        _POLICIES[key] = Policy(selector=selector)
    return _POLICIES[key].plan(ortho_map, robot_pose)
