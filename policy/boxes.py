"""Boxes seen on an ortho map: oriented rectangles fitted to the occupied cells, for sub-cell footprint checks.

A map cell says only whether its *centre* is covered, so a box's edge lies somewhere between its last covered
cell centre and the next free one: up to a whole cell (3 cm) for an edge along the grid. Along an edge at an
angle to the grid the centres fall at every fraction of a cell from it, and the staircase of covered and free
centres pins the edge down to a few millimetres. :func:`fit_boxes` finds, for every connected component of
occupied cells, the oriented rectangle that covers exactly its cell centres (tables and boxes are
rectangles); each edge is put at the nearest free centres beyond its outermost covered ones, at most 3/4 of a
cell out: where the edge lies in that gap the map cannot say, and the cheapest pose hugs it (half-way, a table
at 45 deg to the grid let 6 of 60 chosen poses touch it by 3-6 mm). Components that no rectangle explains
(merged boxes, clutter) stay cells and are checked cell by cell (:func:`vbm.policy.robot.clear_poses`). On a
map from sensors the edges come out ragged by a cell; ``ragged`` lets a rectangle cover free centres within one
cell of its border there (never deeper), so the table is still one rectangle.

Rectangles are (cx, cy, yaw, hx, hy): world frame, metres and radians (:mod:`vbm.common.geometry`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from vbm.common.geometry import points_in_rect
from vbm.common.workspace import Workspace

MIN_CELLS = 6  # smaller components stay cells
COARSE_DEG = 0.5  # first pass over the yaw in [0, 90) deg
SLACK_M = 0.004  # the first pass lets free centres this close inside the edges pass
FINE_SPAN_DEG = 1.0  # second pass: this far either side of the first pass's best
FINE_DEG = 0.02
EDGE_MAX = 0.75  # cells: an edge is put at most this far beyond its outermost covered centres
TOL_M = 0.001  # a rectangle may miss its cell centres, or cover free ones, by this much (the yaw's step)
RING = 1  # free cells this many cells around a component bound its edges


def _fit_yaw(pts: np.ndarray, free: np.ndarray, pixel: float, ragged: bool = False) -> tuple[float, np.ndarray] | None:
    """(M, 2) covered and (F, 2) free cell centres (m) -> the yaw (rad) of the least rectangle that covers all of
    ``pts`` and none of ``free`` (``ragged``: free centres may lie inside it within one cell of its border), with
    the covered centres that bound it (their convex hull); None where no yaw does. :func:`_fit_edges` then puts its
    edges."""

    def extents(yaw: np.ndarray, slack: float):
        # per yaw: how many free centres lie inside the covered centres' box (shrunk by slack), and its area
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        a, b = pts[None, :, 0] * c + pts[None, :, 1] * s, -pts[None, :, 0] * s + pts[None, :, 1] * c
        fa, fb = free[None, :, 0] * c + free[None, :, 1] * s, -free[None, :, 0] * s + free[None, :, 1] * c
        lo_a, hi_a, lo_b, hi_b = a.min(1), a.max(1), b.min(1), b.max(1)
        inside = (
            (fa >= lo_a[:, None] + slack)
            & (fa <= hi_a[:, None] - slack)
            & (fb >= lo_b[:, None] + slack)
            & (fb <= hi_b[:, None] - slack)
        )
        area = (hi_a - lo_a + pixel) * (hi_b - lo_b + pixel)
        return inside.sum(axis=1), area

    if len(pts) >= 3:  # the extremes of every projection are corners of the convex hull
        import cv2

        pts = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    # coarse: a long edge 0.25 deg off moves 3.5 mm at its ends, so free centres that close are let pass
    coarse = np.deg2rad(np.arange(0.0, 90.0, COARSE_DEG))
    bad, area = extents(coarse, SLACK_M)
    start = coarse[np.lexsort((area, bad))[0]]
    fine = start + np.deg2rad(np.arange(-FINE_SPAN_DEG, FINE_SPAN_DEG + 1e-9, FINE_DEG))
    # ragged (a sensor map's edge): free centres just inside are let pass, none deeper than a cell
    bad, area = extents(fine, pixel - TOL_M if ragged else TOL_M)
    ok = np.flatnonzero(bad == 0)
    if not len(ok):
        return None
    amin = area[ok].min()
    # the middle of the yaws that reach (about) the least area
    return float(np.median(fine[ok[area[ok] <= amin * (1 + 1e-6)]])), pts


def _fit_edges(yaw: float, pts: np.ndarray, free: np.ndarray, pixel: float, beside: bool = True) -> np.ndarray:
    """The (5,) rectangle at ``yaw`` around the covered centres ``pts``, each edge put out towards the (F, 2) free
    centres ``free`` beyond it. ``beside``: a free centre beside the outermost covered ones (within ``TOL_M`` of
    their row) bounds the edge there; off, only free centres beyond that row do (the edge then lies up to 3/4 of a
    cell out)."""
    c, s = np.cos(yaw), np.sin(yaw)
    a, b = pts @ np.array([c, s]), pts @ np.array([-s, c])
    fa, fb = free @ np.array([c, s]), free @ np.array([-s, c])
    lo_a, hi_a, lo_b, hi_b = a.min(), a.max(), b.min(), b.max()

    def edge(inner: float, beyond: np.ndarray, sign: float) -> float:
        # out to the nearest free centre beyond the edge (the edge lies anywhere in that gap, and the cheapest
        # pose hugs it), at most 3/4 of a cell out; a free centre may lie up to TOL_M inside
        gap = pixel if len(beyond) == 0 else float(np.min(sign * (beyond - inner)))
        return inner + sign * min(gap, EDGE_MAX * pixel)

    span_b = (fb >= lo_b - TOL_M) & (fb <= hi_b + TOL_M)
    span_a = (fa >= lo_a - TOL_M) & (fa <= hi_a + TOL_M)
    row = TOL_M if beside else -TOL_M
    e_a1 = edge(hi_a, fa[span_b & (fa > hi_a - row)], 1.0)
    e_a0 = edge(lo_a, fa[span_b & (fa < lo_a + row)], -1.0)
    e_b1 = edge(hi_b, fb[span_a & (fb > hi_b - row)], 1.0)
    e_b0 = edge(lo_b, fb[span_a & (fb < lo_b + row)], -1.0)
    ma, mb = (e_a0 + e_a1) / 2, (e_b0 + e_b1) / 2
    return np.array([c * ma - s * mb, s * ma + c * mb, yaw, (e_a1 - e_a0) / 2, (e_b1 - e_b0) / 2])


# edges from the views' points (:mod:`vbm.mapping.edges`): a side's interior reference, its blur, its corners
EDGE_REF = (-0.05, -0.025)  # m past the fitted edge: where the top's point density is taken (well inside)
EDGE_NEAR = (-0.025, -0.01)  # m: the density just inside the edge must be at least EDGE_NEAR_SHARE of it
EDGE_NEAR_SHARE = 0.6  # (less: a shadow on the top by the edge, and the points would pull the edge in)
EDGE_OUT = 0.04  # m: points up to this far past the fitted edge count (the blur reaches 2 cm out)
EDGE_CORNER = 0.04  # m: each side's points this near its ends are left out (the corners' blur is two sides')
EDGE_TOP_BAND = 0.003  # m: a top's points lie within this of its median height (not its sides, nor what stands on
# it): 6 mm took in the side's rim, the edges 1.5-2 mm further out (40 camera-map rooms from 1210000: 80.0 % with 6 mm,
# 82.5 % with 3; 1140000: 85.0 % each; executes as without the points)
# the top's height: the median of the points inside within EDGE_TOP_NEAR of their EDGE_TOP_PERCENTILE (the plain
# median fell on the faces of a box fitted 2 cm out, whose points outnumber its top's)
EDGE_TOP_PERCENTILE = 90
EDGE_TOP_NEAR = 0.01  # m
EDGE_MIN_POINTS = 30  # a side with fewer points in its reference keeps its fitted edge
EDGE_MAX_IN = 0.02  # m: a side moves in by at most this (the fit's edges lie 3-15 mm out, p10-p90)
EDGE_MARGIN = 0.001  # m: each refined edge is put this far beyond the points' estimate (its spread: +-2 mm)
# the box's side face (its points below the top): where the top thins out before an edge the fit put 1-3 cm out, the
# face stands in for that edge (a top whose last centimetres are hidden still fails the check from there)
EDGE_FACE_BELOW = 0.01  # m: a face's points lie this far or more below the top's median height
EDGE_FACE_POINTS = 100  # a side with fewer face points between its corner strips has no face
EDGE_FACE_MAX_IN = 0.04  # m: a side placed from its face moves in by at most this (EDGE_OUT: the face's reach)
# the yaw from the same points: each side's edge in bins along it, a line through them
EDGE_BIN = 0.1  # m along a side
EDGE_BIN_POINTS = 12  # a bin with fewer points in its reference gives no edge
EDGE_YAW_BINS = 3  # a side gives the yaw with at least this many bins (two bins of a short side: 1 deg astray)
EDGE_YAW_MIN = math.radians(0.1)  # a smaller turn is left alone (1.4 mm at a 1.6 m table's corner)
EDGE_YAW_MAX = math.radians(1.5)  # a larger one is not believed (the fit's yaw: 0.2-1.4 deg off on 4 rooms' boxes)
EDGE_YAW_AGREE = math.radians(1.0)  # ... unless the top's smallest extents turn it as far (within this): up to
# EDGE_AREA_SPAN (a box of 1210028 fitted 2.9 deg off: bins -2.8, extents -2.6 deg)
EDGE_YAW_PASSES = 2  # the turn is measured again on the turned sides (the first, on sides 1-3 cm out at one end,
# falls 10-20 % short or over)
# a box too small for the bins (no side of EDGE_YAW_BINS): the turn that makes its top's points' extents smallest
EDGE_AREA_Q = 0.998  # the extents between these quantiles of the points along each axis (0.995: twice the error)
EDGE_AREA_POINTS = 300  # a top with fewer points gives no yaw
EDGE_AREA_MAX_POINTS = 3000  # a top's points are taken one in k down to about this many
EDGE_AREA_SPAN = math.radians(4.0)  # turns searched, 1, 0.25 then 0.05 deg apart; one at the search's end is not
# believed (52 boxes of 21 rooms: the fit's yaw 0.41 deg off at the median, p90 1.53, worst 3.05; the smallest extents'
# 0.11, 0.46, 0.69, boxes under EDGE_AREA_POINTS as fitted)
EDGE_AREA_STEPS_DEG = (1.0, 0.25, 0.05)
EDGE_AREA_BAND = 0.04  # m: each extent's end from the points this near its side (4 deg turns a point 1.2 cm at most)
EDGE_TURN_REACH = 0.03  # m: a turned rectangle's points lie within EDGE_OUT and this of it as fitted
_YAW_SIGN = (-1.0, 1.0, 1.0, -1.0)  # a turn d of the rectangle moves side k's edge at t along it by sign * t * d


def _top_frame(
    rect: np.ndarray, p: np.ndarray, high: bool = True, level: float | None = None
) -> tuple[np.ndarray, ...] | None:
    """The (a, b) coordinates (m, along ``rect``'s yaw and across it, from its centre) of the points ``p`` ((N, 3)
    float64, world) on the box's top within ``EDGE_OUT`` of ``rect`` ((5,) cx, cy, yaw, hx, hy): within
    ``EDGE_TOP_BAND`` of its height among those inside it (``high``: by ``EDGE_TOP_PERCENTILE``; else their
    median; ``level``: that height, m, as found before); then those of its side faces (``EDGE_FACE_BELOW`` or more
    below it, within ``EDGE_OUT``); and the height. None with fewer than ``EDGE_MIN_POINTS`` inside."""
    cx, cy, yaw, hx, hy = (float(v) for v in rect)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = p[:, 0] - cx, p[:, 1] - cy
    a, b = dx * c + dy * s, -dx * s + dy * c
    near = (np.abs(a) < hx + EDGE_OUT) & (np.abs(b) < hy + EDGE_OUT)
    inner = near & (np.abs(a) < hx + EDGE_REF[1]) & (np.abs(b) < hy + EDGE_REF[1])
    if inner.sum() < EDGE_MIN_POINTS:
        return None
    if level is None:
        z = p[inner, 2]
        level = float(np.median(z))  # ``high`` off: as before 2026-12-25 (policy.edge_yaw_faces off)
        if high:  # on the top, even where its faces crowd into a rectangle fitted 2 cm out: the top's own height
            z90 = np.percentile(z, EDGE_TOP_PERCENTILE)
            level = float(np.median(z[np.abs(z - z90) < EDGE_TOP_NEAR]))
    top = near & (np.abs(p[:, 2] - level) < EDGE_TOP_BAND)
    face = near & (p[:, 2] <= level - EDGE_FACE_BELOW)
    return a[top], b[top], a[face], b[face], level


def _sides(a: np.ndarray, b: np.ndarray, hx: float, hy: float, fa=None, fb=None):
    """Each side +a, -a, +b, -b longer than its two corner strips as (k, its top points' distance past its edge (m),
    their place along it from its middle (m), the half length they span, its face points' distances within
    ``EDGE_OUT`` of it), the points between the strips (``fa``, ``fb``: the face points' (a, b); None: none)."""
    fa = np.zeros(0) if fa is None else fa
    fb = np.zeros(0) if fb is None else fb
    sides = ((a, b, fa, fb, hx, hy), (-a, b, -fa, fb, hx, hy), (b, a, fb, fa, hy, hx), (-b, a, -fb, fa, hy, hx))
    for k, (along, across, f_along, f_across, half, other) in enumerate(sides):
        if other <= EDGE_CORNER + 0.01 or half + EDGE_REF[0] <= 0:
            continue
        x = along - half
        # the points from EDGE_OUT inside the reference on (an estimate made again from a face starts there)
        keep = (np.abs(across) < other - EDGE_CORNER) & (x >= EDGE_REF[0] - EDGE_OUT)
        xf = f_along - half
        xf = xf[(np.abs(f_across) < other - EDGE_CORNER) & (np.abs(xf) < EDGE_OUT)]
        yield k, x[keep], across[keep], other - EDGE_CORNER, xf


def _bin_edges(
    x: np.ndarray, at: np.ndarray, n_bins: int, min_points: int = EDGE_BIN_POINTS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edge of a top whose points lie ``x`` (m) past a fitted edge, in each of ``n_bins`` bins along the side at
    once (``at``: each point's bin): the reference's outer end plus the points beyond it over the reference's
    density. Returns the bins that gave an edge (``min_points`` or more in their reference, and no shadow just
    inside: :func:`refine_edges`), their edges (m past the fitted one) and their reference counts (float64)."""
    n_ref = np.bincount(at[(x >= EDGE_REF[0]) & (x < EDGE_REF[1])], minlength=n_bins)
    n_near = np.bincount(at[(x >= EDGE_NEAR[0]) & (x < EDGE_NEAR[1])], minlength=n_bins)
    n_beyond = np.bincount(at[x >= EDGE_REF[1]], minlength=n_bins)
    rho = n_ref / (EDGE_REF[1] - EDGE_REF[0])
    ok = (n_ref >= min_points) & (n_near >= EDGE_NEAR_SHARE * rho * (EDGE_NEAR[1] - EDGE_NEAR[0]))
    i = np.flatnonzero(ok)
    return i, EDGE_REF[1] + n_beyond[i] / rho[i], n_ref[i].astype(np.float64)


def _edge_past(x: np.ndarray, min_points: int, face: np.ndarray | None = None) -> tuple[float, int, bool] | None:
    """:func:`_bin_edges` over the whole side: (its edge, m past the fitted one; its reference's count; whether the
    side's face placed it), or None. ``face``: the side face's points' distances past the fitted edge (None: not
    asked): where the top thins out before the fitted edge (its reference full, a shadow just inside) and the face
    holds ``EDGE_FACE_POINTS`` or more, its median stands in for the fitted edge and the estimate is made again from
    there, its shadow check included (the further out of it and the face)."""
    i, edge, n_ref = _bin_edges(x, np.zeros(len(x), np.int64), 1, min_points)
    if len(i):
        return float(edge[0]), int(n_ref[0]), False
    if face is None or len(face) < EDGE_FACE_POINTS:
        return None
    if ((x >= EDGE_REF[0]) & (x < EDGE_REF[1])).sum() < min_points:
        return None
    wall = float(np.median(face))
    if wall >= 0:  # the face gives no edge further in than the fitted one
        return None
    again = _edge_past(x - wall, min_points)
    return None if again is None else (wall + max(again[0], 0.0), again[1], True)


def _yaw_turn(a: np.ndarray, b: np.ndarray, hx: float, hy: float) -> float | None:
    """The turn (rad, counter-clockwise) that lines a rectangle (half sizes ``hx``, ``hy``) up with its top's
    points ((a, b), :func:`_top_frame`): each side's edge in ``EDGE_BIN`` bins along it (:func:`_bin_edges`), a
    line through them (weighted by the bins' points), the sides' slopes weighted by their spread along the side;
    0 for a turn under ``EDGE_YAW_MIN``; None with no side of ``EDGE_YAW_BINS`` bins (the yaw not known)."""
    turns, weights = [], []
    for k, x, t, span, _ in _sides(a, b, hx, hy):
        n_bins = int(2 * span // EDGE_BIN)
        if n_bins < EDGE_YAW_BINS:
            continue
        at = np.minimum(((t + span) / (2 * span) * n_bins).astype(np.int64), n_bins - 1)
        i, e, w = _bin_edges(x, at, n_bins)
        if len(i) < EDGE_YAW_BINS:
            continue
        tc = (i + 0.5) / n_bins * 2 * span - span
        t0 = np.average(tc, weights=w)
        spread = float(np.sum(w * (tc - t0) ** 2))
        slope = float(np.sum(w * (tc - t0) * (e - np.average(e, weights=w)))) / spread
        turns.append(_YAW_SIGN[k] * slope)
        weights.append(spread)
    if not turns:
        return None
    turn = float(np.average(turns, weights=weights))
    return turn if EDGE_YAW_MIN <= abs(turn) else 0.0


def _area_turn(a: np.ndarray, b: np.ndarray, hx: float, hy: float) -> float | None:
    """The turn (rad, counter-clockwise) of a frame whose axes make the ``EDGE_AREA_Q`` extents of a top's points
    ((a, b), m, :func:`_top_frame`, of a rectangle of half sizes ``hx``, ``hy``) the smallest rectangle, within
    ``EDGE_AREA_SPAN`` (coarse to fine: the area falls to its one low at the box's own axes); None with fewer than
    ``EDGE_AREA_POINTS`` points, or at the search's end. Each extent's end is read from the points within
    ``EDGE_AREA_BAND`` of that side alone (every point further in lies further in, turned)."""
    if len(a) < EDGE_AREA_POINTS:
        return None
    every = -(-len(a) // EDGE_AREA_MAX_POINTS)  # at most EDGE_AREA_MAX_POINTS of them, spread over the top
    a, b = a[::every], b[::every]
    k = int(round((1.0 - EDGE_AREA_Q) * (len(a) - 1)))  # the k-th point from either end
    sides = [
        (a, b, a < EDGE_AREA_BAND - hx, a > hx - EDGE_AREA_BAND),
        (b, -a, b < EDGE_AREA_BAND - hy, b > hy - EDGE_AREA_BAND),
    ]
    if any(min(lo.sum(), hi.sum()) <= k for _, _, lo, hi in sides):
        return None

    def area(turns: np.ndarray) -> np.ndarray:  # (T,) -> (T,) the area between the quantiles at each turn
        c, s = np.cos(turns)[:, None], np.sin(turns)[:, None]
        area = np.ones(len(turns))
        for u, v, lo, hi in sides:
            low = np.partition(u[lo] * c + v[lo] * s, k, axis=1)[:, k]
            high = -np.partition(-(u[hi] * c + v[hi] * s), k, axis=1)[:, k]
            area *= high - low
        return area

    best, lo_t, hi_t = 0.0, -EDGE_AREA_SPAN, EDGE_AREA_SPAN
    for step in np.radians(EDGE_AREA_STEPS_DEG):
        turns = np.arange(lo_t, hi_t + step / 2, step)
        best = float(turns[np.argmin(area(turns))])
        lo_t, hi_t = best - step, best + step
    return None if abs(best) > EDGE_AREA_SPAN - math.radians(EDGE_AREA_STEPS_DEG[0]) / 2 else best


def _turned(rect: np.ndarray, p: np.ndarray, top: tuple) -> tuple | None:
    """``rect`` (5,) turned onto its top's points (``top``: :func:`_top_frame` of the points ``p``) in up to
    ``EDGE_YAW_PASSES`` passes of :func:`_yaw_turn` (a box too small for its bins: once by :func:`_area_turn`), each
    side taken in by the turn times its half length (the sides as fitted held the box's corners: turned, they lie
    out by that): (the rectangle, its ``top``, (4,) how far each side was taken in); None where the points give no
    yaw, or the bins would turn it by more than ``EDGE_YAW_MAX`` and its smallest extents do not turn it as far
    (within ``EDGE_YAW_AGREE``)."""
    turn, take, limit = 0.0, np.zeros(4), EDGE_YAW_MAX
    extents = functools.cache(functools.partial(_area_turn, *top[:2], rect[3], rect[4]))  # as fitted, found once
    for i in range(EDGE_YAW_PASSES):
        step = _yaw_turn(*top[:2], rect[3], rect[4])
        if step is None and i == 0:  # too small for the bins: its points' smallest extents, once
            step, limit = extents(), EDGE_AREA_SPAN
        if step is None:
            return None if i == 0 else (rect, top, take)
        if abs(turn + step) > limit and limit < EDGE_AREA_SPAN:  # a larger turn, believed where the extents agree
            whole = extents()
            if whole is not None and abs(whole - (turn + step)) <= EDGE_YAW_AGREE:
                limit = EDGE_AREA_SPAN
        if abs(turn + step) > limit:
            return None
        if not step:
            break
        took = abs(step) * rect[[4, 4, 3, 3]]
        turned = np.array([*rect[:2], rect[2] + step, rect[3] - took[0], rect[4] - took[2]])
        top_turned = _top_frame(turned, p, level=top[4])
        if top_turned is None:
            break
        rect, top, turn, take = turned, top_turned, turn + step, take + took
    return rect, top, take


def refine_edges(rect: np.ndarray, points: np.ndarray, yaw_faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Put the four edges of a fitted rectangle where the views' points of the box's top end.

    The top's points (within ``EDGE_TOP_BAND`` of the top's height, :func:`_top_frame`) across each side lie
    uniformly up to the true edge, blurred by depth noise and edge pixels; with their density ``rho`` (points per
    m across the side) taken in ``EDGE_REF``, the edge is the reference's outer end plus the count of points beyond
    it over ``rho``: the middle of the blur, whatever its width (:mod:`vbm.mapping.edges`). A side keeps its fitted
    edge where its reference holds fewer than ``EDGE_MIN_POINTS`` points, where the density just inside the edge
    falls under ``EDGE_NEAR_SHARE`` of it (a shadow on the top), or where it is shorter than its two corner
    strips; a side moves in by at most ``EDGE_MAX_IN`` and is put ``EDGE_MARGIN`` beyond the estimate.

    ``yaw_faces`` (``policy.edge_yaw_faces``): first the rectangle is turned about its centre onto the points'
    sides (:func:`_yaw_turn`: the cells' fit leaves a box's yaw 0.5 deg off at the median, 7 mm at a table's
    corner, and up to 3 deg); its sides, which held the box's corners at the fitted yaw, are first taken in by the
    turn times their half length (where they lie at the turned yaw), and a side the points then do not place is put
    out by as much, so that it still holds the side as fitted; no side moves in by more than ``EDGE_MAX_IN`` from
    where it lay, turned. A box too small for the bins is turned by its top's smallest extents
    (:func:`_area_turn`). Where the points cannot give the yaw, or the bins would turn the box by more than
    ``EDGE_YAW_MAX``, the rectangle stays as fitted: sides placed at a yaw 2-3 deg off lay up to 8 mm inside the box
    at its corners. A side whose top thins out before its fitted edge is placed from its face (:func:`_edge_past`),
    by at most ``EDGE_FACE_MAX_IN``.

    Args:
        rect: (5,) float (cx, cy, yaw, hx, hy), world frame, m / rad.
        points: (N, 3) float world points near it (m; :attr:`vbm.mapping.orthomap.OrthoMap.edge_points`).
    Returns:
        ((5,) float64 the rectangle with its refined edges (and yaw), (4,) bool which sides the points placed: +a,
        -a, +b, -b, a along its yaw).
    """
    rect = np.asarray(rect, dtype=np.float64).copy()
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    moved = np.zeros(4, bool)
    if yaw_faces:  # the points a turned rectangle can reach (1.5 deg at a table's corner: 2.4 cm; 4 at a box's: 2.8)
        c, s = math.cos(rect[2]), math.sin(rect[2])
        dx, dy = p[:, 0] - rect[0], p[:, 1] - rect[1]
        reach = EDGE_OUT + EDGE_TURN_REACH
        p = p[(np.abs(dx * c + dy * s) < rect[3] + reach) & (np.abs(dy * c - dx * s) < rect[4] + reach)]
    top = _top_frame(rect, p, yaw_faces)
    if top is None:
        return rect, moved
    take = np.zeros(4)
    if yaw_faces:
        turned = _turned(rect, p, top)
        if turned is None:  # the yaw not known, or the points and the fit disagree on it: as fitted (sides placed
            return rect, moved  # at a yaw 3 deg off went 8 mm inside the box at its corners)
        rect, top, take = turned
    cx, cy, yaw_, hx, hy = (float(v) for v in rect)
    half = np.array([hx, hx, hy, hy])  # each side's distance from the centre: +a, -a, +b, -b
    edges = half + 2 * take  # a side left unplaced still holds its fitted self, turned
    for k, x, _, _, face in _sides(*top[:2], hx, hy, *top[2:4]):
        est = _edge_past(x, EDGE_MIN_POINTS, face if yaw_faces else None)
        if est is not None:
            edges[k] = half[k] + max(est[0] + EDGE_MARGIN, take[k] - (EDGE_FACE_MAX_IN if est[2] else EDGE_MAX_IN))
            moved[k] = True
    return _rect_from_edges(cx, cy, yaw_, edges), moved


def _rect_from_edges(cx: float, cy: float, yaw: float, e: np.ndarray) -> np.ndarray:
    """The (5,) rectangle at ``yaw`` whose sides lie ``e`` ((4,) m: +a, -a, +b, -b) from (cx, cy)."""
    c, s = np.cos(yaw), np.sin(yaw)
    ma, mb = (e[0] - e[1]) / 2, (e[2] - e[3]) / 2
    return np.array([cx + c * ma - s * mb, cy + s * ma + c * mb, yaw, (e[0] + e[1]) / 2, (e[2] + e[3]) / 2])


def _bleed_sides(rect: np.ndarray, bleed: float, keep: np.ndarray) -> np.ndarray:
    """``rect`` (5,) taken ``bleed`` m in on each side not in ``keep`` ((4,) bool: +a, -a, +b, -b), by at most a
    quarter of its size across that side."""
    cx, cy, yaw, hx, hy = (float(v) for v in rect)
    d = np.array([min(bleed, hx / 2), min(bleed, hx / 2), min(bleed, hy / 2), min(bleed, hy / 2)]) * ~keep
    return _rect_from_edges(cx, cy, yaw, np.array([hx, hx, hy, hy]) - d)


class _PointRows:
    """Points sorted by y from the +y edge down (the map's rows; a map's edge points come so, others are
    sorted here), for the points near a rectangle in O(log N) (:func:`fit_components`)."""

    def __init__(self, points: np.ndarray):
        p = np.asarray(points).reshape(-1, 3)
        if np.any(np.diff(p[:, 1]) > 0):
            p = p[np.argsort(-p[:, 1], kind="stable")]
        self.p, self.y = p, -p[:, 1]

    def near(self, rect: np.ndarray, reach: float) -> np.ndarray:
        r = float(np.hypot(rect[3], rect[4])) + reach
        lo, hi = np.searchsorted(self.y, [-(rect[1] + r), -(rect[1] - r)])
        q = self.p[lo:hi]
        return q[np.abs(q[:, 0] - rect[0]) < r].astype(np.float64)


@dataclass(frozen=True)
class FittedBoxes:
    """The rectangles :func:`fit_components` fitted and the components they stand for.

    ``rects``: (N, 5) float64 (cx, cy, yaw, hx, hy); ``labels``: (N,) int, each rectangle's component in
    ``lab``, the (H, W) int32 component labels of the occupancy (0: free)."""

    rects: np.ndarray
    labels: np.ndarray
    lab: np.ndarray

    def within(self, near: tuple[slice, slice] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(rects, (H, W) bool cells they stand for) of the components with a cell in window ``near`` (None:
        all): what :func:`fit_boxes` gives with that window."""
        keep = np.ones(len(self.labels), bool)
        if near is not None:
            keep = np.isin(self.labels, np.unique(self.lab[near]))
        return self.rects[keep].reshape(-1, 5), np.isin(self.lab, self.labels[keep])


def _fit_component(
    comp: np.ndarray, free: np.ndarray, ring: np.ndarray, xy: np.ndarray, pixel: float, ragged: bool, corners: bool
) -> np.ndarray | None:
    """The (5,) rectangle that explains one component (``comp``: (h, w) bool, its cells in a window; ``free``: the
    window's free, seen cells; ``ring``: those around it; ``xy``: (h, w, 2) their centres, m) at the map's
    resolution, or None (:func:`fit_components`)."""
    from scipy.ndimage import binary_erosion

    edge = comp & ~binary_erosion(comp, structure=np.ones((3, 3), bool))  # the extremes lie on the edge
    depth = pixel - TOL_M if ragged else TOL_M
    # ragged: a free centre beside the outermost covered ones is first taken for the raggedness (a box turned
    # a few degrees, fitted square, whose corner reaches past that row: room 1160009's, 17 mm into a chosen
    # footprint), the edge put out to the free centres beyond; where that rectangle covers free centres deeper
    # than a cell, they bound it as on an exact map
    fit = _fit_yaw(xy[edge], xy[ring], pixel, ragged)  # the yaw is the same whichever bounds the edges
    for beside in (False, True) if ragged and corners and fit is not None else (True,):
        rect = None if fit is None else _fit_edges(fit[0], fit[1], xy[ring], pixel, beside)
        # the rectangle must cover exactly the component's centres in the window (no covered free cell;
        # ragged: none deeper than a cell inside)
        if rect is not None and not (
            np.any(comp & ~points_in_rect(xy, rect, TOL_M)) or np.any(free & points_in_rect(xy, rect, -depth))
        ):
            break
        rect = None
    return rect


def fit_boxes(occ: np.ndarray, ws: Workspace, *args, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fit_components` (same arguments) as ((N, 5) float64 rectangles, (H, W) bool cells they stand
    for)."""
    return fit_components(occ, ws, *args, **kwargs).within()


def fit_components(
    occ: np.ndarray,
    ws: Workspace,
    hidden: np.ndarray | None = None,
    min_cells: int = MIN_CELLS,
    near: tuple[slice, slice] | None = None,
    ragged: bool = False,
    bleed: float = 0.0,
    corners: bool = True,
    points: np.ndarray | None = None,
    edge_yaw_faces: bool = True,
) -> FittedBoxes:
    """Fit oriented rectangles to the connected components (8-neighbour) of an occupancy grid.

    Args:
        occ: (H, W) bool, occupied cells of the workspace grid ``ws``.
        ws: the grid.
        hidden: (H, W) bool, cells that may be either (e.g. under the robot itself, which the map cannot see
            past): a rectangle may cover them or not.
        min_cells: components with fewer cells are left as cells.
        near: (rows, columns) window: components without a cell in it are left as cells (not fitted).
        ragged: on a map from sensors, whose box edges come out ragged by a cell (a surface seen within a voxel of
            a cell centre raises that cell): a rectangle may also cover free centres within one cell of its border
            (it is then larger than the map says there: safe), none deeper. False: exact (the simulator's render).
        bleed: with ``ragged``, m each rectangle is taken smaller on every side once it passed the checks (down
            to half its size): a fused map raises cells whose centre lies up to half a voxel beyond a surface's
            edge, so its boxes come out that much too large.
        corners: with ``ragged``, a free centre beside a component's outermost covered ones is first taken for
            the raggedness, not for the edge (``policy.ragged_corners``; off: it bounds the edge, as on an exact
            map, and as before 2026-12-24's seventh stop).
        points: with ``ragged``, (N, 3) float world points by the boxes' edges (the map's ``edge_points``,
            :mod:`vbm.mapping.edges`): each rectangle's sides go where they say (:func:`refine_edges`), and a side
            they moved is not taken in by ``bleed``. None: the cells alone.
        edge_yaw_faces: with ``points``, each rectangle is first turned onto them and a side its top leaves in doubt
            placed from its face (``policy.edge_yaw_faces``; the ``yaw_faces`` of :func:`refine_edges`).
    Returns:
        :class:`FittedBoxes`; its ``within()``: ((N, 5) float64 rectangles (cx, cy, yaw, hx, hy), world frame,
        m / rad; (H, W) bool, the cells the rectangles stand for). A rectangle is kept only if it covers every
        cell centre of its component and no free (not hidden) one: it explains the map at the map's own
        resolution. Each rectangle's component is kept: fitted once on a large window, it gives any smaller
        window's answer (:meth:`FittedBoxes.within`).
    """
    from scipy.ndimage import binary_dilation, find_objects, label

    occ = np.asarray(occ, dtype=bool)
    if occ.shape != ws.shape:
        raise ValueError(f"occupancy must be {ws.shape}, got {occ.shape}")
    seen = np.ones_like(occ) if hidden is None else ~np.asarray(hidden, dtype=bool)
    lab, n = label(occ, structure=np.ones((3, 3), bool))
    rects, labels = [], []
    rows = _PointRows(points) if ragged and points is not None and len(points) else None
    H, W = occ.shape
    for i, sl in enumerate(find_objects(lab), start=1):
        v0, v1 = max(sl[0].start - RING, 0), min(sl[0].stop + RING, H)
        u0, u1 = max(sl[1].start - RING, 0), min(sl[1].stop + RING, W)
        comp = lab[v0:v1, u0:u1] == i
        if comp.sum() < min_cells:
            continue
        if near is not None and not (lab[near] == i).any():
            continue
        free = ~occ[v0:v1, u0:u1] & seen[v0:v1, u0:u1]
        ring = binary_dilation(comp, structure=np.ones((3, 3), bool), iterations=RING) & free
        vv, uu = np.meshgrid(np.arange(v0, v1), np.arange(u0, u1), indexing="ij")
        xy = ws.pix_to_world(np.stack([vv, uu], axis=-1))
        rect = _fit_component(comp, free, ring, xy, ws.pixel, ragged, corners)
        if rect is None:
            continue
        moved = np.zeros(4, bool)
        if rows is not None:
            rect, moved = refine_edges(rect, rows.near(rect, EDGE_OUT), edge_yaw_faces)
        if ragged and bleed > 0:
            rect = _bleed_sides(rect, bleed, moved)
        rects.append(rect)
        labels.append(i)
    return FittedBoxes(np.array(rects, dtype=np.float64).reshape(-1, 5), np.array(labels, dtype=np.int64), lab)
