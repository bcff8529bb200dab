"""Trajectories: poses over time and the text syntax of parse_path."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.site import CalibrationPoint, Site
from lidar_ips.errors import SceneError
from lidar_ips.sim.scenes.paper_room import TEST_POINTS, paper_room_site
from lidar_ips.sim.trajectories import Path, Static, Turn, parse_path

SITE = paper_room_site()
N = np.array(TEST_POINTS["N"])
L = np.array(TEST_POINTS["L"])


def _speed(traj: object, t: np.ndarray) -> np.ndarray:
    assert isinstance(traj, Path)
    dt = 1e-4
    x0, y0, _ = traj.pose(t - dt)
    x1, y1, _ = traj.pose(t + dt)
    return np.asarray(np.hypot(x1 - x0, y1 - y0) / (2 * dt))


def test_static_by_id_by_coordinates_and_at_the_node_start() -> None:
    m = parse_path("static:M", SITE)
    assert isinstance(m, Static)
    assert (m.x, m.y, m.heading_deg) == (*TEST_POINTS["M"], 90.0)
    x, y, h = parse_path("static:1000,2000.5", SITE).pose(np.array([0.0, 5.0]))
    assert x.tolist() == [1000.0, 1000.0] and y.tolist() == [2000.5, 2000.5]
    assert h.tolist() == [90.0, 90.0]
    assert parse_path("static", SITE).pose_at(3.0) == (2600.0, 3000.0, 90.0)
    assert parse_path("static:M;heading=30", SITE).pose_at(0.0)[2] == 30.0


def test_line_walks_at_the_speed_then_stands_at_the_end() -> None:
    traj = parse_path("line:N,L", SITE, speed_mm_s=1400.0)
    length = float(np.hypot(*(L - N)))
    assert traj.motion_end_s == pytest.approx(length / 1400.0)
    assert traj.pose_at(0.0)[:2] == pytest.approx(tuple(N))
    assert traj.pose_at(traj.motion_end_s + 2.0)[:2] == pytest.approx(tuple(L))
    t = np.linspace(0.05, traj.motion_end_s - 0.05, 50)
    np.testing.assert_allclose(_speed(traj, t), 1400.0, rtol=1e-6)
    x, y, _ = traj.pose(t)
    # on the straight line N-L
    cross = (x - N[0]) * (L[1] - N[1]) - (y - N[1]) * (L[0] - N[0])
    np.testing.assert_allclose(cross / length, 0.0, atol=1e-9)
    assert float(_speed(traj, np.array([traj.motion_end_s + 1.0]))[0]) == 0.0


def test_polyline_and_wait_option() -> None:
    traj = parse_path("line:N,L,N;wait=2;speed=1000", SITE)
    length = float(np.hypot(*(L - N)))
    assert traj.pose_at(1.9)[:2] == pytest.approx(tuple(N))
    assert traj.pose_at(2.0 + length / 1000.0)[:2] == pytest.approx(tuple(L))
    assert traj.motion_end_s == pytest.approx(2.0 + 2 * length / 1000.0)


def test_acceleration_gives_a_trapezoid_with_continuous_speed() -> None:
    traj = parse_path("line:0,0,3000,0;accel=1000;speed=1000", SITE)
    # 1 s up, 2 s cruise, 1 s down: 0.5 + 2 + 0.5 m
    assert traj.motion_end_s == pytest.approx(4.0)
    assert traj.pose_at(1.0)[0] == pytest.approx(500.0)
    assert traj.pose_at(3.0)[0] == pytest.approx(2500.0)
    v = _speed(traj, np.linspace(0.01, 3.99, 400))
    assert np.max(np.abs(np.diff(v))) < 20.0  # no jumps
    short = parse_path("line:0,0,100,0;accel=1000", SITE)
    assert short.motion_end_s == pytest.approx(2 * math.sqrt(100 / 1000))  # triangle


def test_loop_repeats_with_dwells() -> None:
    traj = parse_path("loop:N,L,G,H;dwell=2;speed=1000", SITE)
    assert isinstance(traj, Path) and traj.motion_end_s == math.inf
    lap = traj.schedule_s
    t = np.linspace(0, lap, 97)
    a = np.stack(traj.pose(t))
    b = np.stack(traj.pose(t + 3 * lap))
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert traj.pose_at(1.0)[:2] == pytest.approx(tuple(N))  # dwelling at N
    legs = sum(math.dist(TEST_POINTS[p], TEST_POINTS[q]) for p, q in ("NL", "LG", "GH", "HN"))
    assert lap == pytest.approx(4 * 2.0 + legs / 1000.0)
    assert parse_path("loop:N,L", SITE).schedule_s == pytest.approx(  # type: ignore[attr-defined]
        2 * 3.0 + 2 * math.dist(TEST_POINTS["N"], TEST_POINTS["L"]) / 1400.0
    )


def test_turn_rotates_on_the_spot() -> None:
    traj = parse_path("turn:M;rate=-30", SITE)
    assert isinstance(traj, Turn)
    x, y, h = traj.pose(np.array([0.0, 1.0, 4.0]))
    assert np.all(x == TEST_POINTS["M"][0]) and np.all(y == TEST_POINTS["M"][1])
    np.testing.assert_allclose(h, [90.0, 60.0, 330.0])
    assert parse_path("turn", SITE).pose_at(2.0) == (2600.0, 3000.0, 180.0)


def test_gait_adds_speed_ripple_and_sway_only_while_walking() -> None:
    plain = parse_path("line:0,0,20000,0", SITE)
    gait = parse_path("line:0,0,20000,0;gait", SITE)
    t = np.linspace(1.0, 9.0, 4001)
    v = _speed(gait, t)
    assert v.max() == pytest.approx(1400 * 1.07, rel=0.01)
    assert v.min() == pytest.approx(1400 * 0.93, rel=0.01)
    _, y, _ = gait.pose(t)
    assert np.max(np.abs(y)) == pytest.approx(10.0, rel=0.01)
    assert np.max(np.abs(gait.pose(t)[0] - plain.pose(t)[0])) < 10.0
    end = gait.motion_end_s + np.array([0.5, 1.3, 7.0])
    np.testing.assert_allclose(np.stack(gait.pose(end)), np.stack(plain.pose(end)))
    assert parse_path("line:N,L", SITE, gait=True).gait is not None  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty path"),
        ("fly:N,L", "unknown path kind 'fly'"),
        ("line:N", "at least two points"),
        ("line:N,Q", "unknown point 'Q'.*D, G, H"),
        ("line:N,100", "has no Y value"),
        ("static:100,abc", "'abc' is not a number"),
        ("static:M,N", "takes one point"),
        ("line:N,,L", "empty point"),
        ("line:N,L;speed=-3", "speed must be a positive"),
        ("line:N,L;speed=fast", "'fast' is not a number"),
        ("line:N,L;hover=1", "unknown path option 'hover=1'"),
        ("line:N,L;accel=0", "accel must be > 0"),
        ("loop:N,L;dwell=-1", "dwell and wait must be >= 0"),
        ("loop:N,N;dwell=0", "loop needs points"),
        ("static:inf,3", "coordinates must be finite"),
        ("turn:M;rate=nan", "NaN is not allowed"),
    ],
)
def test_bad_paths_are_rejected_with_the_problem_named(text: str, message: str) -> None:
    with pytest.raises(SceneError, match=message):
        parse_path(text, SITE)


def test_node_lookup_errors() -> None:
    with pytest.raises(SceneError, match="no node 'cart-7'"):
        parse_path("static:M", SITE, node_id="cart-7")
    bare = Site(name="bare", reference_points=(), calibration_points=(CalibrationPoint("X", 1, 2),))
    with pytest.raises(SceneError, match="give a point"):
        parse_path("static", bare)
    assert parse_path("static:X", bare).pose_at(0.0) == (1.0, 2.0, 0.0)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=40))
def test_any_text_parses_or_raises_scene_error(text: str) -> None:
    try:
        traj = parse_path(text, SITE)
    except SceneError:
        return
    x, y, h = traj.pose(np.array([0.0, 1.0]))
    assert x.shape == y.shape == h.shape == (2,)
