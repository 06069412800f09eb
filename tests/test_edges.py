"""Edge points (vbm.mapping.edges) and the fitted boxes' sides put where they say (vbm.policy.boxes.refine_edges):
the estimate on a blurred top, a shadow by an edge, too few points, the fit on a map's cells with and without
them, the points a map keeps, and their way through saved maps and recordings."""

import numpy as np
import pytest

from vbm.common.geometry import points_in_rect
from vbm.common.workspace import Workspace
from vbm.logs.recorder import McapRecorder
from vbm.logs.replay import _decode_points, read_recording, same_map
from vbm.mapping.edges import border_band, edge_points_from
from vbm.mapping.orthomap import OrthoMap, OrthoMapError
from vbm.mapping.saved import load_ortho, save_ortho
from vbm.policy.boxes import EDGE_MARGIN, EDGE_YAW_MAX, EDGE_YAW_MIN, fit_components, refine_edges

TRUE = np.array([0.1, -0.2, 0.3, 0.40, 0.25])  # (cx, cy, yaw, hx, hy)
TOP = 0.7


def _edges(rect):
    """The four sides' distances along the rectangle's own axes from TRUE's centre: +a, -a, +b, -b."""
    c, s = np.cos(TRUE[2]), np.sin(TRUE[2])
    d = rect[:2] - TRUE[:2]
    a, b = d @ [c, s], d @ [-s, c]
    return np.array([a + rect[3], rect[3] - a, b + rect[4], rect[4] - b])


def _world(rect, a, b):
    """Box-frame coordinates (a along ``rect``'s yaw, b across, m from its centre) -> world (x, y), m."""
    c, s = np.cos(rect[2]), np.sin(rect[2])
    return rect[0] + a * c - b * s, rect[1] + a * s + b * c


def _along(points, rect):
    """(N, 3) world points -> (N,) their distance along ``rect``'s yaw from its centre, m."""
    return (points[:, 0] - rect[0]) * np.cos(rect[2]) + (points[:, 1] - rect[1]) * np.sin(rect[2])


def _on_top(rng, rect, a, b, blur):
    """Box-frame points (a, b) on ``rect``'s top as (N, 3) float32 world points, blurred by ``blur`` m (1-sigma)
    across and 1 mm in height."""
    x, y = _world(rect, a, b)
    x, y = x + rng.normal(0, blur, len(a)), y + rng.normal(0, blur, len(a))
    return np.stack([x, y, TOP + rng.normal(0, 0.001, len(a))], axis=1).astype(np.float32)


def _top_points(rng, n=60000, blur=0.003, rect=TRUE, drop=None):
    """Points uniform on ``rect``'s top, blurred across by ``blur`` m (1-sigma), 1 mm in height; ``drop``: a
    function of the box-frame (a, b) that leaves points out."""
    a = rng.uniform(-rect[3], rect[3], n)
    b = rng.uniform(-rect[4], rect[4], n)
    keep = np.ones(n, bool) if drop is None else ~drop(a, b)
    a, b = a[keep], b[keep]
    return _on_top(rng, rect, a, b, blur)


def _grown(rect, d):
    """``rect`` with its sides +a, -a, +b, -b moved out by ``d`` (4,) m."""
    c, s = np.cos(rect[2]), np.sin(rect[2])
    ma, mb = (d[0] - d[1]) / 2, (d[2] - d[3]) / 2
    return np.array(
        [
            rect[0] + c * ma - s * mb,
            rect[1] + s * ma + c * mb,
            rect[2],
            rect[3] + (d[0] + d[1]) / 2,
            rect[4] + (d[2] + d[3]) / 2,
        ]
    )


def test_refined_edges_land_on_the_blurred_tops_edge_and_a_shadow_keeps_its_side():
    rng = np.random.default_rng(0)
    fitted = _grown(TRUE, np.array([0.008, 0.012, 0.005, 0.015]))
    out, moved = refine_edges(fitted, _top_points(rng))
    assert moved.all() and out[2] == fitted[2]
    # each side within 1 mm of the true edge plus the margin (the fitted ones were 5-15 mm out)
    np.testing.assert_allclose(_edges(out) - _edges(TRUE), EDGE_MARGIN, atol=0.0015)
    # a wider blur moves the extreme points out, not the estimate
    out, _ = refine_edges(fitted, _top_points(rng, blur=0.006))
    np.testing.assert_allclose(_edges(out) - _edges(TRUE), EDGE_MARGIN, atol=0.002)
    # a shadow on the top by the +a edge (the last 2 cm unseen): that side keeps its fitted edge (put out by at most
    # what a turn of the rectangle takes in at its corners)
    out, moved = refine_edges(fitted, _top_points(rng, drop=lambda a, b: a > TRUE[3] - 0.02))
    assert moved.tolist() == [False, True, True, True]
    turn = abs(out[2] - fitted[2])
    assert turn <= EDGE_YAW_MAX
    assert 0 <= _edges(out)[0] - _edges(fitted)[0] <= turn * fitted[4] + 1e-9
    # points of what stands on the top (a cube 5 cm higher) are not the top's
    cube = _top_points(rng, 4000, rect=np.array([*TRUE[:2] + 0.3, 0.0, 0.03, 0.03]))
    cube[:, 2] += 0.05
    out2, _ = refine_edges(fitted, np.concatenate([_top_points(rng), cube]))
    np.testing.assert_allclose(_edges(out2) - _edges(TRUE), EDGE_MARGIN, atol=0.0015)


