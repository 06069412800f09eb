"""The rig's offset against the robot's frame (:mod:`vbm.calib.align`, ``vbm-calibrate --align-robot``)."""

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from vbm.calib.align import AlignError, Capture, align_rig, apply_alignment, offset_matrix, robot_shape
from vbm.calib.cli import app
from vbm.calib.icp import pose_error
from vbm.common.camera import Intrinsics

INTR = Intrinsics(width=320, height=240, fx=240.0, fy=240.0, cx=159.5, cy=119.5)
ROBOT = (0.3, -0.2, math.radians(25.0))


@dataclass
class View:
    camera_id: str
    depth: np.ndarray
    intrinsics: Intrinsics


def look_at(eye, target) -> np.ndarray:
    """T_world_camera (OpenCV axes: z forward, x right, y down) of a camera at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def render(scene, T_world_camera: np.ndarray, pose) -> np.ndarray:
    """(H, W) float32 depth, m, of ``scene`` (the robot's model and floor, base frame) placed at ``pose``."""
    import open3d as o3d

    v, u = np.mgrid[0 : INTR.height, 0 : INTR.width]
    d_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    R_wb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    R = R_wb.T @ T_world_camera[:3, :3]  # camera -> base frame
    o = R_wb.T @ (T_world_camera[:3, 3] - np.array([pose[0], pose[1], 0.0]))
    rays = np.concatenate([np.broadcast_to(o, d_cam.shape), d_cam @ R.T], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # along d_cam, whose z is 1: the depth
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(INTR.height, INTR.width)


def rig_views(scene, pose=ROBOT):
    """Four cameras in the corners looking at the robot: their true poses and views."""
    truth, views = {}, []
    for i, (x, y) in enumerate(((2.0, 1.8), (-1.9, 2.0), (-2.0, -1.9), (1.9, -2.1))):
        T = look_at((x, y, 2.2), (pose[0], pose[1], 0.3))
        truth[f"cam{i}"] = T
        views.append(View(f"cam{i}", render(scene, T, pose), INTR))
    return truth, views


@pytest.fixture(scope="module")
def shape():
    return robot_shape()


def test_recovers_a_known_offset_of_the_whole_rig(shape):
    truth, views = rig_views(shape.scene)
    theta = np.array([0.02, -0.015, math.radians(0.4), 0.006])  # dx, dy, dyaw, dz
    G_err = offset_matrix(theta, ROBOT[:2])
    start = {c: np.linalg.inv(G_err) @ T for c, T in truth.items()}  # the rig's world is off by G_err
    a = align_rig([Capture(ROBOT, views)], start)
    dx, dy, dz, dyaw = a.offset
    assert abs(dx - 0.02) < 0.002 and abs(dy + 0.015) < 0.002 and abs(dz - 0.006) < 0.002
    assert abs(dyaw - 0.4) < 0.1
    for c, T in apply_alignment(start, a).items():
        t, r = pose_error(T, truth[c])
        assert t < 0.003 and r < 0.1, (c, t, r)
    assert a.rms_m < 0.003 and a.inliers > 0.9 and a.seen[0] > 0.6
    assert all(np.isfinite(a.sigma)) and max(a.sigma[:3]) < 0.005
    block = a.to_dict()
    assert block["poses"][0]["yaw_deg"] == pytest.approx(25.0) and block["cameras"] == sorted(truth)


def test_an_object_beside_the_robot_does_not_pull_the_fit():
    """A table corner inside the robot's box, beside the gripper, is gated out (ungated: yaw 0.18 deg off)."""
    import open3d as o3d

    from vbm.calib.robot_mesh import robot_visual
    from vbm.common.robot_description import active_robot

    verts, tris = robot_visual(active_robot())
    table = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 0.6).translate((0.74, -0.6, 0.0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    quad = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], np.float32)
    scene.add_triangles(o3d.core.Tensor(quad), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32)))
    truth, views = rig_views(scene)
    G_err = offset_matrix(np.array([-0.015, 0.02, math.radians(-0.3), 0.0]), ROBOT[:2])
    a = align_rig([Capture(ROBOT, views)], {c: np.linalg.inv(G_err) @ T for c, T in truth.items()})
    dx, dy, dz, dyaw = a.offset
    assert abs(dx + 0.015) < 0.001 and abs(dy - 0.02) < 0.001 and abs(dyaw + 0.3) < 0.05 and abs(dz) < 0.001


