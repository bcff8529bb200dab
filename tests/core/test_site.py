"""Tests for lidar_ips.core.site: the site model and its outline geometry."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from _naive_polygon import meeting_pairs, naive_distance_outside_polygon, overlapping_adjacent
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.site import (
    MAX_POLYGON_DEFECTS,
    CalibrationPoint,
    NodeConfig,
    ReferencePoint,
    Site,
    distance_outside_polygon,
    polygon_defects,
    polygon_is_simple,
)

ROOM = [(0.0, 0.0), (5970.0, 0.0), (5970.0, 7647.0), (0.0, 7647.0)]
L_SHAPE = [(0, 0), (4, 0), (4, 2), (2, 2), (2, 4), (0, 4)]


def _site() -> Site:
    return Site(
        name="room",
        reference_points=(
            ReferencePoint("A", 0.0, 1406.0, facing_deg=0.0),
            ReferencePoint("P", 10.0, 20.0, kind="pole", radius_mm=30.0),
        ),
        outline=tuple(ROOM),
        nodes=(NodeConfig("cart-1", heading_deg=90.0),),
        calibration_points=(CalibrationPoint("M", 2603.0, 3058.0),),
    )


def test_site_lookups_and_arrays() -> None:
    site = _site()
    assert site.ref_xy().shape == (2, 2)
    np.testing.assert_array_equal(site.ref_xy()[1], [10.0, 20.0])
    assert site.ref_index("P") == 1
    assert site.reference("A").plate_width_mm == 160.0
    assert site.node("cart-1").heading_deg == 90.0
    np.testing.assert_array_equal(site.calibration_point("M").xy, [2603.0, 3058.0])
    outline = site.outline_array()
    assert outline is not None and outline.shape == (4, 2)
    with pytest.raises(KeyError, match="no reference point 'Z'"):
        site.ref_index("Z")
    assert Site(name="x", reference_points=()).ref_xy().shape == (0, 2)


# --------------------------------------------------------------------------- polygon_defects


@pytest.mark.parametrize(
    "vertices",
    [
        ROOM,
        list(reversed(ROOM)),  # either orientation
        L_SHAPE,  # non-convex
        [(0, 0), (2, 0), (4, 0), (4, 4), (0, 4)],  # a straight-through vertex is fine
        [(0, 0), (10, 0), (5, 1e-9)],  # thin but not degenerate
    ],
)
def test_simple_polygons_have_no_defects(vertices: list[tuple[float, float]]) -> None:
    assert polygon_defects(vertices) == []
    assert polygon_is_simple(vertices) == (True, "")


@pytest.mark.parametrize(
    ("vertices", "expected"),
    [
        ([(0, 0), (1, 1), (1, 0), (0, 1)], ["edges 0 and 2 intersect"]),  # bow tie
        ([(0, 0), (1, 0)], ["needs at least 3 vertices, got 2"]),
        ([(0, 0), (1, 0), (1, 0), (0, 1)], ["edge 1 has zero length (vertices 1 and 2 coincide)"]),
        ([(0, 0), (1, 0), (1, 1), (0, 0)], ["edge 3 has zero length (vertices 3 and 0 coincide)"]),
        ([(0, 0), (1, 0), (math.nan, 1)], ["vertices must be finite"]),
        ([(0, 0), (1, 0), (2, 0)], ["edges 0 and 2 overlap", "edges 1 and 2 overlap"]),
        # a spike doubling back along the bottom edge
        ([(0, 0), (4, 0), (2, 0), (2, 2)], ["edges 0 and 1 overlap"]),
        # a non-adjacent vertex repeated: the polygon touches itself there
        ([(0, 0), (4, 0), (2, 2), (4, 4), (0, 4), (2, 2)], ["edges 1 and 4 intersect"]),
    ],
)
def test_defects_are_named(vertices: list[tuple[float, float]], expected: list[str]) -> None:
    assert polygon_defects(vertices) == expected
    ok, reason = polygon_is_simple(vertices)
    assert not ok and reason == "; ".join(expected)


def test_bad_shape_is_reported_not_raised() -> None:
    assert polygon_defects([1.0, 2.0, 3.0]) == ["vertices must have shape (n, 2), got (3,)"]


def test_a_touch_is_named_by_one_of_its_pairs() -> None:
    # vertex 4 touches edge 0 without crossing it: edges 3 and 4 both meet edge 0 there
    defects = polygon_defects([(0, 0), (4, 0), (4, 4), (3, 4), (2, 0), (0, 4)])
    assert defects in (["edges 0 and 3 intersect"], ["edges 0 and 4 intersect"])


def test_many_defects_are_capped() -> None:
    # Every vertex doubled: 40 zero-length edges.
    vertices = [p for k in range(40) for p in [(k, k * k), (k, k * k)]]
    defects = polygon_defects(vertices)
    assert len(defects) == MAX_POLYGON_DEFECTS + 1
    assert defects[-1] == f"... and {40 - MAX_POLYGON_DEFECTS} more"


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.integers(0, 4)), min_size=3, max_size=9))
def test_the_sweep_agrees_with_every_pair_tested(points: list[tuple[int, int]]) -> None:
    # A 5 x 5 integer grid: collinear edges, shared vertices and touches everywhere.
    pts = [(float(x), float(y)) for x, y in points]
    defects = polygon_defects(pts)
    n = len(pts)
    if any(pts[i] == pts[(i + 1) % n] for i in range(n)):
        assert defects and "zero length" in defects[0]
        return
    if overlapping_adjacent(pts):
        assert defects and all(d.endswith(" overlap") for d in defects)
        return
    pairs = meeting_pairs(pts)
    if not pairs:
        assert defects == []
        return
    assert len(defects) == 1, defects
    i, j = (int(w) for w in re.findall(r"\d+", defects[0]))
    assert (i, j) in pairs


def test_a_large_outline_is_checked_in_bounded_time_and_memory() -> None:
    # 20 000 vertices: the pairwise test needed 200 million pairs (killed for memory).
    n = 20_000
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    ellipse = np.column_stack([3000 * np.cos(t), 2000 * np.sin(t)])
    assert polygon_defects(ellipse) == []
    crossed = ellipse.copy()
    crossed[[10, 11]] = crossed[[11, 10]]
    assert polygon_defects(crossed) == ["edges 9 and 11 intersect"]


def _convex(angles: list[float], radius: float) -> np.ndarray:
    theta = np.sort(np.asarray(angles))
    return np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])


@st.composite
def convex_polygons(draw: st.DrawFn) -> np.ndarray:
    """Strictly convex polygons: n points on a circle with angular gaps >= 0.05 rad."""
    n = draw(st.integers(3, 12))
    gaps = np.asarray(draw(st.lists(st.floats(1.0, 10.0), min_size=n, max_size=n)))
    # Normalised gaps sum to 2 pi; the smallest is >= 2 pi / (1 + 10 (n - 1)) >= 0.05.
    theta = np.cumsum(gaps / gaps.sum() * 2 * math.pi)
    radius = draw(st.floats(10.0, 1e5))
    return _convex(list(theta), radius)


@settings(deadline=None)
@given(convex_polygons())
def test_convex_polygons_are_simple(vertices: np.ndarray) -> None:
    assert polygon_defects(vertices) == []
    assert polygon_defects(vertices[::-1]) == []


@settings(deadline=None)
@given(convex_polygons().filter(lambda v: len(v) >= 4), st.data())
def test_swapping_neighbours_of_a_convex_polygon_makes_a_bow_tie(
    vertices: np.ndarray, data: st.DataObject
) -> None:
    # Swapping vertices k, k+1 turns edges k-1 and k+1 into the crossing diagonals of the
    # convex quadrilateral (k-1, k, k+1, k+2).
    n = len(vertices)
    k = data.draw(st.integers(0, n - 1))
    swapped = vertices.copy()
    swapped[[k, (k + 1) % n]] = swapped[[(k + 1) % n, k]]
    e1, e2 = sorted(((k - 1) % n, (k + 1) % n))
    assert f"edges {e1} and {e2} intersect" in polygon_defects(swapped)


# --------------------------------------------------------------------------- distance_outside


def _rect_distance(p: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    dx = np.maximum(np.maximum(x0 - p[:, 0], 0.0), p[:, 0] - x1)
    dy = np.maximum(np.maximum(y0 - p[:, 1], 0.0), p[:, 1] - y1)
    dist: np.ndarray = np.hypot(dx, dy)
    return dist


@pytest.mark.kernel
def test_distance_outside_a_rectangle_matches_the_closed_form() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-3000, 9000, size=(2000, 2))
    got = distance_outside_polygon(points, ROOM)
    np.testing.assert_allclose(got, _rect_distance(points, 0, 0, 5970, 7647), atol=1e-9)


@pytest.mark.kernel
@pytest.mark.parametrize("polygon", ["room", "l-shape", "random"])
def test_the_distance_kernel_is_the_numpy_oracle(polygon: str) -> None:
    """Bit for bit: the same operations per point and edge as the numpy version
    (tests/core/_naive_polygon.py), points inside, outside, on edges and vertices."""
    rng = np.random.default_rng(31)
    if polygon == "random":  # a star-shaped polygon of 9 vertices (simple)
        ang = np.sort(rng.uniform(0, 2 * np.pi, 9))
        rad = rng.uniform(1000, 4000, 9)
        verts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    else:
        verts = np.asarray(ROOM if polygon == "room" else L_SHAPE, dtype=float)
    span = float(np.abs(verts).max()) * 1.5
    points = np.concatenate([rng.uniform(-span, span, size=(3000, 2)), verts, verts[:3] * 0.5])
    got = distance_outside_polygon(points, verts)
    np.testing.assert_array_equal(got, naive_distance_outside_polygon(points, verts))
    assert (got == 0).any() and (got > 0).any()


def test_points_on_the_boundary_and_vertices_are_not_outside() -> None:
    on = np.array([[0, 1406], [2536, 7647], [5970, 1406], [0, 0], [5970, 7647], [2985, 0]])
    np.testing.assert_array_equal(distance_outside_polygon(on, ROOM), np.zeros(len(on)))
    assert distance_outside_polygon([6100, 1406], ROOM).tolist() == [130.0]


def test_distance_outside_a_non_convex_polygon() -> None:
    points = [[1, 1], [3, 3], [3, 1], [1, 3], [5, 1], [-1, -1], [2, 2], [3, 2]]
    # (3, 3) sits in the notch, 1 from both inner edges; (-1, -1) is diagonal to a corner
    expected = [0, 1, 0, 0, 1, math.sqrt(2), 0, 0]
    np.testing.assert_allclose(distance_outside_polygon(points, L_SHAPE), expected, atol=1e-12)


@settings(deadline=None)
@given(convex_polygons(), st.data())
def test_convex_combinations_are_inside(vertices: np.ndarray, data: st.DataObject) -> None:
    n = len(vertices)
    w = np.asarray(data.draw(st.lists(st.floats(0, 1), min_size=n, max_size=n)))
    w[0] += 1e-3
    p = (w / w.sum()) @ vertices
    assert distance_outside_polygon(p, vertices)[0] <= 1e-9 * np.abs(vertices).max()
    # scaled well beyond the polygon about its centroid, the point is outside
    far = vertices.mean(axis=0) + 3.0 * (vertices[0] - vertices.mean(axis=0))
    assert distance_outside_polygon(far, vertices)[0] > 0
