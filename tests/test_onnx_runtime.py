"""Stage 1 and the GNN on ONNX Runtime (:mod:`vbm.policy.runtime`): the same numbers and plans as torch, the
choice of runtime (``policy.runtime``) and its fallbacks, and a planner that runs without torch.

Tolerances (float32 noise; measured over the 60 Table I scenes of seed 900000: stage 1 6.8e-5, the GNN's
likelihoods 2e-8, mu 4.8e-7, the same chosen pose in 60/60):
* stage 1's maps in [0, 1]: ``STAGE1_TOL`` = 2e-4;
* the GNN's logits (|logit| up to ~25): ``LOGIT_TOL`` = 1e-4; its likelihoods and mu: ``PROB_TOL`` = 1e-5.
"""

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vbm.common.config import PolicySettings
from vbm.mapping.orthomap import OrthoMap
from vbm.policy.gnn import DenseStage2, TorchStage2, load_checkpoint
from vbm.policy.model import SHIPPED, Stage1Policy, scene_tensor
from vbm.policy.nets import rot90
from vbm.policy.plan import Policy
from vbm.policy.planner import PlanningError
from vbm.policy.runtime import (
    SHIPPED_STAGE2,
    STAGE1_PARTS,
    STAGE2_PARTS,
    OnnxStage1,
    OnnxStage2,
    RuntimeUnavailable,
    export_path,
    file_sha256,
    session,
)
from vbm.policy.stage1_spec import scene_array

STAGE1_TOL = 2e-4
LOGIT_TOL = 1e-4
PROB_TOL = 1e-5
DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).resolve().parents[1]


def _test_map():
    m = np.load(DATA / "ortho_seed0.npz")
    return OrthoMap(m["rgb"], m["height"], m["known"]), tuple(float(v) for v in m["robot_pose"])


def _sim_maps(world, seeds) -> list:
    """(ortho map with its detail crop, robot pose) of the simulator's scenes of ``seeds``."""
    from vbm.sim.world.config import SceneConfig
    from vbm.sim.world.ortho import render_ortho
    from vbm.sim.world.scene import sample_scene

    cfg, out = SceneConfig(), []
    for seed in seeds:
        sc = sample_scene(cfg, seed)
        world.load(sc)
        out.append((render_ortho(world, cfg.workspace, detail=True), sc.robot))
    return out


@pytest.fixture(scope="module")
def stage1_pair():
    return Stage1Policy.load(), OnnxStage1.load()


@pytest.fixture(scope="module")
def stage2_pair():
    net, meta = load_checkpoint(SHIPPED_STAGE2)
    return TorchStage2(net, meta, SHIPPED_STAGE2), OnnxStage2.load()


@pytest.fixture(scope="module")
def policies():
    """The planner on torch and on ONNX Runtime, stage 1 the shipped stage1_equivariant (exact to the bit on
    these maps; the default stage1_faster: the same decisions, :func:`test_the_default_model_decides_alike`)."""
    eq = {"stage1_model": "stage1_equivariant"}
    return Policy(settings=PolicySettings(runtime="torch", **eq)), Policy(settings=PolicySettings(runtime="onnx", **eq))


# ------------------------------------------------------------------------------------------ the exports


def test_the_shipped_exports_are_current():
    """Every shipped ONNX file was made from the shipped checkpoint as it is now (retrain -> ship -> export)."""
    shipped = (
        (SHIPPED, STAGE1_PARTS, "stage1"),
        (SHIPPED.with_name("stage1_families.pt"), STAGE1_PARTS, "stage1"),  # policy.stage1_model: stage1_families
        (SHIPPED.with_name("stage1_fast.pt"), STAGE1_PARTS, "stage1"),  # ... stage1_fast
        (SHIPPED.with_name("stage1_faster.pt"), STAGE1_PARTS, "stage1"),  # ... and auto's
        (SHIPPED_STAGE2, STAGE2_PARTS, "stage2"),
    )
    for ckpt, parts, kind in shipped:
        sha = file_sha256(ckpt)
        for part in parts:
            path = export_path(ckpt, part)
            assert path.exists() and path.stat().st_size < 5e6, path
            md = session(path).get_modelmeta().custom_metadata_map
            assert md["vbm.kind"] == f"{kind}.{part}"
            assert md["vbm.source_sha256"] == sha, f"{path} is stale: python -m vbm.train.export_onnx"
            assert md["vbm.command"].startswith("python -m vbm.train.export_onnx")


