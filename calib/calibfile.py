"""The calib file: intrinsics + extrinsics of every camera, YAML.

```yaml
format: vbm-calib/1
frame: world                      # extrinsics are T_world_camera, OpenCV camera axes
source: mocap                     # mocap | charuco | icp-kiss | icp-open3d | posegraph | sim-truth ...
cameras:
  cam0:
    intrinsics: {width: 640, height: 480, fx: 381.4, fy: 381.4, cx: 319.5, cy: 239.5}
    T_world_camera: [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0, 0, 0, 1]]
    residual_m: 0.0042            # optional: ICP residual (RMS point distance after refinement)
    note: ...                     # optional: e.g. "ICP did not converge; initial pose kept"
    quality:                      # optional (vbm-calibrate --method posegraph): the stated uncertainty
      sigma_translation_cm: {x: 1.1, y: 1.4, z: 0.2}        # 1-sigma, world frame
      sigma_rotation_deg: {roll: 0.05, pitch: 0.05, yaw: 0.6}   # about the world axes through the camera
      sigma_translation_max_cm: 1.5                          # along the worst direction
      relative_sigma_translation_cm: {x: 0.3, y: 0.5, z: 0.2}   # relative to the rest of the rig
      relative_sigma_rotation_deg: {roll: 0.02, pitch: 0.02, yaw: 0.1}
      constrained: true           # false: a direction the scene does not pin (a warning names it)
      inlier_rmse_mm: 3.4         # point-to-plane RMS of its registered pairs
      pairs: 3
      start_sigma: {translation_cm: 2.887, rotation_deg: 1.732}   # its start's (prior's) largest 1-sigma
      correspondences: 41000
```
A board session's starts (``vbm-calibrate --init charuco --starts-out``) add per camera ``start_information``
(6 x 6, :func:`start_information`) and ``start_sigma`` (its largest 1-sigma, cm and deg); as ``--calib-init``
they are each camera's prior. A mocap export holds the same keys (residual_m omitted). Rotations are
re-orthonormalised on load. Other keys of a camera (``quality``) come back in ``CameraCalib.extra``.

``vbm-calibrate --align-robot`` moves the whole rig onto the robot's frame and says so in a top-level block
(:meth:`vbm.calib.align.Alignment.to_dict`; the extrinsics above already include it; :func:`load_alignment`):

```yaml
alignment:
  reference: robot
  T_robot_rig: [[...], [...], [...], [0, 0, 0, 1]]    # applied to every camera: G @ T_world_camera
  offset: {x_cm: 0.21, y_cm: -1.44, z_cm: -0.05, yaw_deg: 0.024}   # yaw about the pivot (x, y m)
  pivot: [0.52, -1.1]
  sigma: {x_cm: 0.07, y_cm: 0.02, z_cm: 0.02, yaw_deg: 0.053}     # 1-sigma (jackknife over the cameras)
  residual_rms_mm: 5.7          # the robot's inlier points to its model
  inlier_fraction: 0.91
  poses: [{x: 0.52, y: -1.1, yaw_deg: 35.0}]                       # the robot's reported pose(s)
  seen_fraction: [0.98]
  robot_points: [17169]
  cameras: [cam0, ...]
```
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbm.common.camera import CameraError, Intrinsics

FORMAT = "vbm-calib/1"


class CalibError(ValueError):
    """A calib file cannot be read or does not fit the cameras; the message names the file and camera."""


@dataclass
class CameraCalib:
    """One camera's calibration."""

    intrinsics: Intrinsics | None  # None: an initial-pose file that leaves intrinsics to the camera
    T_world_camera: np.ndarray
    residual_m: float | None = None
    note: str = ""
    extra: dict = field(default_factory=dict)


def start_information(cid: str, cam: CameraCalib, path: str | Path = "") -> np.ndarray | None:
    """A camera's ``start_information`` (written by ``vbm-calibrate --init charuco --starts-out``): the (6, 6)
    information of its start pose, in its camera frame, open3d's order [rx, ry, rz, tx, ty, tz] (rad, m); None
    when the file does not state it.

    Raises:
        CalibError: not a symmetric, positive definite 6 x 6 matrix of finite numbers (names file and camera).
    """
    raw = cam.extra.get("start_information")
    if raw is None:
        return None
    try:
        info = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        info = np.zeros(0)
    ok = info.shape == (6, 6) and np.isfinite(info).all() and np.allclose(info, info.T, rtol=1e-6, atol=1e-9)
    if not ok or np.linalg.eigvalsh(0.5 * (info + info.T))[0] <= 0:
        raise CalibError(
            f"calib file {path}: camera {cid}: start_information must be a symmetric positive definite 6 x 6 matrix"
        )
    return 0.5 * (info + info.T)


