"""The planner contract: :class:`PlanInputs` (ortho map + robot pose [+ target]) -> a ranked :class:`Plan`.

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
    """This map does not let the planner decide (e.g. no object on it): the loop records the decision with
    the outcome :attr:`code` (``no_plan`` here; the subclasses say more) and the message, and goes on."""

    code = "no_plan"


class NoTarget(PlanningError):
    """The given target is not on anything: outside the workspace, or the map shows nothing under it (its
    height there is near the floor, or unknown). Outcome ``no_target``."""

    code = "no_target"


class Unreachable(PlanningError):
    """No base pose reaches the given target: no reach map (IRM) for its height, or none of the poses from
    which the arm reaches it has its footprint clear on the map. Outcome ``unreachable``."""

    code = "unreachable"


DEFAULT_TARGET_SIZE = 0.075  # m: the edge of the simulator's (and the shipped IRM's) green cube
TARGET_KEYS = ("x", "y", "z", "size")


@dataclass(frozen=True)
class Target:
    """The object to grasp, in the world frame (metres, z up; see :mod:`vbm.common.workspace`).

    Attributes:
        x, y: the object's centre on the floor plane (m).
        z: the height of the object's **centre** above the floor (m): the grasp height, at which the arm's reach
            map (IRM, :mod:`vbm.policy.irm`) is looked up. Its top is ``z + size / 2`` (:attr:`top`); a cube of
            edge 0.075 m on the simulator's 0.6 m table has z = 0.6375.
        size: the object's edge length (m; its bounding cube), > 0.
    """

    x: float
    y: float
    z: float
    size: float = DEFAULT_TARGET_SIZE

    def __post_init__(self) -> None:
        for name in TARGET_KEYS:
            v = getattr(self, name)
            try:
                ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(float(v))
            except OverflowError:  # an integer too large for a float
                ok = False
            if not ok:
                raise ValueError(f"target: {name} must be a finite number, got {str(v)[:40]!r}")
            object.__setattr__(self, name, float(v))
        if self.size <= 0:
            raise ValueError(f"target: size must be > 0 m, got {self.size}")

    @property
    def xy(self) -> np.ndarray:
        """(2,) float64 (x, y), m."""
        return np.array([self.x, self.y], dtype=np.float64)

    @property
    def top(self) -> float:
        """Height of the object's top above the floor (m)."""
        return self.z + self.size / 2

    def to_dict(self) -> dict:
        """``{"x", "y", "z", "size"}`` (floats; exact through JSON)."""
        return {k: getattr(self, k) for k in TARGET_KEYS}

    @staticmethod
    def from_dict(d: dict) -> Target:
        """The inverse of :meth:`to_dict` (strict: exactly those keys, finite numbers; ValueError names the
        problem)."""
        if not isinstance(d, dict):
            raise ValueError(f"target must be an object with {list(TARGET_KEYS)}, got {type(d).__name__}")
        extra, missing = set(d) - set(TARGET_KEYS), [k for k in TARGET_KEYS if k not in d]
        if extra or missing:
            what = f"unknown {sorted(extra)}" if extra else f"missing {missing}"
            raise ValueError(f"target must have exactly the fields {list(TARGET_KEYS)} ({what})")
        return Target(**{k: d[k] for k in TARGET_KEYS})


@dataclass
class PlanInputs:
    """Everything a planner may use (and so everything the recording holds to replay the decision)."""

    ortho: OrthoMap
    robot_pose: tuple[float, float, float]
    scene: dict | None = None  # the simulator's true state (its to_dict()) for true-state planners, else None
    target: Target | None = None  # the object to grasp; None: the planner finds it (the green cube, by colour)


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
        target: the object the plan is for (the given :attr:`PlanInputs.target`, or the one the planner found on
            the map), or None (none found, or a planner that does not say); ``extra["target_source"]`` says
            which (``given`` | ``colour``).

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
    target: Target | None = None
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
        """The decision as exact JSON (floats round-trip through ``repr``): compared by ``vbm-replay``. The
        target (when the plan has one) is part of it."""
        out = {
            "method": self.method,
            "n_valid": int(self.n_valid),
            "poses": [[float(v) for v in p] for p in self.poses],
            "kvu": [[int(v) for v in p] for p in self.kvu],
            "scores": [float(v) for v in self.scores],
        }
        if self.target is not None:
            out["target"] = self.target.to_dict()
        return out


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
