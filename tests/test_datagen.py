import json

import numpy as np
from typer.testing import CliRunner

from vbm.sim.datagen.scenes import load_dataset, make_sample, read_shard
from vbm.sim.world.config import SceneConfig


def test_datagen_cli_resumable(tmp_path, world):
    from vbm.sim.studies.tables import datagen_app

    out = tmp_path / "d"
    args = [
        "--out",
        str(out),
        "--scenes",
        "5",
        "--seed",
        "20",
        "--workers",
        "1",
        "--shard-size",
        "2",
        "--quiet",
    ]
    res = CliRunner().invoke(datagen_app, args)
    assert res.exit_code == 0, res.output
    man, shards = load_dataset(out)
    assert man["scenes"] == 5 and len(shards) == 3
    samples = [s for p in shards for s in read_shard(p, SceneConfig().workspace)]
    assert [s.seed for s in samples] == [20, 21, 22, 23, 24]
    s = samples[1]
    assert s.rgb.shape == (160, 160, 3) and s.a_valid.shape == (8, 160, 160) and s.costmap.dtype == bool
    assert len(s.cand_kvu) == s.a_valid.sum()
    # identical to a fresh computation of the same seed
    ref = make_sample(world, SceneConfig(), 21)
    assert (ref["a_valid"] == s.a_valid).all() and (ref["rgb"] == s.rgb).all()
    np.testing.assert_allclose(ref["cand_cost"], s.cand_cost)
    # resume: nothing new; a deleted shard is regenerated bit for bit
    before = shards[1].read_bytes()
    shards[1].unlink()
    res = CliRunner().invoke(datagen_app, args)
    assert res.exit_code == 0, res.output
    assert json.loads((out / "manifest.json").read_text())["last_run"]["new_scenes"] == 2
    assert np.load(shards[1])["a_valid"].tobytes() == np.load(__import__("io").BytesIO(before))["a_valid"].tobytes()
    res = CliRunner().invoke(datagen_app, [*args[:-1], "--seed", "99", "--quiet"])
    assert res.exit_code == 2 and "another config" in res.output


def test_datagen_skips_scenes_that_cannot_be_drawn(tmp_path):
    from vbm.sim.studies.tables import datagen_app

    fam = tmp_path / "dense.yaml"  # a dense family whose sampler gives up on seeds 1 and 3 (at 20 tries)
    fam.write_text("scene:\n  n_obstacles: [9, 10]\n  obstacle_size: [0.4, 0.6]\n  max_tries: 20\n")
    out = tmp_path / "d"
    args = ["--out", str(out), "--scenes", "4", "--seed", "0", "--workers", "1", "--shard-size", "2"]
    res = CliRunner().invoke(datagen_app, [*args, "--config", str(fam), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "2 seed(s) skipped" in res.output and "first 1" in res.output
    man, shards = load_dataset(out)
    assert man["scenes"] == 2 and man["skipped_seeds"] == [1, 3] and [s["skipped"] for s in man["shards"]] == [[1], [3]]
    assert [s.seed for p in shards for s in read_shard(p, SceneConfig().workspace)] == [0, 2]
    # resumed: the shards are whole (their skipped seeds count), nothing is drawn again
    res = CliRunner().invoke(datagen_app, [*args, "--config", str(fam), "--quiet"])
    assert res.exit_code == 0 and json.loads((out / "manifest.json").read_text())["last_run"]["new_scenes"] == 0
    # a shard none of whose scenes can be drawn: the family itself is wrong, one line
    fam.write_text("scene:\n  n_obstacles: [9, 10]\n  obstacle_size: [0.4, 0.6]\n  max_tries: 10\n")
    bad = ["--out", str(tmp_path / "e"), "--scenes", "2", "--seed", "8", "--workers", "1", "--shard-size", "2"]
    res = CliRunner().invoke(datagen_app, [*bad, "--config", str(fam), "--quiet"])
    assert res.exit_code == 2 and "no scene of seeds 8-9 can be drawn" in res.output
