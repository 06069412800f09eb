"""The names of the frames (REP 105 and the official camera drivers'), one home for all of them.

The tree every process draws (live on ``tf`` / ``tf_static``, :mod:`vbm.execution.tf_live`; in recordings,
:mod:`vbm.logs.recorder`)::

    <robot.map_frame>                      the robot's map (REP 105 ``map``): Nav2 localises in it
    ├── <zenoh.world_frame>                the rig's world frame (cameras calibrated in it; the same frame
    │   │                                  as the map, and then not drawn, when the two names agree)
    │   ├── <camera>_color_optical_frame   each camera's colour optical frame (OpenCV axes), as the official
    │   │                                  realsense2_camera / orbbec_camera drivers name it
    │   ├── ortho, ortho_detail            the ortho images' pixel frames
    │   └── vbm_goal                       the goal in flight (the base pose it asks for)
    └── odom                               the robot's odometry frame, where the robot reports one
        └── base_link                      the robot's base (without odom: a child of the world frame)

The transform between the world and the map is ``robot.map_from_world`` (x, y, yaw: the world's origin in the
map; identity by default, with both frames named ``map``).
"""

from __future__ import annotations

from vbm.common.keys import check_chunk

BASE_FRAME = "base_link"  # REP 105
ODOM_FRAME = "odom"  # REP 105
ORTHO_FRAME = "ortho"  # the ortho image: origin at its top-left cell corner, x along columns, z down
DETAIL_FRAME = "ortho_detail"  # the same for the detail crop
FINE_FRAME = "ortho_fine"  # the same for the fine layer (vbm.mapping.fine)
GOAL_FRAME = "vbm_goal"  # the base pose of the goal in flight


def camera_frame(name: str) -> str:
    """The colour optical frame of camera ``name`` (``cam0`` -> ``cam0_color_optical_frame``): on the wire (the
    preview topics' headers), in recordings and on live TF alike."""
    return f"{check_chunk(name, 'camera name')}_color_optical_frame"
