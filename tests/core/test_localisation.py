"""Tests for lidar_ips.core.localisation: the pose from the scan alone."""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import pytest
from _naive_localisation import naive_field, naive_nearest, naive_refine, naive_scores
from _scan_synth import TEST_POINTS, paper_scene, synth_revolutions

from lidar_ips.core.extraction import PosePrior
from lidar_ips.core.localisation import (
    LocalisationConfig,
    _Field,
    _grid_scores,
    _likelihood_field,
    _refine,
    _WallIndex,
    estimate_heading,
    localise,
    rotation_rate,
)
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import Revolution
from lidar_ips.errors import EstimationError


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize(
    ("name", "heading"), [("D", 12.0), ("N", 101.0), ("L", 222.0), ("H", 300.0), ("J", 181.0)]
)
def test_localise_from_two_seconds_of_static_scans(name: str, heading: float) -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS[name]
    revs = synth_revolutions(
        scene, (x, y, heading), np.random.default_rng(len(name) + int(heading)), 12
    )
    res = localise(revs, site)
    assert math.hypot(res.x_mm - x, res.y_mm - y) < 15.0
    assert abs(_wrap(res.heading_deg - heading)) < 0.5
    assert not res.moving and res.n_revolutions == 12
    # The rectangle's 180-degree twin is among the candidates, told apart by the plates.
    twin = [c for c in res.candidates if abs(_wrap(c.heading_deg - heading - 180.0)) < 5.0]
    assert twin and twin[0].score < res.score - res.margin + 1e-9
    assert res.margin > LocalisationConfig().min_margin
    # An honest covariance: the errors are well inside 3 sigma, and it is not absurdly large.
    assert math.hypot(res.x_mm - x, res.y_mm - y) < 3 * math.sqrt(2) * res.sigma_xy_mm + 2.0
    assert 0.0 < res.sigma_xy_mm < 20.0 and 0.0 < res.sigma_heading_deg < 1.0
    prior = res.prior()
    assert isinstance(prior, PosePrior) and prior.sigma_xy_mm >= 20.0


def test_known_heading_searches_position_only() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["K"]
    revs = synth_revolutions(scene, (x, y, 75.0), np.random.default_rng(3), 6)
    res = localise(revs, site, heading_deg=77.0)  # a start heading 2 degrees off
    assert math.hypot(res.x_mm - x, res.y_mm - y) < 15.0
    assert abs(_wrap(res.heading_deg - 75.0)) < 0.5
    assert all(abs(_wrap(c.heading_deg - 77.0)) <= 10.0 for c in res.candidates)


def test_symmetric_room_without_references_is_ambiguous() -> None:
    site, scene = paper_scene(with_refs=False)
    x, y = TEST_POINTS["J"]
    revs = synth_revolutions(scene, (x, y, 100.0), np.random.default_rng(4), 12)
    with pytest.raises(EstimationError, match="ambiguous"):
        localise(revs, site)
    # A known heading removes the 180-degree twin.
    res = localise(revs, site, heading_deg=100.0)
    assert math.hypot(res.x_mm - x, res.y_mm - y) < 15.0


def test_moving_slowly_reports_the_last_revolution() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["M"]
    v = (150.0, 50.0)
    revs = synth_revolutions(scene, (x, y, 30.0), np.random.default_rng(5), 12, velocity_mm_s=v)
    res = localise(revs, site)
    assert res.moving
    t = float(np.median(revs[-1].t_s))
    assert res.t_s == pytest.approx(t)
    assert math.hypot(res.x_mm - (x + v[0] * t), res.y_mm - (y + v[1] * t)) < 30.0
    assert abs(_wrap(res.heading_deg - 30.0)) < 1.0


def test_localise_refuses_what_it_cannot_determine() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["J"]
    revs = synth_revolutions(scene, (x, y, 0.0), np.random.default_rng(6), 2)
    with pytest.raises(EstimationError, match="outline"):
        localise(revs, Site("no outline", site.reference_points))
    with pytest.raises(EstimationError, match="no revolutions"):
        localise([], site)
    empty = Revolution(0, True, 0.0, revs[0].t_s, revs[0].angle_deg, revs[0].distance_mm * 0, 6, 6)
    with pytest.raises(EstimationError, match="too few returns"):
        localise([empty], site)
    # Returns at random ranges (a scan of nothing like this room) match no pose.
    rng = np.random.default_rng(7)
    junk = [
        Revolution(
            i, True, r.t_start_s, r.t_s, r.angle_deg, rng.uniform(300, 7000, r.t_s.size), 6, 6
        )
        for i, r in enumerate(synth_revolutions(scene, (x, y, 0.0), None, 3))
    ]
    with pytest.raises(EstimationError, match="does not match the outline"):
        localise(junk, site)
    # A pose whose position sigma exceeds the bound is no pose (seen: 1 km, when a walker's
    # revolutions were read as a turn); here the bound is set below this scan's few mm.
    with pytest.raises(EstimationError, match="does not determine the pose"):
        localise(revs, site, config=LocalisationConfig(max_sigma_xy_mm=0.01))
    with pytest.raises(ValueError, match="max_sigma_xy_mm"):
        LocalisationConfig(max_sigma_xy_mm=0.0)


