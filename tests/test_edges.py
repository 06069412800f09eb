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
from vbm.policy.boxes import EDGE_MARGIN, fit_components, refine_edges

TRUE = np.array([0.1, -0.2, 0.3, 0.40, 0.25])  # (cx, cy, yaw, hx, hy)
TOP = 0.7


def _edges(rect):
    """The four sides' distances along the rectangle's own axes from TRUE's centre: +a, -a, +b, -b."""
    c, s = np.cos(TRUE[2]), np.sin(TRUE[2])
    d = rect[:2] - TRUE[:2]
    a, b = d @ [c, s], d @ [-s, c]
    return np.array([a + rect[3], rect[3] - a, b + rect[4], rect[4] - b])


def _top_points(rng, n=60000, blur=0.003, rect=TRUE, drop=None):
    """Points uniform on ``rect``'s top, blurred across by ``blur`` m (1-sigma), 1 mm in height; ``drop``: a
    function of the box-frame (a, b) that leaves points out."""
    a = rng.uniform(-rect[3], rect[3], n)
    b = rng.uniform(-rect[4], rect[4], n)
    keep = np.ones(n, bool) if drop is None else ~drop(a, b)
    a, b = a[keep], b[keep]
    c, s = np.cos(rect[2]), np.sin(rect[2])
    x = rect[0] + a * c - b * s + rng.normal(0, blur, len(a))
    y = rect[1] + a * s + b * c + rng.normal(0, blur, len(a))
    return np.stack([x, y, TOP + rng.normal(0, 0.001, len(a))], axis=1).astype(np.float32)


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
    # a shadow on the top by the +a edge (the last 2 cm unseen): that side keeps its fitted edge
    out, moved = refine_edges(fitted, _top_points(rng, drop=lambda a, b: a > TRUE[3] - 0.02))
    assert moved.tolist() == [False, True, True, True]
    assert _edges(out)[0] == pytest.approx(_edges(fitted)[0])
    # points of what stands on the top (a cube 5 cm higher) are not the top's
    cube = _top_points(rng, 4000, rect=np.array([*TRUE[:2] + 0.3, 0.0, 0.03, 0.03]))
    cube[:, 2] += 0.05
    out2, _ = refine_edges(fitted, np.concatenate([_top_points(rng), cube]))
    np.testing.assert_allclose(_edges(out2) - _edges(TRUE), EDGE_MARGIN, atol=0.0015)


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
