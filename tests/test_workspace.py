import numpy as np
import pytest
from pydantic import ValidationError

from vbm.common.workspace import DEFAULT_WORKSPACE as WS
from vbm.common.workspace import Workspace


def test_defaults():
    assert WS.shape == (160, 160) and WS.n_rot == 8 and WS.pixel == pytest.approx(0.03)


def test_pix_world_round_trip():
    rng = np.random.default_rng(0)
    vu = rng.integers(0, 160, size=(500, 2))
    assert (WS.world_to_pix(WS.pix_to_world(vu)) == vu).all()
    xy = rng.uniform(-2.4, 2.4, size=(500, 2))
    back = WS.pix_to_world(WS.world_to_pix(xy))
    assert np.abs(back - xy).max() <= WS.pixel / 2 + 1e-9


def test_image_axes():
    # +x to the right (column grows), +y up (row shrinks); corners
    assert tuple(WS.world_to_pix(np.array([-2.39, 2.39]))) == (0, 0)
    assert tuple(WS.world_to_pix(np.array([2.39, -2.39]))) == (159, 159)
    a, b = WS.world_to_pix(np.array([[0.0, 0.0], [0.3, 0.0]]))
    assert b[1] > a[1] and b[0] == a[0]


def test_rot90_is_ccw_rotation_of_the_room():
    img = np.zeros(WS.shape)
    p = np.array([1.0, 0.5])
    img[tuple(WS.world_to_pix(p))] = 1
    rot = np.rot90(img, 1, axes=(-2, -1))
    q = np.array([-p[1], p[0]])  # CCW 90 deg about the centre
    assert rot[tuple(WS.world_to_pix(q))] == 1


def test_yaw_bins_round_trip():
    k = np.arange(-8, 16)
    assert (WS.yaw_to_bin(WS.bin_to_yaw(k)) == np.mod(k, 8)).all()
    assert WS.yaw_to_bin(2 * np.pi - 0.1) == 0 and WS.yaw_to_bin(np.pi / 4 + 0.3) == 1
    pose = np.array([[0.31, -1.2, 3 * np.pi / 4]])
    kvu = WS.pose_to_index(pose)
    assert (WS.pose_to_index(WS.index_to_pose(kvu)) == kvu).all()


def test_bad_workspace():
    with pytest.raises(ValidationError, match="whole number"):
        Workspace(x_max=2.41)
    with pytest.raises(ValidationError):
        Workspace(pixel=-1)


def test_mask_to_kvu_is_argwhere():
    from vbm.common.workspace import mask_to_kvu, true_box

    rng = np.random.default_rng(4)
    for density, box in ((0.3, (slice(None), slice(None))), (0.2, (slice(40, 60), slice(7, 9))), (0.0, (0, 0))):
        m = np.zeros((8, 160, 160), bool)
        m[:, box[0], box[1]] = rng.random(m[:, box[0], box[1]].shape) < density
        got = mask_to_kvu(m)
        assert got.dtype == np.int64 and np.array_equal(got, np.argwhere(m).reshape(-1, 3))
    m = np.zeros((2, 5, 6), bool)
    m[1, 4, 5] = m[0, 1, 2] = True
    assert true_box(m.any(axis=0)) == (1, 5, 2, 6) and true_box(np.zeros((3, 3), bool)) is None
