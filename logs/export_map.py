"""``vbm-replay FILE --export-map DIR``: every recorded decision's ortho map as a saved-map file.

Each decision of a recording (``/vbm/plan_inputs`` with its ortho images, the detail crop included, exactly as
:func:`vbm.logs.replay.plan_inputs` rebuilds them for replay) is written by :func:`vbm.mapping.saved.save_ortho`
to ``DIR/ortho_eNNN.npz`` (NNN: the episode, three digits or more), with the robot's pose of that decision
(``robot_pose``). ``vbm-run --map file:DIR/ortho_e003.npz`` plans on it again; :func:`vbm.mapping.saved.load_ortho`
reads it back bit for bit.
"""

from __future__ import annotations

from pathlib import Path

from vbm.logs.replay import ReplayError, plan_inputs, read_recording
from vbm.mapping.saved import save_ortho


def map_file_name(episode: int) -> str:
    """The file name of episode ``episode``'s map: ``ortho_e003.npz``."""
    return f"ortho_e{episode:03d}.npz"


def export_maps(path: Path | str, out: Path | str) -> dict:
    """Write the map of every recorded decision of ``path`` into the folder ``out`` (made if missing; files of
    the same names are replaced).

    Returns:
        the report: ``file``, ``out``, ``maps`` (per written map: ``episode``, ``path``, ``shape`` (H, W),
        ``detail`` (the crop's (h, w) or None), ``robot_pose``), ``skipped`` (one line per decision whose map
        could not be rebuilt: its images are missing or damaged), ``stopped`` / ``lost`` (as in the replay
        report: a torn or damaged file is exported up to what is readable).
    Raises:
        ReplayError: the file cannot be read at all (:func:`vbm.logs.replay.read_recording`).
        ValueError: ``out`` is a file, or cannot be made.
    """
    rec = read_recording(path)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--export-map {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot make --export-map {out}: {exc.strerror or exc}") from None
    maps, skipped = [], []
    for ep in sorted(set(rec.decisions) | set(rec.inputs)):
        if ep not in rec.inputs:
            skipped.append(f"episode {ep}: the decision's inputs (/vbm/plan_inputs) are missing")
            continue
        try:
            inputs = plan_inputs(rec, ep)
        except (ReplayError, ValueError, KeyError, TypeError) as exc:
            skipped.append(str(exc) if isinstance(exc, ReplayError) else f"episode {ep}: {type(exc).__name__}: {exc}")
            continue
        om = inputs.ortho
        target = save_ortho(out / map_file_name(ep), om, robot_pose=inputs.robot_pose)
        maps.append(
            {
                "episode": ep,
                "path": str(target),
                "shape": list(om.workspace.shape),
                "detail": None if om.detail is None else list(om.detail.workspace.shape),
                "robot_pose": list(inputs.robot_pose),
            }
        )
    return {
        "file": str(rec.path),
        "out": str(out),
        "maps": maps,
        "skipped": skipped,
        "stopped": rec.stopped,
        "lost": rec.lost,
    }
