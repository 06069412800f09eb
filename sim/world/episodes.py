"""The simulator's episodes as a world driver for the live loop (``vbm-run --world sim``).

Before each decision: draw the scene for the episode's seed (:func:`vbm.sim.world.scene.sample_scene` with the
file's ``scene`` section), load it into the map source (a simulator source has ``load(scene)``) and into the
simulated robot over its ``<ns>/<robot>/sim/reset`` queryable (the reply is the robot's start pose). The
loop itself (:mod:`vbm.execution.loop`) does not know any of it.
"""

from __future__ import annotations

import time

from pydantic import BaseModel, ConfigDict, Field

from vbm.common.config import validate
from vbm.execution.loop import LoopError, RobotOffline, WorldError
from vbm.execution.world import Setup
from vbm.sim.world.config import SceneConfig, scene_of


class SimSettings(BaseModel):
    """The ``sim`` section of the config file."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    reset_timeout_s: float = Field(5.0, gt=0.0, description="wait for the sim robot to load a scene")
    drive_speed_m_s: float = Field(0.0, ge=0.0, description="sim robot: 0 teleports, else sleeps path/speed")


def sim_settings(cfg) -> SimSettings:
    return validate(SimSettings, dict(cfg.sim), "sim")


class SimEpisodes:
    """``--world sim`` (see module doc)."""

    name = "sim"

    def __init__(self):
        self.scene_cfg = SceneConfig()
        self.settings = SimSettings()

    def configure(self, cfg) -> None:
        self.scene_cfg = scene_of(cfg)
        self.settings = sim_settings(cfg)

    def embedded_robot(self, session, cfg):
        from vbm.sim.robot.server import SimRobotServer

        return SimRobotServer(
            session,
            cfg.zenoh.keys,
            cfg.workspace,
            drive_speed_m_s=self.settings.drive_speed_m_s,
            on_planner_lost=cfg.robot.on_planner_lost,
        ).start()

    def prepare(self, loop, index: int, seed: int) -> Setup:
        from vbm.sim.robot.server import reset_sim_robot
        from vbm.sim.world.scene import sample_scene

        t0 = time.perf_counter()
        scene = sample_scene(self.scene_cfg, seed)
        if hasattr(loop.source, "load"):
            loop.source.load(scene)
        link = loop.link
        gone = lambda: link.board.alive is False  # noqa: E731
        try:
            pose = reset_sim_robot(
                link.session, link.keys, scene, timeout=2.0, retry_s=self.settings.reset_timeout_s, offline=gone
            )
        except (RuntimeError, KeyError, ValueError, TypeError) as exc:  # an error reply, or a reply without a pose
            raise WorldError(f"the simulated robot's reset reply: {type(exc).__name__}: {exc}") from None
        except TimeoutError:
            if gone():
                raise RobotOffline("the robot went offline") from None
            raise LoopError(
                f"the simulated robot did not answer {link.keys.sim_reset} within {self.settings.reset_timeout_s:.0f} s"
            ) from None
        return Setup(seed=seed, scene=scene.to_dict(), robot_pose=pose, prep_s=time.perf_counter() - t0)

    def episode(self, loop, index: int, seed: int):
        """Set up the room for ``seed`` and make the decision: the record of one episode."""
        setup = self.prepare(loop, index, seed)
        return loop.decide(index, setup.robot_pose, setup.scene, setup.seed, setup.prep_s)
