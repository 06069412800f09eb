"""The planner draws its own robot into the map as training saw it (``vbm.policy.robot.stamp_self``)."""

import numpy as np
import pytest

from vbm.mapping.pipeline import build_map, usable_views
from vbm.policy.robot import ROBOT_TOP, self_mask, stamp_self
from vbm.sim.rig.mapper import simulate_views
from vbm.sim.world.oracle import a_valid


def _iou(prob, target):
    p, t = prob >= 0.5, target.astype(bool)
    return float((p & t).sum() / max((p | t).sum(), 1))


@pytest.fixture(scope="module")
def room(world):
    """Seed 500101 (never trained on): the analytic map and the camera-path map of the same room."""
    sim = simulate_views(500101, 20, world=world)
    cam = build_map(usable_views(sim.views)[0], sim.rig.true_poses, sim.truth.workspace).ortho
    return sim, cam


def test_the_stamp_reproduces_the_analytic_robot(room):
    sim, _ = room
    tr, r = sim.truth, sim.scene.robot
    before = tr.height.copy()
    st = stamp_self(tr, r)
    assert np.array_equal(tr.height, before), "the input map must not change"
    box = self_mask(r, tr.workspace)
    off = np.abs(st.height - tr.height) > 0.01
    assert off[~box].sum() == 0 and off.sum() <= 0.03 * box.sum()
    assert st.known[box].all() and ROBOT_TOP.exists()
    far = stamp_self(tr, (50.0, 50.0, 0.0))  # a robot off the map changes nothing
    assert far is tr


def test_stage1_works_on_camera_maps_once_the_robot_is_stamped(room):
    """Cameras see the robot's meshes: stage 1 collapses there; with the stamp it is back near the analytic map."""
    from vbm.policy.model import Stage1Policy

    sim, cam = room
    pol = Stage1Policy.load(None)
    r, target = sim.scene.robot, a_valid(sim.scene, sim.truth.workspace)
    analytic = _iou(pol.predict(sim.truth, r), target)
    raw = _iou(pol.predict(cam, r), target)
    stamped = _iou(pol.predict(stamp_self(cam, r), r), target)
    assert raw < 0.3 and stamped > 0.7 and stamped > analytic - 0.1, (analytic, raw, stamped)


def test_corruption_statistics_command(tmp_path):
    """``vbm-eval corruption``: paired camera-path / analytic maps, statistics per cell class."""
    import json

    from typer.testing import CliRunner

    from vbm.sim.studies.cli import app
    from vbm.sim.studies.corruption import CLASSES, CorruptionModel
    from vbm.train.augment import CameraLook

    out, look = tmp_path / "c.json", tmp_path / "look.json"
    args = ["corruption", "--scenes", "1", "--seed", "500101", "--frames", "3", "--out", str(out)]
    args += ["--look-out", str(look)]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    m = CorruptionModel.load(out)
    assert set(m.classes) == set(CLASSES) and m.scenes == 1 and json.loads(out.read_text())["frames"] == 3
    assert m.classes["robot"].outlier > 5 * m.classes["flat"].outlier  # the meshes: where the maps differ
    lk = CameraLook.load(look)
    o = np.asarray(lk.outer)
    # the cameras see the boxes' sides: some cells just outside an edge hold part of the side, darker than the top
    assert lk.scenes == 1 and 0.05 < 1 - o[:, 0].mean() < 0.95 and np.median(o[o[:, 0] < 0.5, 2:]) < 1.0
    assert 0.9 < lk.top_ratio[0] < 1.0 and abs(lk.top_dh[0]) < 0.02 and "camera look: outer rim" in r.output


