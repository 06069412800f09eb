"""The config file of ``vbm-run`` and ``vbm-robot``: one YAML with optional sections.

```yaml
zenoh:            # vbm.execution.zconfig.ZenohSettings (endpoint, mode, scouting, robot name, ...)
  endpoint: tcp/127.0.0.1:7447
run:              # RunSettings below (timeouts, retries, planner, map source)
  ack_timeout_s: 0.5
workspace:        # vbm.common.workspace.Workspace (the mapped area and grid)
  pixel: 0.03
scene:            # for a world driver (--world sim: vbm.sim.world.config.SceneConfig, the simulated room)
  n_obstacles: [0, 4]
sim:              # for the simulator (vbm.sim.world.episodes.SimSettings: scene reset timeout, drive speed)
  drive_speed_m_s: 0.0
```
The core validates its own sections; ``scene`` and ``sim`` are handed to the world driver or simulated
robot, which validate them. Unknown keys and bad values give a one-line
:class:`vbm.common.config.ConfigError` naming the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from vbm.common.config import load_config, read_yaml_mapping
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.execution.zconfig import ZenohSettings


class RunSettings(BaseModel):
    """How the live loop talks to the robot and which stages it uses."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    map_source: str = Field("sim-ortho", description="where the ortho map comes from (vbm.common.registry)")
    planner: str = Field("vbm", description="base pose planner (vbm.common.registry); the better one on Table I")
    n_candidates: int = Field(20, ge=1, le=1000, description="ranked candidates kept per plan")
    max_attempts: int = Field(3, ge=1, description="candidates tried per decision (next one on reject/failure)")
    ack_timeout_s: float = Field(0.5, gt=0.0, description="wait for the robot's ack of one goal publication")
    ack_retries: int = Field(2, ge=0, description="re-publications of a goal without ack")
    result_timeout_s: float = Field(30.0, gt=0.0, description="wait for the end of a goal after its ack")
    robot_timeout_s: float = Field(10.0, gt=0.0, description="wait for the robot to come online")
    pose_timeout_s: float = Field(5.0, gt=0.0, description="wait for the robot's pose on <ns>/<robot>/pose")
    calib: Path | None = Field(None, description="calib file of the cameras (map source 'cameras')")
    n_frames: int = Field(50, ge=1, le=600, description="frames averaged per camera view (map source 'cameras')")
    view_timeout_s: float = Field(10.0, gt=0.0, description="wait for the cameras' views (map source 'cameras')")
    view_retries: int = Field(2, ge=0, description="retries when no camera gave a view (map source 'cameras')")


class FileConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    zenoh: ZenohSettings = ZenohSettings()
    run: RunSettings = RunSettings()
    workspace: Workspace = DEFAULT_WORKSPACE
    scene: dict[str, Any] = Field(default_factory=dict, description="the world driver's room settings")
    sim: dict[str, Any] = Field(default_factory=dict, description="the simulated robot's settings")


def load_file(path: Path | None) -> FileConfig:
    """Read a config file (None: all defaults)."""
    if path is None:
        return FileConfig()
    values = read_yaml_mapping(path, "sections zenoh / run / workspace / scene / sim")
    z = values.get("zenoh")
    if isinstance(z, dict) and isinstance(z.get("options"), dict):
        # certificate and key files named relative to the config file (as vbm-certs writes them)
        base = Path(path).resolve().parent
        z["options"] = {
            k: str(base / v) if k.endswith(TLS_FILE_KEYS) and isinstance(v, str) and not Path(v).is_absolute() else v
            for k, v in z["options"].items()
        }
    return load_config(FileConfig, values)


TLS_FILE_KEYS = ("_certificate", "_private_key")
