import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.policy.candidates import BLOCK, refine, select_candidates
from vbm.sim.studies.evaluate import MARGIN_LEVELS_MM, success_margin_mm
from vbm.sim.world.config import SceneConfig
from vbm.sim.world.oracle import a_valid
from vbm.sim.world.scene import sample_scene


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from vbm.sim.datagen.scenes import generate

    out = tmp_path_factory.mktemp("s2data")
    generate(out, scenes=6, seed=300, cfg=SceneConfig(), workers=1, shard_size=3, progress=False)
    return out


def test_candidates_thinning_and_refine():
    sc = sample_scene(SceneConfig(), 4)
    mask = a_valid(sc)
    c = select_candidates(mask.astype(np.float32), WS, max_candidates=30)
    assert 0 < len(c) <= 30
    assert len({tuple(b) for b in c.block}) == len(c)  # one per block
    assert mask[tuple(c.kvu.T)].all()
    for i in range(len(c)):
        k, v, u = refine(c, i, np.array(sc.robot[:2]))
        assert mask[k, v, u] and (v // BLOCK, u // BLOCK) == tuple(c.block[i])
    with pytest.raises(ValueError, match="stage-1 map"):
        select_candidates(np.zeros((8, 10, 10)))
    assert len(select_candidates(np.zeros((8, 160, 160)))) == 0


def test_hybrid_matches_nbs_on_true_candidates(world):
    from vbm.policy.hybrid import select_hybrid
    from vbm.policy.robot import map_occupancy, own_cells
    from vbm.sim.world.navigation import cost_to_all
    from vbm.sim.world.ortho import render_ortho

    for seed in (1, 5, 9):
        sc = sample_scene(SceneConfig(), seed)
        world.load(sc)
        om = render_ortho(world)
        v, u = WS.world_to_pix(np.array(sc.robot[:2]))
        occ = map_occupancy(om, sc.robot, own=own_cells(sc.robot, om.workspace))
        assert om.height[v, u] > 0.3 and not occ[v, u]  # the robot sees itself
        mask = a_valid(sc)
        kvu, _, _ = select_hybrid(mask, om, sc.robot)
        true = cost_to_all(sc)
        kv = np.argwhere(mask)
        nbs = true[kv[:, 1], kv[:, 2]].min()
        assert true[kvu[1], kvu[2]] <= max(1.02 * nbs, nbs + 0.0425)


def test_gnn_is_permutation_equivariant():
    from vbm.policy.gnn import Stage2Net, image_features, node_features

    torch.manual_seed(0)
    net = Stage2Net().eval()
    rng = np.random.default_rng(0)
    poses = np.c_[rng.uniform(-2, 2, (7, 2)), rng.uniform(0, 6, 7)]
    cf, rf = node_features(poses, rng.uniform(0.5, 1, 7).astype(np.float32), (0.1, 0.2, 0.3))
    img = torch.from_numpy(image_features(np.zeros(WS.shape, np.float32), (0.1, 0.2, 0.3)))[None]
    with torch.no_grad():
        a = net(torch.from_numpy(cf), torch.from_numpy(rf), img)
        perm = rng.permutation(7)
        b = net(torch.from_numpy(cf[perm]), torch.from_numpy(rf), img)
        one = net(torch.from_numpy(cf[:1]), torch.from_numpy(rf), img)
    assert a.shape == (7,) and one.shape == (1,)
    torch.testing.assert_close(a[perm], b, atol=1e-5, rtol=1e-5)


def test_advantages():
    from vbm.train.stage2 import EPS, advantage

    assert advantage(1.0, 2.0, "paper") == pytest.approx(np.log1p(EPS))  # never below log(1 + eps)
    assert advantage(2.0, 1.0, "paper") == pytest.approx(np.log(2.0))
    assert advantage(1.0, 2.0, "signed") == pytest.approx(-np.log(2.0))
    assert advantage(-3.0, 0.0, "none") == pytest.approx(-np.log(4.0))
    with pytest.raises(ValueError):
        advantage(0, 0, "bogus")


def test_reinforce_learns_on_a_few_scenes(tiny_data):
    from vbm.sim.datagen.episodes import folder_episodes
    from vbm.train.stage2 import evaluate, train

    torch.set_num_threads(1)
    eps = folder_episodes(tiny_data, 6, "oracle", progress=False)
    assert len(eps) >= 4
    net0, _ = train(eps, 1, seed=0, advantage_kind="signed", progress=False)
    before = evaluate(net0, eps)["success_rate"]
    net, curve = train(eps, 600, seed=0, advantage_kind="signed", lr=1e-3, batch=4, progress=False)
    after = evaluate(net, eps)["success_rate"]
    assert len(curve) == 600 and after > before, (before, after)


def test_cli_train_and_plan_end_to_end(tiny_data, tmp_path):
    from vbm.sim.datagen.train_cli import app as train_app
    from vbm.sim.studies.cli import app as eval_app

    ck = tmp_path / "s2.pt"
    res = CliRunner().invoke(
        train_app,
        [
            "stage2",
            "--data",
            str(tiny_data),
            "--out",
            str(ck),
            "--interactions",
            "20",
            "--scenes",
            "4",
            "--val",
            "2",
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    out, png = tmp_path / "p.json", tmp_path / "p.png"
    res = CliRunner().invoke(
        eval_app,
        [
            "plan",
            "--scenes",
            "2",
            "--seed",
            "900",
            "--methods",
            "nbs,vbm,vbm-hybrid",
            "--stage1",
            "oracle",
            "--stage2",
            str(ck),
            "--no-astar",
            "--json",
            str(out),
            "--plot",
            str(png),
            "--quiet",
        ],
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    for m in ("nbs", "vbm", "vbm-hybrid"):
        assert {"planning_time_s", "path_length_m", "success_rate", "executes_rate"} <= set(d[m])
    assert d["vbm-hybrid"]["optimal_rate"] == 1.0 and d["nbs"]["success_rate"] == 1.0
    assert png.stat().st_size > 10_000
    # the best any selector could do on the same poses: the oracle's region holds the optimum
    assert d["vbm-hybrid"]["ceiling"]["region"] == 1.0
    for m in ("vbm", "vbm-hybrid"):
        assert d[m]["ceiling"]["region"] >= d[m]["success_rate"] and 0 <= d[m]["ceiling"]["candidates"] <= 1
    assert "the best any selector could do" in res.output
    assert d["detail"] is True and d["region_threshold"] == 0.1
    # the ablations: maps without their detail crop, stage 1's region at 0.5; a region out of range refused
    abl = ["plan", "--scenes", "1", "--seed", "900", "--methods", "vbm-hybrid", "--stage1", "oracle", "--quiet"]
    res = CliRunner().invoke(eval_app, [*abl, "--no-detail", "--region", "0.5", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["detail"] is False and d["region_threshold"] == 0.5 and d["vbm-hybrid"]["success_rate"] is not None
    assert CliRunner().invoke(eval_app, [*abl, "--region", "0"]).exit_code == 2
    res = CliRunner().invoke(eval_app, ["plan", "--scenes", "1", "--methods", "nbs,foo", "--quiet"])
    assert res.exit_code == 2 and "foo" in res.output


def test_a_gnn_that_sees_the_map_made_cost(tiny_data, tmp_path, world):
    """``vbm-train stage2 --map-cost``: 9 node features (the last: how much longer each candidate's path on the
    map-made costmap is than the shortest one's, in 0.1 m); the planner loads it and gives it those costs; a
    network of another width is refused."""
    import pytest

    from vbm.common.workspace import DEFAULT_WORKSPACE as ws
    from vbm.policy.gnn import Stage2Net, load_checkpoint, node_features
    from vbm.policy.hybrid import cost_map_from_ortho
    from vbm.policy.plan import Policy
    from vbm.sim.datagen.train_cli import app as train_app
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    ck = tmp_path / "s2c.pt"
    args = ["stage2", "--data", str(tiny_data), "--out", str(ck), "--interactions", "20", "--scenes", "4"]
    res = CliRunner().invoke(train_app, [*args, "--val", "2", "--map-cost", "--stage1", "shipped", "--quiet"])
    assert res.exit_code == 0, res.output
    net, meta = load_checkpoint(ck)
    assert net.node_dim == 9 and meta["map_cost"] is True and meta["node_dim"] == 9
    scene = sample_scene(SceneConfig(), 901)
    world.load(scene)
    om = render_ortho(world, ws)
    d = Policy(stage2_path=ck, selector="gnn").plan(om, scene.robot)
    assert d.chosen is not None and np.isfinite(cost_map_from_ortho(om, scene.robot)[d.chosen_kvu[1], d.chosen_kvu[2]])
    cf, rf = node_features(np.zeros((3, 3)), np.ones(3), (0, 0, 0), np.array([1.2, np.inf, 1.45]))
    assert cf.shape == (3, 9) and rf.shape == (9,) and np.allclose(cf[:, 8], [0, 10, 2.5]) and rf[8] == 0
    with pytest.raises(ValueError, match="node_dim"):
        Stage2Net(node_dim=5)


def test_planner_bad_input(tmp_path):
    from vbm.policy.plan import Policy
    from vbm.policy.planner import PlanningError
    from vbm.sim.studies.plan_eval import OracleStage1

    with pytest.raises(PlanningError, match="selector"):
        Policy(stage1=OracleStage1(), selector="magic")
    with pytest.raises(PlanningError, match="stage-2 checkpoint"):
        Policy(stage1=OracleStage1(), stage2_path=tmp_path / "none.pt")
    p = Policy(stage1=OracleStage1(), selector="hybrid")
    with pytest.raises(PlanningError, match="OrthoMap"):
        p.plan(np.zeros((160, 160)), (0, 0, 0))


def test_plan_eval_on_a_scene_family_with_infeasible_scenes(tmp_path):
    """``vbm-eval plan --config YAML --infeasible``: any scene family, and scenes without a valid pose scored."""
    from vbm.sim.studies.cli import app as eval_app

    cfg, out = tmp_path / "dense.yaml", tmp_path / "dense.json"
    cfg.write_text("scene:\n  n_obstacles: [9, 14]\n")
    # dense clutter from seed 600000: of the first scenes some have no valid pose
    args = ["plan", "--scenes", "3", "--seed", "600000", "--methods", "nbs,vbm-hybrid", "--no-astar", "--quiet"]
    res = CliRunner().invoke(eval_app, [*args, "--config", str(cfg), "--infeasible", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["config"]["n_obstacles"] == [9, 14] and d["reach_check"] is True
    inf = d["infeasible"]["vbm-hybrid"]
    assert inf["scenes"] == d["excluded_reasons"]["no_valid_pose"] >= 1
    assert 0 <= inf["proposed_failing"] <= inf["proposed"] <= inf["scenes"]
    assert "without a valid pose" in res.output
    assert d["widen_cells"] == 2
    res = CliRunner().invoke(
        eval_app, [*args, "--config", str(cfg), "--no-reach-check", "--widen", "0", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["reach_check"] is False and d["widen_cells"] == 0
    cfg.write_text("scene:\n  n_obstacles: [-1, 3]\n")
    res = CliRunner().invoke(eval_app, [*args, "--config", str(cfg)])
    assert res.exit_code == 2 and "n_obstacles" in res.output and "Traceback" not in res.output


class _ReachAhead:
    """An IRM stand-in: the arm reaches an object up to ``x_max`` m ahead of the base (its frame's +x)."""

    def __init__(self, x_max: float):
        self.x_max = x_max

    def lookup(self, rel: np.ndarray) -> np.ndarray:
        return rel[..., 0] <= self.x_max


def test_success_margin_is_how_far_a_map_may_be_off_with_a_successful_pose_still_so():
    """The truth's successful poses: the largest margin level some pose keeps against the boxes and the reach."""
    from vbm.common.robot_description import active_robot

    front = max(cx + hx for cx, _, hx, _ in active_robot().base.footprint)  # the footprint's +x end at yaw 0, m
    box = np.array([[front + 0.0025 + 0.1, 0.0, 0.0, 0.1, 1.0]])  # 2.5 mm in front of a pose at the origin
    origin = np.zeros((1, 3))
    assert success_margin_mm(origin, box) == 2.0
    assert success_margin_mm(np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]), box) == MARGIN_LEVELS_MM[-1]
    # the object 1.5 mm inside the arm's reach: the reach holds it to 1 mm; the tighter of the two counts
    assert success_margin_mm(origin, box, _ReachAhead(0.7), (0.6985, 0.0)) == 1.0
    assert success_margin_mm(origin, box, _ReachAhead(0.7), (0.5, 0.0)) == 2.0
    assert success_margin_mm(origin, box, _ReachAhead(0.7), (0.71, 0.0)) == 0.0
    box[0, 0] -= 0.003  # 0.5 mm into it
    assert success_margin_mm(origin, box) == 0.0
    assert success_margin_mm(np.zeros((0, 3)), box) is None


def test_plan_eval_on_camera_maps(tmp_path, monkeypatch):
    """``vbm-eval plan --map sim-rig``: the visual planners plan on the map the simulated camera rig makes of
    each room (as in the live loop), scored against the same truth; the rig calibrates on the run's first room,
    where the alignment is refused there the first room mapped calibrates, a room refused then is left out and the
    next calibrates again; a bad map source or extrinsics refused."""
    from vbm.calib.align import AlignError
    from vbm.sim.rig.mapper import SimRigMapper
    from vbm.sim.studies.cli import app as eval_app

    calibrate, calls = SimRigMapper._calibrate, []

    def refused_twice(self, sim, objects=None):
        calls.append(sim.scene.seed)
        if len(calls) <= 2:
            raise AlignError("--align-robot: poor fit (a test's)")
        return calibrate(self, sim, objects)

    monkeypatch.setattr(SimRigMapper, "_calibrate", refused_twice)
    out = tmp_path / "cam.json"
    args = ["plan", "--scenes", "2", "--seed", "500300", "--methods", "nbs,vbm-hybrid", "--no-astar", "--quiet"]
    res = CliRunner().invoke(eval_app, [*args, "--map", "sim-rig", "--extrinsics", "truth", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["map"] == "sim-rig (8 RGB-D cameras, extrinsics truth)" and "visual planners on: sim-rig" in res.output
    assert calls == [500300, 500300, 500301] and d["excluded_reasons"]["calibration_refused"] == 1
    assert d["scenes_used"] == 1 and d["per_scene"][0]["seed"] == 500301
    assert d["calibration"] == {"room": 500301, "calib_objects": False, "stated_sigma_m": 0.0, "warnings": []}
    rec = d["per_scene"][0]["vbm-hybrid"]
    assert rec["pose"] is not None and d["nbs"]["success_rate"] == 1.0
    assert d["vbm-hybrid"]["ceiling"]["region"] >= d["vbm-hybrid"]["success_rate"]
    assert d["per_scene"][0]["success_margin_mm"] in (0.0, *MARGIN_LEVELS_MM)
    assert d["success_margin"]["tight_rooms"] == int(d["per_scene"][0]["success_margin_mm"] < 3.0)
    assert "tight rooms: " in res.output
    bads = (
        (["--map", "lidar"], "--map must be one of"),
        (["--extrinsics", "guess"], "--extrinsics must"),
        (["--calib-objects"], "needs --map sim-rig"),
    )
    for bad, says in bads:
        res = CliRunner().invoke(eval_app, [*args, *bad])
        assert res.exit_code == 2 and says in res.output, res.output