def _corners(rect):
    """(4, 2) corners of a (5,) rectangle, m."""
    c, s = np.cos(rect[2]), np.sin(rect[2])
    a = np.array([1, 1, -1, -1]) * rect[3]
    b = np.array([1, -1, -1, 1]) * rect[4]
    return rect[:2] + np.stack([a * c - b * s, a * s + b * c], axis=1)


def _pixel_top(rng, rect, step=0.006, blur=0.003, turn=0.3):
    """Points on ``rect``'s top as a camera's pixels fall on it: a grid of ``step`` m turned ``turn`` rad against
    the box (a room's edge points: every second pixel, 6-9 mm apart), each blurred by ``blur`` m (1-sigma)."""
    r = rect[3] + rect[4]
    u, v = (g.ravel() + rng.uniform(0, step) for g in np.meshgrid(*[np.arange(-r, r, step)] * 2))
    a, b = u * np.cos(turn) - v * np.sin(turn), u * np.sin(turn) + v * np.cos(turn)
    keep = (np.abs(a) < rect[3]) & (np.abs(b) < rect[4])
    a, b = a[keep], b[keep]
    return _on_top(rng, rect, a, b, blur)


def test_a_box_fitted_turned_is_turned_onto_its_tops_sides():
    rng = np.random.default_rng(4)
    table = np.array([0.1, -0.2, 0.3, 0.80, 0.40])  # a 1.6 x 0.8 m table
    for off_deg in (0.7, -0.5, 1.2, -1.0):
        fitted = _grown(table, np.array([0.006, 0.009, 0.007, 0.005]))
        fitted[2] += np.radians(off_deg)  # the cells' fit: its yaw off, 10-17 mm at the corners
        fitted[3:] += np.radians(abs(off_deg)) * table[[4, 3]]  # and wide enough to hold the box
        assert points_in_rect(_corners(table), fitted, 1e-9).all()
        pts = _pixel_top(rng, table)
        out, moved = refine_edges(fitted, pts)
        assert moved.all()
        assert abs(np.degrees(out[2] - table[2])) < 0.1
        # every corner within 4.5 mm of the true one (the margin: 1 mm out; a side's spread: +-2 mm)
        assert np.linalg.norm(_corners(out) - _corners(table), axis=1).max() < 0.0045
        # without the turn (policy.edge_yaw_faces off) the corners stay out by the fit's yaw
        flat, _ = refine_edges(fitted, pts, yaw_faces=False)
        assert flat[2] == fitted[2]
        assert np.linalg.norm(_corners(flat) - _corners(table), axis=1).max() > 0.006
    # a turn too small to matter is left alone; where the points would turn the box further than they are believed
    # to, its sides cannot be placed for its yaw either: it stays as fitted
    fitted = _grown(table, np.full(4, 0.006))
    fitted[2] += np.radians(EDGE_YAW_MIN) / 3
    out, moved = refine_edges(fitted, _pixel_top(rng, table))
    assert out[2] == fitted[2] and moved.all()
    fitted = _grown(table, np.full(4, 0.006))
    fitted[2] += np.radians(2.5)
    fitted[3:] += np.radians(2.5) * table[[4, 3]]
    out, moved = refine_edges(fitted, _pixel_top(rng, table))
    assert np.array_equal(out, fitted) and not moved.any()
    # turned, a side the points do not place (a shadow by it) still holds the side as fitted
    fitted = _grown(table, np.array([0.006, 0.009, 0.007, 0.005]))
    fitted[2] += np.radians(0.7)
    fitted[3:] += np.radians(0.7) * table[[4, 3]]
    shadowed = _pixel_top(rng, table)
    out, moved = refine_edges(fitted, shadowed[_along(shadowed, table) < table[3] - 0.02])
    assert out[2] != fitted[2] and moved.tolist() == [False, True, True, True]
    side = _corners(fitted)[:2]  # the +a side's two corners as fitted: the turned side lies beyond both
    c, s = np.cos(out[2]), np.sin(out[2])
    assert ((side - out[:2]) @ [c, s] <= out[3] + 1e-9).all()