def test_refuses_a_room_without_the_robot(shape):
    import open3d as o3d

    floor = o3d.t.geometry.RaycastingScene()
    quad = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], np.float32)
    floor.add_triangles(o3d.core.Tensor(quad), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32)))
    truth, views = rig_views(floor)
    with pytest.raises(AlignError, match="not seen at its reported pose"):
        align_rig([Capture(ROBOT, views)], truth)


def test_refuses_a_wrong_pose(shape):
    truth, views = rig_views(shape.scene)
    wrong = (ROBOT[0] + 0.35, ROBOT[1] - 0.3, ROBOT[2] + math.radians(40))
    with pytest.raises(AlignError, match="not seen|poor fit"):
        align_rig([Capture(wrong, views)], truth)


def test_cli_needs_a_pose_for_a_recording(tmp_path):
    """A recording has no robot to ask: --robot-pose (live cameras hear it: tests/test_camera_layouts.py)."""
    rec = tmp_path / "run.mcap"
    rec.write_bytes(b"")
    res = CliRunner().invoke(app, ["--source", "mcap", str(rec), "--align-robot"])
    assert res.exit_code == 2 and "needs the robot's pose: --robot-pose" in res.output, res.output
    res = CliRunner().invoke(app, ["--source", "sim", "--robot-pose", "1,2"])
    assert res.exit_code == 2 and "--robot-pose must be 'x,y,yaw'" in res.output


def test_cli_aligns_the_simulated_rig_end_to_end(tmp_path):
    out, js = tmp_path / "calib.yaml", tmp_path / "calib.json"
    args = ["--source", "sim", "--seed", "960001", "--frames", "5", "--align-robot", "--out", str(out)]
    res = CliRunner().invoke(app, [*args, "--json", str(js)])
    assert res.exit_code == 0, res.output
    assert "rig offset against the robot (1 pose(s))" in res.output
    doc = yaml.safe_load(out.read_text())
    block = doc["alignment"]
    assert block["reference"] == "robot" and len(block["poses"]) == 1 and block["residual_rms_mm"] < 12
    summary = json.loads(js.read_text())
    before, after = summary["before_alignment"]["common_offset"], summary["common_offset"]
    assert after["translation_m"] < 0.5 * before["translation_m"], (before, after)
    G = np.asarray(block["T_robot_rig"])
    assert np.allclose(G[3], [0, 0, 0, 1]) and np.allclose(G[:3, :3] @ G[:3, :3].T, np.eye(3), atol=1e-6)


def test_cli_aligns_live_cameras_at_the_pose_the_robot_reports(tmp_path, monkeypatch):
    """``--source cameras --align-robot`` without ``--robot-pose``: the capture (here the simulated rig's views
    behind the ``live_views`` registry entry) brings the robot's reported pose, and the rig is aligned at it;
    a robot that reported nothing is one line saying how to give the pose."""
    from vbm.calib.calibfile import CameraCalib, save_calib
    from vbm.common import registry
    from vbm.execution.cameras.source import LiveViews
    from vbm.sim.rig.mapper import simulate_views

    sim = simulate_views(960001, n_frames=5)
    init, truth = tmp_path / "m.yaml", tmp_path / "truth.yaml"
    save_calib(init, {c: CameraCalib(None, T) for c, T in sim.rig.mocap_poses(0.05, 3.0, seed=0).items()})
    save_calib(truth, {c: CameraCalib(None, T) for c, T in sim.rig.true_poses.items()})
    heard = {"pose": tuple(float(v) for v in sim.scene.robot)}

    def live_views(cameras, n_frames, config=None, endpoint=None, timeout_s=10.0, robot_pose=False):
        assert robot_pose  # asked for, since no --robot-pose was given
        warn = [] if heard["pose"] else ["no robot pose on vbm/sim/pose during the capture"]
        return LiveViews([v for v in sim.views if v.camera_id in cameras], warn, {"capture": 0.0}, heard["pose"])

    factory = registry.factory
    monkeypatch.setattr(registry, "factory", lambda k, n: live_views if k == "live_views" else factory(k, n))
    out = tmp_path / "c.yaml"
    args = ["--source", "cameras", "--calib-init", str(init), "--align-robot", "--out", str(out)]
    res = CliRunner().invoke(app, [*args, "--truth", str(truth)])
    assert res.exit_code == 0, res.output
    x, y = heard["pose"][:2]
    assert f"the robot reports x {x:.3f} y {y:.3f} m" in res.output
    assert "rig offset against the robot (1 pose(s))" in res.output
    assert yaml.safe_load(out.read_text())["alignment"]["poses"][0]["x"] == pytest.approx(x, abs=1e-3)
    heard["pose"] = None
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and "no robot pose on vbm/sim/pose" in res.output and "--robot-pose x,y,yaw" in res.output
