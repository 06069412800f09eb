"""The shipped stage-1 checkpoint: loads offline with plain torch, predicts world poses, is equivariant."""

import math
import subprocess
import sys

import numpy as np
import torch

from vbm.common.config import PolicySettings
from vbm.common.workspace import DEFAULT_WORKSPACE
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.model import SHIPPED, Stage1Policy, forward_full


def test_shipped_checkpoint_is_small_and_loads_without_e2cnn():
    assert SHIPPED.exists(), f"{SHIPPED} missing"
    assert SHIPPED.stat().st_size < 5e6
    code = (
        "import sys; from vbm.policy.model import Stage1Policy; p = Stage1Policy.load();"
        "assert p.cfg.arch == 'equivariant' and 'e2cnn' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_shipped_model_predicts_and_is_equivariant():
    pol = Stage1Policy.load()
    ws = DEFAULT_WORKSPACE
    rgb = np.full((*ws.shape, 3), 200, np.uint8)
    rgb[60:90, 50:110] = (150, 100, 60)  # a table-coloured block
    height = np.zeros(ws.shape, np.float32)
    height[60:90, 50:110] = 0.6
    rgb[72:75, 70:73] = (30, 200, 30)  # the cube
    height[72:75, 70:73] = 0.675
    robot = np.array([-1.2, -1.0, 0.3])
    prob = pol.predict(OrthoMap(rgb, height), robot)
    assert prob.shape == (ws.n_rot, *ws.shape) and 0 <= prob.min() <= prob.max() <= 1
    poses, scores = pol.propose(OrthoMap(rgb, height), robot, threshold=float(prob.max()) - 1e-6)
    assert len(poses) >= 1 and ws.contains_xy(poses[:, :2]).all()
    # rotating the room by 90 deg CCW rotates the maps and moves channel k to k + 2
    scene = torch.from_numpy(np.concatenate([rgb.transpose(2, 0, 1) / 255.0 - 0.5, height[None] / ws.z_max]))
    scene = scene.float()[None]
    r = torch.tensor([robot], dtype=torch.float32)
    r90 = torch.tensor([[-robot[1], robot[0], robot[2] + math.pi / 2]], dtype=torch.float32)
    with torch.no_grad():
        a = forward_full(pol.model, scene, r, pol.cfg)
        b = forward_full(pol.model, torch.rot90(scene, 1, dims=(-2, -1)), r90, pol.cfg)
    expect = torch.rot90(torch.roll(a, 2, dims=1), 1, dims=(-2, -1))
    assert (b - expect).abs().max() < 1e-3 * max(1.0, float(a.abs().max()))


def test_no_pose_is_proposed_whose_footprint_the_map_shows_blocked(world):
    """The policy's own map check: a pose stage 1 likes is dropped once the map shows an obstacle under its
    footprint; with every pose blocked the answer is "no feasible pose" with the reason."""
    from vbm.policy.plan import Policy
    from vbm.policy.robot import clear_poses_fitted, map_occupancy, self_mask
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    ws = DEFAULT_WORKSPACE
    scene = sample_scene(SceneConfig(), 3)
    world.load(scene)
    om = render_ortho(world, ws)
    robot = np.array(scene.robot)
    stage1 = Stage1Policy.load()
    on, off = (
        Policy(stage1=stage1, selector="hybrid"),
        Policy(stage1=stage1, selector="hybrid", settings=PolicySettings(check_footprint=False)),
    )
    first = off.plan(om, robot)
    assert first.chosen is not None
    # a box appears where that pose's base would stand
    v, u = (int(i) for i in ws.world_to_pix(np.array(first.chosen[:2])))
    near = np.abs(np.arange(ws.shape[0])[:, None] - v) + np.abs(np.arange(ws.shape[1])[None] - u) < 6
    blocked = OrthoMap(om.rgb, np.where(near, np.float32(0.5), om.height), om.known, ws)
    d = on.plan(blocked, robot)
    assert d.chosen is not None and d.chosen != first.chosen
    assert clear_poses_fitted(map_occupancy(blocked, robot), ws, hidden=self_mask(robot, ws))[
        d.chosen_kvu
    ]  # clear on the map
    # every floor cell becomes unknown (a camera saw nothing there): nothing is proposed, and it says why
    blind = OrthoMap(om.rgb, om.height, om.height > 0.3, ws)
    d = on.plan(blind, robot)
    assert d.chosen is None and d.reason.startswith("no feasible pose"), d.reason
    gnn_off = Policy(stage1=stage1, selector="gnn", settings=PolicySettings(check_footprint=False))
    assert gnn_off.plan(blind, robot).chosen is not None  # without the check the GNN would have proposed one
    assert Policy(stage1=stage1, selector="gnn").plan(blind, robot).chosen is None


def test_footprint_benchmark_command_runs_and_writes_json(tmp_path):
    import json

    from typer.testing import CliRunner

    from vbm.sim.bench.footprint import app

    out = tmp_path / "fp.json"
    res = CliRunner().invoke(app, ["--feasible", "2", "--infeasible", "1", "--quiet", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["infeasible_scenes"] == 1 and len(d["rows"]) == 6 and "vbm footprint+reach" in res.output


def test_the_planner_proposes_only_poses_from_which_the_arm_reaches_the_object_it_sees(world):
    """``Policy(check_reach=True)`` (the default): every pose left after the check reaches the green cube found
    on the map with the shipped IRM; a map that shows the cube elsewhere moves or empties the choice; a map
    with no green object keeps stage 1's poses and the decision's note says the reach was not checked."""
    from vbm.common.geometry import world_to_body
    from vbm.common.workspace import DEFAULT_WORKSPACE
    from vbm.policy.irm import snap_irm
    from vbm.policy.model import Stage1Policy
    from vbm.policy.nbs_map import find_cube
    from vbm.policy.plan import Policy
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    ws = DEFAULT_WORKSPACE
    scene = sample_scene(SceneConfig(), 5)
    world.load(scene)
    om = render_ortho(world, ws)
    robot = np.array(scene.robot)
    stage1 = Stage1Policy.load()
    pol = Policy(stage1=stage1, selector="hybrid")
    d = pol.plan(om, robot)
    assert d.chosen is not None and d.note is None
    xy, top, _ = find_cube(om)
    irm = snap_irm(top - 0.075 / 2)
    assert irm.lookup(world_to_body(np.asarray(d.candidates), xy)).all()
    # the same room, but the green cells painted 1.5 m away on the floor: nothing stage 1 proposes reaches there
    c = om.rgb.astype(int)
    green = (c[..., 1] > 120) & (c[..., 1] > c[..., 0] + 60) & (c[..., 1] > c[..., 2] + 60) & (om.height > 0.2)
    vv, uu = np.nonzero(green)
    rgb, height = om.rgb.copy(), om.height.copy()
    rgb[green], height[green] = om.rgb[0, 0], 0.0
    offsets = [np.array(xy) + 1.5 * np.array(o) for o in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    far = max((o for o in offsets if np.abs(o).max() < 2.1), key=lambda o: np.hypot(*(o - robot[:2])))
    fv, fu = (int(i) for i in ws.world_to_pix(far))
    rgb[vv - vv.min() + fv, uu - uu.min() + fu] = om.rgb[vv[0], uu[0]]
    height[vv - vv.min() + fv, uu - uu.min() + fu] = top
    moved = OrthoMap(rgb, height, om.known, ws)
    got = pol.plan(moved, robot)
    fxy, _, _ = find_cube(moved)
    if got.chosen is None:
        assert "reach of the object" in got.reason, got.reason
    else:
        assert irm.lookup(world_to_body(np.asarray(got.candidates), fxy)).all()
    # no green object at all: stage 1's poses stay, and the decision says why the reach was not checked
    plain = OrthoMap(np.where(green[..., None], om.rgb[0, 0], om.rgb).astype(np.uint8), om.height, om.known, ws)
    nd = pol.plan(plain, robot)
    assert nd.note is not None and nd.note.startswith("reach not checked: no green object"), nd.note


def _plan_in_child(pol, om, robot, q):
    q.put(pol.plan(om, robot).chosen)


def test_the_planner_works_in_a_forked_child():
    """The planner makes its costmap on a worker thread; a forked child (which inherits the pool but not its
    thread) makes its own pool and gives the same decision."""
    import multiprocessing as mp
    from pathlib import Path

    from vbm.policy.plan import Policy

    m = np.load(Path(__file__).parent / "data" / "ortho_seed0.npz")
    om, robot = OrthoMap(m["rgb"], m["height"], m["known"]), tuple(m["robot_pose"])
    pol = Policy(selector="hybrid")
    here = pol.plan(om, robot).chosen
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_plan_in_child, args=(pol, om, robot, q))
    p.start()
    p.join(60)
    assert p.exitcode == 0 and q.get(timeout=5) == here


def test_checks_study_command_runs_and_writes_json(tmp_path):
    import json

    from typer.testing import CliRunner

    from vbm.sim.studies.checks import RULES
    from vbm.sim.studies.cli import app

    out = tmp_path / "c.json"
    res = CliRunner().invoke(app, ["checks", "--scenes", "2", "--seed", "20000", "--quiet", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["scenes_used"] == 2 and len(d["rows"]) == len(RULES) and "bound" in res.output
    assert all(0 <= r["success_rate"] <= r["in_a_valid_rate"] <= 1 for r in d["rows"])
