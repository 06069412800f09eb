"""The robot description (``robots/*.yaml``, :mod:`vbm.common.robot_description`): the preset keeps the old
numbers, bad descriptions are one-line errors naming the field, models carry their robot, the second robot
builds in the simulator and ``vbm-irm --robot`` computes its maps."""

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from vbm.common.robot_description import (
    ROBOTS_DIR,
    RobotDescriptionError,
    active_robot,
    load_description,
    use_robot,
)


@pytest.fixture(autouse=True)
def restore_robot():
    """Put the active robot back after every test here (tests and the commands they run switch it)."""
    before = active_robot()
    yield
    use_robot(before)


def _write(tmp_path: Path, values: dict, name: str = "bot") -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(values))
    return path


def _preset_values() -> dict:
    return yaml.safe_load((ROBOTS_DIR / "husky_panda.yaml").read_text())


def test_the_preset_has_the_numbers_the_planner_had_before_descriptions():
    """Husky + Panda, as policy/robot.py and sim/world/robot.py kept them as constants."""
    r = load_description("husky_panda")
    assert r.base.footprint == ((0.0, 0.0, 0.505, 0.286), (0.0, 0.0, 0.437, 0.346))
    assert r.arm.rest_part == (0.391, 0.0, 0.372, 0.134)
    assert r.base.inscribed_radius == 0.286 and r.circumscribed_radius == math.hypot(0.505, 0.286)
    assert r.arm.mount == (0.25, 0.0, 0.405) and r.base.self_box == (0.105, 0.0, 0.655, 0.39)
    assert (r.base.self_margin, r.base.check_pad, r.base.start_clearance) == (0.15, 0.015, 0.05)
    assert r.arm.lower == (-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671)
    assert r.arm.upper == (2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671)
    assert r.arm.rest == (0.0, -0.5, 0.0, -2.2, 0.0, 1.9, 0.785) and r.arm.finger_open == 0.04
    g = r.grasp
    assert (g.ik_pos_tol, g.ik_orn_tol, g.ik_refine, g.ik_iterations) == (0.01, 0.10, 6, 60)
    assert r.irm.extent == (-0.9, 1.4, -1.2, 1.2) and (r.irm.res, r.irm.erode, r.arm.max_reach) == (0.01, 2, 1.05)
    assert (r.look.base_colour, r.look.wheel_colour, r.look.arm_colour) == (
        (230, 180, 30),
        (40, 40, 40),
        (235, 235, 235),
    )
    assert r.arm.ee_link == "panda_grasptarget" and r.arm.tcp_offset == 0.0
    # the planner's module-level names read the active description
    from vbm.policy import robot as PR

    assert PR.FOOTPRINT_PARTS == r.base.footprint and PR.CHECK_PAD == 0.015 and PR.ROBOT_TOP.exists()


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda v: v["arm"].update(mount=[0.9, 0.0, 0.4]), "arm.mount"),  # off the base
        (lambda v: v["base"]["footprint"].__setitem__(0, [0.0, 0.0, -0.5, 0.286]), "base.footprint[0]"),
        (lambda v: v["base"].update(self_box=[0.1, 0.0, 0.6, -0.3]), "base.self_box"),
        (lambda v: v["base"].update(inscribed_radius=-0.1), "base.inscribed_radius"),
        (lambda v: v["base"].update(inscribed_radius=0.9), "base.inscribed_radius"),
        (lambda v: v["arm"].update(ee_link="panda_nothing"), "arm.ee_link"),
        (lambda v: v["arm"].update(joints=v["arm"]["joints"][:6] + ["panda_jointX"]), "arm.joints"),
        (lambda v: v["arm"].update(lower=v["arm"]["lower"][:6]), "arm.lower"),
        (lambda v: v["arm"].update(rest=[0.0, -0.5, 0.0, 0.5, 0.0, 1.9, 0.785]), "arm.rest"),
        (lambda v: v["arm"].update(urdf="missing.urdf"), "arm.urdf"),
        (lambda v: v["look"].update(base_colour=[300, 0, 0]), "look.base_colour"),
        (lambda v: v["look"].update(wheel_links=["no_wheel"]), "look.wheel_links"),
        (lambda v: v["irm"].update(extent=[1.0, -1.0, -1.0, 1.0]), "irm.extent"),
        (lambda v: v["irm"].update(res=0.0), "irm.res"),
        (lambda v: v["base"].update(wheels=4), "base.wheels"),  # unknown key
    ],
)
def test_a_bad_description_is_one_line_naming_the_field(tmp_path, edit, field):
    values = _preset_values()
    edit(values)
    with pytest.raises(RobotDescriptionError) as err:
        load_description(_write(tmp_path, values))
    msg = str(err.value)
    assert "\n" not in msg and field in msg and "bot.yaml" in msg, msg


