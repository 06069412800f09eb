"""Calibration objects: boxes of known size placed at known poses on the floor (``--calib-objects FILE``).

A room of floor and a few boxes constrains the cameras relative to each other, but where the rig as a
whole sits along the floor (x, y, yaw) only the start poses say. Boxes whose size and pose are known in the
world frame (measured with the same tape or mocap that defines the world) fix it: every camera that sees
one gets a measured camera-to-world edge in the pose graph (:mod:`vbm.calib.posegraph`). Two box faces
that are not parallel pin x and y, so place each box turned (not aligned with the room) and where at least
two cameras see two of its faces.

File format (YAML; sizes and positions in metres, yaw in degrees about +z, world frame)::

    objects:
      - {name: box_a, size: [0.60, 0.40, 0.50], pose: [1.80, -1.70, 30]}
      - {name: box_b, size: [0.50, 0.50, 0.40], pose: [-1.75, 1.80, -20]}
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator


class CalibObjectError(ValueError):
    """A calibration-objects file that cannot be used (one line)."""


class CalibBox(BaseModel):
    """A box standing on the floor: full sizes (m) and (x, y, yaw deg) of its centre in the world frame."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = "box"
    size: tuple[float, float, float]
    pose: tuple[float, float, float]

    @field_validator("size")
    @classmethod
    def _size(cls, v):
        if not all(0.05 <= s <= 5.0 for s in v):
            raise ValueError(f"sizes must be 0.05..5 m, got {v}")
        return v

    @field_validator("pose")
    @classmethod
    def _pose(cls, v):
        if not all(math.isfinite(x) for x in v):
            raise ValueError(f"pose must be finite, got {v}")
        return v


class CalibObjects(BaseModel):
    model_config = ConfigDict(extra="forbid")
    objects: list[CalibBox] = Field(min_length=1)


def load_objects(path: Path | str) -> list[CalibBox]:
    """Read a calibration-objects file (module doc).

    Raises:
        CalibObjectError: missing or unreadable file, bad YAML, bad fields (one line).
    """
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise CalibObjectError(f"--calib-objects: cannot read {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise CalibObjectError(f"--calib-objects: {path} is not valid YAML ({str(exc).splitlines()[0]})") from None
    try:
        return CalibObjects.model_validate(doc).objects
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(x) for x in e["loc"])
        raise CalibObjectError(f"--calib-objects: {path}: {where}: {e['msg']}") from None


ROBOT_CLEARANCE_M = 0.25  # m: keep a box this far from the robot's footprint when it is the reference too


def objects_near(objects: list[CalibBox], poses, radius: float) -> list[str]:
    """Names of the boxes whose footprint comes within ``radius`` m of the centre of any of ``poses`` ((N, >=2)
    x, y in m, world frame): boxes that stand by the robot, where ``--align-robot`` must see the robot alone."""
    near = []
    xy = np.asarray(poses, dtype=np.float64).reshape(-1, np.shape(poses)[-1])[:, :2]
    for o in objects:
        t = math.radians(o.pose[2])
        d = xy - np.array(o.pose[:2])
        a = np.abs(d[:, 0] * math.cos(t) + d[:, 1] * math.sin(t)) - o.size[0] / 2
        b = np.abs(-d[:, 0] * math.sin(t) + d[:, 1] * math.cos(t)) - o.size[1] / 2
        if (np.hypot(np.maximum(a, 0.0), np.maximum(b, 0.0)) < radius).any():
            near.append(o.name)
    return near


def save_objects(path: Path | str, objects: list[CalibBox]) -> None:
    import yaml

    doc = {"objects": [{"name": o.name, "size": list(o.size), "pose": list(o.pose)} for o in objects]}
    Path(path).write_text(yaml.safe_dump(doc, sort_keys=False))


def model_points(objects: list[CalibBox], spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Points on the visible faces (four sides and the top; not the bottom) of the boxes and their outward
    normals.

    Args:
        spacing: grid step on each face, m.
    Returns:
        (N, 3) float64 points and (N, 3) float64 unit normals, world frame, m.
    """
    pts, nrm = [], []
    for o in objects:
        lx, ly, h = o.size
        x, y, yaw = o.pose[0], o.pose[1], math.radians(o.pose[2])
        faces = []  # (centre, normal, u axis, u length, v axis, v length) in the box frame
        for s in (-1, 1):
            faces.append(((s * lx / 2, 0, h / 2), (s, 0, 0), (0, 1, 0), ly, (0, 0, 1), h))
            faces.append(((0, s * ly / 2, h / 2), (0, s, 0), (1, 0, 0), lx, (0, 0, 1), h))
        faces.append(((0, 0, h), (0, 0, 1), (1, 0, 0), lx, (0, 1, 0), ly))
        c, s_ = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
        for centre, n, u, lu, v, lv in faces:
            a = np.arange(-lu / 2 + spacing / 2, lu / 2, spacing)
            b = np.arange(-lv / 2 + spacing / 2, lv / 2, spacing)
            A, B = np.meshgrid(a, b, indexing="ij")
            P = np.asarray(centre) + A.reshape(-1, 1) * np.asarray(u) + B.reshape(-1, 1) * np.asarray(v)
            pts.append(P @ R.T + [x, y, 0.0])
            nrm.append(np.tile(R @ np.asarray(n, dtype=float), (len(P), 1)))
    return np.concatenate(pts), np.concatenate(nrm)
