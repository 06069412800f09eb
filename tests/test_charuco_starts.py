"""A board session's starts, each with its own prior: ``vbm-calibrate --init charuco --starts-out``.

The board's PnP states how well it pins each camera (:func:`vbm.calib.charuco.pnp_information`); two placements
of the mat are fused per camera (:func:`vbm.calib.charuco.fuse_starts`); the furnished room's run takes the
starts file as ``--calib-init`` and every camera keeps its own prior in the pose graph."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.calib.calibfile import CalibError, CameraCalib, load_calib, save_calib, start_information
from vbm.calib.charuco import fuse_starts, overlay_board, pnp_information
from vbm.calib.cli import app
from vbm.calib.icp import pose_error
from vbm.calib.posegraph import _exp_so3, _inv, _lin6
from vbm.common import registry
from vbm.common.config import BoardSpec
from vbm.mapping.average import average_source
from vbm.sim.rig.mapper import simulate_views
from vbm.sim.rig.render import RigConfig, SimRig
from vbm.sim.world.bullet import SimWorld

MAT = "squares: [5, 5]\nsquare: 0.4\nmarker: 0.3\ndictionary: DICT_4X4_50\ncentre: [{x}, 0.0]\nyaw: 0\n"


def _motion(d: np.ndarray) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3] = _exp_so3(d[:3])
    D[:3, 3] = d[3:]
    return D


def test_the_pnp_information_is_that_of_the_corners_pixels():
    rng = np.random.default_rng(0)
    obj = np.c_[rng.uniform(0, 2, (12, 2)), np.zeros(12)]
    K = np.array([[381.0, 0, 320], [0, 381, 240], [0, 0, 1]])
    T_cb = np.eye(4)
    T_cb[:3, :3] = cv2.Rodrigues(np.array([2.2, 0.1, 0.3]))[0]
    T_cb[:3, 3] = [-1.0, 0.5, 4.0]
    T_wc = _inv(T_cb)  # the board at the world origin

    def pixels(T):
        P = (_inv(T)[:3, :3] @ obj.T).T + _inv(T)[:3, 3]
        return (P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).ravel()

    h, J = 1e-6, np.zeros((24, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (pixels(T_wc @ _motion(d)) - pixels(T_wc @ _motion(-d))) / (2 * h)
    info = pnp_information(obj, T_cb, K, 0.5)
    assert np.allclose(info, J.T @ J / 0.25, rtol=1e-6, atol=1e-3 * np.abs(info).max())
    assert np.linalg.eigvalsh(info)[0] > 0  # 12 corners pin all six directions


def test_two_placements_are_fused_by_their_information():
    T = np.eye(4)
    T[:3, 3] = [3.0, 1.0, 2.6]
    I_a = np.diag([1e4, 1e4, 1e4, 1e6, 1e6, 1e6])
    I_b = np.diag([1e4, 1e4, 1e4, 1e6, 1e6, 1e4])  # b pins z 100 x less well
    a = T @ _motion(np.array([0, 0, 0, 0.0, 0.0, 0.004]))
    b = T @ _motion(np.array([0, 0, 0, 0.0, 0.0, -0.004]))
    Tf, If = fuse_starts([(a, I_a), (b, I_b)])
    dz = _lin6(_inv(T) @ Tf)[5]
    assert abs(dz - 0.004 * (1e6 - 1e4) / (1e6 + 1e4)) < 2e-5  # near a's z, weighted by the information
    assert np.allclose(If[3:, 3:], (I_a + I_b)[3:, 3:], rtol=1e-6)  # summed (moved 8 mm into one frame)
    assert np.allclose(np.diag(If)[:3], np.diag(I_a + I_b)[:3], rtol=0.01)
    same, twice = fuse_starts([(a, I_a), (a, I_a)])
    assert np.allclose(same, a) and np.allclose(twice, 2 * I_a)


def test_a_bad_start_information_is_one_line_naming_the_camera(tmp_path):
    path = tmp_path / "s.yaml"
    save_calib(path, {"cam0": CameraCalib(None, np.eye(4), extra={"start_information": [[1, 2], [3, 4]]})})
    cams = load_calib(path, need_intrinsics=False)
    with pytest.raises(CalibError, match="camera cam0: start_information must be a symmetric positive definite"):
        start_information("cam0", cams["cam0"], path)
    save_calib(path, {"cam0": CameraCalib(None, np.eye(4), extra={"start_information": np.eye(6).tolist()})})
    assert np.allclose(start_information("cam0", load_calib(path, need_intrinsics=False)["cam0"], path), np.eye(6))


@pytest.fixture(scope="module")
def room(world):
    return simulate_views(11, n_frames=8, rig_cfg=RigConfig(), world=world)


@pytest.fixture(scope="module")
def bare_floor():
    """The rig's views of the bare floor (no scene: the robot at the origin), as in a board session."""
    with SimWorld() as w:
        return [average_source(c, 8) for c in SimRig(w, RigConfig()).cameras]


