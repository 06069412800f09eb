"""ChArUco on live cameras: ``vbm-calibrate --source cameras --init charuco --board BOARD.yaml``.

The cameras' averaged colour views show the board on the floor (drawn as the simulated cameras draw it,
``vbm.calib.charuco.overlay_board``, over the whole view: a session with the floor cleared for the mat); a camera
that does not see it starts from ``--calib-init``."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.calib.calibfile import CameraCalib, save_calib
from vbm.calib.charuco import overlay_board
from vbm.calib.cli import app
from vbm.common import registry
from vbm.common.config import BoardSpec, ConfigError, load_board
from vbm.sim.rig.mapper import simulate_views
from vbm.sim.rig.render import RigConfig

BOARD = "squares: [5, 5]\nsquare: 0.4\nmarker: 0.3\ndictionary: DICT_4X4_50\ncentre: [0.3, -0.2]\nyaw: 15\n"


@pytest.fixture(scope="module")
def rig_views(world):
    return simulate_views(11, n_frames=4, rig_cfg=RigConfig(), world=world)


def test_board_files_are_checked_in_one_line(tmp_path):
    good = tmp_path / "b.yaml"
    good.write_text(BOARD)
    spec = load_board(good)
    assert spec.yaw == 15 and spec.centre == (0.3, -0.2)
    T = spec.T_world_board()
    centre = T @ np.array([spec.size[0] / 2, spec.size[1] / 2, 0, 1])  # the board's middle, in the world
    assert np.allclose(centre[:3], [0.3, -0.2, 0.0])
    for text, says in [
        ("squares: [5, 5]\nsquare: 0.4\nmarker: 0.5\n", "marker (0.5 m) must be smaller than square"),
        ("squares: [12, 12]\n", "needs 72 markers; DICT_4X4_50 has 50"),
        ("dictionary: DICT_9X9_50\n", "dictionary must be one of cv2.aruco's"),
        ("- 1\n- 2\n", "expected a mapping of board fields"),
        ("squares: [5, 5\n", "not YAML"),
    ]:
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=says.replace("(", r"\(").replace(")", r"\)")):
            load_board(bad)
    with pytest.raises(ConfigError, match="No such file"):
        load_board(tmp_path / "none.yaml")


def test_live_cameras_are_calibrated_from_the_board_and_a_blind_camera_from_calib_init(
    tmp_path, rig_views, monkeypatch
):
    sim = rig_views
    spec = BoardSpec(centre=(0.3, -0.2), yaw=15.0)
    (tmp_path / "b.yaml").write_text(BOARD)
    true = sim.rig.true_poses
    views = [
        v if v.camera_id == "cam5" else replace(v, rgb=overlay_board(v.rgb, spec, v.intrinsics, true[v.camera_id]))
        for v in sim.views
    ]  # cam5 does not see the board (someone stands on it)
    monkeypatch.setattr(
        registry,
        "factory",
        (lambda f: lambda kind, name: (lambda *a, **k: SimpleNamespace(views=views, warnings=[], time_s={}))
         if kind == "live_views" else f(kind, name))(registry.factory),
    )  # fmt: skip
    save_calib(tmp_path / "truth.yaml", {c: CameraCalib(None, T) for c, T in true.items()}, source="truth")
    mocap = sim.rig.mocap_poses(0.05, 3.0, seed=1)
    save_calib(tmp_path / "m.yaml", {c: CameraCalib(None, T) for c, T in mocap.items()}, source="mocap")
    js = tmp_path / "c.json"
    base = ["--source", "cameras", "--init", "charuco", "--board", str(tmp_path / "b.yaml"), "--json", str(js)]
    base += ["--truth", str(tmp_path / "truth.yaml"), "--out", str(tmp_path / "c.yaml")]
    r = CliRunner().invoke(app, base)  # no start for cam5: refused, naming it
    assert r.exit_code == 2 and "cam5" in r.output.strip().splitlines()[-1], r.output
    r = CliRunner().invoke(app, [*base, "--calib-init", str(tmp_path / "m.yaml")])
    assert r.exit_code == 0, r.output
    d = json.loads(js.read_text())
    assert "cam5" not in d["board_seen"] or d["board_seen"]["cam5"]["corners"] < 6
    assert any("cam5: starts from --calib-init" in w for w in d["warnings"])
    assert d["missing_cameras"] == [] and d["board"]["yaw"] == 15.0
    assert d["initial"]["translation_error_m"]["max"] > 0.01  # cam5's mocap start
    assert d["translation_error_m"]["max"] < 0.02 and d["rotation_error_deg"]["max"] < 0.5, d["translation_error_m"]
    r = CliRunner().invoke(app, [*base[:-4], "--cameras", "cam0,a b"])
    assert r.exit_code == 2 and "--cameras name 'a b'" in r.output, r.output


def test_the_printable_board_is_the_board_the_detector_finds(tmp_path):
    import cv2

    png = tmp_path / "board.png"
    r = CliRunner().invoke(app, ["--board", "calib/boards/a0_5x7.yaml", "--print-board", str(png), "--dpi", "30"])
    assert r.exit_code == 0 and "75 x 105 cm" in r.output, r.output
    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    per_m = 30 / 0.0254
    assert abs(img.shape[1] - (0.75 + 0.04) * per_m) < 2 and abs(img.shape[0] - (1.05 + 0.04) * per_m) < 2
    corners, ids, _, _ = cv2.aruco.CharucoDetector(load_board("calib/boards/a0_5x7.yaml").board()).detectBoard(img)
    assert ids is not None and len(ids) == 4 * 6  # every inner corner of 5 x 7 squares