def test_a_small_box_is_turned_by_its_tops_smallest_extents():
    rng = np.random.default_rng(6)
    small = np.array([-0.3, 0.4, -0.4, 0.17, 0.14])  # 0.34 x 0.28 m: too short for the bins
    for off_deg in (2.5, -1.5, 3.0):
        fitted = _grown(small, np.full(4, 0.005))
        fitted[2] += np.radians(off_deg)
        fitted[3:] += np.radians(abs(off_deg)) * small[[4, 3]]
        two_views = np.concatenate([_pixel_top(rng, small, step=0.008, turn=t) for t in (0.3, 1.1)])
        out, moved = refine_edges(fitted, two_views)
        assert abs(np.degrees(out[2] - small[2])) < 0.75 and moved.all()  # (21 rooms' small boxes: 0.69 deg at worst)
        # every true corner held within 2 mm, none of the fitted ones' 5-12 mm left
        assert points_in_rect(_corners(small), out, 0.002).all()
        assert np.linalg.norm(_corners(out) - _corners(small), axis=1).max() < 0.005
        assert np.linalg.norm(_corners(fitted) - _corners(small), axis=1).max() > 0.008
    # a box long enough for the bins on two sides, fitted 2 deg off: the bins' two passes turn it further than they
    # are believed to alone, its smallest extents as far: turned (1210028's box, fitted 2.9 deg off)
    longer = np.array([-0.3, 0.4, -0.4, 0.17, 0.28])
    for off_deg in (2.0, -2.2):
        fitted = _grown(longer, np.full(4, 0.004))
        fitted[2] += np.radians(off_deg)
        fitted[3:] += np.radians(abs(off_deg)) * longer[[4, 3]]
        out, moved = refine_edges(fitted, _pixel_top(rng, longer))
        assert abs(np.degrees(out[2] - longer[2])) < 0.25 and moved.all()
        assert points_in_rect(_corners(longer), out, 0.002).all()
    # a top with too few points gives no yaw: the box stays as fitted (its sides placed at a wrong yaw would cut
    # into it at the corners)
    fitted = _grown(small, np.full(4, 0.005))
    fitted[2] += np.radians(2.0)
    out, moved = refine_edges(fitted, _pixel_top(rng, small, step=0.03))
    assert np.array_equal(out, fitted) and not moved.any()


def _face_points(rng, rect, side_a, n=600, low=0.2):
    """Points on the +a side face of ``rect`` (its vertical side at a = ``side_a`` m from its centre, from ``low``
    m up to just under the top), blurred by 2 mm across."""
    b = rng.uniform(-rect[4], rect[4], n)
    a = side_a + rng.normal(0, 0.002, n)
    z = rng.uniform(low, TOP - 0.02, n)
    return np.stack([*_world(rect, a, b), z], axis=1).astype(np.float32)


def test_a_side_fitted_far_out_is_placed_from_its_face_and_a_shadow_is_not():
    rng = np.random.default_rng(5)
    fitted = _grown(TRUE, np.array([0.021, 0.006, 0.006, 0.006]))  # the +a side 21 mm out: the top thins out
    top = _pixel_top(rng, TRUE, blur=0.001)  # a clean edge
    out, moved = refine_edges(fitted, top, yaw_faces=False)
    assert not moved[0]  # the top alone: its points end where a shadow would
    out, moved = refine_edges(fitted, np.concatenate([top, _face_points(rng, TRUE, TRUE[3])]))
    assert moved.all()
    assert 0 <= _edges(out)[0] - _edges(TRUE)[0] <= 0.003
    # the top's last 2 cm hidden (a shadow), its face at the true edge: the side never goes inside the face
    hidden = _pixel_top(rng, TRUE, blur=0.001)
    along = _along(hidden, TRUE)
    for out_m in (0.006, 0.021):
        for depth in (0.01, 0.02, 0.03):
            shadowed = np.concatenate([hidden[along < TRUE[3] - depth], _face_points(rng, TRUE, TRUE[3])])
            out, _ = refine_edges(_grown(TRUE, np.array([out_m, 0.006, 0.006, 0.006])), shadowed)
            assert _edges(TRUE)[0] - 0.0015 <= _edges(out)[0] <= _edges(TRUE)[0] + out_m + 1e-9
    # without its face the top alone cannot tell: the side stays as fitted
    out, moved = refine_edges(_grown(TRUE, np.full(4, 0.006)), hidden[along < TRUE[3] - 0.02])
    assert not moved[0] and _edges(out)[0] == pytest.approx(_edges(TRUE)[0] + 0.006)