def test_rot90_and_scene_array_are_exact():
    """The exportable rot90 is torch.rot90 (a permutation), and the numpy input is the torch input bit for bit."""
    x = torch.randn(2, 3, 7, 7)
    for k in range(-4, 6):
        assert torch.equal(rot90(x, k), torch.rot90(x, k, dims=(-2, -1)))
    om, _ = _test_map()
    ws = om.workspace
    assert np.array_equal(scene_array(om.rgb, om.height, ws), scene_tensor(om.rgb, om.height, ws).numpy())


# ----------------------------------------------------------------------------------------- exactness


def test_stage1_onnx_matches_torch(stage1_pair):
    from vbm.train.export_onnx import random_stage1_inputs

    t, o = stage1_pair
    om, robot = _test_map()
    a, b = t.predict(om, robot), o.predict(om, robot)
    assert a.shape == b.shape == (8, 160, 160) and b.dtype == np.float32
    assert np.abs(a - b).max() < STAGE1_TOL
    assert np.array_equal(a >= 0.5, b >= 0.5)
    rgb, height, poses = random_stage1_inputs(t.cfg, 3, seed=7)
    a, b = t.predict_batch(rgb, height, poses), o.predict_batch(rgb, height, poses)  # a batch of 3 at once
    assert np.abs(a - b).max() < STAGE1_TOL
    # the API around the network is shared: the same checks
    with pytest.raises(ValueError, match="outside the workspace"):
        o.predict(om, (9.0, 0.0, 0.0))


def test_stage1_on_a_window_is_the_whole_maps_there(stage1_pair):
    """``predict_window``: the head runs on the window and 3 coarse cells around (at the map's border too); the
    window's values are the whole map's, bit for bit, and 0 outside. An export whose head has a fixed size (made
    before heads took any) runs on the whole map."""
    _, o = stage1_pair
    om, robot = _test_map()
    full = o.predict(om, robot)
    assert o.crops
    for win in ((40, 112, 20, 93), (0, 75, 101, 160), (151, 160, 0, 9), (0, 160, 0, 160)):
        v0, v1, u0, u1 = win
        part = o.predict_window(om, robot, win)
        assert np.array_equal(part[:, v0:v1, u0:u1], full[:, v0:v1, u0:u1])
        outside = np.ones(full.shape[1:], bool)
        outside[v0:v1, u0:u1] = False
        assert not part[:, outside].any()
    fixed = OnnxStage1(o.sessions, o.cfg, o.meta, o.path)
    fixed.crops = False
    assert np.array_equal(fixed.predict_window(om, robot, (40, 112, 20, 93)), full)


def test_the_planner_on_a_window_decides_as_on_the_whole_map(world):
    """``policy.stage1_window`` (the head on the reach window only) leaves the checked map, the candidates and
    the ranked poses as they are on the whole map."""
    on, off = Policy(), Policy(settings=PolicySettings(stage1_window=False))
    maps = [_test_map(), *_sim_maps(world, (900004, 900005))]
    for om, robot in maps:
        a, b = on.plan(om, robot, keep_map=True, rank=3), off.plan(om, robot, keep_map=True, rank=3)
        assert a.chosen is not None and a.decision() == b.decision()
        assert np.array_equal(a.stage1_map, b.stage1_map) and np.array_equal(a.candidates, b.candidates)
        assert np.array_equal(a.selection, b.selection)


def test_dense_gat_is_torch_geometric_gat():
    """The GAT layers as dense ops (what the ONNX graph holds) give the GATConv network's logits, N = 1 too."""
    net, _ = load_checkpoint(SHIPPED_STAGE2)
    dense = DenseStage2(net).eval()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        mu = net.embed(torch.rand(1, 2, 160, 160, generator=g))
        for n in (1, 2, 9, 64):
            cand, robot = torch.rand(n, net.node_dim, generator=g), torch.rand(net.node_dim, generator=g)
            assert (net(cand, robot, None, mu) - dense(cand, robot, mu)).abs().max() < LOGIT_TOL


def test_gnn_onnx_matches_torch(stage2_pair):
    from vbm.train.export_onnx import random_stage2_inputs

    t, o = stage2_pair
    assert (o.node_dim, o.cost_skip) == (t.node_dim, t.cost_skip)
    for img, cand, robot in random_stage2_inputs(t.node_dim, 6, seed=5):
        mt, mo = t.embed(img), o.embed(img)
        assert np.abs(mt.numpy() - mo).max() < PROB_TOL
        pt, po = t.likelihood(cand, robot, mt), o.likelihood(cand, robot, mo)
        assert po.shape == (len(cand),) and abs(float(po.sum()) - 1) < 1e-5
        assert np.abs(pt - po).max() < PROB_TOL and np.argmax(pt) == np.argmax(po)


