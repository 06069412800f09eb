"""The robot's visual geometry at rest, from its description's URDFs: what cameras see of it (``--align-robot``).

The base URDF's root link sits on the base frame (origin on the floor under the base centre, x forward, z up);
the arm URDF's root link on the arm's mount (``arm.mount``, yaw 0). Every joint takes its rest value (the arm's
``arm.rest``, the fingers ``arm.finger_open``, any other 0); each link's ``<visual>`` elements (meshes read by
open3d: STL, OBJ, PLY; boxes, cylinders, spheres) are placed by the chain of joint origins. No simulator.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from vbm.common.robot_description import RobotDescription


class RobotMeshError(ValueError):
    """The robot's visual geometry cannot be read; one line naming the URDF and the element."""


def rpy_matrix(xyz, rpy) -> np.ndarray:
    """URDF origin (xyz m, roll pitch yaw rad: R = Rz(yaw) Ry(pitch) Rx(roll)) -> (4, 4) float64."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = xyz
    return T


def _origin(el) -> np.ndarray:
    o = el.find("origin") if el is not None else None
    if o is None:
        return np.eye(4)
    xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
    return rpy_matrix(xyz, rpy)


def _motion(kind: str, axis: np.ndarray, q: float) -> np.ndarray:
    """A joint's motion at value ``q``: rotation about ``axis`` (revolute, continuous) or a shift along it."""
    T = np.eye(4)
    if kind in ("revolute", "continuous"):
        a = axis / np.linalg.norm(axis)
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(q) * K + (1 - math.cos(q)) * K @ K
    elif kind == "prismatic":
        T[:3, 3] = axis * q
    return T


def link_poses(root_el, values: dict[str, float]) -> dict[str, np.ndarray]:
    """Every link's (4, 4) pose in the URDF root link's frame, the joints at ``values`` (name -> rad or m; 0)."""
    joints = root_el.findall("joint")
    children = {j.find("child").get("link") for j in joints}
    roots = [e.get("name") for e in root_el.findall("link") if e.get("name") not in children]
    poses = {roots[0]: np.eye(4)} if roots else {}
    pending = list(joints)
    while pending:
        left = []
        for j in pending:
            parent, child = j.find("parent").get("link"), j.find("child").get("link")
            if parent not in poses:
                left.append(j)
                continue
            try:
                origin = _origin(j)
            except ValueError:  # an unexpanded xacro expression: the child (a sensor frame) gets no pose
                continue
            ax = j.find("axis")
            axis = np.array([float(v) for v in (ax.get("xyz") if ax is not None else "1 0 0").split()])
            q = float(values.get(j.get("name"), 0.0))
            poses[child] = poses[parent] @ origin @ _motion(j.get("type", "fixed"), axis, q)
        if len(left) == len(pending):
            break
        pending = left
    return poses


def _geometry(geom, urdf: Path):
    """One ``<geometry>`` -> an open3d legacy TriangleMesh (its own frame), or None (nothing to draw)."""
    import open3d as o3d

    el = next(iter(geom), None) if geom is not None else None
    if el is None:
        return None
    if el.tag == "mesh":
        ref = el.get("filename", "").removeprefix("package://")
        path = urdf.parent / ref
        mesh = o3d.io.read_triangle_mesh(str(path))
        if not mesh.has_triangles():
            raise RobotMeshError(f"{urdf.name}: visual mesh {ref} cannot be read (or has no triangles)")
        scale = [float(v) for v in el.get("scale", "1 1 1").split()]
        v = np.asarray(mesh.vertices) * np.array(scale)
        mesh.vertices = o3d.utility.Vector3dVector(v)
        return mesh
    if el.tag == "box":
        sx, sy, sz = (float(v) for v in el.get("size").split())
        return o3d.geometry.TriangleMesh.create_box(sx, sy, sz).translate((-sx / 2, -sy / 2, -sz / 2))
    if el.tag == "cylinder":
        return o3d.geometry.TriangleMesh.create_cylinder(float(el.get("radius")), float(el.get("length")), 32)
    if el.tag == "sphere":
        return o3d.geometry.TriangleMesh.create_sphere(float(el.get("radius")))
    return None


def urdf_visual(urdf: Path, values: dict[str, float], T_base: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """A URDF's visual geometry placed by ``T_base`` (its root link in the base frame) at joint ``values``.

    Returns:
        per visual element (vertices (V, 3) float64 m in the base frame, triangles (F, 3) int32).
    """
    try:
        root = ET.parse(urdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotMeshError(f"{urdf}: not a readable URDF ({exc})") from None
    poses = link_poses(root, values)
    out = []
    for link in root.findall("link"):
        T_link = poses.get(link.get("name"))
        for vis in link.findall("visual") if T_link is not None else []:
            mesh = _geometry(vis.find("geometry"), urdf)
            if mesh is None:
                continue
            T = T_base @ T_link @ _origin(vis)
            v = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
            out.append((v, np.asarray(mesh.triangles, dtype=np.int32)))
    return out


def robot_visual(robot: RobotDescription) -> tuple[np.ndarray, np.ndarray]:
    """The robot at rest (base and arm) as one triangle mesh in its base frame: vertices (V, 3) float64 m,
    triangles (F, 3) int32."""
    arm = robot.arm
    values = dict(zip(arm.joints, arm.rest, strict=True))
    values |= {j: arm.finger_open for j in arm.finger_joints}
    mount = np.eye(4)
    mount[:3, 3] = arm.mount
    parts = urdf_visual(robot.file(robot.base.urdf), {}, np.eye(4))
    parts += urdf_visual(robot.file(arm.urdf), values, mount)
    if not parts:
        raise RobotMeshError(f"{robot.name}: its URDFs have no visual geometry")
    verts, tris, n = [], [], 0
    for v, f in parts:
        verts.append(v)
        tris.append(f + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)
