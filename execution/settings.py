"""The config file of ``vbm-run`` and ``vbm-robot``: one YAML with three optional sections.

```yaml
zenoh:            # execution.zconfig.ZenohSettings (endpoint, mode, scouting, robot name, ...)
  endpoint: tcp/127.0.0.1:7447
run:              # RunSettings below (timeouts, retries, planner, map source)
  ack_timeout_s: 0.5
scene:            # sim.config.SceneConfig (the simulated world)
  n_obstacles: [0, 4]
```
Unknown keys and bad values give a one-line :class:`sim.config.ConfigError` naming the field.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from vbm.execution.zconfig import ZenohSettings
from vbm.mapping.config import load_config, read_yaml_mapping
from vbm.sim.config import SceneConfig


class RunSettings(BaseModel):
    """How the live loop talks to the robot and which stages it uses."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    map_source: str = Field("sim-ortho", description="where the ortho map comes from (execution.pipeline)")
    planner: str = Field("nbs", description="base pose planner (execution.pipeline.PLANNERS)")
    n_candidates: int = Field(20, ge=1, le=1000, description="ranked candidates kept per plan")
    max_attempts: int = Field(3, ge=1, description="candidates tried per episode (next one on reject/failure)")
    ack_timeout_s: float = Field(0.5, gt=0.0, description="wait for the robot's ack of one goal publication")
    ack_retries: int = Field(2, ge=0, description="re-publications of a goal without ack")
    result_timeout_s: float = Field(30.0, gt=0.0, description="wait for the end of a goal after its ack")
    robot_timeout_s: float = Field(10.0, gt=0.0, description="wait for the robot to come online")
    reset_timeout_s: float = Field(5.0, gt=0.0, description="wait for the sim robot to load a scene")
    drive_speed_m_s: float = Field(0.0, ge=0.0, description="sim robot: 0 teleports, else sleeps path/speed")


class FileConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    zenoh: ZenohSettings = ZenohSettings()
    run: RunSettings = RunSettings()
    scene: SceneConfig = SceneConfig()


def load_file(path: Path | None) -> FileConfig:
    """Read a config file (None: all defaults)."""
    if path is None:
        return FileConfig()
    values = read_yaml_mapping(path, "sections zenoh / run / scene")
    return load_config(FileConfig, values)
