"""Saved ortho maps: save/load round trip (detail crop included), bad files, ``vbm-replay --export-map``, and
``vbm-run --map file:ORTHO.npz`` against a simulated robot in the mapped room."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vbm.common import registry
from vbm.common.config import load_config
from vbm.common.workspace import DEFAULT_WORKSPACE, Workspace
from vbm.logs.replay import compare, plan_inputs, read_recording, recorded_tree, same_map
from vbm.mapping.orthomap import OrthoMap
from vbm.mapping.saved import FileMapSource, SavedMapError, load_ortho, load_saved, save_ortho, source_name
from vbm.mapping.source import MapSource
from vbm.policy.planner import PlanInputs

DATA = Path(__file__).parent / "data"
SEED0 = DATA / "ortho_seed0.npz"
DEMO = DATA / "demo_3f4c638.mcap"


@pytest.fixture(scope="module")
def demo():
    return read_recording(DEMO)


def _one_line_error(res, *needles):
    """Exit 2 with one ``error: ...`` line holding every needle, no traceback (a run still says where it wrote
    its JSON)."""
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert res.exit_code == 2 and "Traceback" not in res.output and len(errors) == 1, res.output
    for n in needles:
        assert n in errors[0], errors[0]


def test_save_and_load_round_trip_with_detail_crop(tmp_path, demo):
    om = plan_inputs(demo, 2).ortho
    assert om.detail is not None and om.detail.workspace.pixel == 0.005
    path = save_ortho(tmp_path / "m.npz", om, robot_pose=(0.5, -1.0, 0.25))
    back, pose = load_saved(path)
    assert same_map(back, om) and back.detail.workspace == om.detail.workspace and pose == (0.5, -1.0, 0.25)
    assert back.height.dtype == np.float32 and back.known.dtype == bool and back.rgb.dtype == np.uint8
    with np.load(path, allow_pickle=False) as f:  # plain arrays, no pickles
        assert {"rgb", "height", "known", "workspace", "detail_rgb", "detail_workspace", "robot_pose"} <= set(f.files)
    # a map without crop, on another grid, with unknown cells; no suffix is added to the name
    ws = Workspace(x_min=-1.2, x_max=1.2, y_min=-0.6, y_max=0.6, pixel=0.05)
    rng = np.random.default_rng(0)
    small = OrthoMap(
        rng.integers(0, 255, (*ws.shape, 3), dtype=np.uint8),
        rng.random(ws.shape, dtype=np.float32),
        rng.random(ws.shape) > 0.3,
        ws,
    )
    back = load_ortho(save_ortho(tmp_path / "plain", small))
    assert (tmp_path / "plain").exists() and same_map(back, small) and back.detail is None
    assert load_saved(tmp_path / "plain")[1] is None and back.sigma_m is None
    # a camera map's stated 1-sigma travels with it (the planner's clearance follows it)
    small.sigma_m = 0.012
    assert load_ortho(save_ortho(tmp_path / "sig.npz", small)).sigma_m == 0.012


def test_the_seed0_file_loads_on_the_default_grid_and_saves_in_the_same_format(tmp_path):
    om, pose = load_saved(SEED0)
    m = np.load(SEED0)
    assert om.workspace == DEFAULT_WORKSPACE and om.detail is None and pose == tuple(m["robot_pose"])
    assert np.array_equal(om.rgb, m["rgb"]) and np.array_equal(om.height, m["height"])
    again = np.load(save_ortho(tmp_path / "s.npz", om, pose))
    for k in m.files:  # the old file's arrays, same shapes, dtypes and values
        assert again[k].dtype == m[k].dtype and np.array_equal(again[k], m[k]), k


def _save_arrays(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "case, needle",
    [
        ("missing", "no such file"),
        ("folder", "not a regular file"),
        ("text", "not an npz archive"),
        ("npy", "single .npy array"),
        ("no_height", "no 'height' array"),
        ("rgb_float", "rgb has dtype float32"),
        ("bad_shape", "height must be (160, 160)"),
        ("half_detail", "a detail crop needs all of"),
        ("bad_workspace", "bad workspace"),
        ("nan", "NaN"),
        ("pickle", "pickles"),
        ("truncated", "not a readable npz archive"),
        ("sigma_text", "sigma_m must be one float"),
        ("sigma_negative", "sigma_m must be a finite 1-sigma"),
    ],
)
def test_a_bad_file_is_one_line_naming_it(tmp_path, case, needle):
    m = dict(np.load(SEED0))
    p = tmp_path / f"{case}.npz"
    if case == "folder":
        p.mkdir()
    elif case == "text":
        p.write_text("not a map\n")
    elif case == "npy":
        np.save(open(p, "wb"), m["height"])
    elif case == "no_height":
        _save_arrays(p, rgb=m["rgb"], known=m["known"])
    elif case == "rgb_float":
        _save_arrays(p, **{**m, "rgb": m["rgb"].astype(np.float32)})
    elif case == "bad_shape":
        _save_arrays(p, **{**m, "height": m["height"][:100]})
    elif case == "half_detail":
        _save_arrays(p, **m, detail_rgb=m["rgb"][:10, :10])
    elif case == "bad_workspace":
        _save_arrays(p, **m, workspace=np.array('{"x_min": 3}'))
    elif case == "nan":
        _save_arrays(p, **{**m, "height": np.full((160, 160), np.nan, np.float32)})
    elif case == "pickle":
        _save_arrays(p, **m, extra=np.array([{"a": 1}], dtype=object))
    elif case == "truncated":
        p.write_bytes(SEED0.read_bytes()[:2000])
    elif case == "sigma_text":
        _save_arrays(p, **m, sigma_m=np.array("1 cm"))
    elif case == "sigma_negative":
        _save_arrays(p, **m, sigma_m=np.array(-0.01))
    with pytest.raises(SavedMapError) as exc:
        load_ortho(p)
    text = str(exc.value)
    assert needle in text and str(p) in text and "\n" not in text, text


def test_the_file_map_source_and_its_name(tmp_path):
    assert source_name("file:a/b.npz") == "file" and source_name("sim-ortho") == "sim-ortho"
    assert "file" in registry.names("map_source")
    cfg = load_config(None, {"run.map_source": f"file:{SEED0}"})
    src = registry.make("map_source", source_name(cfg.run.map_source), cfg.workspace, cfg)
    assert isinstance(src, FileMapSource) and isinstance(src, MapSource) and src.name == "file"
    a, b = src.capture(), src.capture()
    assert a.ortho is b.ortho and set(a.timings) == {"map"} and a.source == src.label and str(SEED0) in src.label
    src.close()
    # the key in a config file, and --dump-config reading it back
    from vbm.execution.run_cli import app

    f = tmp_path / "c.yaml"
    f.write_text(f"run:\n  map_source: file:{SEED0}\n")
    res = CliRunner().invoke(app, ["--config", str(f), "--dump-config"])
    assert res.exit_code == 0 and f"file:{SEED0}" in res.output
    g = tmp_path / "d.yaml"
    g.write_text(res.output)
    assert load_config(g).run.map_source == f"file:{SEED0}"
    with pytest.raises(SavedMapError, match="file:PATH"):
        FileMapSource(DEFAULT_WORKSPACE, load_config(None, {"run.map_source": "file:"}))


def test_vbm_run_refuses_a_bad_file_map_in_one_line(tmp_path):
    from vbm.execution.run_cli import app

    other = Workspace(x_min=-1.2, x_max=1.2, y_min=-1.2, y_max=1.2)
    om = load_ortho(SEED0)
    small = OrthoMap(om.rgb[40:120, 40:120], om.height[40:120, 40:120], om.known[40:120, 40:120], other)
    save_ortho(tmp_path / "small.npz", small)
    (tmp_path / "bad.npz").write_text("x")
    ext = ["--robot", "external", "--episodes", "1", "--planner", "nbs-map"]  # nbs-map: no model to load first
    for spec, needles in [
        (f"file:{tmp_path / 'none.npz'}", ("none.npz: no such file",)),
        (f"file:{tmp_path / 'bad.npz'}", ("bad.npz: not an npz archive",)),
        (f"file:{tmp_path / 'small.npz'}", ("the map's workspace (x [-1.2, 1.2]", "is not the run's")),
        ("file", ("file:PATH",)),
    ]:
        out = tmp_path / "r.json"
        res = CliRunner().invoke(app, [*ext, "--map", spec, "--json", str(out)])
        _one_line_error(res, *needles)
        assert json.loads(out.read_text())["n_episodes"] == 0
    # one fixed room cannot follow the simulator's rooms: the embedded demo says so
    res = CliRunner().invoke(app, ["--map", f"file:{SEED0}", "--episodes", "1"])
    _one_line_error(res, "is one fixed room", "--robot external --world none")


def test_export_map_writes_every_decision_and_the_maps_plan_the_same(tmp_path, demo):
    """``vbm-replay --export-map``: one file per decision, bit for bit the recorded map; the recorded planner
    on the loaded map and pose gives the recorded decision exactly."""
    from vbm.logs.replay_cli import app

    out, rep = tmp_path / "maps", tmp_path / "export.json"
    res = CliRunner().invoke(app, [str(DEMO), "--export-map", str(out), "--json", str(rep)])
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"ortho_e{ep:03d}.npz" for ep in sorted(demo.decisions)]
    assert f"wrote {out / 'ortho_e003.npz'}" in res.output and "5 maps written" in res.output
    data = json.loads(rep.read_text())
    assert [m["episode"] for m in data["maps"]] == sorted(demo.decisions) and data["skipped"] == []
    assert data["maps"][3]["path"] == str(out / "ortho_e003.npz") and data["maps"][3]["detail"] == [48, 48]
    for ep in demo.decisions:
        om, pose = load_saved(out / f"ortho_e{ep:03d}.npz")
        inp = plan_inputs(demo, ep)
        assert same_map(om, inp.ortho) and pose == inp.robot_pose
    d = demo.inputs[1]
    planner = registry.make("planner", d["planner"], Workspace(**d["workspace"]), recorded_tree(demo))
    om, pose = load_saved(out / "ortho_e001.npz")
    plan = planner.plan(PlanInputs(om, pose, None), int(d["n_candidates"]))
    assert compare(demo.decisions[1], plan.decision()) == []
    # bad uses: a file as the folder, with --check, a non-recording
    res = CliRunner().invoke(app, [str(DEMO), "--export-map", str(rep)])
    _one_line_error(res, "is a file, not a folder")
    res = CliRunner().invoke(app, [str(DEMO), "--export-map", str(out), "--check"])
    _one_line_error(res, "--check applies to a replay")
    res = CliRunner().invoke(app, [str(SEED0), "--export-map", str(out)])
    _one_line_error(res, "not an MCAP file")


def test_vbm_run_plans_on_a_saved_map_with_a_robot_in_that_room(tmp_path):
    """``vbm-run --robot external --map file:tests/data/ortho_seed0.npz``: the simulated robot holds the room of
    seed 0 (the room the file shows) and is reset by nobody; the run plans on the file, the robot reaches the
    goal and grasps; the recording replays exactly."""
    from vbm.execution.run_cli import app
    from vbm.execution.zconfig import loopback_settings, open_session
    from vbm.logs.replay_cli import app as replay_app
    from vbm.sim.robot.server import SimRobotServer
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.scene import sample_scene

    s = loopback_settings()
    rs = open_session(s, "robot")  # connects (with retries) once vbm-run listens
    robot = SimRobotServer(rs, s.keys)
    robot.load(sample_scene(SceneConfig(), 0))
    robot.start()
    try:
        out, mcap = tmp_path / "r.json", tmp_path / "r.mcap"
        args = ["--robot", "external", "--endpoint", s.endpoint, "--map", f"file:{SEED0}", "--episodes", "1"]
        res = CliRunner().invoke(app, [*args, "--json", str(out), "--record", str(mcap)])
        assert res.exit_code == 0, res.output
        assert f"map: file ({SEED0})" in res.output and "world: none" in res.output
        data = json.loads(out.read_text())
        ep = data["episodes"][0]
        assert data["n_episodes"] == 1 and ep["outcome"] == "succeeded", ep
        assert ep["start"] == list(np.load(SEED0)["robot_pose"]) and ep["seed"] is None
    finally:
        robot.stop()
        rs.close()
    res = CliRunner().invoke(replay_app, [str(mcap), "--check"])
    assert res.exit_code == 0 and "1/1 decisions reproduced" in res.output, res.output