def test_unreadable_descriptions_and_config_errors(tmp_path):
    from vbm.common.config import ConfigError, load_config

    with pytest.raises(RobotDescriptionError, match="no such file"):
        load_description(tmp_path / "none.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(RobotDescriptionError, match="a mapping"):
        load_description(tmp_path / "list.yaml")
    with pytest.raises(ConfigError, match="robot.description") as err:
        load_config(None, {"robot.description": "no_such_robot"})
    assert "\n" not in str(err.value)
    # a path in a config file is relative to that file
    _write(tmp_path, _preset_values(), "copy")  # the preset in another folder: the same robot
    shutil.copytree(ROBOTS_DIR / "husky_panda", tmp_path / "copy")
    (tmp_path / "cfg.yaml").write_text("robot:\n  description: copy.yaml\n")
    cfg = load_config(tmp_path / "cfg.yaml")
    assert load_description(cfg.robot.description).hash == load_description("husky_panda").hash


def test_joint_limits_left_out_are_read_from_the_urdf(tmp_path):
    values = _preset_values()
    del values["arm"]["lower"], values["arm"]["upper"]
    r = load_description(_write(tmp_path, values))
    assert r.arm.lower == load_description("husky_panda").arm.lower and r.arm.upper[3] == 0.0
    assert r.hash == load_description("husky_panda").hash  # the same robot


def test_the_hash_is_the_fields_and_not_the_file(tmp_path):
    a = load_description("husky_panda")
    values = _preset_values()
    values["models"] = {"stage1": "elsewhere.pt"}  # the models are not the robot
    b = load_description(_write(tmp_path, values))
    assert a.hash == b.hash and len(a.hash) == 16
    values["base"]["check_pad"] = 0.02
    assert load_description(_write(tmp_path, values, "other")).hash != a.hash


def test_switching_the_robot_switches_every_footprint_check(restore_robot):
    from vbm.common.workspace import DEFAULT_WORKSPACE as ws
    from vbm.policy.navigation import costmap_from_occupancy
    from vbm.policy.robot import clear_poses, footprint_collides

    box = np.array([[0.0, 0.0, 0.0, 0.2, 0.2]])
    pose = np.array([0.56, 0.0, 0.0])  # 0.36 m of clearance: the Husky's chassis reaches, the small base does not
    occ = np.zeros(ws.shape, bool)
    occ[80, 80] = True
    husky = (
        bool(footprint_collides(pose, box)),
        int(clear_poses(occ, ws).sum()),
        int(costmap_from_occupancy(occ).sum()),
    )
    use_robot("box_iiwa")
    small = (
        bool(footprint_collides(pose, box)),
        int(clear_poses(occ, ws).sum()),
        int(costmap_from_occupancy(occ).sum()),
    )
    assert husky[0] and not small[0] and small[1] > husky[1] and small[2] > husky[2]


def test_models_carry_their_robot_and_another_robot_refuses_them(restore_robot):
    from vbm.policy.model_robot import ModelRobotError, check_models, model_stamp, robot_stamp

    husky = robot_stamp()
    assert check_models({"stage-1 model a.pt": {"robot": husky}, "old b.pt": {}}) is None  # unstamped = the preset
    assert model_stamp({})["hash"] == husky["hash"]
    use_robot("box_iiwa")
    with pytest.raises(ModelRobotError) as err:
        check_models({"stage-1 model a.pt": {"robot": husky}})
    msg = str(err.value)
    assert "\n" not in msg and "husky_panda" in msg and "box_iiwa" in msg and "allow_other_robot" in msg
    note = check_models({"stage-1 model a.pt": {"robot": husky}}, allow_other=True)
    assert note.startswith("model trained for robot husky_panda")


def test_the_shipped_models_are_stamped_and_refused_for_the_second_robot(restore_robot):
    """The shipped Husky models with box_iiwa: a one-line refusal naming both robots; with the override every
    decision says which robot the model was trained for."""
    from vbm.common.config import PolicySettings
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.model import Stage1Policy
    from vbm.policy.model_robot import ModelRobotError
    from vbm.policy.plan import Policy
    from vbm.policy.runtime import SHIPPED_STAGE2, OnnxStage1, OnnxStage2
    from vbm.policy.stage1_spec import SHIPPED

    husky = load_description("husky_panda")
    assert Stage1Policy.load().meta["robot"]["hash"] == husky.hash
    assert OnnxStage1.load().meta["robot"]["hash"] == husky.hash
    assert OnnxStage2.load(SHIPPED_STAGE2).meta["robot"]["hash"] == husky.hash
    use_robot("box_iiwa")
    with pytest.raises(ModelRobotError, match="box_iiwa"):  # vbm-eval stage1 --ckpt, vbm-train stage2 --stage1 CKPT
        Stage1Policy.load(SHIPPED)
    own = Stage1Policy.load()  # no path: the robot's own model (robots/box_iiwa/, models: in its description)
    assert own.meta["robot"]["hash"] == load_description("box_iiwa").hash
    with pytest.raises(ModelRobotError) as err:
        Policy(stage1=None, stage2_path=SHIPPED_STAGE2, selector="gnn")
    assert "husky_panda" in str(err.value) and "box_iiwa" in str(err.value) and "\n" not in str(err.value)
    pol = Policy(stage1=None, stage2_path=SHIPPED_STAGE2, settings=PolicySettings(allow_other_robot=True))
    m = np.load(Path(__file__).parent / "data" / "ortho_seed0.npz")
    plan = pol.plan(OrthoMap(m["rgb"], m["height"], m["known"]), tuple(m["robot_pose"]))
    assert "model trained for robot husky_panda" in plan.note and plan.extra["model_robot"] == pol.robot_note


def test_the_second_robot_builds_renders_and_reaches(restore_robot):
    pytest.importorskip("pybullet")
    from vbm.sim.world import robot as R
    from vbm.sim.world.bullet import SimWorld

    desc = use_robot("box_iiwa")
    with SimWorld() as world:
        rb = world.robot
        assert rb.desc.name == "box_iiwa" and len(rb.arm_joints) == 7 and len(rb.wheel_links) == 4
        assert world.colours[(rb.base, rb.base_links[-1])] == tuple(desc.look.base_colour)
        rb.set_base((0.0, 0.0, 0.0))
        mount = rb.mount_xy((0.0, 0.0, 0.0))
        target = np.array([mount[0] + 0.65, 0.1, 0.6375])
        ok, pos_err, orn_err, q = rb.solve_grasp(target, R.grasp_yaw_for(mount, target[:2], None))
        assert ok and pos_err <= desc.grasp.ik_pos_tol and not rb.arm_hits_base(), (pos_err, orn_err)
        ok_far, *_ = rb.solve_grasp(np.array([mount[0] + 1.5, 0.0, 0.6375]), 0.0)
        assert not ok_far


def test_vbm_irm_robot_writes_the_maps_beside_the_description(tmp_path, restore_robot):
    """A copy of box_iiwa on a coarse grid: one map per table height, beside the copy; the planner interpolates
    between them (the poses both reach)."""
    pytest.importorskip("pybullet")
    from typer.testing import CliRunner

    from vbm.policy.irm import load_irm, shipped_heights, snap_irm
    from vbm.sim.studies.tables import irm_app

    values = yaml.safe_load((ROBOTS_DIR / "box_iiwa.yaml").read_text())
    values.update(name="tiny", irm={"extent": [-0.5, 1.0, -0.5, 0.5], "res": 0.1, "erode": 0})
    (tmp_path / "tiny").mkdir()
    shutil.copy(ROBOTS_DIR / "box_iiwa" / "base.urdf", tmp_path / "tiny" / "base.urdf")
    path = _write(tmp_path, values, "tiny")
    res = CliRunner().invoke(irm_app, ["--robot", str(path), "--table-heights", "0.5,0.7", "--quiet"])
    assert res.exit_code == 0, res.output
    desc = load_description(path)
    assert shipped_heights(desc) == [0.538, 0.737]  # as the file names give them (mm)
    lo, hi = (load_irm(h, desc) for h in shipped_heights(desc))
    assert lo.reach.shape == (11, 16) and 0 < lo.reach.sum() < lo.reach.size
    mid = snap_irm(0.6375, robot=desc)
    assert np.array_equal(mid.reach, lo.reach & hi.reach) and mid.grasp_height == 0.6375
    with np.load(tmp_path / "tiny" / "irm_h0538.npz") as d:
        assert str(d["robot_hash"]) == desc.hash
    bad = CliRunner().invoke(irm_app, ["--robot", str(path), "--table-heights", "0.5,x"])
    assert bad.exit_code == 2 and "--table-heights" in bad.output


def test_ship_stamps_a_checkpoint_without_a_robot_and_keeps_the_weights(tmp_path):
    import torch

    from vbm.policy.gnn import CHECKPOINT_KIND
    from vbm.train.ship import main as ship_main
    from vbm.train.ship import ship

    src = tmp_path / "old.pt"
    weights = {"w": torch.arange(4.0)}
    torch.save({"kind": CHECKPOINT_KIND, "state_dict": weights, "meta": {"node_dim": 3}}, src)
    out = ship(src, tmp_path / "new.pt")
    back = torch.load(tmp_path / "new.pt", weights_only=False)
    assert torch.equal(back["state_dict"]["w"], weights["w"]) and back["meta"]["node_dim"] == 3
    assert out["meta"]["robot"]["hash"] == load_description("husky_panda").hash
    with pytest.raises(SystemExit) as err:  # a stamp is never changed to another robot
        ship_main([str(tmp_path / "new.pt"), str(tmp_path / "x.pt"), "--robot", "box_iiwa"])
    assert err.value.code == 2


def test_a_datagen_shard_is_made_for_the_robot_its_job_names(tmp_path, restore_robot):
    """The shard job (what the pool and Ray run) builds the world for the job's robot, records the dataset's robot
    beside the shards and refuses a folder made for another robot."""
    pytest.importorskip("pybullet")
    from vbm.sim.datagen.scenes import _shard_job, _Worker, read_shard
    from vbm.sim.world.config import SceneConfig

    ws = SceneConfig().workspace
    cfg = SceneConfig().model_dump(mode="json")
    _Worker.init()
    index, n, _, skipped = _shard_job((str(tmp_path / "shard_00000.npz"), 0, [0], cfg, "box_iiwa"))
    assert (index, n) == (0, 1) and _Worker.world.robot.desc.name == "box_iiwa"
    rec = yaml.safe_load((tmp_path / "robot.json").read_text())
    assert rec["hash"] == load_description("box_iiwa").hash and rec["fields"]["arm"]["ee_link"] == "lbr_iiwa_link_7"
    (sample,) = read_shard(tmp_path / "shard_00000.npz", ws)
    assert tuple(load_description("box_iiwa").look.arm_colour) in {tuple(c) for c in sample.rgb.reshape(-1, 3)}
    with pytest.raises(ValueError, match="box_iiwa"):
        _shard_job((str(tmp_path / "shard_00001.npz"), 1, [1], cfg, "husky_panda"))
    _Worker.world.close()
    _Worker.init()


def test_vbm_run_and_vbm_robot_take_a_robot_description():
    from typer.testing import CliRunner

    from vbm.execution.run_cli import app as run_app
    from vbm.sim.robot.cli import app as robot_app

    for app, args in ((run_app, []), (robot_app, ["--sim"])):
        res = CliRunner().invoke(app, [*args, "--robot-description", "no_such_robot", "--dump-config"])
        assert res.exit_code == 2 and "robot.description" in res.output, res.output
    res = CliRunner().invoke(run_app, ["--robot-description", "box_iiwa", "--dump-config"])
    assert res.exit_code == 0 and "description: box_iiwa" in res.output


def test_a_robot_plans_with_its_own_models(tmp_path, restore_robot):
    """``models:`` in a description: the planner loads that robot's checkpoints instead of the shipped ones (here
    copies of the shipped ones, so their stamp is the preset's and the override is needed)."""
    from vbm.common.config import PolicySettings
    from vbm.policy.plan import Policy
    from vbm.policy.runtime import SHIPPED_STAGE2
    from vbm.policy.stage1_spec import SHIPPED

    values = yaml.safe_load((ROBOTS_DIR / "box_iiwa.yaml").read_text())
    values["models"] = {"stage1": "s1.pt", "stage2": "s2.pt"}
    shutil.copytree(ROBOTS_DIR / "box_iiwa", tmp_path / "mine")
    shutil.copy(SHIPPED, tmp_path / "mine" / "s1.pt")
    shutil.copy(SHIPPED_STAGE2, tmp_path / "mine" / "s2.pt")
    desc = use_robot(_write(tmp_path, values, "mine"))
    assert desc.hash == load_description("box_iiwa").hash  # the models are not the robot
    pol = Policy(settings=PolicySettings(allow_other_robot=True, runtime="torch"))
    assert pol.stage1.path == tmp_path / "mine" / "s1.pt" and pol.stage2.path == tmp_path / "mine" / "s2.pt"
    assert "model trained for robot husky_panda" in pol.robot_note


def test_the_second_robot_runs_the_live_loop_on_its_own_models(tmp_path, restore_robot):
    """``vbm-run --robot-description box_iiwa``: its shipped models (robots/box_iiwa/, trained for it) plan, no
    override needed, and the simulated robot grasps."""
    pytest.importorskip("pybullet")
    import json

    from typer.testing import CliRunner

    from vbm.execution.run_cli import app as run_app

    out = tmp_path / "run.json"
    args = ["--robot-description", "box_iiwa", "--planner", "vbm", "--episodes", "2", "--seed", "0", "--json", str(out)]
    res = CliRunner().invoke(run_app, args)
    assert res.exit_code == 0, res.output
    run = json.loads(out.read_text())
    assert run["success_rate"] == 1.0 and "model trained for robot" not in res.output