def _orthonormalise(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def _plain(v):
    """An intrinsics value as YAML writes it plainly: float, int, str (a distortion model), a list of floats (d)."""
    if isinstance(v, str):
        return v
    if isinstance(v, (list, tuple)):
        return [float(x) for x in v]
    return float(v) if isinstance(v, float) else int(v)


def disagreeing(qualities: dict[str, dict | None]) -> list[str]:
    """The cameras (of {camera: its ``quality`` block}) whose calibration disagrees with the rest of the rig
    (``agrees: false``: the pose graph's ``calib.posegraph.min_agreement``); their poses are not to be used."""
    return sorted(c for c, q in qualities.items() if isinstance(q, dict) and q.get("agrees") is False)


def save_calib(path: str | Path, cams: dict[str, CameraCalib], source: str = "", alignment: dict | None = None) -> None:
    """Write the calib file; ``alignment``: the rig's offset against the robot's frame that the extrinsics
    include (``vbm-calibrate --align-robot``, :meth:`vbm.calib.align.Alignment.to_dict`), kept as ``alignment``."""
    import yaml

    doc = {"format": FORMAT, "frame": "world", "source": source, "cameras": {}}
    if alignment is not None:
        doc["alignment"] = alignment
    for cid, c in cams.items():
        entry = {}
        if c.intrinsics is not None:
            entry["intrinsics"] = {k: _plain(v) for k, v in c.intrinsics.to_dict().items()}
        entry["T_world_camera"] = [[float(x) for x in row] for row in np.asarray(c.T_world_camera)]
        if c.residual_m is not None:
            entry["residual_m"] = float(c.residual_m)
        if c.note:
            entry["note"] = c.note
        if c.extra:
            entry.update(c.extra)
        doc["cameras"][cid] = entry
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=160))


def load_calib(
    path: str | Path, known_ids: list[str] | None = None, need_intrinsics: bool = True
) -> dict[str, CameraCalib]:
    """Read a calib (or mocap) file.

    Args:
        known_ids: if given, every camera in the file must be one of these.
        need_intrinsics: False for an initial-pose file (``vbm-calibrate --calib-init``): a camera without an
            ``intrinsics`` entry gets ``None`` (the live camera reports its own).
    Raises:
        CalibError: missing/unreadable file, bad YAML, bad matrix, unknown camera (one-line message).
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise CalibError(f"calib file {path} does not exist")
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CalibError(f"calib file {path} is not valid YAML: {first}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), dict) or not doc["cameras"]:
        raise CalibError(f"calib file {path} has no 'cameras' mapping (expected format {FORMAT})")
    out: dict[str, CameraCalib] = {}
    for cid, entry in doc["cameras"].items():
        cid = str(cid)
        if known_ids is not None and cid not in known_ids:
            raise CalibError(
                f"calib file {path} names camera {cid!r}, which is not in the rig ({', '.join(known_ids)})"
            )
        if not isinstance(entry, dict):
            raise CalibError(f"calib file {path}: camera {cid} must be a mapping")
        try:
            intr = (
                None
                if not need_intrinsics and not entry.get("intrinsics")
                else Intrinsics.from_dict(entry.get("intrinsics") or {})
            )
        except (CameraError, TypeError, ValueError) as exc:
            raise CalibError(f"calib file {path}: camera {cid}: {exc}") from None
        try:
            T = np.asarray(entry["T_world_camera"], dtype=np.float64)
        except KeyError:
            raise CalibError(f"calib file {path}: camera {cid} has no T_world_camera") from None
        except (TypeError, ValueError):
            raise CalibError(
                f"calib file {path}: camera {cid}: T_world_camera is not a 4 x 4 matrix of numbers"
            ) from None
        if T.shape == (3, 4):
            T = np.vstack([T, [0, 0, 0, 1]])
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise CalibError(f"calib file {path}: camera {cid}: T_world_camera must be a finite 4 x 4 matrix")
        if abs(np.linalg.det(T[:3, :3]) - 1.0) > 0.05:
            raise CalibError(f"calib file {path}: camera {cid}: T_world_camera rotation is not a rotation (det != 1)")
        res = entry.get("residual_m")
        extra = {k: v for k, v in entry.items() if k not in ("intrinsics", "T_world_camera", "residual_m", "note")}
        out[cid] = CameraCalib(
            intr, _orthonormalise(T), None if res is None else float(res), str(entry.get("note", "")), extra
        )
    return out


def load_alignment(path: str | Path) -> dict | None:
    """The ``alignment`` block of a calib file (:func:`save_calib`), or None when the rig was not aligned."""
    import yaml

    path = Path(path)
    doc = yaml.safe_load(path.read_text()) if path.is_file() else None
    block = doc.get("alignment") if isinstance(doc, dict) else None
    if block is not None and not isinstance(block, dict):
        raise CalibError(f"calib file {path}: alignment must be a mapping")
    return block