@pytest.mark.parametrize("with_outline", [True, False])
@pytest.mark.parametrize(("name", "heading"), [("D", 47.0), ("N", 333.0), ("I", 190.0)])
def test_heading_from_reference_bearings(name: str, heading: float, with_outline: bool) -> None:
    site, scene = paper_scene(outline=with_outline)
    x, y = TEST_POINTS[name]
    revs = synth_revolutions(scene, (x, y, heading), np.random.default_rng(int(heading)), 6)
    est = estimate_heading(revs, site, x, y)
    assert abs(_wrap(est.heading_deg - heading)) < 0.3
    assert est.refs_matched == 3
    assert 0 < est.sigma_deg < 0.5
    assert est.margin > LocalisationConfig().min_margin


def test_heading_needs_references() -> None:
    site, scene = paper_scene(with_refs=False)
    revs = synth_revolutions(scene, (2000.0, 3000.0, 0.0), np.random.default_rng(8), 2)
    with pytest.raises(EstimationError, match="no reference points"):
        estimate_heading(revs, site, 2000.0, 3000.0)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="position_step_mm"):
        LocalisationConfig(position_step_mm=0.0)
    with pytest.raises(ValueError, match="counts"):
        LocalisationConfig(coarse_points=3)


def _turning_revolutions(path: str, seconds: float = 2.0) -> list[Revolution]:
    from lidar_ips.core.x2 import PacketBatch, RevolutionAssembler, StreamDecoder
    from lidar_ips.sim.scenes import build_scene
    from lidar_ips.sim.trajectories import parse_path
    from lidar_ips.sim.x2_emulator import render

    scene = build_scene("paper-room", seed=3)
    cap = render(scene, "cart-1", parse_path(path, scene.site, node_id="cart-1"), seconds, seed=5)
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    return [r for r in RevolutionAssembler().push(batch) if r.complete]


@pytest.mark.parametrize("rate", [-120.0, -45.0, 90.0, 200.0])
def test_rotation_rate_of_a_node_turning_on_the_spot(rate: float) -> None:
    revs = _turning_revolutions(f"turn:M;rate={rate}")
    got = [rotation_rate(a, b) for a, b in pairwise(revs)]
    assert len(got) >= 8
    assert all(g is not None for g in got)
    # Without the sweep's correction (D / T) 90 deg/s read 93.9 and 200 read 220.
    assert float(np.median([g for g in got if g is not None])) == pytest.approx(rate, rel=0.02)


def test_rotation_rate_of_a_still_node_is_about_zero_and_of_a_walker_unknown() -> None:
    still = _turning_revolutions("static:M")
    got = [rotation_rate(a, b) for a, b in pairwise(still)]
    assert all(g is not None and abs(g) < 3.0 for g in got)
    walking = _turning_revolutions("line:1300,3720,3840,3720")
    # a walker's profiles match under no rotation: no rate rather than a wrong one
    assert all(rotation_rate(a, b) is None for a, b in pairwise(walking))


def test_rotation_rate_without_returns_is_unknown() -> None:
    empty = Revolution(0, True, 0.0, np.zeros(0), np.zeros(0), np.zeros(0), 6.0, 6.0)
    later = Revolution(1, True, 0.2, np.array([0.2]), np.array([10.0]), np.array([0.0]), 6.0, 6.0)
    assert rotation_rate(empty, later) is None


# --------------------------------------------------------------------------- kernels


def _l_room() -> np.ndarray:
    """An L-shaped room (6 walls), mm."""
    c = np.array([[0, 0], [6000, 0], [6000, 3000], [3000, 3000], [3000, 5000], [0, 5000]], float)
    return np.stack([c, np.roll(c, -1, axis=0)], axis=1)


