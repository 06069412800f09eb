"""The planner contract: :class:`PlanInputs` (ortho map + robot pose) -> a ranked :class:`Plan`.

Planners are registered by name (:mod:`vbm.common.registry`) and must be deterministic functions of their
inputs: ``vbm-replay`` re-runs them from a recording and compares every decision exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from vbm.mapping.orthomap import OrthoMap


class PlanningError(ValueError):
    """This map does not let the planner decide (e.g. no object on it): the loop records the decision as
    ``no_plan`` with the message and goes on."""


@dataclass
class PlanInputs:
    """Everything a planner may use (and so everything the recording holds to replay the decision)."""

    ortho: OrthoMap
    robot_pose: tuple[float, float, float]
    scene: dict | None = None  # the simulator's true state (its to_dict()) for true-state planners, else None


@dataclass
class Plan:
    """A ranked list of base pose candidates (best first).

    Attributes:
        method: planner label, e.g. ``"nbs (true state)"``.
        poses: (N, 3) float64 world poses (x, y, yaw), N <= the requested number; N = 0: no candidate.
        kvu: (N, 3) int64 grid indices (k, v, u) of the poses.
        scores: (N,) float64, the planner's ranking key (NBS: navigation cost in m; lower is better).
        n_valid: how many candidates the planner considered in all (before keeping the top N).
        mask: (K, H, W) bool of all candidates (for pictures), or None.
        time_s: wall time of :meth:`Planner.plan`.
        extra: what a planner reports besides (e.g. the object it found).

    This is the one plan type: the learned policy returns it too, with its own fields (below) filled in.
    """

    method: str
    poses: np.ndarray
    kvu: np.ndarray
    scores: np.ndarray
    n_valid: int
    mask: np.ndarray | None = None
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)
    # what a learned policy (vbm.policy.plan.Policy) also says about its decision; empty for other planners
    reason: str | None = None  # why there is no pose (N = 0)
    note: str | None = None  # a check the planner could not make on this map (e.g. no object found for the reach)
    timings: dict = field(default_factory=dict)  # seconds per stage (stage1_s, candidates_s, stage2_s, total_s)
    candidates: np.ndarray | None = None  # (M, 3) world poses of the thinned candidates stage 2 chose from
    candidate_scores: np.ndarray | None = None  # (M,) their stage-1 values
    selection: np.ndarray | None = None  # (M,) stage 2's scores (GNN likelihood, or minus the map-made cost)
    stage1_map: np.ndarray | None = None  # (K, H, W) float32 stage 1's map after the planner's checks

    @property
    def chosen(self) -> tuple[float, float, float] | None:
        """The best pose (x, y, yaw), or None when there is no candidate."""
        return tuple(float(v) for v in self.poses[0]) if len(self.poses) else None

    @property
    def chosen_kvu(self) -> tuple[int, int, int] | None:
        """The best pose's grid index (k, v, u), or None."""
        return tuple(int(v) for v in self.kvu[0]) if len(self.kvu) else None

    def decision(self) -> dict:
        """The decision as exact JSON (floats round-trip through ``repr``): compared by ``vbm-replay``."""
        return {
            "method": self.method,
            "n_valid": int(self.n_valid),
            "poses": [[float(v) for v in p] for p in self.poses],
            "kvu": [[int(v) for v in p] for p in self.kvu],
            "scores": [float(v) for v in self.scores],
        }


@runtime_checkable
class Planner(Protocol):
    name: str
    label: str
    needs_true_state: bool

    def plan(self, inputs: PlanInputs, n: int) -> Plan: ...


def pose_tuple(p) -> tuple[float, float, float]:
    x, y, yaw = (float(v) for v in p)
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ValueError(f"pose {p!r} is not finite")
    return (x, y, yaw)