def test_planner_on_onnx_plans_as_on_torch(policies, world):
    """Three simulator scenes and the test map: the same choice, candidates and first three ranked poses (the
    live loop's attempts)."""
    pt, po = policies
    assert (pt.stage1.runtime, pt.stage2.runtime, po.stage1.runtime, po.stage2.runtime) == (
        "torch",
        "torch",
        "onnx",
        "onnx",
    )
    maps = [_test_map(), *_sim_maps(world, (900001, 900002, 900003))]
    for om, robot in maps:
        a, b = pt.plan(om, robot, keep_map=True, rank=3), po.plan(om, robot, keep_map=True, rank=3)
        assert a.chosen is not None and a.decision() == b.decision()
        assert b.extra["runtime"] == {"stage1": "onnx", "stage2": "onnx"} and a.extra["runtime"]["stage1"] == "torch"
        _same_candidates(a, b, om.workspace)
        assert np.abs(a.selection - b.selection).max() < PROB_TOL


def _same_candidates(a, b, ws) -> None:
    """Two plans' candidates are the same poses, but where a block's two poses of one cell tie on the map-made
    cost and within ``PROB_TOL`` on stage 1 (1.0 on torch, 0.99999994 on ONNX Runtime: which one stands for the
    block then is the last float bit's, and it varies with the CPU's kernels)."""
    ka, kb = ({(v, u): k for k, v, u in ws.pose_to_index(p.candidates).tolist()} for p in (a, b))
    assert len(ka) == len(a.candidates) and ka.keys() == kb.keys()  # the same cells, so the same costs
    for (v, u), k1 in ka.items():
        if k1 != kb[(v, u)]:
            for m in (a.stage1_map, b.stage1_map):
                assert abs(float(m[k1, v, u]) - float(m[kb[(v, u)], v, u])) < PROB_TOL


def test_the_default_model_decides_alike(world):
    """The default stage 1 (``policy.stage1_model: auto``: stage1_faster) on torch and on ONNX Runtime: the same
    choice and ranked poses (a candidate may differ where two poses of a block tie within the export's 2e-6)."""
    pt, po = Policy(settings=PolicySettings(runtime="torch")), Policy(settings=PolicySettings(runtime="onnx"))
    assert pt.stage1.path.name == po.stage1.path.name == "stage1_faster.pt"
    for om, robot in [_test_map(), *_sim_maps(world, (900001, 900002, 900003))]:
        assert pt.plan(om, robot, rank=3).decision() == po.plan(om, robot, rank=3).decision()


# --------------------------------------------------------------------------------- choice and fallbacks


def _one_warning(caplog) -> str:
    lines = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(lines) == 1 and "\n" not in lines[0], lines
    return lines[0]


def test_a_missing_export_falls_back_to_torch_with_one_warning(tmp_path, caplog):
    ckpt = tmp_path / "gnn.pt"
    shutil.copy(SHIPPED_STAGE2, ckpt)  # a checkpoint without its export beside it
    with caplog.at_level(logging.WARNING, logger="vbm.policy.runtime"):
        p = Policy(stage2_path=ckpt)  # policy.runtime: auto (the default)
    assert p.stage1.runtime == "onnx" and p.stage2.runtime == "torch"
    assert "no ONNX export" in _one_warning(caplog) and "gnn.embed.onnx" in caplog.text
    with pytest.raises(PlanningError, match="policy.runtime is onnx but the stage-2 GNN cannot run on it"):
        Policy(stage2_path=ckpt, settings=PolicySettings(runtime="onnx"))


def test_a_stale_export_is_not_run(tmp_path, caplog):
    """A checkpoint retrained (shipped again) without a new export: its old ONNX files are refused."""
    net, meta = load_checkpoint(SHIPPED_STAGE2)
    with torch.no_grad():
        net.mlp[-1].bias.add_(1.0)
    from vbm.policy.gnn import save_checkpoint

    ckpt = tmp_path / "gnn.pt"
    save_checkpoint(ckpt, net, meta)
    for part in STAGE2_PARTS:
        shutil.copy(export_path(SHIPPED_STAGE2, part), export_path(ckpt, part))
    with pytest.raises(RuntimeUnavailable, match="stale"):
        OnnxStage2.load(ckpt)
    with caplog.at_level(logging.WARNING, logger="vbm.policy.runtime"):
        assert Policy(stage2_path=ckpt).stage2.runtime == "torch"
    assert "stale" in _one_warning(caplog)


