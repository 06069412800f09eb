"""Joint registration of the rig (pose graph), its error estimate, refused inputs, and vbm-calibrate --method
posegraph. Quarter-size, 8-frame simulated views: fast, and harder than the full-size rig."""

import json
import re

import numpy as np
import pytest

from vbm.calib.calibfile import load_calib, save_calib
from vbm.calib.cli import calib_cameras, camera_table, error_summary
from vbm.calib.icp import pose_error, refine_extrinsics
from vbm.calib.posegraph import CalibrationError, axis_errors, refine_posegraph
from vbm.common.config import ICPParams, PoseGraphParams
from vbm.mapping.average import AveragedView
from vbm.mapping.fusion import pixel_rays
from vbm.sim.rig.mapper import simulate_views
from vbm.sim.rig.render import RigConfig


@pytest.fixture(scope="module")
def small_sim(world):
    return simulate_views(5, n_frames=8, rig_cfg=RigConfig(width=320, height=240), world=world)


@pytest.fixture(scope="module")
def start(small_sim):
    return small_sim.rig.mocap_poses(0.05, 3.0, seed=1)  # 5 cm / 3 deg per camera, as in test_calib_icp


@pytest.fixture(scope="module")
def graph_result(small_sim, start):
    return refine_posegraph(small_sim.views, start)


def _errors(ext, truth):
    e = [pose_error(ext[c], truth[c]) for c in truth]
    return np.array([x[0] for x in e]), np.array([x[1] for x in e])


def test_posegraph_beats_one_camera_at_a_time_icp_on_the_same_views(small_sim, start, graph_result):
    truth = small_sim.rig.true_poses
    icp = refine_extrinsics(small_sim.views, start, params=ICPParams(method="open3d", rounds=6))
    ti, ri = _errors(icp.extrinsics, truth)
    tp, rp = _errors(graph_result.extrinsics, truth)
    # measured on these views: ICP 14.2 / 8.7 cm (max / mean), 3.5 deg; pose graph 9.5 / 5.1 cm, 1.0 deg
    assert tp.max() < 0.85 * ti.max() and tp.mean() < 0.8 * ti.mean(), (tp, ti)
    assert rp.max() < 2.0 and rp.max() < ri.max(), (rp, ri)
    res = graph_result
    assert res.method == "posegraph" and res.quality["pair_edges"] >= len(truth)  # at least a ring of pairs
    for c in truth:
        r = res.cameras[c]
        assert r.cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(r.cov) > 0)
        assert r.sigma_t_m.shape == (3,) and r.sigma_r_deg.shape == (3,)
        # the floor pins height, roll and pitch; the room's few boxes pin x and y less well
        assert r.sigma_t_m[2] < 0.5 * min(r.sigma_t_m[:2])
        assert r.quality["inlier_rmse_mm"] > 0 and r.quality["pairs"] >= 1
        # the world node is the reference: cameras stay near the floor's z = 0 gauge
        assert abs(r.T[2, 3] - truth[c][2, 3]) < 0.03


def test_the_stated_bounds_hold_the_true_error(small_sim, graph_result):
    # per camera and axis, |error| / sigma: 2-sigma coverage 0.90 and largest 2.8 on these views (quarter
    # size, 8 frames: harder than the full-size rig the factors were fitted on, python -m vbm.sim.bench.calib)
    z = []
    for c, r in graph_result.cameras.items():
        e = axis_errors(r.T, small_sim.rig.true_poses[c])
        z.append(np.abs(e) / np.sqrt(np.diag(r.cov)))
    z = np.array(z)
    assert (z <= 2).mean() >= 0.85 and z.max() <= 3.5, np.round(z, 1)


BOXES = (  # (centre x, centre y, length, width, height, yaw deg): a few boxes at odd angles
    (0.5, 0.3, 0.6, 0.4, 0.5, 20.0),
    (-0.8, -0.4, 0.4, 0.4, 0.8, -35.0),
    (0.2, -1.15, 1.0, 0.3, 0.4, 10.0),
    (-0.7, 0.9, 0.4, 0.6, 0.6, 55.0),
)


def _render(rig, boxes=(), noise=0.002, seed=0):
    """Each camera of ``rig`` seeing the floor (z = 0) and the ``boxes`` (ray casting), with a little
    Gaussian depth noise."""
    rng = np.random.default_rng(seed)
    views = []
    for cam_id, T in rig.true_poses.items():
        intr = rig.intrinsics
        rays = pixel_rays(intr).reshape(-1, 3).astype(np.float64)  # camera frame, z = 1: t is the depth
        d = rays @ T[:3, :3].T
        o = T[:3, 3]
        t = np.where(d[:, 2] < -1e-9, -o[2] / np.minimum(d[:, 2], -1e-9), np.inf)
        for cx, cy, lx, ly, h, yaw in boxes:
            c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
            R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> box frame
            ob, db = R @ (o - [cx, cy, 0.0]), d @ R.T
            lo, hi = np.array([-lx / 2, -ly / 2, 0.0]), np.array([lx / 2, ly / 2, h])
            with np.errstate(divide="ignore", invalid="ignore"):
                a, b = (lo - ob) / db, (hi - ob) / db
            near = np.nanmax(np.minimum(a, b), axis=1)
            far = np.nanmin(np.maximum(a, b), axis=1)
            t = np.where((near <= far) & (near > 0) & (near < t), near, t)
        ok = np.isfinite(t) & (t < 8.0)
        depth = np.where(ok, t + rng.normal(0, noise, t.shape), 0.0).reshape(intr.height, intr.width)
        depth = depth.astype(np.float32)
        zeros = np.zeros(depth.shape, np.int32)
        views.append(
            AveragedView(cam_id, intr, depth, np.zeros((*depth.shape, 3), np.uint8), zeros + 8, zeros * 0.0, 8)
        )
    return views


