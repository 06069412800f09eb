"""vbm-train stage1 / vbm-eval stage1 on tiny generated data; metrics."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from vbm.sim.datagen.scenes import generate
from vbm.sim.world.config import SceneConfig
from vbm.train.evaluate import summarise

TINY = ["--widths", "2,2,2,2", "--dim", "2", "--crop", "9", "--batch", "2", "--val", "1", "--quiet"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("stage1data") / "d"
    generate(out, scenes=5, seed=300, cfg=SceneConfig(), workers=1, shard_size=2, progress=False)
    return out


def _train(args):
    from vbm.sim.datagen.train_cli import app

    return CliRunner().invoke(app, ["stage1", *args])


def _eval(args):
    from vbm.sim.studies.cli import app

    return CliRunner().invoke(app, ["stage1", *args])


def test_train_resume_and_eval(data, tmp_path):
    ck = tmp_path / "eq.pt"
    res = _train(["--data", str(data), "--out", str(ck), "--epochs", "1", "--lr", "1e-3", *TINY])
    assert res.exit_code == 0, res.output
    assert "1 steps/epoch" not in res.output and "wrote" in res.output
    first = torch.load(ck, weights_only=False)
    assert first["train"]["scenes"] == 4 and first["progress"]["epoch"] == 1
    # the same command with more epochs continues where it stopped
    res = _train(["--data", str(data), "--out", str(ck), "--epochs", "2", "--lr", "1e-3", *TINY])
    assert res.exit_code == 0, res.output
    assert "resuming" in res.output
    second = torch.load(ck, weights_only=False)
    assert second["progress"]["epoch"] == 2 and second["progress"]["step"] == 2 * first["progress"]["step"]
    # a different architecture into the same file names both
    res = _train(["--data", str(data), "--out", str(ck), "--arch", "unet", *TINY])
    assert res.exit_code == 2 and "equivariant" in res.output and "unet" in res.output

    js, png = tmp_path / "ev.json", tmp_path / "ev.png"
    res = _eval(["--ckpt", str(ck), "--data", str(data), "--json", str(js), "--plot", str(png), "--quiet"])
    assert res.exit_code == 0, res.output
    for word in ("IoU", "Dice", "Prec", "Recall", "ms/scene"):
        assert word in res.output
    out = json.loads(js.read_text())
    for key in ("iou", "dice", "precision", "recall", "inference_time_s", "scenes"):
        assert key in out
    assert out["scenes"] == 5 and 0 <= out["iou"] <= 1 and png.stat().st_size > 1000

    res = _eval(["--ckpt", str(ck), "--data", str(data), "--arch", "unet", "--quiet"])
    assert res.exit_code == 2 and "'equivariant' but 'unet'" in res.output
    # fresh scenes of another family (--config, as vbm-datagen takes it)
    fam = tmp_path / "family.yaml"
    fam.write_text("scene:\n  n_obstacles: [5, 6]\n  table_yaw_deg: [0, 0]\n")
    res = _eval(
        ["--ckpt", str(ck), "--scenes", "2", "--seed", "777", "--config", str(fam), "--json", str(js), "--quiet"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(js.read_text())["source"]["config"]["n_obstacles"] == [5, 6]
    res = _eval(["--ckpt", str(ck), "--data", str(data), "--config", str(fam), "--quiet"])
    assert res.exit_code == 2 and "--config" in res.output


def test_train_on_a_mix_of_folders(data, tmp_path):
    from vbm.train.data import concat, split_folders

    other = tmp_path / "small"  # a second scene family in its own folder
    generate(other, scenes=5, seed=400, cfg=SceneConfig(table_length=1.2, table_width=0.6), workers=1, progress=False)
    ck = tmp_path / "mix.pt"
    args = ["--data", str(data), "--data", str(other), "--out", str(ck), "--epochs", "1", *TINY[:-3]]
    res = _train([*args, "--val", "2", "--quiet"])
    assert res.exit_code == 0, res.output
    assert f"5 from {data}" in res.output and f"5 from {other}" in res.output
    rec = torch.load(ck, weights_only=False)
    assert rec["train"]["scenes"] == 8  # each folder keeps its last scene for validation
    seeds = rec["train"]["seeds"]
    assert seeds[0] == 300 and seeds[1] >= 400
    # the split, by hand: validation shared by size, at most a fifth of each folder
    from vbm.policy.model import Stage1Config
    from vbm.sim.studies.stage1_eval import shard_paths
    from vbm.train import data as D

    cfg = Stage1Config(widths=[2, 2, 2, 2], dim=2, crop=9)
    a, b = (D.load(d, shard_paths(d), cfg, progress=False) for d in (data, other))
    tr, va = split_folders([a, b], 2)
    assert list(va.seeds) == [304, 404] and len(tr) == 8 and list(tr.seeds[:4]) == [300, 301, 302, 303]
    tr, va = split_folders([a, b], 0)
    assert va is None and len(concat([a, b])) == len(tr) == 10
    with pytest.raises(ValueError, match="grid or resolution"):
        concat([a, D.load(data, shard_paths(data), cfg, progress=False, full_res=True)])


def test_refinement_head_from_a_trained_model(data, tmp_path):
    base, ref = tmp_path / "base.pt", tmp_path / "ref.pt"
    assert _train(["--data", str(data), "--out", str(base), "--epochs", "1", *TINY]).exit_code == 0
    res = _train(["--data", str(data), "--out", str(ref), "--epochs", "1", "--refine", "1", "--init", str(base), *TINY])
    assert res.exit_code == 0, res.output
    assert "new modules: refine" in res.output
    ck = torch.load(ref, weights_only=False)
    assert ck["config"]["refine"] == 1 and any(k.startswith("refine.") for k in ck["exported"])
    assert ck["init"]["checkpoint"] == str(base) and ck["init"]["train"]["scenes"] == 4  # the phase it came from
    res = _eval(["--ckpt", str(ref), "--data", str(data), "--quiet"])
    assert res.exit_code == 0, res.output
    # shipping keeps the inference weights and the record of both phases, drops the training state
    from vbm.train.ship import main as ship_main

    slim = tmp_path / "slim.pt"
    ship_main([str(ref), str(slim)])
    sk = torch.load(slim, weights_only=False)
    assert "train_state" not in sk and "optimizer" not in sk and sk["init"]["checkpoint"] == str(base)
    assert _eval(["--ckpt", str(slim), "--data", str(data), "--quiet"]).exit_code == 0
    # a shipped model's training state is recovered exactly (the expansion is linear) and trains on
    from vbm.train.unship import main as unship_main
    from vbm.train.unship import unship

    rec, err = unship(slim)
    assert err < 1e-5 and set(rec["exported"]) == set(sk["exported"])
    back = tmp_path / "back.pt"
    unship_main([str(slim), str(back)])
    tuned = tmp_path / "tuned.pt"
    res = _train(
        ["--data", str(data), "--out", str(tuned), "--epochs", "1", "--refine", "1", "--init", str(back), *TINY]
    )
    assert res.exit_code == 0, res.output
    with pytest.raises(SystemExit):
        unship_main([str(tmp_path / "missing.pt"), str(back)])
    unship_main(["--help"])  # prints the module doc with its example, exit 0
    # the init must be the same architecture
    bad = ["--data", str(data), "--out", str(tmp_path / "u.pt"), "--arch", "unet", "--init", str(base), *TINY]
    res = _train(bad)
    assert res.exit_code == 2 and "equivariant" in res.output and "unet" in res.output
    # ... but the nets may run on coarser cells with a smaller crop (a faster model from a trained one)
    coarse = ["--data", str(data), "--out", str(tmp_path / "c.pt"), "--epochs", "1", "--init", str(base)]
    res = _train([*coarse, *TINY[:4], "--crop", "5", "--downsample", "4", *TINY[6:]])
    assert res.exit_code == 0 and "initialised from" in res.output, res.output
    assert torch.load(tmp_path / "c.pt", weights_only=False)["config"]["downsample"] == 4
    res = _train([*coarse, "--widths", "2,2,2,4", *TINY[2:]])
    assert res.exit_code == 2 and "asks for" in res.output


def test_a_pruned_model_stays_equivariant_and_fine_tunes(data, tmp_path, capsys):
    from vbm.policy.model import Stage1Policy
    from vbm.train.prune import FIELD, cut_widths, prune
    from vbm.train.prune import main as prune_main
    from vbm.train.ship import main as ship_main
    from vbm.train.unship import unship

    base, slim, cut = tmp_path / "base.pt", tmp_path / "slim.pt", tmp_path / "cut.pt"
    wide = ["--widths", "2,2,4,4", *TINY[2:]]
    assert _train(["--data", str(data), "--out", str(base), "--epochs", "1", *wide]).exit_code == 0
    ship_main([str(base), str(slim)])
    assert cut_widths([2, 2, 4, 4], 0.5) == [1, 1, 2, 2] and cut_widths([1, 3], 0.1) == [1, 1]
    prune_main([str(slim), str(cut), "--keep", "0.5", "--json"])
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["cut_widths"] == [1, 1, 2, 2] and res["exported_weights"] < res["exported_weights_before"]
    ck = torch.load(cut, weights_only=False)
    old = torch.load(slim, weights_only=False)["exported"]
    # the kept field of enc.0's first conv is the one its batch norm scales most, with all its channels
    g = old["key.enc.0.1.weight"].abs().reshape(-1, FIELD).mean(1)
    f = int(g.argmax())
    assert torch.equal(ck["exported"]["key.enc.0.0.weight"], old["key.enc.0.0.weight"][FIELD * f : FIELD * f + FIELD])
    # the cut filters are blocks of the equivariant ones: e2cnn coefficients reproduce them exactly
    rec, err = unship(cut)
    assert err < 1e-5 and rec["config"]["widths"] == [1, 1, 2, 2]
    pol = Stage1Policy.load(cut)
    rgb = np.random.default_rng(0).integers(0, 255, (*pol.workspace.shape, 3), dtype=np.uint8)
    out = pol.predict_batch(rgb[None], np.zeros((1, *pol.workspace.shape), np.float32), np.zeros((1, 3)))
    assert out.shape == (1, pol.workspace.n_rot, *pol.workspace.shape) and np.isfinite(out).all()
    back = tmp_path / "back.pt"
    torch.save(rec, back)
    tuned = ["--data", str(data), "--out", str(tmp_path / "t.pt"), "--epochs", "1", "--init", str(back)]
    res = _train([*tuned, "--widths", "1,1,2,2", *TINY[2:]])
    assert res.exit_code == 0 and "initialised from" in res.output, res.output
    with pytest.raises(Exception, match="keep"):
        prune(slim, 0.0)
    with pytest.raises(SystemExit):
        prune_main([str(tmp_path / "missing.pt"), str(cut)])
    with pytest.raises(SystemExit) as ex:
        prune_main(["--help"])
    assert ex.value.code == 0 and "example: python -m vbm.train.prune" in capsys.readouterr().out


def test_unet_ablation_and_fresh_scenes(data, tmp_path):
    ck = tmp_path / "unet.pt"
    args = ["--data", str(data), "--out", str(ck), "--arch", "unet", "--epochs", "1", "--loss", "bce+dice"]
    res = _train([*args, *TINY])
    assert res.exit_code == 0, res.output
    js = tmp_path / "f.json"
    res = _eval(["--ckpt", str(ck), "--scenes", "1", "--seed", "100000", "--json", str(js), "--quiet"])
    assert res.exit_code == 0, res.output
    assert json.loads(js.read_text())["scenes"] == 1


def test_bad_cli_input(data, tmp_path):
    res = _eval(["--ckpt", str(tmp_path / "nope.pt"), "--data", str(data)])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = _eval(["--data", str(data), "--scenes", "3"])
    assert res.exit_code == 2 and "exactly one" in res.output
    res = _train(["--data", str(tmp_path / "none"), "--out", str(tmp_path / "x.pt"), *TINY])
    assert res.exit_code == 2 and "does not exist" in res.output
    res = _train(["--data", str(data), "--out", str(tmp_path / "x.pt"), "--crop", "8", "--quiet"])
    assert res.exit_code == 2 and "odd" in res.output
    res = _train(["--data", str(data), "--out", str(tmp_path / "x.pt"), "--loss", "hinge", *TINY])
    assert res.exit_code == 2 and "loss" in res.output


def test_summarise():
    # scene 1: 2 of 4 predicted right out of 3 true; scene 2: both empty
    r = summarise(np.array([[2, 4, 3], [0, 0, 0]]))
    assert r["iou"] == pytest.approx((2 / 5 + 1) / 2)
    assert r["dice"] == pytest.approx((4 / 7 + 1) / 2)
    assert r["precision"] == pytest.approx((0.5 + 1) / 2)
    assert r["recall"] == pytest.approx((2 / 3 + 1) / 2)
    assert r["pooled"]["iou"] == pytest.approx(2 / 5)


def _study(args):
    from vbm.sim.studies.cli import app

    return CliRunner().invoke(app, ["stage1-samples", *args])


def test_sample_study(data, tmp_path):
    js, png = tmp_path / "s.json", tmp_path / "s.png"
    args = ["--data", str(data), "--out", str(tmp_path / "runs"), "--sizes", "2,4", "--samples", "2,4", "--batch", "2"]
    tiny = ["--eq-widths", "2,2,2,2", "--unet-widths", "2,2,2,2", "--dim", "2", "--crop", "9", "--eval-scenes", "1"]
    res = _study([*args, *tiny, "--json", str(js), "--plot", str(png), "--quiet"])
    assert res.exit_code == 0, res.output
    runs = json.loads(js.read_text())["runs"]
    # each run is scored at both budgets (1 then 2 steps of 2 samples), training on from the first
    assert [(r["arch"], r["scenes"], r["samples"], r["steps"]) for r in runs] == [
        (a, n, b, b // 2) for a in ("equivariant", "unet") for n in (2, 4) for b in (2, 4)
    ]
    assert [r["epochs"] for r in runs[:4]] == [1, 2, 0.5, 1] and 0 <= runs[0]["iou"] <= 1
    assert "IoU" in res.output and png.stat().st_size > 1000
    # a second call with a larger budget added trains on from the saved runs only
    res = _study([*args[:-4], "--samples", "2,4,6", "--batch", "2", *tiny, "--quiet"])
    assert res.exit_code == 0, res.output
    assert res.output.count("resuming") == 4 and res.output.count("IoU") >= 12
    res = _study([*args[:4], "--sizes", "2,50", *tiny, "--quiet"])
    assert res.exit_code == 2 and "needs 50" in res.output


def test_training_on_camera_looking_maps(data, tmp_path):
    """``--camera-look``: a share of each batch gets the camera path's look; recorded in the checkpoint; a
    model without a refinement head is trained on full-resolution maps pooled after the corruption."""
    from vbm.train.augment import DEFAULT_LOOK

    ck = tmp_path / "look.pt"
    res = _train(["--data", str(data), "--out", str(ck), "--epochs", "1", "--camera-look", str(DEFAULT_LOOK), *TINY])
    assert res.exit_code == 0, res.output
    tr = torch.load(ck, weights_only=False)["train"]
    assert tr["camera_look"] == str(DEFAULT_LOOK) and tr["look_share"] == 0.5
    res = _train(
        ["--data", str(data), "--out", str(tmp_path / "x.pt"), "--camera-look", str(tmp_path / "no.json"), *TINY]
    )
    assert res.exit_code != 0 and "no camera-look model" in res.output
    res = _train(["--data", str(data), "--out", str(tmp_path / "y.pt"), "--look-share", "1.5", *TINY])
    assert res.exit_code == 2


def test_focus_weighting_on_the_border_nearest_the_robot(data, tmp_path):
    """``--focus-weight``: the cells where the pick is made (valid poses near the cheapest, and around them)."""
    from vbm.policy.model import Stage1Config
    from vbm.sim.studies.stage1_eval import shard_paths
    from vbm.train import data as D

    cfg = Stage1Config(arch="equivariant", widths=[2, 2, 2, 2], dim=2, crop=9, downsample=2)
    ds = D.load(data, shard_paths(data), cfg, progress=False)
    idx = np.arange(len(ds))
    focus, target = ds.focus_maps(idx), ds.targets(idx)
    for f, t in zip(focus, target, strict=True):
        if t.any():  # inside the focus: valid cells and cells just outside A_valid
            assert f.any() and (f & t.any(0)).any() and (f & ~t.any(0)).any()
            assert f.sum() < 0.2 * f.size
    ck = tmp_path / "focus.pt"
    res = _train(["--data", str(data), "--out", str(ck), "--epochs", "1", "--focus-weight", "5", *TINY])
    assert res.exit_code == 0, res.output
    assert torch.load(ck, weights_only=False)["train"]["focus_weight"] == 5.0
    res = _train(["--data", str(data), "--out", str(tmp_path / "x.pt"), "--focus-weight", "-1", *TINY])
    assert res.exit_code == 2


def test_eval_scores_the_planners_region_with_checks(tmp_path):
    """``--checks``: the region the planner chooses from (stage 1, then its footprint and reach checks on the
    map with its detail crop) is scored beside the network; on exact maps the checks draw the border better."""
    js = tmp_path / "c.json"
    res = _eval(["--scenes", "3", "--seed", "20000", "--checks", "--json", str(js), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "+ planner checks" in res.output
    out = json.loads(js.read_text())
    c = out["checked"]
    assert set(c) >= {"iou", "dice", "precision", "recall", "pooled"}
    assert c["iou"] > out["iou"] + 0.03 and c["precision"] > out["precision"], (c, out["iou"])
    res = _eval(["--scenes", "1", "--seed", "20000", "--json", str(js), "--quiet"])
    assert "checked" not in json.loads(js.read_text()) and "planner checks" not in res.output
