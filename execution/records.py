"""Typed records of the live loop: one :class:`DecisionRecord` per decision, one :class:`Attempt` per candidate
tried. ``to_dict`` gives the JSON of ``vbm-run --json`` (``episodes``) and of the recording's ``/vbm/outcome``:
a field that was never set is left out (a skipped candidate has no ``ack``; a goal without an ack has
``ack: null``)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

UNSET: Any = type("Unset", (), {"__repr__": lambda self: "UNSET", "__bool__": lambda self: False})()


def _dict(obj) -> dict:
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if v is UNSET:
            continue
        out[f.name] = [a.to_dict() for a in v] if f.name == "attempts" else v
    return out


@dataclass
class Attempt:
    """One candidate of a decision: skipped by the map check, or sent as a goal and followed.

    ``pose``: (x, y, yaw) in the world frame (m, rad); ``ack``: the robot's first answer (``accepted`` /
    ``rejected``; None: no answer in time); ``final``: the goal's last state (None: no end in time)."""

    candidate: int
    pose: list
    skipped: str = UNSET
    goal_id: str = UNSET
    tries: int = UNSET
    ack: str | None = UNSET
    ack_s: float = UNSET
    final: str | None = UNSET
    reason: str = UNSET
    detail: dict = UNSET

    @property
    def sent(self) -> bool:
        return self.goal_id is not UNSET

    def to_dict(self) -> dict:
        return _dict(self)


@dataclass
class DecisionRecord:
    """One decision of the live loop (an episode in the simulator's runs).

    ``outcome``: succeeded | failed | no_map | no_plan | no_target | unreachable | no_candidate | a transport
    reason (e.g. ``no_ack``); ``latency_s``: seconds per stage (:data:`vbm.execution.loop.STAGES`); ``start``,
    ``chosen``, ``pose``: world poses (x, y, yaw); ``target``: the object the decision was for, in the world frame
    (``{"x", "y", "z", "size", "source"}``: centre and edge in m, ``source`` ``given`` (``--target`` or
    ``<ns>/planner/target``) or ``colour`` (the planner's detector); left out when the planner names none)."""

    episode: int
    seed: int | None
    success: bool = False
    attempts: list[Attempt] = field(default_factory=list)
    latency_s: dict = field(default_factory=dict)
    outcome: str = UNSET
    reason: str = UNSET
    goals_acked: int = UNSET
    wall_s: float = UNSET
    map_source: str = UNSET
    method: str = UNSET
    n_valid: int = UNSET
    chosen: Any = UNSET
    target: dict = UNSET
    start: list = UNSET
    pose: list = UNSET
    path_length_m: float | None = UNSET

    @property
    def goals_sent(self) -> int:
        return sum(a.sent for a in self.attempts)

    def to_dict(self) -> dict:
        return _dict(self)
