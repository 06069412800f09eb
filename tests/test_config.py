"""The config tree: one-line errors naming the key, dotted overrides, the --dump-config round trip."""

import pytest
import yaml
from typer.testing import CliRunner

from vbm.common.config import Config, ConfigError, dump_config, load_config, merge
from vbm.sim.world.config import scene_of


@pytest.mark.parametrize(
    "values, field",
    [
        ({"table_length": -1.0}, "scene.table_length"),
        ({"table_length": 6.0}, "table_length"),
        ({"n_obstacles": (0, 400)}, "n_obstacles"),
        ({"n_obstacles": (3, 1)}, "n_obstacles"),
        ({"cube_size": 0}, "scene.cube_size"),
        ({"obstacle_height": (0.05, 0.5)}, "obstacle_height"),
    ],
)
def test_bad_scene_values_name_the_key(values, field):
    with pytest.raises(ConfigError) as exc:
        scene_of(Config(scene=values))
    msg = str(exc.value)
    assert field in msg and "invalid scene" in msg and "\n" not in msg


@pytest.mark.parametrize(
    "overrides, key",
    [
        ({"run.ack_timeout_s": -1}, "run.ack_timeout_s"),
        ({"mapping.fusion.columns_per_pixel": "two"}, "mapping.fusion.columns_per_pixel"),
        ({"calib.posegraph.icp.voxel": "x"}, "calib.posegraph.icp.voxel"),
        ({"calib.method": "magic"}, "calib.method"),
        ({"policy.widen_cells": -1}, "policy.widen_cells"),
        ({"zenoh.endpoint": "nonsense"}, "zenoh.endpoint"),
        ({"mapping.average.colour": 3}, "mapping.average.colour"),
        ({"nosuchsection.x": 1}, "nosuchsection"),
    ],
)
def test_bad_tree_values_and_unknown_keys_name_the_key(overrides, key):
    with pytest.raises(ConfigError) as exc:
        load_config(None, overrides)
    msg = str(exc.value)
    assert key in msg and "\n" not in msg


def test_overrides_meet_the_file_in_one_place(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("run:\n  planner: nbs-map\n  ack_retries: 5\nmapping:\n  project:\n    floor_tol: 0.05\n")
    cfg = load_config(f, {"run.planner": "vbm-hybrid", "cameras.calib": None})
    assert cfg.run.planner == "vbm-hybrid" and cfg.run.ack_retries == 5  # the flag wins, the file stays
    assert cfg.mapping.project.floor_tol == 0.05 and cfg.mapping.fusion.columns_per_pixel == 2
    assert merge({"a": {"b": 1}}, {"a.c": 2, "a.d": None}) == {"a": {"b": 1, "c": 2}}
    with pytest.raises(ConfigError, match="run.planner"):
        merge({"run": {"planner": "x"}}, {"run.planner.sub": 1})
    f.write_text("- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(f)


def test_dump_round_trip_is_identical(tmp_path):
    cfg = load_config(None, {"policy.region_threshold": 0.3, "calib.icp.rounds": 7})
    f = tmp_path / "dump.yaml"
    f.write_text(dump_config(cfg))
    again = load_config(f)
    assert again == cfg and again.model_dump(mode="json") == cfg.model_dump(mode="json")


@pytest.mark.parametrize(
    "module, args",
    [
        ("vbm.execution.run_cli", ["--planner", "nbs-map"]),
        ("vbm.calib.cli", []),
        ("vbm.execution.cameras.cli", ["sim", "--camera", "cam0"]),
        ("vbm.sim.robot.cli", ["--sim"]),
        ("vbm.sim.studies.cli", ["plan", "--widen", "0"]),
        ("vbm.sim.studies.cli", ["baselines"]),
    ],
)
def test_every_command_dumps_its_config_and_takes_the_dump_back(module, args, tmp_path):
    """``--dump-config`` prints the effective tree (flags applied) as YAML; fed back with ``--config`` the dump
    is the same."""
    import importlib

    app = importlib.import_module(module).app
    first = CliRunner().invoke(app, [*args, "--dump-config"])
    assert first.exit_code == 0, first.output
    tree = yaml.safe_load(first.output)
    assert set(tree) >= {"zenoh", "mapping", "calib", "policy", "run", "record", "cameras", "workspace"}
    if "--planner" in args:
        assert tree["run"]["planner"] == "nbs-map"
    if "--widen" in args:
        assert tree["policy"]["widen_cells"] == 0
    if module.startswith("vbm.sim"):
        assert tree["scene"]["table_length"] == 1.6  # the simulator's scene section, filled in
    f = tmp_path / "dump.yaml"
    f.write_text(first.output)
    second = CliRunner().invoke(app, [*args, "--config", str(f), "--dump-config"])
    assert second.exit_code == 0, second.output
    assert yaml.safe_load(second.output) == tree


def test_vbm_run_forever_waits_for_its_robot_without_end(tmp_path):
    """``--forever`` is ``run.robot_wait_s: .inf``, and the dump of it reads back."""
    from vbm.execution.run_cli import app

    res = CliRunner().invoke(app, ["--forever", "--dump-config"])
    assert res.exit_code == 0 and yaml.safe_load(res.output)["run"]["robot_wait_s"] == float("inf")
    f = tmp_path / "d.yaml"
    f.write_text(res.output)
    assert load_config(f).run.robot_wait_s == float("inf")


def test_cli_bad_config_is_one_line(tmp_path):
    from vbm.sim.studies.tables import eval_app

    bad = tmp_path / "bad.yaml"
    bad.write_text("scene:\n  table_length: -2\n")
    res = CliRunner().invoke(eval_app, ["baselines", "--scenes", "1", "--config", str(bad), "--quiet"])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.strip().splitlines() if ln]
    assert len(lines) == 1 and "scene.table_length" in lines[0] and "Traceback" not in res.output
    bad.write_text("run:\n  plannr: vbm\n")
    res = CliRunner().invoke(eval_app, ["baselines", "--scenes", "1", "--config", str(bad), "--quiet"])
    assert res.exit_code == 2 and "run.plannr: unknown key" in res.output