def test_too_few_points_or_none_near_leave_the_rectangle_as_fitted():
    rng = np.random.default_rng(1)
    fitted = _grown(TRUE, np.full(4, 0.01))
    for pts in (_top_points(rng, 20), np.zeros((0, 3), np.float32), _top_points(rng) + np.float32([5, 0, 0])):
        out, moved = refine_edges(fitted, pts)
        assert not moved.any() and np.array_equal(out, fitted)
    # an edge never moves in by more than EDGE_MAX_IN: a top half seen (the rest dark) stops at 2 cm
    out, moved = refine_edges(fitted, _top_points(rng, drop=lambda a, b: a > 0.2))
    assert not moved[0] and moved[1:].all()


def test_the_fit_on_a_maps_cells_takes_the_points_edges_and_no_bleed_on_them():
    ws = Workspace(x_min=-1.2, x_max=1.2, y_min=-1.2, y_max=1.2, pixel=0.03)
    centres = ws.pix_to_world(np.stack(np.meshgrid(*map(np.arange, ws.shape), indexing="ij"), axis=-1))
    occ = points_in_rect(centres, _grown(TRUE, np.full(4, 0.012)))  # a fused map raises cells past the edge
    plain = fit_components(occ, ws, ragged=True, bleed=0.005)
    assert len(plain.rects) == 1
    pts = _top_points(np.random.default_rng(2))
    fitted = fit_components(occ, ws, ragged=True, bleed=0.005, points=pts)
    np.testing.assert_allclose(_edges(fitted.rects[0]) - _edges(TRUE), EDGE_MARGIN, atol=0.0015)
    assert np.abs(_edges(plain.rects[0]) - _edges(TRUE)).max() > 0.005  # the cells alone: mm out
    # on an exact map (not ragged) the points are not used; the same rectangle as without them
    exact = fit_components(occ, ws, points=pts)
    assert np.array_equal(exact.rects, fit_components(occ, ws).rects)


def test_a_map_keeps_the_high_points_by_its_raised_cells_border():
    ws = Workspace(x_min=-0.6, x_max=0.6, y_min=-0.6, y_max=0.6, pixel=0.03)
    h = np.zeros(ws.shape, np.float32)
    h[10:30, 10:30] = 0.7
    om = OrthoMap(np.zeros((*ws.shape, 3), np.uint8), h, np.ones(ws.shape, bool), ws)
    band = border_band(om, 2)
    assert band[10, 20] and band[8, 20] and band[12, 20] and not band[13, 20] and not band[20, 20]
    assert not band[7, 20]
    xy = ws.pix_to_world(np.array([[10, 20], [20, 20], [8, 20], [8, 20]]))
    pts = np.column_stack([xy, [0.7, 0.7, 0.7, 0.05]])  # by the border, deep inside, outside, outside but low
    kept = edge_points_from(pts, om, 2)
    assert kept.dtype == np.float32 and kept.shape == (2, 3)
    np.testing.assert_allclose(kept[:, :2], xy[[2, 0]], atol=1e-6)  # sorted by y from the +y edge (row 8 first)
    with pytest.raises(OrthoMapError, match="edge_points"):
        OrthoMap(om.rgb, om.height, om.known, ws, edge_points=np.zeros((3, 2), np.float32))


def test_edge_points_travel_through_saved_maps_and_recordings(tmp_path):
    ws = Workspace(x_min=-0.6, x_max=0.6, y_min=-0.6, y_max=0.6, pixel=0.03)
    rng = np.random.default_rng(3)
    pts = rng.normal(0, 0.3, (500, 3)).astype(np.float32)
    om = OrthoMap(np.zeros((*ws.shape, 3), np.uint8), np.zeros(ws.shape, np.float32), None, ws, edge_points=pts)
    back = load_ortho(save_ortho(tmp_path / "m.npz", om))
    assert np.array_equal(back.edge_points, pts) and same_map(back, om)
    other = om.with_layers(om.rgb, om.height, om.known)
    other.edge_points = pts[:-1]
    assert not same_map(other, om)
    with McapRecorder(tmp_path / "r.mcap", {}) as rec:
        rec.points("/ortho/edge_points", pts, "map", 123)
    got = read_recording(tmp_path / "r.mcap").images[("/ortho/edge_points", 123)]
    assert got.dtype == np.float32 and np.array_equal(got, pts)
    with pytest.raises(ValueError, match="float32 x, y, z"):
        from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

        _decode_points(PointCloud(point_stride=16, data=b"\0" * 16).SerializeToString())
