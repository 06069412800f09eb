"""The simulated mobile manipulator, built from the active robot description (the preset: a Clearpath Husky base
with a Franka Panda arm, both from pybullet_data; ``robots/husky_panda.yaml``).

The base URDF is placed at the base pose, the arm URDF on its mount (``arm.mount``); both use fixed bases (the
robot is placed, not simulated). Every number (links, joints, limits, rest pose, IK tolerances, colours) is a
field of the description (:mod:`vbm.common.robot_description`); nothing of a particular robot is kept here.

Base frame: origin on the floor under the base centre, x forward, y left, z up; the base pose in the
world is (x, y, yaw).

The grasp is top-down at the cube centre: gripper z pointing down, the closing direction aligned with a
cube face; the grasp point lies ``arm.tcp_offset`` m along the end-effector link's z axis. IK is pybullet's
damped-least-squares solver from the rest configuration (deterministic), refined by repeated calls; a solution
counts if it is within ``grasp.ik_pos_tol`` m and ``grasp.ik_orn_tol`` rad of the target after clamping to the
joint limits, and the arm does not hit the base.
"""

from __future__ import annotations

import contextlib
import math
import os

import numpy as np

from vbm.common.robot_description import RobotDescription, RobotDescriptionError, active_robot

IK_RESIDUAL = 1e-5  # pybullet IK's residual threshold (a solver setting, not the robot's)

# the active description's numbers under their former names
_LEGACY = {
    "START_CLEARANCE": lambda r: r.base.start_clearance,
    "IK_POS_TOL": lambda r: r.grasp.ik_pos_tol,
    "IK_ORN_TOL": lambda r: r.grasp.ik_orn_tol,
    "IK_REFINE": lambda r: r.grasp.ik_refine,
    "ARM_REST": lambda r: np.array(r.arm.rest),
    "PANDA_REST": lambda r: np.array(r.arm.rest),
    "COLOUR_BASE": lambda r: tuple(r.look.base_colour),
    "COLOUR_WHEEL": lambda r: tuple(r.look.wheel_colour),
    "COLOUR_ARM": lambda r: tuple(r.look.arm_colour),
}


