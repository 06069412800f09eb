"""The world-driver contract: who sets up the room before each decision, when someone must.

A real rig needs none: the robot is where it is (its pose arrives on ``<ns>/<robot>/pose``) and the map
shows the room as it is. A test bench does: the simulator's episodes draw a new room, load it into the
simulated cameras and robot, and know the robot's start pose. A world is registered by name
(:mod:`vbm.common.registry`, kind ``world``) and ``vbm-run --world NAME`` drives the loop with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from vbm.common.config import Config


@dataclass
class Setup:
    """What a world did before one decision.

    Attributes:
        seed: the room's seed (None: not a drawn room).
        scene: the room's true state as JSON (for planners that read it, and for the recording), or None.
        robot_pose: (x, y, yaw) where the robot starts, or None (the loop reads the pose key).
        prep_s: seconds the set-up took (recorded as the ``reset`` stage).
    """

    seed: int | None
    scene: dict | None
    robot_pose: tuple[float, float, float] | None
    prep_s: float


@runtime_checkable
class World(Protocol):
    name: str

    def configure(self, cfg: Config) -> None:
        """Validate the file's ``scene`` / ``sim`` sections (raise ConfigError or ValueError)."""

    def embedded_robot(self, session, cfg: Config):
        """Start a robot in this process on ``session``; returns an object with ``stop()``."""

    def prepare(self, loop, index: int, seed: int) -> Setup:
        """Set up the room for decision ``index`` (``loop.source``, ``loop.link`` are the loop's)."""
