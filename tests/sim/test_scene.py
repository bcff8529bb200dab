"""Scenes: the surveyed site, the truth drawn per installation, and their geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidar_ips.core.geometry import HIT_CIRCLE, HIT_SEGMENT, bearing_deg, cast_rays
from lidar_ips.core.site import ReferencePoint, Site
from lidar_ips.errors import SceneError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import ROLE_BACK, ROLE_FACE, ROLE_WALL, make_scene
from lidar_ips.sim.scenes import build_scene, paper_room
from lidar_ips.sim.scenes.paper_room import TEST_AREA_CENTRE, TEST_POINTS, paper_room_site


def test_paper_room_site_has_the_papers_points() -> None:
    site = paper_room_site()
    assert site.outline == ((0, 0), (5970, 0), (5970, 7647), (0, 7647))
    assert {p.id: (p.x, p.y) for p in site.calibration_points} == TEST_POINTS
    assert TEST_POINTS["M"] == (2603.0, 3058.0) and TEST_POINTS["D"] == (2523.0, 4419.0)
    node = site.node("cart-1")
    assert node.heading_deg == 90.0
    assert node.initial is not None and (node.initial.x, node.initial.y) == (2600.0, 3000.0)
    a, b, c = (site.reference(k) for k in "ABC")
    # Wall points (0, 1406), (2536, 7647), (5970, 1406), standing off their walls.
    assert a.y == 1406 and b.x == 2536 and c.y == 1406
    assert 20 <= a.x <= 100 and 20 <= 7647 - b.y <= 100 and 20 <= 5970 - c.x <= 100
    assert pytest.approx((2567.6, 3733.8), abs=0.1) == TEST_AREA_CENTRE


def test_nominal_plates_face_the_test_area_and_flush_plates_their_wall_normal() -> None:
    nominal = paper_room_site("nominal")
    for r in nominal.reference_points:
        assert r.kind == "plate" and r.width_mm == 160
        to_centre = float(bearing_deg([r.x, r.y], TEST_AREA_CENTRE))
        assert r.facing_deg == pytest.approx(to_centre, abs=0.5)
    flush = paper_room_site("flush")
    assert [r.facing_deg for r in flush.reference_points] == [0.0, 270.0, 180.0]
    assert flush.reference_points[0].x == 20.0  # the plate thickness


def test_variants_add_poles_and_a_fourth_reference() -> None:
    poles = paper_room_site("poles")
    assert all(r.kind == "pole" and r.radius_mm == 60.0 for r in poles.reference_points)
    left = paper_room_site("e-left")
    e = left.reference("E")
    assert e.y == 4300.0 and 0 < e.x < 100
    assert paper_room_site("fourth").reference("E") == e
    bottom = paper_room_site("e-bottom+flush").reference("E")
    assert bottom.x == 2985.0 and bottom.facing_deg == 90.0
    assert paper_room(variant="pessimistic").error_model == ErrorModel.pessimistic()
    assert paper_room(variant="flush+ideal").variant == "flush+ideal"


@pytest.mark.parametrize(
    ("variant", "message"),
    [
        ("round", "unknown paper-room variant round"),
        ("e-left+e-bottom", "one of e-left and e-bottom"),
        ("ideal+pessimistic", "one of pessimistic and ideal"),
    ],
)
def test_bad_variants_are_named(variant: str, message: str) -> None:
    with pytest.raises(SceneError, match=message):
        paper_room(variant=variant)


def test_build_scene_by_name_and_variant() -> None:
    s = build_scene("paper-room:flush", seed=3)
    assert s.variant == "flush" and s.seed == 3
    assert build_scene("paper-room:flush", variant="poles").variant == "poles"
    with pytest.raises(SceneError, match=r"unknown scene 'kitchen'.*paper-room"):
        build_scene("kitchen")


def test_ideal_truth_equals_the_survey() -> None:
    s = paper_room(seed=5, error_model=ErrorModel.ideal())
    np.testing.assert_array_equal(s.survey_error_mm(), 0.0)
    assert s.calibration_points == s.site.calibration_points
    assert all(r.bias_mm == 0.0 for r in s.references)
    assert dict(s.range_scale) == {"cart-1": 0.0}


def test_installations_draw_survey_errors_and_biases_from_the_model() -> None:
    scenes = [paper_room(seed=i) for i in range(150)]
    err = np.concatenate([s.survey_error_mm().ravel() for s in scenes])
    assert np.std(err) == pytest.approx(30.0, rel=0.1)
    assert abs(np.mean(err)) < 3.0
    floor = np.array(
        [
            [t.x - p.x, t.y - p.y]
            for s in scenes
            for t, p in zip(s.calibration_points, s.site.calibration_points, strict=True)
        ]
    )
    assert np.std(floor) == pytest.approx(3.0, rel=0.1)
    c_bias = np.array([s.reference("C").bias_mm for s in scenes])
    ab_bias = np.array([s.reference(k).bias_mm for s in scenes for k in "AB"])
    assert c_bias.min() >= 20 and c_bias.max() <= 60 and np.ptp(c_bias) > 30
    assert ab_bias.min() >= -10 and ab_bias.max() <= 10 and np.ptp(ab_bias) > 15
    assert all(s.reference("C").rough and not s.reference("A").rough for s in scenes[:3])
    scales = np.array([s.range_scale["cart-1"] for s in scenes])
    assert np.std(scales) == pytest.approx(0.002, rel=0.15)


def test_same_seed_same_installation() -> None:
    a, b, c = paper_room(seed=9), paper_room(seed=9), paper_room(seed=10)
    assert a.references == b.references
    np.testing.assert_array_equal(a.geometry.segments, b.geometry.segments)
    assert a.references != c.references
    # The survey draw does not depend on the variant's other choices.
    np.testing.assert_allclose(
        paper_room(seed=9, variant="flush").survey_error_mm(), a.survey_error_mm(), atol=1e-9
    )


@pytest.mark.parametrize("variant", ["nominal", "flush", "poles", "e-left", "e-bottom"])
def test_every_target_is_visible_from_the_test_points(variant: str) -> None:
    """Whatever the drawn survey error, the beam towards a target hits that target."""
    for seed in range(25):
        s = paper_room(seed=seed, variant=variant)
        geo = s.geometry
        for p in s.calibration_points:
            for i, r in enumerate(s.references):
                hits = cast_rays(
                    [[p.x, p.y]],
                    [math.atan2(r.y - p.y, r.x - p.x)],
                    geo.segments,
                    geo.circles,
                )
                if hits.kind[0] == HIT_SEGMENT:
                    j = int(hits.index[0])
                    assert geo.segment_surface[j] == i and geo.segment_role[j] == ROLE_FACE
                else:
                    assert hits.kind[0] == HIT_CIRCLE and geo.circle_surface[hits.index[0]] == i


def test_walls_are_cut_behind_mounted_plates() -> None:
    s = paper_room(seed=2)
    geo = s.geometry
    walls = geo.segments[geo.segment_role == ROLE_WALL]
    assert walls.shape[0] == 4 + 3  # three walls split in two around their plate
    total = sum(float(np.hypot(*(w[1] - w[0]))) for w in walls)
    # Each gap is the face's shadow on its wall: width |cos(facing - wall normal)|.
    normals = {"A": 0.0, "B": 270.0, "C": 180.0}
    gaps = sum(
        160.0 * abs(math.cos(math.radians(r.facing_deg - normals[r.id])))
        for r in s.references
        if r.facing_deg is not None
    )
    assert total == pytest.approx(2 * (5970 + 7647) - gaps, abs=1e-6)
    assert geo.surface_ids[:3] == ("A", "B", "C") and geo.n_references == 3
    assert geo.surface_bias_mm.shape == (3 + 4,)
    assert geo.reference_segments(0).shape == (3, 2, 2)  # face and two side edges


def test_free_standing_plate_gets_a_body_and_poles_become_circles() -> None:
    site = Site(
        name="hall",
        reference_points=(
            ReferencePoint("P", 1000.0, 0.0, "plate", facing_deg=180.0, width_mm=100.0),
            ReferencePoint("Q", 0.0, 1000.0, "pole", radius_mm=50.0),
        ),
    )
    s = make_scene(site, seed=0, error_model=ErrorModel.ideal(), plate_thickness_mm=30.0)
    geo = s.geometry
    assert geo.segment_role.tolist().count(ROLE_BACK) == 1
    back = geo.segments[geo.segment_role == ROLE_BACK][0]
    np.testing.assert_allclose(back[:, 0], [1030.0, 1030.0])
    np.testing.assert_allclose(geo.circles, [[0.0, 1000.0, 50.0]])
    hits = cast_rays([[0.0, 0.0]], [0.0], geo.segments, geo.circles)
    assert hits.distance[0] == pytest.approx(1000.0)


def test_make_scene_rejects_what_it_cannot_simulate() -> None:
    no_facing = Site(name="x", reference_points=(ReferencePoint("P", 0.0, 0.0),))
    with pytest.raises(SceneError, match="needs facing_deg"):
        make_scene(no_facing)
    pole = Site(name="x", reference_points=(ReferencePoint("P", 0.0, 0.0, "pole"),))
    with pytest.raises(SceneError, match="positive radius_mm"):
        make_scene(pole)
    with pytest.raises(SceneError, match="rough references"):
        make_scene(paper_room_site(), rough_refs=("Z",))
    with pytest.raises(SceneError, match=r"no node 'cart-9'.*cart-1"):
        paper_room().node("cart-9")


def test_true_site_carries_the_truth() -> None:
    s = paper_room(seed=4)
    t = s.true_site()
    assert [(r.x, r.y) for r in t.reference_points] == [(r.x, r.y) for r in s.references]
    assert t.calibration_points == s.calibration_points
    assert t.nodes == s.site.nodes


def test_the_workshop_is_a_second_three_reference_room_with_the_same_marks() -> None:
    from lidar_ips.sim.scenes import scene_names

    assert "workshop" in scene_names()
    scene = build_scene("workshop", seed=2)
    site = scene.site
    assert [r.id for r in site.reference_points] == ["A", "B", "C"]
    assert {p.id for p in site.calibration_points} >= {"N", "L", "G", "H", "M"}
    # every reference is inside the room, off its wall, and its plate faces the work area
    for r in site.reference_points:
        assert 0.0 < r.x < 8000.0 or 0.0 < r.y < 5200.0
        m = site.calibration_point("M")
        to_m = math.degrees(math.atan2(m.y - r.y, m.x - r.x))
        assert r.facing_deg is not None
        assert abs((r.facing_deg - to_m + 180.0) % 360.0 - 180.0) < 1.0
    assert (
        build_scene("workshop", seed=2).survey_error_mm().tolist()
        == scene.survey_error_mm().tolist()
    )
    with pytest.raises(SceneError, match="workshop variant"):
        build_scene("workshop", variant="poles")