def __getattr__(name: str):
    """``COLOUR_BASE``, ``IK_POS_TOL``, ``START_CLEARANCE``, ...: the active description's values."""
    if name in _LEGACY:
        return _LEGACY[name](active_robot())
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    """A robot description's base and arm in a pybullet client (fixed bases: the robot is placed, not simulated).

    Raises:
        RobotDescriptionError: a URDF the description names does not load or lacks a named link or joint.
    """

    def __init__(self, client: int, robot: RobotDescription | None = None):
        import pybullet as p
        import pybullet_data

        self.p = p
        self.cid = client
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        self.desc = robot = robot or active_robot()
        self.base = self._load("base.urdf", robot.base.urdf, (0.0, 0.0, 0.0))
        self.arm = self._load("arm.urdf", robot.arm.urdf, robot.arm.mount)
        self.n_arm_joints = p.getNumJoints(self.arm, physicsClientId=client)
        base_links, self.arm_links = self._names(self.base, "link"), self._names(self.arm, "link")
        arm_joints = self._names(self.arm, "joint")
        self.ee_link = self._index(self.arm_links, robot.arm.ee_link, "arm.ee_link")
        self.arm_joints = tuple(self._index(arm_joints, j, "arm.joints") for j in robot.arm.joints)
        self.finger_joints = tuple(self._index(arm_joints, j, "arm.finger_joints") for j in robot.arm.finger_joints)
        self.base_links = tuple(self._index(base_links, n, "look.base_links") for n in robot.look.base_links)
        self.wheel_links = tuple(self._index(base_links, n, "look.wheel_links") for n in robot.look.wheel_links)
        self.lower, self.upper = np.array(robot.arm.lower), np.array(robot.arm.upper)
        self.rest = np.array(robot.arm.rest)
        # IK over every movable joint pybullet counts: the arm's, then the fingers' (held open)
        nf, fo = len(self.finger_joints), robot.arm.finger_open
        self._ll = list(self.lower) + [0.0] * nf
        self._ul = list(self.upper) + [fo] * nf
        self._jr = [u - lo for u, lo in zip(self._ul, self._ll, strict=True)]
        self._rest_ik = list(self.rest) + [fo] * nf
        self.set_arm(self.rest)
        self.set_base((0.0, 0.0, 0.0))

    def _load(self, field: str, ref: str, pos) -> int:
        p = self.p
        path = self.desc.file(ref)
        if not path.exists():
            raise RobotDescriptionError(f"{field}: {ref} not found ({path})")
        try:
            with quiet_stdout():
                return p.loadURDF(str(path), list(pos), useFixedBase=True, physicsClientId=self.cid)
        except p.error as exc:
            raise RobotDescriptionError(f"{field}: pybullet cannot load {path} ({exc})") from None

    def _names(self, body: int, kind: str) -> dict[str, int]:
        """{link or joint name: index} of a body (the root link is -1)."""
        p, cid = self.p, self.cid
        info = [p.getJointInfo(body, j, physicsClientId=cid) for j in range(p.getNumJoints(body, physicsClientId=cid))]
        if kind == "joint":
            return {i[1].decode(): i[0] for i in info}
        return {p.getBodyInfo(body, physicsClientId=cid)[0].decode(): -1} | {i[12].decode(): i[0] for i in info}

    @staticmethod
    def _index(names: dict[str, int], name: str, field: str) -> int:
        if name not in names:
            raise RobotDescriptionError(f"{field}: {name!r} is not in the URDF (have: {', '.join(names)})")
        return names[name]

    # ------------------------------------------------------------------ placement
    def set_base(self, pose: tuple[float, float, float]) -> None:
        """Place the base at world pose (x, y, yaw) and the arm on its mount."""
        p, x, y, yaw = self.p, float(pose[0]), float(pose[1]), float(pose[2])
        mount = self.desc.arm.mount
        q = p.getQuaternionFromEuler([0, 0, yaw])
        p.resetBasePositionAndOrientation(self.base, [x, y, 0.0], q, physicsClientId=self.cid)
        c, s = math.cos(yaw), math.sin(yaw)
        mx = x + c * mount[0] - s * mount[1]
        my = y + s * mount[0] + c * mount[1]
        p.resetBasePositionAndOrientation(self.arm, [mx, my, mount[2]], q, physicsClientId=self.cid)

    def mount_xy(self, pose: tuple[float, float, float]) -> np.ndarray:
        """World (x, y) of the arm mount for a base pose."""
        m = self.desc.arm.mount
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return np.array([pose[0] + c * m[0] - s * m[1], pose[1] + s * m[0] + c * m[1]])

    def set_arm(self, q: np.ndarray | None = None, fingers: float | None = None) -> None:
        """Joint angles (rad, one per ``arm.joints``; None: the rest pose); fingers (None: open)."""
        q = self.rest if q is None else q
        fingers = self.desc.arm.finger_open if fingers is None else fingers
        for j, v in zip(self.arm_joints, q, strict=True):
            self.p.resetJointState(self.arm, j, float(v), physicsClientId=self.cid)
        for j in self.finger_joints:
            self.p.resetJointState(self.arm, j, fingers, physicsClientId=self.cid)

    # ------------------------------------------------------------------ IK
    def solve_grasp(self, target: np.ndarray, hand_yaw: float) -> tuple[bool, float, float, np.ndarray]:
        """Top-down grasp IK with the base where it is.

        Args:
            target: (3,) grasp point in the world, metres.
            hand_yaw: hand yaw in the world, rad.
        Returns:
            (ok, position error m, orientation error rad, (J,) joint angles). The arm is left at the
            solution.
        """
        p, cid, g = self.p, self.cid, self.desc.grasp
        orn = p.getQuaternionFromEuler([math.pi, 0.0, hand_yaw])
        goal = np.asarray(target, dtype=np.float64)
        if self.desc.arm.tcp_offset > 0:  # the link sits tcp_offset behind the grasp point along its own z
            z_axis = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]
            goal = goal - self.desc.arm.tcp_offset * z_axis
        self.set_arm(self.rest)
        q = self.rest.copy()
        nj = len(self.arm_joints)
        pos_err = orn_err = float("inf")
        for _ in range(g.ik_refine):
            sol = p.calculateInverseKinematics(
                self.arm,
                self.ee_link,
                list(map(float, goal)),
                orn,
                lowerLimits=self._ll,
                upperLimits=self._ul,
                jointRanges=self._jr,
                restPoses=self._rest_ik,
                maxNumIterations=g.ik_iterations,
                residualThreshold=IK_RESIDUAL,
                physicsClientId=cid,
            )
            q = np.clip(np.asarray(sol[:nj]), self.lower, self.upper)
            self.set_arm(q)
            ls = p.getLinkState(self.arm, self.ee_link, computeForwardKinematics=True, physicsClientId=cid)
            pos_err = float(np.linalg.norm(np.asarray(ls[4]) - goal))
            dq = p.getDifferenceQuaternion(orn, ls[5])
            orn_err = float(2.0 * math.acos(min(1.0, abs(dq[3]))))
            if pos_err < g.ik_pos_tol / 5 and orn_err < g.ik_orn_tol / 5:
                break
        ok = pos_err <= g.ik_pos_tol and orn_err <= g.ik_orn_tol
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