def test_a_floor_only_room_leaves_x_y_and_yaw_unconstrained_and_says_so(small_sim, start):
    rig = small_sim.rig
    # independent Gaussian depth noise here: the simulator's correlation factor (fitted on its systematic
    # errors, see vbm.sim.bench.calib) would hide the contrast this test is about
    p = PoseGraphParams(init_rounds=2, info_corr=20.0)
    floor = refine_posegraph(_render(rig), start, params=p)
    boxes = refine_posegraph(_render(rig, BOXES), start, params=p)
    for c in rig.ids:
        f, b = floor.cameras[c], boxes.cameras[c]
        sx, sy, sz = f.sigma_t_m
        # bare floor: x and y no better than the prior (5 cm RMS: 2.9 cm per axis), z pinned to millimetres
        assert min(sx, sy) > 0.025 and sz < 0.005, (c, f.sigma_t_m)
        assert f.sigma_r_deg[2] > 1.5 and max(f.sigma_r_deg[:2]) < 0.1, (c, f.sigma_r_deg)
        assert any(
            w.startswith(f"{c}: translation along") and "unconstrained by this scene" in w for w in floor.warnings
        )
        assert any(w.startswith(f"{c}: rotation yaw unconstrained by this scene") for w in floor.warnings)
        assert not f.quality["constrained"]
        # with boxes: x and y relative to the rig pinned (millimetres), only the common offset of the mocap left
        rel_f = f.quality["relative_sigma_translation_cm"]
        rel_b = b.quality["relative_sigma_translation_cm"]
        assert max(rel_b["x"], rel_b["y"]) < 0.35 * min(rel_f["x"], rel_f["y"]), (c, rel_b, rel_f)
        assert b.quality["constrained"], boxes.warnings
    assert not floor.quality["constrained"] and boxes.quality["constrained"]
    # with boxes the cameras agree with each other to millimetres; what is left is where the mocap puts the
    # rig as a whole (its mean error: no camera-to-camera registration observes it)
    err = error_summary(boxes.extrinsics, rig.true_poses)
    assert err["relative_translation_error_m"]["max"] < 0.01 and err["relative_rotation_error_deg"]["max"] < 0.2, err
    assert not any("unconstrained" in w for w in boxes.warnings), boxes.warnings


def test_one_camera_or_no_depth_is_refused(small_sim, start, tmp_path):
    with pytest.raises(CalibrationError, match="at least two cameras"):
        refine_posegraph(small_sim.views[:1], start)
    blank = small_sim.views[1]
    empty = AveragedView(blank.camera_id, blank.intrinsics, np.zeros_like(blank.depth), blank.rgb, blank.count,
                         blank.std, blank.n_frames)  # fmt: skip
    with pytest.raises(CalibrationError, match="got 1 usable"):
        refine_posegraph([small_sim.views[0], empty], start)


def test_views_without_enough_depth_are_left_out_by_name(small_sim):
    from vbm.calib.refine import screen_views

    v0, v1, v2 = small_sim.views[:3]
    sparse = np.zeros_like(v2.depth)
    sparse[:5, :5] = 2.0  # 25 valid pixels of 76800
    few = AveragedView(v2.camera_id, v2.intrinsics, sparse, v2.rgb, v2.count, v2.std, v2.n_frames)
    msgs: list[str] = []
    keep = screen_views([v0, v1, few], {v.camera_id: np.eye(4) for v in (v0, v1, few)}, msgs)
    assert [v.camera_id for v in keep] == ["cam0", "cam1"]
    assert len(msgs) == 1 and msgs[0].startswith("camera cam2: only 25 valid depth pixels") and "left out" in msgs[0]
    msgs = []
    with pytest.raises(CalibrationError, match=r"at least two cameras .* got 1 \(cam0\)"):
        screen_views([v0, few, v1], {"cam0": np.eye(4), "cam2": np.eye(4)}, msgs)
    assert any("no initial pose for camera cam1" in m for m in msgs)


