"""The pybullet world: one DIRECT client holding the robot and the current scene's boxes.

The robot is loaded once; :meth:`SimWorld.load` swaps the table, cube and obstacles for a new
:class:`sim.scene.SceneState` (cheap, so one world serves thousands of scenes).
"""

from __future__ import annotations

import math

import numpy as np

from vbm.common.robot_description import RobotDescription
from vbm.sim.world import robot as R
from vbm.sim.world.scene import Box, SceneState

COLOUR_TABLE = (150, 110, 70)
COLOUR_CUBE = (30, 200, 40)
COLOUR_OBSTACLE = (70, 90, 160)
COLOUR_FLOOR = (200, 200, 200)


class SimWorld:
    """pybullet DIRECT world with the robot of a description and one scene at a time."""

    def __init__(self, robot: RobotDescription | None = None):
        """``robot``: the description to build (None: the active one)."""
        import pybullet as p

        self.p = p
        with R.quiet_stdout():
            self.cid = p.connect(p.DIRECT)
        try:
            self.robot = R.SimRobot(self.cid, robot)
        except Exception:
            p.disconnect(self.cid)
            raise
        self.scene: SceneState | None = None
        self.table_id = -1
        self.cube_id = -1
        self.obstacle_ids: list[int] = []
        # (body, link) -> RGB for the ortho renderer
        self.colours: dict[tuple[int, int], tuple[int, int, int]] = {}
        look = self.robot.desc.look
        for link in self.robot.base_links:
            self.colours[(self.robot.base, link)] = tuple(look.base_colour)
        for link in self.robot.wheel_links:
            self.colours[(self.robot.base, link)] = tuple(look.wheel_colour)
        for link in range(-1, self.robot.n_arm_joints):
            self.colours[(self.robot.arm, link)] = tuple(look.arm_colour)

    def close(self) -> None:
        if self.cid >= 0:
            self.p.disconnect(self.cid)
            self.cid = -1

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ scene
    def _box(self, half: list[float], pos: list[float], yaw: float, rgb: tuple[int, int, int]) -> int:
        p, cid = self.p, self.cid
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=[c / 255 for c in rgb] + [1.0], physicsClientId=cid
        )
        q = p.getQuaternionFromEuler([0, 0, yaw])
        bid = p.createMultiBody(0.0, col, vis, pos, q, physicsClientId=cid)
        self.colours[(bid, -1)] = rgb
        return bid

    def _floor_box(self, b: Box, rgb: tuple[int, int, int]) -> int:
        return self._box([b.lx / 2, b.ly / 2, b.h / 2], [b.cx, b.cy, b.h / 2], b.yaw, rgb)

    def load(self, scene: SceneState) -> None:
        """Replace the current scene's bodies by ``scene``'s; the robot goes to ``scene.robot``."""
        p, cid = self.p, self.cid
        for bid in [self.table_id, self.cube_id, *self.obstacle_ids]:
            if bid >= 0:
                p.removeBody(bid, physicsClientId=cid)
                self.colours.pop((bid, -1), None)
        self.table_id = self._floor_box(scene.table, COLOUR_TABLE)
        s = scene.cube_size / 2
        self.cube_id = self._box(
            [s, s, s], [scene.cube[0], scene.cube[1], scene.table.h + s], scene.cube[2], COLOUR_CUBE
        )
        self.obstacle_ids = [self._floor_box(o, COLOUR_OBSTACLE) for o in scene.obstacles]
        self.robot.set_arm()
        self.robot.set_base(scene.robot)
        self.scene = scene

    @property
    def obstacle_bodies(self) -> list[int]:
        """Bodies the robot must not touch (table and obstacles; the cube is the thing grasped)."""
        return [self.table_id, *self.obstacle_ids]

    # ------------------------------------------------------------------ full check
    def check_pose(self, pose: tuple[float, float, float]) -> dict:
        """Full pybullet check of one base pose for the current scene.

        Places the robot at ``pose``, solves the top-down grasp IK for the cube (hand yaw aligned with a
        cube face), and checks every contact of base and arm with the table and obstacles.
        The robot is put back at the scene's start pose afterwards.

        Returns:
            {"ok", "ik_ok", "collision_free", "pos_err_m", "orn_err_rad", "hits": [...]}.
        """
        assert self.scene is not None, "load a scene first"
        sc = self.scene
        rb = self.robot
        rb.set_base(pose)
        rb.set_arm()
        base_hits = [h for h in rb.hits(self.obstacle_bodies) if h[0] == "base"]
        target = np.array([sc.cube[0], sc.cube[1], sc.grasp_height])
        # the cube can be grasped across either pair of faces: try the face-aligned hand yaws nearest
        # to the natural (radial) one first
        yaw0 = R.grasp_yaw_for(rb.mount_xy(pose), target[:2], sc.cube[2])
        for dy in (0.0, math.pi / 2, -math.pi / 2, math.pi):
            ik_ok, pe, oe, _ = rb.solve_grasp(target, yaw0 + dy)
            if ik_ok:
                break
        arm_hits = []
        if ik_ok:
            arm_hits = [h for h in rb.hits(self.obstacle_bodies) if h[0] == "arm"]
            if rb.arm_hits_base():
                arm_hits.append(("arm", rb.base))
        hits = base_hits + arm_hits
        rb.set_arm()
        rb.set_base(sc.robot)
        free = not hits
        return {
            "ok": bool(ik_ok and free),
            "ik_ok": bool(ik_ok),
            "collision_free": bool(free),
            "pos_err_m": pe,
            "orn_err_rad": oe,
            "hits": [(n, int(b)) for n, b in hits],
        }