def _serve(monkeypatch, box: dict) -> None:
    """``live_views`` answers with ``box["views"]`` (what the cameras on the network would send)."""
    monkeypatch.setattr(
        registry,
        "factory",
        (lambda f: lambda kind, name: (lambda *a, **k: SimpleNamespace(views=box["views"], warnings=[], time_s={}))
         if kind == "live_views" else f(kind, name))(registry.factory),
    )  # fmt: skip


def test_two_board_placements_then_the_room_calibrate_every_camera_from_its_own_prior(
    tmp_path, room, bare_floor, monkeypatch
):
    true = room.rig.true_poses
    save_calib(tmp_path / "t.yaml", {c: CameraCalib(None, T) for c, T in true.items()}, source="truth")
    mocap = room.rig.mocap_poses(0.05, 3.0, seed=1)
    save_calib(tmp_path / "m.yaml", {c: CameraCalib(None, T) for c, T in mocap.items()}, source="mocap")
    box: dict = {}
    _serve(monkeypatch, box)
    for name, x in (("east", 1.3), ("west", -1.3)):
        (tmp_path / f"{name}.yaml").write_text(MAT.format(x=x))
    truth = ["--truth", str(tmp_path / "t.yaml")]
    sessions = {}
    for name, x, init in (("east", 1.3, "m.yaml"), ("west", -1.3, "s_east.yaml")):
        spec = BoardSpec(centre=(x, 0.0))
        box["views"] = [  # the mat on the bare floor
            replace(v, rgb=overlay_board(v.rgb, spec, v.intrinsics, true[v.camera_id], v.depth)) for v in bare_floor
        ]
        out = tmp_path / f"s_{name}.yaml"
        args = ["--source", "cameras", "--init", "charuco", "--board", str(tmp_path / f"{name}.yaml")]
        r = CliRunner().invoke(app, [*args, "--calib-init", str(tmp_path / init), "--starts-out", str(out), *truth])
        assert r.exit_code == 0 and "wrote" in r.output, r.output
        sessions[name] = load_calib(out, need_intrinsics=False)
    east, both = sessions["east"], sessions["west"]
    seen = [c for c, k in east.items() if "start_information" in k.extra]
    assert 4 <= len(seen) < 8  # the east mat is out of the far cameras' sight: they keep the mocap start
    assert all(np.allclose(east[c].T_world_camera, mocap[c]) for c in east if c not in seen)
    assert all("start_information" in k.extra for k in both.values())  # the west mat: every camera has a board
    errs = {c: pose_error(k.T_world_camera, true[c]) for c, k in both.items()}
    assert max(e[0] for e in errs.values()) < 0.01 and max(e[1] for e in errs.values()) < 0.3, errs
    for c in seen:  # a camera seen twice is known better than once
        s1, s2 = east[c].extra["start_sigma"], both[c].extra["start_sigma"]
        assert s2["translation_cm"] <= s1["translation_cm"] + 1e-9

    box["views"] = room.views  # the furnished room, the mat taken away
    js = tmp_path / "c.json"
    args = ["--source", "cameras", "--calib-init", str(tmp_path / "s_west.yaml"), "--json", str(js), *truth]
    r = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "c.yaml")])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert d["translation_error_m"]["max"] < 0.006 and d["rotation_error_deg"]["max"] < 0.15, d["per_camera"]
    sig = {c: q["sigma_translation_max_cm"] for c, q in d["quality"]["cameras"].items()}
    assert max(sig.values()) < 0.6, sig  # the board's priors, not mocap's 5 cm / sqrt(3)


def test_starts_out_is_for_a_board_session_only(tmp_path):
    r = CliRunner().invoke(app, ["--source", "sim", "--starts-out", str(tmp_path / "s.yaml")])
    assert r.exit_code == 2 and "--starts-out is for a board session" in r.output.strip().splitlines()[-1], r.output