@pytest.mark.kernel
def test_nearest_wall_kernel_matches_the_numpy_oracle() -> None:
    walls = _l_room()
    index = _WallIndex.build(walls)
    rng = np.random.default_rng(11)
    pts = rng.uniform(-1500.0, 7500.0, (4000, 2))
    pts[:6] = walls[:, 0]  # on the corners: equal distances to two walls
    dist, vec, wall = index.nearest(pts)
    want = naive_nearest(index, pts)
    np.testing.assert_allclose(dist, want[0], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(vec, want[1], rtol=1e-12, atol=1e-9)
    assert np.array_equal(wall, want[2])


@pytest.mark.kernel
@pytest.mark.parametrize("seed", range(6))
def test_refinement_kernel_matches_the_numpy_oracle(seed: int) -> None:
    """Returns of the L room from a pose, refined from a start 80 mm and 2 deg off."""
    walls = _l_room()
    index = _WallIndex.build(walls)
    rng = np.random.default_rng(seed)
    x, y, th = 1500.0 + rng.uniform(-300, 300), 1500.0 + rng.uniform(-300, 300), 0.3
    # Ray-cast 400 beams to the walls (plus noise and a few clutter returns).
    phi = np.linspace(0.0, 2.0 * math.pi, 400, endpoint=False)
    d = np.full(phi.size, np.inf)
    for (ax, ay), (bx, by) in walls:
        ex, ey = bx - ax, by - ay
        ux, uy = np.cos(phi), np.sin(phi)
        den = ux * ey - uy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((ax - x) * ey - (ay - y) * ex) / den
            s = ((ax - x) * uy - (ay - y) * ux) / den
        hit = (t > 0) & (s >= 0) & (s <= 1)
        d = np.where(hit, np.minimum(d, t), d)
    d += rng.normal(0.0, 5.0, d.size)
    d[rng.choice(d.size, 20, replace=False)] *= 0.6  # clutter in front of the walls
    q = np.stack([d * np.cos(phi - th), d * np.sin(phi - th)], axis=1)
    start = (x + 60.0, y - 50.0, th + math.radians(2.0))
    cfg = LocalisationConfig()
    got = _refine(q, walls, start[0], start[1], math.degrees(start[2]), cfg=cfg)
    taus = [300.0, 200.0, 120.0, cfg.fine_tau_mm, cfg.fine_tau_mm, cfg.fine_tau_mm]
    wx, wy, wth, _ = naive_refine(index, q, *start, taus, cfg.wall_sigma_mm)
    assert got.x == pytest.approx(wx, abs=1e-6) and got.y == pytest.approx(wy, abs=1e-6)
    assert got.heading_deg == pytest.approx(math.degrees(wth) % 360.0, abs=1e-7)
    assert math.hypot(got.x - x, got.y - y) < 5.0  # and it found the pose


@pytest.mark.kernel
@pytest.mark.parametrize("step", [1, 2, 3])
def test_score_map_kernel_matches_the_numpy_oracle(step: int) -> None:
    """The coarse search's score map, to the bit: a random field, returns of which some fall
    off it at some headings."""
    rng = np.random.default_rng(step)
    nx, ny, cell = 83, 71, 50.0
    field = _Field(rng.random((nx, ny), dtype=np.float32), (0.0, 0.0), cell)
    ni, nj = (nx // 2 - 1) // step, (ny // 2 - 1) // step
    i0, j0 = nx // 4, ny // 4
    phi = rng.uniform(0.0, 2.0 * math.pi, 90)
    d = rng.uniform(100.0, 1200.0, phi.size)
    d[::9] = 2500.0  # 50 cells: off the field at every heading
    q = np.stack([d * np.cos(phi), d * np.sin(phi)], axis=1)
    headings = np.arange(0.0, 360.0, 7.0)
    cs = np.array([[math.cos(math.radians(h)), math.sin(math.radians(h))] for h in headings])
    got = np.empty((headings.size, ni, nj), dtype=np.float32)
    _grid_scores(q, cs, field.parts(step), cell, i0, j0, step, nx, ny, got)
    want = naive_scores(q, headings, field.cost, cell, i0, j0, step, ni, nj)
    assert np.array_equal(got, want)


@pytest.mark.kernel
@pytest.mark.parametrize("room", ["L", "polygon"])
def test_likelihood_field_kernel_matches_the_numpy_oracle(
    room: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The field, to the bit: the L room's walls along the axes, and a 60-vertex polygon's
    oblique ones (cut into pieces)."""
    if room == "L":
        walls = _l_room()
    else:
        rng = np.random.default_rng(5)
        phi = np.sort(rng.uniform(0.0, 2.0 * math.pi, 60))
        r = rng.uniform(2000.0, 4000.0, phi.size)
        c = np.stack([r * np.cos(phi) + 123.4, r * np.sin(phi) - 56.7], axis=1)
        walls = np.stack([c, np.roll(c, -1, axis=0)], axis=1)
    monkeypatch.setattr("lidar_ips.core.localisation._FIELD_CACHE", {})
    got = _likelihood_field(walls, 1500.0, 50.0, 150.0)
    want = naive_field(walls, 1500.0, 50.0, 150.0)
    assert got.cost.dtype == np.float32 and np.array_equal(got.cost, want)
    assert got.origin == tuple(walls.reshape(-1, 2).min(axis=0) - 2000.0)
