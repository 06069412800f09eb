"""Models carry their robot: the stamp a checkpoint stores and the planner's check of it against its own robot.

A checkpoint (stage 1, stage 2, and the metadata of their ONNX exports) stores the robot description it was
trained for as ``{"name", "hash", "fields"}`` (:func:`robot_stamp`; the hash is
:attr:`vbm.common.robot_description.RobotDescription.hash`, the canonical hash of the fields). A model without a
stamp predates descriptions: every such model was trained for the preset (``husky_panda``).

The planner compares each model's stamp with the active description (:func:`check_models`): another robot is
refused with a one-line :class:`ModelRobotError` naming both; with the override (``policy.allow_other_robot``)
the models are used and every decision carries the note "model trained for robot X".
"""

from __future__ import annotations

from vbm.common.robot_description import DEFAULT_ROBOT, RobotDescription, active_robot, load_description


class ModelRobotError(ValueError):
    """A model was trained for another robot description; the message names both."""


def robot_stamp(robot: RobotDescription | None = None) -> dict:
    """``{"name", "hash", "fields"}`` of a description (None: the active one), as a checkpoint stores it."""
    robot = robot or active_robot()
    return {"name": robot.name, "hash": robot.hash, "fields": robot.fields()}


def model_stamp(meta: dict | None) -> dict:
    """The stamp in a model's metadata; the preset's for a model without one (it predates descriptions)."""
    stamp = (meta or {}).get("robot")
    if isinstance(stamp, dict) and "hash" in stamp:
        return stamp
    return {**robot_stamp(load_description(DEFAULT_ROBOT)), "legacy": True}


def check_models(models: dict[str, dict | None], allow_other: bool = False, robot: RobotDescription | None = None):
    """Compare the models' stamps with the planner's robot.

    Args:
        models: {what (e.g. "stage-1 model path.pt"): its metadata (with ``robot``, or none)}.
        allow_other: use models of another robot (the override) instead of refusing them.
        robot: the planner's description (None: the active one).
    Returns:
        None when every model was trained for ``robot``; else, with ``allow_other``, the note every decision
        carries ("model trained for robot X (hash)").
    Raises:
        ModelRobotError: a model of another robot, without ``allow_other``.
    """
    robot = robot or active_robot()
    others = []
    for what, meta in models.items():
        stamp = model_stamp(meta)
        if stamp["hash"] != robot.hash:
            others.append((what, stamp))
    if not others:
        return None
    what, stamp = others[0]
    trained = f"{stamp.get('name', '?')} ({stamp['hash']})"
    if not allow_other:
        raise ModelRobotError(
            f"the {what} was trained for robot {trained}, but the planner's robot is {robot.label}: use that "
            f"robot's models, or set policy.allow_other_robot: true to plan with it anyway"
        )
    return "; ".join(f"model trained for robot {s.get('name', '?')} ({s['hash']}): {w}" for w, s in others)
