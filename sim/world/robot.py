"""The simulated mobile manipulator: a Clearpath Husky base with a Franka Panda arm (pybullet_data parts).

Choice: both models ship with pybullet_data, so the robot needs no download. The Panda is mounted on the
Husky's top plate, 0.25 m ahead of the base centre (``ARM_MOUNT``), so the arm reaches ~0.5 m past the
front bumper and ~0.45 m past the side wheels.

Base frame: origin on the floor under the base centre, x forward, y left, z up; the base pose in the
world is (x, y, yaw).

The footprint, arm mount and radii are the planner's robot description (:mod:`vbm.policy.robot`); this
module builds the pybullet model on them.

The grasp is top-down at the cube centre: gripper z pointing down, the closing direction aligned with a
cube face. IK is pybullet's damped-least-squares solver from a fixed rest configuration (deterministic),
refined by repeated calls; a solution counts if it is within ``IK_POS_TOL`` m and ``IK_ORN_TOL`` rad of
the target after clamping to the joint limits, and the arm does not hit the base.
"""

from __future__ import annotations

import contextlib
import math
import os

import numpy as np

from vbm.policy.robot import ARM_MOUNT

# --------------------------------------------------------------------------- geometry (footprint: vbm.policy.robot)
START_CLEARANCE = 0.05  # start poses keep this much from every box, m

# --------------------------------------------------------------------------- IK constants
IK_POS_TOL = 0.01  # m
IK_ORN_TOL = 0.10  # rad (5.7 deg)
IK_REFINE = 6  # repeated IK calls from the previous solution
PANDA_EE_LINK = 11  # panda_grasptarget
PANDA_ARM_JOINTS = tuple(range(7))
PANDA_FINGER_JOINTS = (9, 10)
PANDA_LOWER = np.array([-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671])
PANDA_UPPER = np.array([2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671])
PANDA_REST = np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.9, 0.785])

# colours used by the ortho renderer (RGB uint8)
COLOUR_BASE = (230, 180, 30)
COLOUR_WHEEL = (40, 40, 40)
COLOUR_ARM = (235, 235, 235)


@contextlib.contextmanager
def quiet_stdout():
    """Silence pybullet's C-level prints (URDF warnings) on fd 1 and 2."""
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def grasp_yaw_for(mount_xy: np.ndarray, target_xy: np.ndarray, cube_yaw: float | None) -> float:
    """Hand yaw (rad, world frame) for a top-down grasp.

    The natural yaw points from the arm mount to the target; with a cube yaw given it is snapped to the
    nearest of the four face-aligned yaws ``cube_yaw + m*pi/2`` (the cube is 90-deg symmetric).
    """
    radial = math.atan2(target_xy[1] - mount_xy[1], target_xy[0] - mount_xy[0])
    if cube_yaw is None:
        return radial
    step = math.pi / 2
    m = round((radial - cube_yaw) / step)
    return cube_yaw + m * step