def test_vbm_calibrate_refuses_a_single_camera(small_sim, tmp_path):
    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.common import registry
    from vbm.sim.rig.mapper import SimViews

    one = SimViews(small_sim.scene, small_sim.rig, small_sim.views[:1], None, dict(small_sim.time_s))
    registry.register("calib_source", "one-camera", lambda seed, frames, **options: one)
    try:
        for method in ("posegraph", "open3d"):
            r = CliRunner().invoke(
                app, ["--source", "one-camera", "--method", method, "--out", str(tmp_path / "c.yaml")]
            )
            assert r.exit_code == 2, r.output
            lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
            assert len(lines) == 1 and "at least two cameras" in lines[0] and "got 1 (cam0)" in lines[0], r.output
            assert "Traceback" not in r.output and "nan" not in r.output.lower()
            assert not (tmp_path / "c.yaml").exists()
    finally:
        registry.unregister("calib_source", "one-camera")


def test_a_camera_that_disagrees_with_the_rig_is_flagged(small_sim, start, graph_result):
    """Each camera's quality states how many of its points lie on the other cameras' (``agreement``); under
    ``calib.posegraph.min_agreement`` it is flagged (``agrees: false``, not constrained, a warning naming it) and
    :func:`vbm.calib.calibfile.disagreeing` names it, for the map and the alignment to leave out."""
    from vbm.calib.calibfile import disagreeing

    q = {c: r.quality for c, r in graph_result.cameras.items()}
    assert all(b["agrees"] for b in q.values()) and disagreeing(q) == []
    worst = min(q, key=lambda c: q[c]["agreement"])
    second = sorted(b["agreement"] for b in q.values())[1]
    strict = PoseGraphParams(min_agreement=(q[worst]["agreement"] + second) / 2, agreement_ratio=1.0)
    res = refine_posegraph(small_sim.views, start, params=strict)
    q2 = {c: r.quality for c, r in res.cameras.items()}
    assert disagreeing(q2) == [worst] and q2[worst]["constrained"] is False
    (w,) = [w for w in res.warnings if "min_agreement" in w]
    assert w.startswith(f"{worst}: only ") and "left out of the map and the alignment" in w
    (line,) = [x for x in camera_table(res, start) if x.startswith(worst)]
    assert f"{100 * q2[worst]['agreement']:.1f}%  DISAGREES with the rig" in line
    # the same agreement, missing no more often than 50 times the rig's median camera: not flagged
    res = refine_posegraph(small_sim.views, start, params=strict.model_copy(update={"agreement_ratio": 50.0}))
    assert disagreeing({c: r.quality for c, r in res.cameras.items()}) == []


def test_the_quality_block_round_trips_through_the_calib_file(tmp_path, small_sim, graph_result):
    path = tmp_path / "calib.yaml"
    save_calib(path, calib_cameras(graph_result, small_sim.rig.intrinsics), source="posegraph")
    cams = load_calib(path, known_ids=small_sim.rig.ids)
    for c, r in graph_result.cameras.items():
        q = cams[c].extra["quality"]
        assert q == json.loads(json.dumps(r.quality))  # plain numbers, same values
        assert set(q["sigma_translation_cm"]) == {"x", "y", "z"} and set(q["sigma_rotation_deg"]) == {
            "roll",
            "pitch",
            "yaw",
        }
        assert np.allclose(cams[c].T_world_camera, r.T, atol=1e-9)


def test_vbm_calibrate_posegraph_end_to_end(tmp_path, small_sim):
    from typer.testing import CliRunner

    from vbm.calib.cli import app
    from vbm.common import registry

    registry.register("calib_source", "sim-small", lambda seed, frames, **options: small_sim)
    try:
        out, js = tmp_path / "calib.yaml", tmp_path / "calib.json"
        r = CliRunner().invoke(
            app,
            ["--source", "sim-small", "--seed", "1", "--method", "posegraph", "--rounds", "3", "--prior-sigma",
             "0.05,3", "--out", str(out), "--json", str(js)],
        )  # fmt: skip
        assert r.exit_code == 0, r.output
        assert "1-sigma x/y/z cm" in r.output and "inlier RMSE" in r.output
        table = [ln for ln in r.output.splitlines() if re.match(r"\s*cam\d", ln)]
        assert len(table) == 8 and all(" cm " in ln for ln in table)
        cams = load_calib(out, known_ids=small_sim.rig.ids)
        assert all("quality" in k.extra for k in cams.values())
        d = json.loads(js.read_text())
        assert d["method"] == "posegraph" and d["prior_sigma"] == [0.05, 3.0]
        assert set(d["quality"]["cameras"]) == set(small_sim.rig.ids)
        # quarter-size views: the rotations get fixed, translations on average (single cameras can get worse)
        assert d["translation_error_m"]["mean"] < d["initial"]["translation_error_m"]["mean"]
        assert d["rotation_error_deg"]["max"] < 0.5 * d["initial"]["rotation_error_deg"]["max"]
        r = CliRunner().invoke(app, ["--source", "sim-small", "--method", "icp"])
        assert r.exit_code == 2 and "posegraph" in r.output
        r = CliRunner().invoke(app, ["--source", "sim-small", "--method", "posegraph", "--prior-sigma", "5"])
        assert r.exit_code == 2 and "--prior-sigma" in r.output
    finally:
        registry.unregister("calib_source", "sim-small")