def test_the_shipped_camera_look_gives_analytic_maps_the_camera_rim():
    """:func:`vbm.train.augment.corrupt` with the fitted look on a box: only the cells around its edges and its
    top change (the robot's cells not at all), the same seed gives the same map, unknown cells are black."""
    from vbm.common.workspace import DEFAULT_WORKSPACE as ws
    from vbm.policy.robot import self_mask
    from vbm.train.augment import INNER, OUTER, TOP, CameraLook, cell_kinds, corrupt

    look = CameraLook.load()
    assert look.scenes >= 10 and len(look.outer) >= 1000
    H, W = ws.shape
    height = np.zeros((H, W), np.float32)
    rgb = np.full((H, W, 3), 200, np.uint8)
    height[40:80, 50:110], rgb[40:80, 50:110] = 0.6, 150  # a table
    keep = self_mask((1.5, -1.5, 0.3), ws)
    height[keep], rgb[keep] = 0.4, 90  # the robot, drawn as the planner draws it
    kind = cell_kinds(height)
    assert (kind[39, 60], kind[40, 60], kind[60, 80], kind[20, 20]) == (OUTER, INNER, TOP, 0)
    a = corrupt(rgb, height, look, np.random.default_rng(3), keep=keep)
    b = corrupt(rgb, height, look, np.random.default_rng(3), keep=keep)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c_rgb, c_h, known = a
    assert np.array_equal(c_h[keep], height[keep]) and np.array_equal(c_rgb[keep], rgb[keep].astype(np.float32))
    changed = (np.abs(c_h - height) > 1e-6) | (np.abs(c_rgb - rgb).max(-1) > 0.5)
    rim = np.isin(kind, (OUTER, INNER, TOP))
    assert changed[~rim & known].sum() == 0 and changed[kind == OUTER].mean() > 0.2
    assert (c_h[kind == OUTER] <= 0.6 + 1e-6).all() and (c_rgb[~known] == 0).all() and (c_h[~known] == 0).all()


def test_a_bad_camera_look_is_refused_with_its_name(tmp_path):
    import pytest

    from vbm.train.augment import CameraLook

    with pytest.raises(FileNotFoundError, match="no camera-look model"):
        CameraLook.load(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"outer": [[1, 2]], "inner": [[0, 1, 1, 1]]}')
    with pytest.raises(ValueError, match="bad.json"):
        CameraLook.load(bad)


def test_the_shipped_robot_table_is_the_simulators_robot(tmp_path):
    """``python -m vbm.sim.world.robot_template`` re-makes ``policy/data/robot_top.npz`` exactly (robot model changed
    without re-making the table: this fails)."""
    from typer.testing import CliRunner

    from vbm.sim.world.robot_template import app

    out = tmp_path / "top.npz"
    r = CliRunner().invoke(app, ["--out", str(out)])
    assert r.exit_code == 0, r.output
    with np.load(out) as new, np.load(ROBOT_TOP) as shipped:
        for k in ("height", "rgb", "origin", "step"):
            assert np.array_equal(new[k], shipped[k]), k


def test_footprint_hits_counts_the_cells_under_every_footprint():
    """The planner's footprint check (one FFT per map, cached kernel spectra, float32) equals the direct count
    of occupied cell centres under the footprint grown by half a cell, on random maps of every density; the
    kernel holds every cell whose centre the footprint itself covers and a rim around them."""
    from vbm.common.workspace import DEFAULT_WORKSPACE as ws
    from vbm.policy.robot import footprint_hits, footprint_kernel

    rng = np.random.default_rng(0)
    K, H, W = ws.n_rot, *ws.shape
    for density in (0.0, 0.002, 0.05, 0.5, 1.0):
        occ = rng.random(ws.shape) < density
        hits = footprint_hits(occ, ws)
        for _ in range(40):
            k, v, u = int(rng.integers(K)), int(rng.integers(H)), int(rng.integers(W))
            kern = footprint_kernel(ws, k).astype(bool)
            r = kern.shape[0] // 2
            pad = np.pad(occ, r)
            assert hits[k, v, u] == bool((pad[v : v + 2 * r + 1, u : u + 2 * r + 1] & kern).any()), (density, k, v, u)
    for k in range(K):
        over, centre = footprint_kernel(ws, k).astype(bool), footprint_kernel(ws, k, 0.0).astype(bool)
        assert (centre <= over).all() and 0 < over.sum() - centre.sum() < 0.5 * centre.sum()


