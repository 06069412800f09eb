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
    """

    method: str
    poses: np.ndarray
    kvu: np.ndarray
    scores: np.ndarray
    n_valid: int
    mask: np.ndarray | None = None
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def chosen(self) -> tuple[float, float, float] | None:
        return tuple(float(v) for v in self.poses[0]) if len(self.poses) else None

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
