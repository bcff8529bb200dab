"""Ray casting, distances and frame conversions of lidar_ips.core.geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.geometry import (
    HIT_CIRCLE,
    HIT_NONE,
    HIT_SEGMENT,
    bearing_deg,
    cast_rays,
    distance_to_surfaces,
    heading_from_bearings,
    mod360_deg,
    plate_segment,
    point_circle_distance,
    point_segment_distance,
    polygon_segments,
    room_to_sensor,
    segment_normals,
    semi_major_mm,
    sensor_to_room,
    sym2_eigenvalues,
    wrap_deg,
)
from lidar_ips.core.x2 import x2_to_room_bearing_deg

SQUARE = polygon_segments([(0, 0), (10, 0), (10, 10), (0, 10)])


def test_rays_from_inside_a_square_hit_the_walls_at_the_analytic_distance() -> None:
    origins = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [2.0, 5.0]])
    dirs = np.radians([0.0, 90.0, 45.0, 180.0])
    hits = cast_rays(origins, dirs, SQUARE)
    np.testing.assert_allclose(hits.distance, [9.0, 9.0, 9.0 * math.sqrt(2), 2.0])
    assert np.all(hits.kind == HIT_SEGMENT)
    assert hits.index.tolist()[0] == 1  # the right wall (10,0)-(10,10)
    np.testing.assert_allclose(hits.incidence_rad, [0.0, 0.0, math.pi / 4, 0.0], atol=1e-12)
    np.testing.assert_allclose(hits.point[2], [10.0, 10.0])


def test_nearest_surface_wins_and_circles_report_their_normal_incidence() -> None:
    circles = np.array([[5.0, 5.0, 1.0]])
    origins = np.array([[1.0, 5.0], [1.0, 5.0], [1.0, 5.0 + math.sqrt(0.5)]])
    dirs = np.radians([0.0, 180.0, 0.0])
    hits = cast_rays(origins, dirs, SQUARE, circles)
    assert hits.kind.tolist() == [HIT_CIRCLE, HIT_SEGMENT, HIT_CIRCLE]
    np.testing.assert_allclose(hits.distance[:2], [3.0, 1.0])
    # Off-centre by r sin 45 deg: the circle is met at 45 deg incidence.
    np.testing.assert_allclose(hits.incidence_rad, [0.0, 0.0, math.pi / 4], atol=1e-9)
    np.testing.assert_allclose(hits.distance[2], 4.0 - math.sqrt(0.5), atol=1e-12)


def test_a_ray_that_misses_everything_reports_no_hit() -> None:
    hits = cast_rays([[20.0, 20.0]], [0.0], SQUARE, [[5.0, 5.0, 1.0]])
    assert hits.kind.tolist() == [HIT_NONE]
    assert hits.index.tolist() == [-1]
    assert math.isinf(hits.distance[0])
    assert math.isnan(hits.incidence_rad[0])
    assert not hits.hit[0]


def test_origin_inside_a_circle_exits_through_the_far_side() -> None:
    hits = cast_rays([[5.0, 5.0]], [0.0], None, [[5.0, 5.0, 2.0]])
    assert hits.kind.tolist() == [HIT_CIRCLE]
    np.testing.assert_allclose(hits.distance, [2.0])


def test_a_ray_starting_on_a_segment_does_not_hit_it_again() -> None:
    hits = cast_rays([[10.0, 5.0]], [math.pi], SQUARE)
    np.testing.assert_allclose(hits.distance, [10.0])


def test_empty_scene_and_single_origin_broadcast() -> None:
    hits = cast_rays([0.0, 0.0], np.zeros(3))
    assert hits.n == 3
    assert np.all(hits.kind == HIT_NONE)
    with pytest.raises(ValueError, match="origins"):
        cast_rays(np.zeros((2, 2)), np.zeros(3), SQUARE)
    with pytest.raises(ValueError, match="shape"):
        cast_rays(np.zeros((1, 2)), np.zeros(1), np.zeros((3, 4)))


def _reference_cast(
    o: np.ndarray, a: float, segs: np.ndarray, circ: np.ndarray
) -> tuple[float, int, int]:
    """Plain-Python ray cast, one ray: (t, kind, index)."""
    ux, uy = math.cos(a), math.sin(a)
    best = (math.inf, HIT_NONE, -1)
    for j, ((px, py), (qx, qy)) in enumerate(segs):
        ex, ey = qx - px, qy - py
        den = ux * ey - uy * ex
        if den == 0:
            continue
        wx, wy = px - o[0], py - o[1]
        t = (wx * ey - wy * ex) / den
        s = (wx * uy - wy * ux) / den
        if t > 1e-6 and 0 <= s <= 1 and t < best[0]:
            best = (t, HIT_SEGMENT, j)
    for j, (cx, cy, r) in enumerate(circ):
        mx, my = o[0] - cx, o[1] - cy
        b = ux * mx + uy * my
        disc = b * b - (mx * mx + my * my - r * r)
        if disc < 0:
            continue
        for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)):
            if t > 1e-6:
                if t < best[0]:
                    best = (t, HIT_CIRCLE, j)
                break
    return best


def test_vectorised_cast_equals_a_plain_python_reference() -> None:
    rng = np.random.default_rng(7)
    segs = rng.uniform(-100, 100, (9, 2, 2))
    circ = np.column_stack([rng.uniform(-100, 100, (4, 2)), rng.uniform(1, 20, 4)])
    origins = rng.uniform(-120, 120, (300, 2))
    dirs = rng.uniform(-math.pi, math.pi, 300)
    hits = cast_rays(origins, dirs, segs, circ, chunk=37)
    for i in range(300):
        t, kind, idx = _reference_cast(origins[i], float(dirs[i]), segs, circ)
        assert hits.kind[i] == kind
        assert hits.index[i] == idx
        if kind != HIT_NONE:
            assert hits.distance[i] == pytest.approx(t, rel=1e-12, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(0.5, 9.5),
    y=st.floats(0.5, 9.5),
    angle=st.floats(-10.0, 10.0),
)
def test_hit_points_lie_on_the_surface_they_report(x: float, y: float, angle: float) -> None:
    circles = np.array([[7.0, 3.0, 0.4]])
    hits = cast_rays([[x, y]], [angle], SQUARE, circles)
    if hits.kind[0] == HIT_NONE:  # only when the origin is inside the pole
        assert math.hypot(x - 7.0, y - 3.0) <= 0.4
        return
    p = hits.point
    np.testing.assert_allclose(np.hypot(*(p[0] - [x, y])), hits.distance[0], rtol=1e-12)
    assert distance_to_surfaces(p, SQUARE, circles)[0] < 1e-9
    assert 0.0 <= hits.incidence_rad[0] <= math.pi / 2


def test_point_segment_and_circle_distances() -> None:
    seg = np.array([[[0.0, 0.0], [10.0, 0.0]], [[5.0, 5.0], [5.0, 5.0]]])
    pts = np.array([[5.0, 3.0], [-3.0, 4.0], [12.0, 0.0]])
    d = point_segment_distance(pts, seg)
    np.testing.assert_allclose(d[:, 0], [3.0, 5.0, 2.0])
    np.testing.assert_allclose(d[0, 1], 2.0)  # zero-length segment: distance to its point
    dc = point_circle_distance(pts, [[5.0, 0.0, 1.0]])
    np.testing.assert_allclose(dc[:, 0], [2.0, math.hypot(8, 4) - 1, 6.0])
    np.testing.assert_allclose(distance_to_surfaces(pts, seg, [[5.0, 0.0, 1.0]]), [2.0, 5.0, 2.0])


def test_plate_segment_is_centred_and_perpendicular_to_its_facing() -> None:
    face = plate_segment(100.0, 200.0, 30.0, 160.0)
    np.testing.assert_allclose(face.mean(axis=0), [100.0, 200.0])
    np.testing.assert_allclose(np.hypot(*(face[1] - face[0])), 160.0)
    n = segment_normals(face[None])[0]
    np.testing.assert_allclose(n, [math.cos(math.radians(30)), math.sin(math.radians(30))])


def test_polygon_segments_closed_and_open() -> None:
    v = [(0, 0), (1, 0), (1, 1)]
    assert polygon_segments(v).shape == (3, 2, 2)
    assert polygon_segments(v, closed=False).shape == (2, 2, 2)
    np.testing.assert_allclose(polygon_segments(v)[2], [[1, 1], [0, 0]])


def test_sensor_and_room_frames_follow_the_x2_convention() -> None:
    # heading 90: the 0 deg mark looks along +y; X2 angle 90 (clockwise) is room bearing 0.
    p = sensor_to_room([0.0, 90.0], [1000.0, 1000.0], 0.0, 0.0, 90.0)
    np.testing.assert_allclose(p, [[0.0, 1000.0], [1000.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(x2_to_room_bearing_deg(90.0, 90.0), 0.0)


def test_world_sensor_world_round_trip() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5000, 5000, (500, 2))
    x, y, h = rng.uniform(-100, 100, 500), rng.uniform(-100, 100, 500), rng.uniform(0, 360, 500)
    a, d = room_to_sensor(pts, x, y, h)
    assert np.all((a >= 0) & (a < 360))
    np.testing.assert_allclose(sensor_to_room(a, d, x, y, h), pts, atol=1e-8)


def test_mod360_stays_below_360_where_np_mod_rounds_up() -> None:
    assert float(np.mod(-1e-14, 360.0)) == 360.0  # what np.mod does
    np.testing.assert_array_equal(mod360_deg([-1e-14, 0.0, 360.0, 725.0, -90.0]), [0, 0, 0, 5, 270])
    # a point straight ahead of a node at heading 0 minus a hair: angle 0, not 360
    a, _ = room_to_sensor([[1000.0, 1e-14]], 0.0, 0.0, 0.0)
    assert 0.0 <= float(a[0]) < 360.0


def test_wrap_and_bearing() -> None:
    np.testing.assert_allclose(wrap_deg([180.0, -180.0, 370.0, -10.0]), [-180, -180, 10, -10])
    np.testing.assert_allclose(bearing_deg([0, 0], [[1, 1], [-1, 0], [0, -1]]), [45, 180, 270])


@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
def test_sym2_eigenvalues_are_numpy_s(a: float, b: float, c: float) -> None:
    lo, hi = sym2_eigenvalues(a, b, c)
    want = np.linalg.eigvalsh(np.array([[a, b], [b, c]]))
    np.testing.assert_allclose([lo, hi], want, rtol=1e-9, atol=1e-6)
    cov = np.array([[abs(a), 0.0], [0.0, abs(c)]])
    assert semi_major_mm(cov) == pytest.approx(math.sqrt(max(abs(a), abs(c))))


def test_heading_from_bearings_averages_on_the_circle() -> None:
    """A node at the origin heading 10 deg sees a reference at room bearing b at X2 angle
    10 - b; two references at headings 359 and 1 deg average to 0, not 180."""
    refs = np.array([[1000.0, 0.0], [0.0, 1000.0]])
    xy = np.zeros(2)
    assert heading_from_bearings(refs, xy, [0, 1], [10.0, 10.0 - 90.0], 0.0) == pytest.approx(10.0)
    got = heading_from_bearings(refs, xy, [0, 1], [359.0, 1.0 - 90.0], 0.0)
    assert min(got, 360.0 - got) == pytest.approx(0.0, abs=1e-9)
    assert heading_from_bearings(refs, xy, [], [], 42.0) == 42.0