def test_a_table_beside_the_arm_stays_an_obstacle():
    """The robot's box reaches ahead of the bumper for the arm: a tall cell there away from the robot's model is
    not the robot (camera maps, room 1030017: a goal swept 8.7 cm into a table there)."""
    from vbm.common.workspace import DEFAULT_WORKSPACE as WS
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.robot import cell_centres, map_occupancy, robot_cells

    robot = np.array([0.0, 0.0, 0.0])
    box = self_mask(robot, WS)
    xy = cell_centres(WS)
    table = (xy[..., 0] > 0.62) & (np.abs(xy[..., 1] - 0.3) < 0.06)  # ahead of the bumper, beside the arm
    assert (box & table).any()
    height = np.where(table, 0.6, 0.0).astype(np.float32)
    om = OrthoMap(np.zeros((*WS.shape, 3), np.uint8), height, workspace=WS)
    own = robot_cells(om, robot)
    assert np.array_equal(own, box & ~table)
    assert map_occupancy(om, robot)[box & table].all()  # an obstacle for the footprint check
    st = stamp_self(om, robot)
    assert np.array_equal(st.height[box & table], height[box & table])  # the stamp leaves it
    empty = OrthoMap(np.zeros((*WS.shape, 3), np.uint8), np.zeros(WS.shape, np.float32), workspace=WS)
    robot_drawn = stamp_self(empty, robot)
    assert robot_cells(robot_drawn, robot).sum() == box.sum()  # the robot's own model: all its own


def test_the_floor_the_robot_hides_beside_its_box_is_its_shadow():
    """Unknown cells a few cells around the robot's box are the floor its body hides from the cameras: the
    robot's, stamped as floor; unknown cells farther out, and known tall cells beside it, still block (camera maps,
    room 1010026: one such cell blocked every grasping pose)."""
    from scipy.ndimage import binary_dilation

    from vbm.common.config import PolicySettings
    from vbm.common.workspace import DEFAULT_WORKSPACE as WS
    from vbm.mapping.orthomap import OrthoMap
    from vbm.policy.robot import SHADOW_CELLS, map_occupancy, robot_cells

    assert SHADOW_CELLS == PolicySettings().shadow_cells == 3  # the planner's and the goal check's agree
    robot = np.array([0.3, -0.2, 0.4])
    box = self_mask(robot, WS)
    ring1 = binary_dilation(box, np.ones((3, 3), bool)) & ~box
    ring2 = binary_dilation(box, np.ones((3, 3), bool), iterations=2) & ~box & ~ring1
    known = np.ones(WS.shape, bool)
    v1, v2 = np.argwhere(ring1)[[0, len(np.argwhere(ring1)) // 2]], np.argwhere(ring2)[0]
    known[tuple(v1.T)] = False  # two shadow cells
    known[tuple(v2)] = False  # one cell farther out
    height = np.zeros(WS.shape, np.float32)
    tall = np.argwhere(ring1)[-1]
    height[tuple(tall)] = 0.5  # a box right beside the robot, seen
    om = OrthoMap(np.zeros((*WS.shape, 3), np.uint8), height, known, workspace=WS)
    own = robot_cells(om, robot, 1)
    assert own[tuple(v1.T)].all() and not own[tuple(v2)] and not own[tuple(tall)]
    assert np.array_equal(own & ~box, ~known & ring1)
    assert robot_cells(om, robot)[tuple(v2)] and robot_cells(om, robot, 2)[tuple(v2)]  # 3 (the default), 2 reach it
    occ = map_occupancy(om, robot, shadow=1)
    assert not occ[tuple(v1.T)].any() and occ[tuple(v2)] and occ[tuple(tall)]
    st = stamp_self(om, robot, 1)
    assert st.known[tuple(v1.T)].all() and (st.height[tuple(v1.T)] == 0).all() and not st.known[tuple(v2)]
    far = np.ones(WS.shape, bool)
    ring4 = binary_dilation(box, np.ones((3, 3), bool), iterations=4) & ~box
    far[tuple(np.argwhere(ring4 & ~binary_dilation(box, np.ones((3, 3), bool), iterations=3))[0])] = False
    beyond = OrthoMap(om.rgb, height, far, workspace=WS)
    assert not (robot_cells(beyond, robot) & ~box).any() and map_occupancy(beyond, robot)[~far].all()  # 4 out: blocks
    # 0: as before, the shadow blocks
    assert np.array_equal(robot_cells(om, robot, 0), robot_cells(om, robot, 0) & box)
    assert map_occupancy(om, robot, shadow=0)[tuple(v1.T)].all()
    assert not stamp_self(om, robot, 0).known[tuple(v1.T)].any()