def test_no_onnx_runtime_falls_back_or_fails_in_one_line(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime raises ImportError
    with caplog.at_level(logging.WARNING, logger="vbm.policy.runtime"):
        p = Policy(selector="hybrid")
    assert p.stage1.runtime == "torch"
    assert "ONNX Runtime is not installed" in _one_warning(caplog)
    with pytest.raises(PlanningError, match="policy.runtime is onnx but stage 1 cannot run on it") as e:
        Policy(settings=PolicySettings(runtime="onnx"))
    assert "\n" not in str(e.value)


def test_given_stage1_models(stage1_pair):
    """A model loaded from a checkpoint on torch runs on that checkpoint's export; one built in memory stays on
    torch (auto) or is refused (onnx); runtime torch keeps torch; a stand-in that is no network is kept."""
    t, _ = stage1_pair
    assert Policy(stage1=t, selector="hybrid").stage1.runtime == "onnx"
    assert Policy(stage1=t, selector="hybrid", settings=PolicySettings(runtime="torch")).stage1 is t
    mem = Stage1Policy(t.model, t.cfg)  # no path: no export
    assert Policy(stage1=mem, selector="hybrid").stage1 is mem
    with pytest.raises(PlanningError, match="built in memory"):
        Policy(stage1=mem, selector="hybrid", settings=PolicySettings(runtime="onnx"))

    class Oracle:
        def predict(self, ortho, robot):
            return np.zeros((8, 160, 160), np.float32)

    oracle = Oracle()
    assert Policy(stage1=oracle, selector="hybrid", settings=PolicySettings(runtime="onnx")).stage1 is oracle


def test_the_planner_runs_without_torch(policies):
    """With torch, torch_geometric and e2cnn unimportable the shipped planner plans (on ONNX Runtime) and the
    plan is torch's."""
    pt, _ = policies
    om, robot = _test_map()
    want = pt.plan(om, robot).decision()
    code = (
        "import sys, json, numpy as np\n"
        "for m in ('torch', 'torch_geometric', 'e2cnn'): sys.modules[m] = None\n"
        "from vbm.mapping.orthomap import OrthoMap\n"
        "from vbm.policy.plan import Policy\n"
        "m = np.load('tests/data/ortho_seed0.npz')\n"
        "om = OrthoMap(m['rgb'], m['height'], m['known'])\n"
        "p = Policy()\n"
        "assert (p.stage1.runtime, p.stage2.runtime) == ('onnx', 'onnx')\n"
        "print(json.dumps(p.plan(om, tuple(float(v) for v in m['robot_pose'])).decision()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == want


def test_the_export_command_writes_checked_graphs_beside_a_checkpoint(tmp_path):
    """``python -m vbm.train.export_onnx --no-stage1 --stage2 CKPT``: the GNN's graphs beside the checkpoint,
    checked against torch, recording the checkpoint's hash."""
    import shutil
    import subprocess
    import sys

    from vbm.policy.runtime import SHIPPED_STAGE2, export_path, file_sha256

    ckpt = tmp_path / "stage2_gnn.pt"
    shutil.copy(SHIPPED_STAGE2, ckpt)
    cmd = [sys.executable, "-m", "vbm.train.export_onnx", "--no-stage1", "--stage2", str(ckpt)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    import onnx

    for part in ("embed", "select"):
        md = {p.key: p.value for p in onnx.load(export_path(ckpt, part)).metadata_props}
        assert md["vbm.source_sha256"] == file_sha256(ckpt)


def test_the_tree_picks_the_stage1_model():
    """``policy.stage1_model``: a shipped name or a path, on its export; a missing one names the shipped ones."""
    from vbm.policy.planner import PlanningError

    p = Policy(selector="hybrid", settings=PolicySettings(stage1_model="stage1_families"))
    assert p.stage1.runtime == "onnx" and p.stage1.path == SHIPPED.with_name("stage1_families.pt")
    assert Policy(selector="hybrid", settings=PolicySettings(stage1_model=str(SHIPPED))).stage1.path == SHIPPED
    shipped = "stage1_equivariant, stage1_families, stage1_fast, stage1_faster"
    with pytest.raises(PlanningError, match=f"no checkpoint at .*nope.pt .*{shipped}"):
        Policy(selector="hybrid", settings=PolicySettings(stage1_model="nope"))
