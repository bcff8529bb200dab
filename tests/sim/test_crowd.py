"""People walking through the room: the crowd's walks, its ray test, and the emulator's
returns from the bodies."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.errors import SceneError
from lidar_ips.sim.crowd import BODY_WIDTH_MM, SPEED_MM_S, Crowd, Person
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import PERSON_SURFACE, render

BOX = (0.0, 5970.0, 0.0, 7647.0)


def _still(x: float, y: float) -> Person:
    return Person(np.array([0.0, 1.0]), np.array([[x, y], [x, y]]))


def _one(person: Person, ox: float, oy: float, bearing_deg: float) -> float:
    b = math.radians(bearing_deg)
    d, who = Crowd((person,)).hit_distance(
        np.zeros(1),
        np.array([ox]),
        np.array([oy]),
        np.array([math.cos(b)]),
        np.array([math.sin(b)]),
    )
    assert (who[0] == 0) == math.isfinite(d[0])
    return float(d[0])


def test_a_beam_meets_the_body_at_its_near_side() -> None:
    p = _still(2000.0, 0.0)
    assert _one(p, 0.0, 0.0, 0.0) == pytest.approx(2000.0 - 0.5 * BODY_WIDTH_MM)
    # grazing the side: the chord's near end
    assert _one(p, 0.0, 0.0, math.degrees(math.atan2(100.0, 2000.0))) > 1800.0
    assert math.isinf(_one(p, 0.0, 0.0, 10.0))  # 350 mm beside it at 2 m
    assert math.isinf(_one(p, 0.0, 0.0, 180.0))  # behind the node
    assert _one(p, 1950.0, 0.0, 90.0) == 0.0  # a beam starting inside a body sees it at once


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-3000, 3000), st.floats(-3000, 3000), st.floats(0, 360), st.floats(50, 400)
)  # fmt: skip
def test_a_hit_lies_on_the_body_and_a_miss_passes_outside_it(
    cx: float, cy: float, bearing_deg: float, radius: float
) -> None:
    p = Person(np.array([0.0, 1.0]), np.array([[cx, cy], [cx, cy]]), radius)
    d = _one(p, 0.0, 0.0, bearing_deg)
    b = math.radians(bearing_deg)
    inside = math.hypot(cx, cy) < radius
    if math.isfinite(d) and not inside:
        assert math.hypot(d * math.cos(b) - cx, d * math.sin(b) - cy) == pytest.approx(
            radius, abs=1e-6 * max(1.0, math.hypot(cx, cy))
        )
    if not math.isfinite(d):  # the beam's closest approach ahead of the node clears the body
        s = max(math.cos(b) * cx + math.sin(b) * cy, 0.0)
        assert math.hypot(s * math.cos(b) - cx, s * math.sin(b) - cy) >= radius * (1 - 1e-9)


def test_people_walk_inside_the_room_at_walking_speed() -> None:
    crowd = Crowd.random(BOX, 5, 30.0, seed=4)
    assert len(crowd.people) == 5
    for p in crowd.people:
        assert p.t_s[0] <= 0.0 and p.t_s[-1] > 30.0
        assert np.all(p.xy[:, 0] >= 300.0) and np.all(p.xy[:, 0] <= 5970.0 - 300.0)
        assert np.all(p.xy[:, 1] >= 300.0) and np.all(p.xy[:, 1] <= 7647.0 - 300.0)
        legs = np.hypot(*np.diff(p.xy, axis=0).T)
        speed = legs / np.diff(p.t_s)
        assert np.all(legs >= 1500.0)
        assert np.all(speed >= SPEED_MM_S[0] - 1e-9) and np.all(speed <= SPEED_MM_S[1] + 1e-9)


def test_a_crowd_is_reproducible_and_adding_a_person_moves_no_one() -> None:
    two = Crowd.random(BOX, 2, 20.0, seed=9)
    three = Crowd.random(BOX, 3, 20.0, seed=9)
    again = Crowd.random(BOX, 2, 20.0, seed=9)
    for a, b, c in zip(two.people, three.people, again.people, strict=False):
        assert np.array_equal(a.xy, b.xy) and np.array_equal(a.t_s, c.t_s)
    assert not np.array_equal(Crowd.random(BOX, 2, 20.0, seed=10).people[0].xy, two.people[0].xy)


def test_a_room_too_small_for_a_crowd_is_refused() -> None:
    with pytest.raises(SceneError, match="margin"):
        Crowd.random((0.0, 500.0, 0.0, 500.0), 1, 10.0, seed=0)
    with pytest.raises(SceneError, match="too small"):
        Crowd.random((0.0, 1500.0, 0.0, 1500.0), 1, 10.0, seed=0)


def test_bodies_return_the_beams_they_block_and_hide_what_is_behind() -> None:
    scene = build_scene("paper-room", seed=1)
    traj = parse_path("static:M", scene.site, node_id="cart-1")
    # One person walking across the room between the node and reference B (y 7647 above).
    walker = Person(np.array([0.0, 6.0]), np.array([[600.0, 5000.0], [5400.0, 5000.0]]))
    cap = render(scene, "cart-1", traj, 6.0, seed=2, crowd=Crowd((walker,)))
    tr = cap.truth
    body = tr.surface == PERSON_SURFACE
    assert np.count_nonzero(body) > 100
    # every body return is nearer than the wall behind it, at the body's distance
    cx, cy = walker.centre(tr.t_s[body])
    axis = np.hypot(cx - tr.x_mm[body], cy - tr.y_mm[body])
    assert np.all(tr.range_true_mm[body] <= axis)
    assert np.all(tr.range_true_mm[body] >= axis - walker.radius_mm - 1e-6)
    b = scene.geometry.surface_index("B")
    assert np.any(tr.hidden_surface[body] == b)  # it walked through B's line of sight
    assert np.all(tr.hidden_surface[~body] == -1)
    # the X2's words carry the short ranges (0.25 mm units), as for any surface
    reached = body & (tr.range_mm > 0)
    assert np.count_nonzero(reached) > 0.9 * np.count_nonzero(body)
    assert np.all(np.abs(tr.si[reached] / 4.0 - tr.range_mm[reached]) <= 0.125)


def test_an_empty_crowd_renders_the_same_bytes_as_no_crowd() -> None:
    scene = build_scene("paper-room", seed=1)
    traj = parse_path("loop:N,L,G,H", scene.site, node_id="cart-1")
    plain = render(scene, "cart-1", traj, 2.0, seed=3)
    empty = render(scene, "cart-1", traj, 2.0, seed=3, crowd=Crowd(()))
    assert plain.records == empty.records
    assert np.all(plain.truth.hidden_surface == -1)