class SimRobot:
    """Husky + Panda in a pybullet client. Bodies use fixed bases: the robot is placed, not simulated."""

    def __init__(self, client: int):
        import pybullet as p
        import pybullet_data

        self.p = p
        self.cid = client
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        with quiet_stdout():
            self.base = p.loadURDF("husky/husky.urdf", [0, 0, 0], useFixedBase=True, physicsClientId=client)
            self.arm = p.loadURDF("franka_panda/panda.urdf", list(ARM_MOUNT), useFixedBase=True, physicsClientId=client)
        self.n_arm_joints = p.getNumJoints(self.arm, physicsClientId=client)
        self._ll = list(PANDA_LOWER) + [0.0, 0.0]
        self._ul = list(PANDA_UPPER) + [0.04, 0.04]
        self._jr = [u - lo for u, lo in zip(self._ul, self._ll, strict=True)]
        self.set_arm(PANDA_REST)
        self.set_base((0.0, 0.0, 0.0))

    # ------------------------------------------------------------------ placement
    def set_base(self, pose: tuple[float, float, float]) -> None:
        """Place the base at world pose (x, y, yaw) and the arm on its mount."""
        p, x, y, yaw = self.p, float(pose[0]), float(pose[1]), float(pose[2])
        q = p.getQuaternionFromEuler([0, 0, yaw])
        p.resetBasePositionAndOrientation(self.base, [x, y, 0.0], q, physicsClientId=self.cid)
        c, s = math.cos(yaw), math.sin(yaw)
        mx = x + c * ARM_MOUNT[0] - s * ARM_MOUNT[1]
        my = y + s * ARM_MOUNT[0] + c * ARM_MOUNT[1]
        p.resetBasePositionAndOrientation(self.arm, [mx, my, ARM_MOUNT[2]], q, physicsClientId=self.cid)

    def mount_xy(self, pose: tuple[float, float, float]) -> np.ndarray:
        """World (x, y) of the arm mount for a base pose."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return np.array([pose[0] + c * ARM_MOUNT[0] - s * ARM_MOUNT[1], pose[1] + s * ARM_MOUNT[0] + c * ARM_MOUNT[1]])

    def set_arm(self, q: np.ndarray, fingers: float = 0.04) -> None:
        for j, v in zip(PANDA_ARM_JOINTS, q, strict=True):
            self.p.resetJointState(self.arm, j, float(v), physicsClientId=self.cid)
        for j in PANDA_FINGER_JOINTS:
            self.p.resetJointState(self.arm, j, fingers, physicsClientId=self.cid)

    # ------------------------------------------------------------------ IK
    def solve_grasp(self, target: np.ndarray, hand_yaw: float) -> tuple[bool, float, float, np.ndarray]:
        """Top-down grasp IK with the base where it is.

        Args:
            target: (3,) grasp point in the world, metres.
            hand_yaw: hand yaw in the world, rad.
        Returns:
            (ok, position error m, orientation error rad, (7,) joint angles). The arm is left at the
            solution.
        """
        p, cid = self.p, self.cid
        orn = p.getQuaternionFromEuler([math.pi, 0.0, hand_yaw])
        self.set_arm(PANDA_REST)
        q = PANDA_REST.copy()
        pos_err = orn_err = float("inf")
        for _ in range(IK_REFINE):
            sol = p.calculateInverseKinematics(
                self.arm,
                PANDA_EE_LINK,
                list(map(float, target)),
                orn,
                lowerLimits=self._ll,
                upperLimits=self._ul,
                jointRanges=self._jr,
                restPoses=list(PANDA_REST) + [0.04, 0.04],
                maxNumIterations=60,
                residualThreshold=1e-5,
                physicsClientId=cid,
            )
            q = np.clip(np.asarray(sol[:7]), PANDA_LOWER, PANDA_UPPER)
            self.set_arm(q)
            ls = p.getLinkState(self.arm, PANDA_EE_LINK, computeForwardKinematics=True, physicsClientId=cid)
            pos_err = float(np.linalg.norm(np.asarray(ls[4]) - target))
            dq = p.getDifferenceQuaternion(orn, ls[5])
            orn_err = float(2.0 * math.acos(min(1.0, abs(dq[3]))))
            if pos_err < IK_POS_TOL / 5 and orn_err < IK_ORN_TOL / 5:
                break
        ok = pos_err <= IK_POS_TOL and orn_err <= IK_ORN_TOL
        return ok, pos_err, orn_err, q

    # ------------------------------------------------------------------ contacts
    def arm_hits_base(self) -> bool:
        """True if any arm link above link0 penetrates the base."""
        pts = self.p.getClosestPoints(self.arm, self.base, 0.0, physicsClientId=self.cid)
        return any(pt[3] > 0 and pt[8] < -1e-4 for pt in pts)

    def hits(self, bodies: list[int]) -> list[tuple[str, int]]:
        """Penetrations of base or arm with the given bodies: [('base'|'arm', body id), ...]."""
        out = []
        for name, rb in (("base", self.base), ("arm", self.arm)):
            for b in bodies:
                pts = self.p.getClosestPoints(rb, b, 0.0, physicsClientId=self.cid)
                if any(pt[8] < -1e-4 for pt in pts):
                    out.append((name, b))
        return out
