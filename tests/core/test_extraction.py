"""Tests for lidar_ips.core.extraction: reference ranges from synthetic X2 revolutions."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from _naive_extraction import (
    NAIVE_STAGES,
    naive_decide_targets,
    naive_extract_batch,
    naive_fit_targets,
    naive_grid_runs,
    naive_layout,
    naive_predict,
    naive_predict_window,
    naive_residuals,
    naive_scene_checks,
    naive_score_batch,
    naive_select,
    naive_template_pass,
    naive_template_search,
    naive_window,
)
from _scan_synth import (
    ROOM_OUTLINE,
    SAMPLE_RATE_HZ,
    TEST_POINTS,
    Scene,
    noise_sigma,
    paper_scene,
    synth_revolution,
    true_range,
    true_x2_angle,
)

from lidar_ips.core.extraction import (
    _EV,
    _FIT,
    _FIT_N,
    _GAP,
    _HALF,
    _JOB,
    _MISM,
    _NPRED,
    _OCCL,
    _POLE,
    _STEP,
    _SUSPECT,
    ExtractionConfig,
    ExtractionRequest,
    PosePrior,
    ReferenceMap,
    _Job,
    _plan,
    extract,
    extract_many,
    extract_widening,
    noise_sigma_mm,
    reference_evidence,
)
from lidar_ips.core.observations import RangeObservation, RejectReason
from lidar_ips.core.site import ReferencePoint, Site

POINTS = list(TEST_POINTS)


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _run_point(
    kind: str, name: str, seed: int, n_revs: int = 12, **scene_kw: object
) -> tuple[Site, list[tuple[RangeObservation, float, float]], int]:
    """Observations at a test point over ``n_revs`` revolutions (random headings, a prior
    perturbed by its own sigma): (observation, true range, true X2 angle) and #attempts."""
    site, scene = paper_scene(kind, **scene_kw)  # type: ignore[arg-type]
    rmap = ReferenceMap.from_site(site)
    rng = np.random.default_rng(seed)
    x, y = TEST_POINTS[name]
    out = []
    for r in range(n_revs):
        h = float(rng.uniform(0.0, 360.0))
        rev = synth_revolution(scene, (x, y, h), rng, t0=r / 6.0, index=r)
        prior = PosePrior(
            x + rng.normal(0, 10), y + rng.normal(0, 10), h + rng.normal(0, 0.2), 10.0, 0.2
        )
        obs, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, prior)
        assert [s.ref_index for s in status] == [0, 1, 2]
        for o in obs:
            out.append(
                (
                    o,
                    true_range(site, o.ref_index, (x, y)),
                    true_x2_angle(site, o.ref_index, (x, y, h)),
                )
            )
    return site, out, n_revs * len(site.reference_points)


@pytest.mark.parametrize("kind", ["plate", "pole"])
@pytest.mark.parametrize("name", POINTS)
def test_ranges_within_noise_at_paper_points(kind: str, name: str) -> None:
    _, rows, attempts = _run_point(
        kind, name, seed=POINTS.index(name) + (100 if kind == "pole" else 0)
    )
    assert len(rows) >= 0.9 * attempts
    err = np.array([o.range_mm - d for o, d, _ in rows])
    sig = np.array([o.sigma_mm for o, _, _ in rows])
    law = np.array(
        [float(noise_sigma(np.array([d]))[0]) / math.sqrt(o.n_samples) for o, d, _ in rows]
    )
    # Each range is about as good as the noise law allows for its returns ...
    assert np.mean(np.abs(err)) < 1.5 * np.mean(law)
    # ... its sigma is honest (E|e| = 0.8 sigma for a Gaussian) ...
    assert 0.5 < np.sqrt(np.mean((err / sig) ** 2)) < 1.6
    # ... and there is no bias beyond what the sample size allows.
    assert abs(np.mean(err)) < 4.0 * np.std(err) / math.sqrt(err.size) + 1.0
    # Bearings: within their stated sigma.
    ang = np.array([_wrap(o.x2_angle_deg - a) for o, _, a in rows])
    sig_a = np.array([o.sigma_angle_deg for o, _, _ in rows])
    assert np.sqrt(np.mean((ang / sig_a) ** 2)) < 2.0
    assert all(o.n_samples >= 1 and o.fit_rms_mm >= 0 for o, _, _ in rows)


@pytest.mark.parametrize("kind", ["plate", "pole"])
def test_noise_free_ranges_are_exact(kind: str) -> None:
    site, scene = paper_scene(kind)
    for name in ("D", "N", "L"):
        x, y = TEST_POINTS[name]
        for h in (10.0, 137.0, 250.0):
            rev = synth_revolution(scene, (x, y, h), None)
            obs, _ = extract(
                rev.t_s, rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, h, 5.0, 0.1)
            )
            assert len(obs) == 3
            for o in obs:
                # No model error: quantisation (0.25 mm) and, for a plate seen obliquely, the
                # centre bearing's uncertainty (D e tan(incidence), part of sigma_mm) remain.
                err = abs(o.range_mm - true_range(site, o.ref_index, (x, y)))
                assert err < (1.5 if kind == "pole" else max(1.0, 0.5 * o.sigma_mm))
                assert abs(_wrap(o.x2_angle_deg - true_x2_angle(site, o.ref_index, (x, y, h)))) < (
                    3 * o.sigma_angle_deg + 0.05
                )


def test_sample_time_is_when_the_beam_points_at_the_centre() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["J"]
    h = 77.0
    angle0 = 0.31
    t0 = 12.5
    rev = synth_revolution(scene, (x, y, h), np.random.default_rng(3), t0=t0, angle0_deg=angle0)
    obs, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, h, 10, 0.2))
    assert len(obs) == 3
    step_per_s = 0.72 * SAMPLE_RATE_HZ
    for o in obs:
        a = true_x2_angle(site, o.ref_index, (x, y, h))
        expected = t0 + ((a - angle0) % 360.0) / step_per_s
        assert abs(o.t_s - expected) < 0.4e-3  # a fraction of one sample period (0.33 ms)
    assert len({round(o.t_s, 3) for o in obs}) == 3  # each target at its own time


def test_rough_surface_behind_the_wall_is_still_extracted() -> None:
    # B stands 20 mm proud of its wall; a +45 mm bias puts its returns 25 mm *behind* the
    # wall line, and +20 mm exactly level with it. C (tilted) gets +60 mm.
    for bias_b in (20.0, 45.0):
        site, scene = paper_scene(bias_mm={"B": bias_b, "C": 60.0})
        rng = np.random.default_rng(int(bias_b))
        errs: dict[int, list[float]] = {1: [], 2: []}
        for name in ("J", "M", "I"):
            x, y = TEST_POINTS[name]
            for r in range(8):
                h = float(rng.uniform(0, 360))
                rev = synth_revolution(scene, (x, y, h), rng, t0=r / 6)
                prior = PosePrior(x + rng.normal(0, 5), y + rng.normal(0, 5), h, 5.0, 0.1)
                obs, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior)
                for o in obs:
                    if o.ref_index in errs:
                        errs[o.ref_index].append(o.range_mm - true_range(site, o.ref_index, (x, y)))
        assert len(errs[1]) >= 20 and len(errs[2]) >= 20
        # The bias is measured (calibration removes it later), not lost or half-mixed with
        # the wall.
        assert abs(np.mean(errs[1]) - bias_b) < 6.0
        assert abs(np.mean(errs[2]) - 60.0) < 6.0


def test_occluded_by_a_person_in_front() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["J"]
    a = site.reference("A")
    u = np.array([a.x - x, a.y - y]) / math.hypot(a.x - x, a.y - y)
    scene.add_circle("person", x + 900 * u[0], y + 900 * u[1], 180.0)
    rev = synth_revolution(scene, (x, y, 40.0), np.random.default_rng(1))
    obs, status = extract(
        rev.t_s, rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, 40.0, 10, 0.2)
    )
    assert status[0].reason is RejectReason.OCCLUDED and not status[0].used
    assert {o.ref_index for o in obs} == {1, 2}


def test_not_visible_out_of_range_facing_away_and_behind_a_wall() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["M"]
    rev = synth_revolution(scene, (x, y, 0.0), np.random.default_rng(2))
    prior = PosePrior(x, y, 0.0, 10, 0.2)
    # Out of range: a sensor limited to 3.5 m sees only A (3.1 m from M).
    _, status = extract(
        rev.t_s,
        rev.angle_deg,
        rev.distance_mm,
        site,
        prior,
        config=ExtractionConfig(max_range_mm=3500),
    )
    assert [s.used for s in status] == [True, False, False]
    assert all(s.reason is RejectReason.NOT_VISIBLE and "range" in s.detail for s in status[1:])
    # Facing away: A's plate turned to face the wall.
    a = site.reference("A")
    turned = Site(
        "turned",
        (ReferencePoint("A", a.x, a.y, "plate", facing_deg=180.0), *site.reference_points[1:]),
        outline=site.outline,
    )
    _, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, turned, prior)
    assert status[0].reason is RejectReason.NOT_VISIBLE and "faces away" in status[0].detail
    # Behind a wall: an L-shaped room, the target round the corner.
    room = (
        (0.0, 0.0),
        (6000.0, 0.0),
        (6000.0, 3000.0),
        (3000.0, 3000.0),
        (3000.0, 7000.0),
        (0.0, 7000.0),
    )
    l_site = Site("L", (ReferencePoint("Z", 5900.0, 1500.0, "pole", radius_mm=60.0),), outline=room)
    l_scene = Scene()
    l_scene.add_polygon("walls", room)
    l_scene.add_circle("Z", 5900.0, 1500.0, 60.0)
    rev = synth_revolution(l_scene, (1500.0, 6000.0, 0.0), np.random.default_rng(3))
    _, status = extract(
        rev.t_s, rev.angle_deg, rev.distance_mm, l_site, PosePrior(1500, 6000, 0, 10, 0.2)
    )
    assert status[0].reason is RejectReason.NOT_VISIBLE and "wall" in status[0].detail


@pytest.mark.parametrize("dh", [-5.0, 4.0, 8.0])
def test_wrong_prior_is_rejected_then_widening_recovers(dh: float) -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["J"]
    rev = synth_revolution(scene, (x, y, 50.0), np.random.default_rng(int(dh * 10) + 70))
    # A prior 4-8 degrees off that claims 0.3 degrees.
    prior = PosePrior(x, y, 50.0 + dh, 10.0, 0.3)
    obs, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior)
    # Nothing is reported at a wrong place: a wrong prior shows as a scene that does not
    # match the map, and then no target is taken by its predicted location alone.
    for o in obs:
        assert abs(o.range_mm - true_range(site, o.ref_index, (x, y))) < 4 * o.sigma_mm + 3.0
    assert len(obs) < 3
    obs, status = extract_widening(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior)
    assert len(obs) >= 2
    for o in obs:
        assert abs(o.range_mm - true_range(site, o.ref_index, (x, y))) < 4 * o.sigma_mm + 3.0
        truth = true_x2_angle(site, o.ref_index, (x, y, 50.0))
        assert abs(_wrap(o.x2_angle_deg - truth)) < 4 * o.sigma_angle_deg + 0.1
    assert any("search x" in s.detail for s in status if s.used)


def test_caller_widened_prior_finds_the_targets() -> None:
    site, scene = paper_scene("pole")
    x, y = TEST_POINTS["K"]
    rev = synth_revolution(scene, (x, y, 200.0), np.random.default_rng(5))
    prior = PosePrior(x + 150, y - 100, 206.0, 200.0, 4.0)  # a generous prior after a gap
    obs, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior)
    assert len(obs) == 3
    for o in obs:
        assert abs(o.range_mm - true_range(site, o.ref_index, (x, y))) < 4 * o.sigma_mm + 3.0


@pytest.mark.parametrize("x2_at_target", [0.0, 0.2, 359.8, 359.5])
def test_target_across_the_revolution_boundary(x2_at_target: float) -> None:
    """A target at X2 angle ~0 is split between the start and the end of the revolution."""
    site, scene = paper_scene()
    x, y = TEST_POINTS["L"]
    a = site.reference("A")
    beta = math.degrees(math.atan2(a.y - y, a.x - x))
    h = (beta + x2_at_target) % 360.0
    rev = synth_revolution(scene, (x, y, h), np.random.default_rng(9), angle0_deg=0.05, t0=1.0)
    obs, status = extract(
        rev.t_s, rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, h, 10, 0.2)
    )
    assert status[0].used, status[0]
    o = obs[0]
    assert abs(o.range_mm - true_range(site, 0, (x, y))) < 4 * o.sigma_mm + 2
    assert abs(_wrap(o.x2_angle_deg - x2_at_target)) < 4 * o.sigma_angle_deg + 0.1
    # The time is that of one sweep: near the start or near the end of the revolution.
    period = 500 / SAMPLE_RATE_HZ
    assert min(abs(o.t_s - 1.0), abs(o.t_s - (1.0 + period))) < 2e-3


def test_two_surfaces_in_the_gate_are_not_averaged() -> None:
    """An object 60 mm in front of half of plate B: either ambiguous, or one surface."""
    site, scene = paper_scene(facing="wall")
    x, y = TEST_POINTS["J"]
    b = site.reference("B")
    # A thin board in front of the plate's left half, 60 mm proud of it.
    scene.add_segments("board", np.array([[[b.x - 100.0, b.y - 60.0], [b.x + 2.0, b.y - 60.0]]]))
    outcomes = set()
    for seed in range(6):
        rng = np.random.default_rng(seed)
        h = float(rng.uniform(0, 360))
        rev = synth_revolution(scene, (x, y, h), rng)
        obs, status = extract(
            rev.t_s, rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, h, 5, 0.1)
        )
        s = status[1]
        if s.used:
            o = next(o for o in obs if o.ref_index == 1)
            d = true_range(site, 1, (x, y))
            # One of the two surfaces, never a blend of both.
            assert min(abs(o.range_mm - d), abs(o.range_mm - (d - 60.0))) < 4 * o.sigma_mm + 3
            outcomes.add("one surface")
        else:
            assert s.reason in (RejectReason.AMBIGUOUS, RejectReason.OUTLIER, RejectReason.OCCLUDED)
            outcomes.add(s.reason.value)
    assert outcomes


def test_calibrated_coordinates_override_the_survey() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["J"]
    rev = synth_revolution(scene, (x, y, 123.0), np.random.default_rng(4))
    prior = PosePrior(x, y, 123.0, 10, 0.2)
    # A survey 30 mm off along x for every reference, corrected by calibration.
    wrong = Site(
        "off",
        tuple(
            ReferencePoint(r.id, r.x + 30.0, r.y, r.kind, r.facing_deg, r.width_mm)
            for r in site.reference_points
        ),
        outline=ROOM_OUTLINE,
    )
    good, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, wrong, prior, ref_xy=site.ref_xy())
    ref, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior)
    assert [o.range_mm for o in good] == pytest.approx([o.range_mm for o in ref])
    with pytest.raises(ValueError, match="ref_xy"):
        extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior, ref_xy=np.zeros((2, 2)))


def test_a_plates_facing_is_measured_from_its_returns_not_from_the_map() -> None:
    """Each plate observation carries its face line's facing fitted from the returns alone
    (the calibration estimates the facings from them): with the map's facing of plate 0
    six degrees off, its measured facing averages to the true one within 3 sigma and a
    quarter of that error, the others' within 3 sigma, and the sigmas are honest. A pole
    has none."""
    site, scene = paper_scene("plate")
    true_f = [float(r.facing_deg or 0.0) for r in site.reference_points]
    wrong = Site(
        "off",
        tuple(
            ReferencePoint(
                r.id, r.x, r.y, r.kind, (r.facing_deg or 0.0) + (6.0 if k == 0 else 0.0), r.width_mm
            )
            for k, r in enumerate(site.reference_points)
        ),
        outline=ROOM_OUTLINE,
    )
    rng = np.random.default_rng(5)
    rows: dict[int, list[tuple[float, float]]] = {0: [], 1: [], 2: []}
    for name in ("J", "M", "K", "D"):
        x, y = TEST_POINTS[name]
        for r in range(10):
            h = float(rng.uniform(0.0, 360.0))
            rev = synth_revolution(scene, (x, y, h), rng, t0=r / 6.0, index=r)
            obs, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, wrong, PosePrior(x, y, h))
            for o in obs:
                if math.isfinite(o.facing_deg):
                    rows[o.ref_index].append((o.facing_deg, o.sigma_facing_deg))
    for i, got in rows.items():
        f = np.array(got)
        assert f.shape[0] >= 25
        err = (f[:, 0] - true_f[i] + 180.0) % 360.0 - 180.0
        w = 1.0 / f[:, 1] ** 2
        # Within 3 sigma of the mean; plate 0: the map's facing still selects the returns
        # (the face's ends), which pulls up to a quarter of its error back in.
        mean, sd = float(np.sum(w * err) / np.sum(w)), 1.0 / math.sqrt(float(np.sum(w)))
        assert abs(mean) < 3.0 * sd + (1.5 if i == 0 else 0.0), (i, mean, sd)
        z = err / f[:, 1]
        assert 0.3 < float(np.sqrt(np.mean(z**2))) < 2.0, i
    psite, pscene = paper_scene("pole")
    x, y = TEST_POINTS["J"]
    rev = synth_revolution(pscene, (x, y, 30.0), rng)
    obs, _ = extract(rev.t_s, rev.angle_deg, rev.distance_mm, psite, PosePrior(x, y, 30.0))
    assert obs and all(math.isnan(o.facing_deg) and math.isnan(o.sigma_facing_deg) for o in obs)


def test_a_prior_that_says_nothing_costs_one_turn_of_trial_headings() -> None:
    """A scan match that did not determine the pose once handed the engine a prior of 1 km
    sigma: its search was planned as 38 000 template passes and asked for 6 GB (found on the
    calibration walk of a benchmark installation, tracked uncalibrated). The trial headings
    now cover one turn at most; the search still runs and answers."""
    site, scene = paper_scene()
    x, y = TEST_POINTS["J"]
    rev = synth_revolution(scene, (x, y, 40.0), np.random.default_rng(8))
    rmap = ReferenceMap.from_site(site)
    cfg = ExtractionConfig()
    loose = PosePrior(x, y, 40.0, 1.0e6, 0.5)
    jobs, _ = _plan(
        _Job(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, loose, 1.0, None, None), cfg
    )
    assert len(jobs) <= 2 * math.ceil(180.0 / cfg.search_chunk_deg) + 1
    _, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, loose)
    assert len(status) == len(site.reference_points)


def test_only_and_no_outline() -> None:
    site, scene = paper_scene(outline=False)
    x, y = TEST_POINTS["I"]
    rev = synth_revolution(scene, (x, y, 300.0), np.random.default_rng(8))
    prior = PosePrior(x, y, 300.0, 10, 0.2)
    obs, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior, only=[2, 0])
    assert [s.ref_index for s in status] == [0, 2]
    assert {o.ref_index for o in obs} == {0, 2}
    for o in obs:
        assert abs(o.range_mm - true_range(site, o.ref_index, (x, y))) < 4 * o.sigma_mm + 2
    with pytest.raises(ValueError, match="out of range"):
        extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior, only=[5])


def test_bad_input_is_rejected() -> None:
    site, _ = paper_scene()
    prior = PosePrior(1000, 1000, 0, 10, 0.2)
    with pytest.raises(ValueError, match="equal shapes"):
        extract(np.zeros(3), np.zeros(4), np.zeros(3), site, prior)
    with pytest.raises(ValueError, match="1-D"):
        extract(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), site, prior)
    with pytest.raises(ValueError, match="search_scale"):
        extract(np.zeros(3), np.zeros(3), np.zeros(3), site, prior, search_scale=0.0)
    with pytest.raises(ValueError, match="sigmas"):
        PosePrior(0, 0, 0, -1.0, 0.1)
    with pytest.raises(ValueError, match="finite"):
        PosePrior(math.nan, 0, 0, 1.0, 0.1)
    with pytest.raises(ValueError, match="gate_sigmas"):
        ExtractionConfig(gate_sigmas=0.0)
    with pytest.raises(ValueError, match="radius"):
        ReferenceMap.from_site(Site("p", (ReferencePoint("P", 1.0, 1.0, "pole"),)))
    # An empty revolution: every reference "too few samples", nothing raised.
    obs, status = extract(np.zeros(0), np.zeros(0), np.zeros(0), site, prior)
    assert obs == [] and all(s.reason is RejectReason.TOO_FEW_SAMPLES for s in status)


def test_reference_evidence_separates_targets_from_bare_wall() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["D"]
    rev = synth_revolution(scene, (x, y, 30.0), np.random.default_rng(6))
    here = reference_evidence(rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, 30.0, 30, 1))
    # The same scan, the map turned by 180 degrees about the room centre: bare walls.
    turned = reference_evidence(
        rev.angle_deg, rev.distance_mm, site, PosePrior(5970 - x, 7647 - y, 210.0, 30, 1)
    )
    assert np.nansum(here) > 100
    assert np.nansum(np.clip(turned, -25, 25)) < 0.25 * np.nansum(np.clip(here, -25, 25))


def test_noise_law() -> None:
    assert noise_sigma_mm(4000.0) == pytest.approx(math.sqrt(4 + 64))
    assert noise_sigma_mm([0.0])[0] == pytest.approx(2.0)


def test_per_reference_priors_match_one_prior_and_follow_each_pose() -> None:
    site, scene = paper_scene()
    x, y = TEST_POINTS["K"]
    h = 140.0
    rev = synth_revolution(scene, (x, y, h), np.random.default_rng(21))
    rmap = ReferenceMap.from_site(site)
    prior = PosePrior(x, y, h, 10.0, 0.2)
    one = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, prior)
    each = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, dict.fromkeys(range(3), prior))
    assert one == each  # the same prior for every reference: the same search
    # Priors that differ per reference (heading +-0.3 deg, a few mm): every target is still
    # found at its true range, and the bearing is measured, not copied from the prior.
    rng = np.random.default_rng(5)
    priors = {
        i: PosePrior(x + rng.normal(0, 5), y + rng.normal(0, 5), h + dh, 10.0, 0.3)
        for i, dh in enumerate((-0.3, 0.0, 0.3))
    }
    obs, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, priors)
    assert [s.used for s in status] == [True, True, True]
    for o in obs:
        assert abs(o.range_mm - true_range(site, o.ref_index, (x, y))) < 4 * o.sigma_mm + 2
        true_a = true_x2_angle(site, o.ref_index, (x, y, h))
        assert abs(_wrap(o.x2_angle_deg - true_a)) < 3 * o.sigma_angle_deg + 0.05
    # A wide prior for one reference only: it is searched on its own, the others together.
    priors[1] = PosePrior(x, y, h + 4.0, 40.0, 3.0)
    obs, status = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, priors)
    assert [s.ref_index for s in status] == [0, 1, 2]
    assert {o.ref_index for o in obs} == {0, 1, 2}
    with pytest.raises(ValueError, match="no prior given"):
        extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, {0: prior, 2: prior})


@pytest.mark.parametrize("kind", ["plate", "pole"])
def test_a_batch_gives_each_request_exactly_its_own_result(kind: str) -> None:
    """extract_many scores all requests in one pass; each result must be bit-identical to
    extract alone (a node's fix must not depend on which nodes share its batch): tight and
    wide searches (chunked), one prior and per-reference priors, other revolutions and
    maps, and a request left without candidates."""
    site, scene = paper_scene(kind)
    rmap = ReferenceMap.from_site(site)
    moved = rmap.with_ref_xy(rmap.ref_xy + 40.0)
    coarse = ExtractionConfig(search_chunk_deg=3.0, grid_step_deg=0.2)
    rng = np.random.default_rng(8)
    reqs = []
    for k, name in enumerate(POINTS[:5]):
        x, y = TEST_POINTS[name]
        h = float(rng.uniform(0.0, 360.0))
        rev = synth_revolution(scene, (x, y, h), rng, t0=k / 6.0, index=k)
        one = PosePrior(
            x + rng.normal(0, 15), y + rng.normal(0, 15), h + rng.normal(0, 1), 20.0, 1.0
        )
        each = {
            i: PosePrior(one.x_mm + rng.normal(0, 10), one.y_mm, one.heading_deg, 20.0 + i, 1.0 + i)
            for i in range(3)
        }
        for prior in (one, each):
            for scale in (1.0, 4.0):
                reqs.append(
                    ExtractionRequest(
                        rev.t_s,
                        rev.angle_deg,
                        rev.distance_mm,
                        moved if k == 2 else rmap,
                        prior,
                        search_scale=scale,
                    )
                )
        reqs.append(
            ExtractionRequest(rev.t_s[:0], rev.angle_deg[:0], rev.distance_mm[:0], rmap, one)
        )
        reqs.append(ExtractionRequest(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, one, only=[1]))
        # another config in the same batch (served in its own pass)
        reqs.append(
            ExtractionRequest(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, one, config=coarse)
        )
    alone = [
        extract(
            r.t_s,
            r.angle_deg,
            r.distance_mm,
            r.site,
            r.prior,
            config=r.config,
            search_scale=r.search_scale,
            only=r.only,
        )
        for r in reqs
    ]
    together = extract_many(reqs)
    assert together == alone
    assert any(obs for obs, _ in together)
    # and in another order, or split into other batches: neither matters
    assert extract_many(reqs[::-1]) == alone[::-1]
    for _ in range(3):
        perm = rng.permutation(len(reqs))
        cuts = sorted(rng.choice(np.arange(1, len(reqs)), size=3, replace=False).tolist())
        got: dict[int, object] = {}
        for part in np.split(perm, cuts):
            for k, res in zip(part, extract_many([reqs[k] for k in part]), strict=True):
                got[int(k)] = res
        assert [got[k] for k in range(len(reqs))] == alone
    # bad input in one request is named
    bad = ExtractionRequest(rev.t_s, rev.angle_deg[:-1], rev.distance_mm, rmap, one)
    with pytest.raises(ValueError, match="equal shapes"):
        extract_many([reqs[0], bad])
    assert extract_many([]) == []


# --------------------------------------------------------------------------- the kernels


_BATCH_STAGES = ("_predict_window", "_score_batch", "_decide_targets")


def _template_inputs(monkeypatch: pytest.MonkeyPatch, name: str) -> list[tuple[object, ...]]:
    """The arguments of every call of the kernel ``name`` in real searches: plates and
    poles, with and without the outline (no wall behind: the background cost), one prior
    and a wide search (several jobs in one pass)."""
    from lidar_ips.core import extraction

    if name in _BATCH_STAGES:  # stages of the fused batch kernel
        batched: dict[str, list[tuple[Any, ...]]] = {}
        halves = {k: getattr(extraction, k) for k in _BATCH_STAGES}
        for args in _template_inputs(monkeypatch, "_extract_batch"):
            naive_extract_batch(*args, stages=halves, calls=batched)  # type: ignore[arg-type]
        return list(batched[name])
    if name in ("_predict_refs", "_window"):  # stages of the fused preparation kernel
        prepared: dict[str, list[tuple[Any, ...]]] = {}
        stages = {k: getattr(extraction, k) for k in ("_predict_refs", "_window")}
        for args in _template_inputs(monkeypatch, "_predict_window"):
            naive_predict_window(*args, stages=stages, calls=prepared)  # type: ignore[arg-type]
        return list(prepared[name])
    if name in NAIVE_STAGES:  # a stage of the fused kernel: its calls inside it
        staged: dict[str, list[tuple[Any, ...]]] = {}
        kernels = {k: getattr(extraction, k) for k in NAIVE_STAGES}
        for args in _template_inputs(monkeypatch, "_score_batch"):
            naive_score_batch(*args, stages=kernels, calls=staged)  # type: ignore[arg-type]
        return list(staged[name])
    calls: list[tuple[object, ...]] = []
    kernel = getattr(extraction, name)

    def record(*args: Any) -> tuple[Any, ...]:
        calls.append(tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args))
        out: tuple[Any, ...] = kernel(*args)
        return out

    monkeypatch.setattr(extraction, name, record)
    rng = np.random.default_rng(21)
    batch: list[ExtractionRequest] = []
    for kind, outline in (("plate", True), ("pole", True), ("plate", False), ("pole", False)):
        site, scene = paper_scene(kind, outline=outline)
        x, y = TEST_POINTS["J"]
        rev = synth_revolution(scene, (x, y, 120.0), rng)
        prior = PosePrior(x, y, 120.0, 10, 0.2)
        extract(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior)
        extract_widening(
            rev.t_s, rev.angle_deg, rev.distance_mm, site, PosePrior(x, y, 90.0, 10, 0.2)
        )
        batch.append(ExtractionRequest(rev.t_s, rev.angle_deg, rev.distance_mm, site, prior))
    extract_many(batch)  # several revolutions and maps in one batch
    return calls


@pytest.mark.kernel
def test_the_template_kernel_is_the_numpy_oracle(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled template pass gives exactly the numpy version's scores, and its prefix
    sums the numpy version's sums at every cell (tests/core/_naive_extraction.py): the same
    operations in the same order."""
    searches = _template_inputs(monkeypatch, "_template_search")
    monkeypatch.undo()  # the kernels themselves again, not the recorder
    from lidar_ips.core.extraction import _sums_at, _template_pass, _template_search

    # The template pass's arguments are the search's first 20, with the search's gates
    # before and after its outliers left (its two passes).
    calls = []
    for search in searches:
        calls.append(search[:20])
        gt, gw = _template_search(*search)[:2]  # type: ignore[arg-type]
        calls.append((search[0], gt, gw, *search[3:20]))
    assert len(calls) >= 8
    assert any(int(np.asarray(c[8]).shape[0]) > 1 for c in calls), "no multi-job pass"
    assert any(bool(np.asarray(c[18]).any()) for c in calls), "no pass without a wall"
    for args in calls:
        L, chi_null, M = _template_pass(*args)  # type: ignore[arg-type]
        # The core and background sums at every cell, from the pass's prefix sums.
        run_at, tot_lo, tot_hi = (np.asarray(a) for a in args[10:13])
        nc, _, G = run_at.shape
        cells = [_sums_at(M, run_at, tot_lo, tot_hi, np.full(nc, g, np.intp)) for g in range(G)]
        on = np.stack([c[0] for c in cells], axis=1)
        off = np.stack([c[1] for c in cells], axis=1)
        want = naive_template_pass(*args)  # type: ignore[arg-type]
        got = (L, chi_null, on, off)
        for name, g, w in zip(("L", "chi_null", "on", "off"), got, want, strict=True):
            assert g.shape == w.shape, name
            same = (g == w) | (np.isnan(g) & np.isnan(w))
            assert bool(same.all()), (name, g.shape, float(np.nanmax(np.abs(g - w))))


@pytest.mark.kernel
def test_the_template_search_kernel_is_the_numpy_oracle(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled search (outliers out, template again, posterior over the grid) gives
    the numpy version's results: the gates, best cells and sums exactly, the posterior's
    figures to rounding (numba's exp and numpy's differ in the last bit)."""
    calls = _template_inputs(monkeypatch, "_template_search")
    assert len(calls) >= 8
    assert any(int(np.asarray(c[8]).shape[0]) > 1 for c in calls), "no multi-job search"
    monkeypatch.undo()
    from lidar_ips.core.extraction import _template_search

    outliers = 0
    for args in calls:
        got = _template_search(*args)  # type: ignore[arg-type]
        want = naive_template_search(*args)  # type: ignore[arg-type]
        outliers += int((np.asarray(args[1]) != got[0]).sum())
        names = ("gt", "gw", "on", "off", "jstar", "ev", "lbest", "post", "d_hat", "s_hat",
                 "d_star", "second")  # fmt: skip
        for name, g, w in zip(names, got, want, strict=True):
            assert g.shape == w.shape, name
            if name in ("post", "d_hat", "s_hat"):
                np.testing.assert_allclose(
                    np.asarray(g, dtype=float), np.asarray(w, dtype=float), rtol=1e-13,
                    atol=1e-15, err_msg=name,
                )  # fmt: skip
            else:
                same = (g == w) | (np.isnan(g) & np.isnan(w))
                assert bool(same.all()), name
    assert outliers > 0, "no search dropped an outlier: the re-score is not exercised"


def _same(got: np.ndarray, want: np.ndarray) -> bool:
    return bool(((got == want) | (np.isnan(got) & np.isnan(want))).all())


@pytest.mark.kernel
def test_the_fit_kernel_is_the_python_oracle(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled gate, seed and fits (plate line, pole circle, IRLS) give exactly 0.4.2's
    plain-Python fits (tests/core/_naive_extraction.py), on the selections of real searches
    and on the same candidates with every return selected and seeded random ranges: a
    second surface, outliers, returns out of the gate."""
    calls = _template_inputs(monkeypatch, "_fit_targets")
    monkeypatch.undo()
    from lidar_ips.core.extraction import _fit_targets

    rng = np.random.default_rng(5)
    cases = list(calls)
    for args in calls:
        sel, gid, xi, t, d = (np.asarray(a) for a in args[:5])
        # Ranges moved by up to +-3 noise sigmas, a share by a second surface (+-60 mm) or
        # by far (out of the gate, nearer than the target).
        jump = rng.choice(
            [0.0, 60.0, -60.0, -400.0, 400.0], size=d.shape, p=[0.6, 0.1, 0.1, 0.1, 0.1]
        )
        moved = d + rng.normal(0.0, 6.0, size=d.shape) + jump
        cases.append((np.ones_like(sel), gid, xi, t, moved, *args[5:]))
    assert len(cases) >= 16
    n_rej = n_near = n_poles = 0
    for args in cases:
        got = _fit_targets(*args)  # type: ignore[arg-type]
        want = naive_fit_targets(*args)  # type: ignore[arg-type]
        for name, g, w in zip(("fits", "counts"), got, want, strict=True):
            assert g.shape == w.shape, name
            assert _same(g, w), (name, g, w)
        n_near += int(got[1][:, 2].sum())
        n_rej += int(got[1][:, 4].sum())
        n_poles += int((np.asarray(args[5])[:, _POLE] > 0).sum())
    assert n_near > 0, "no return nearer than the gate"
    assert n_rej > 0, "no fit rejected a return: the seed and IRLS are not exercised"
    assert n_poles > 0, "no pole fitted"


def _perturbed(name: str, args: tuple[Any, ...], rng: np.random.Generator) -> tuple[Any, ...]:
    """``args`` of kernel ``name`` with seeded random changes the searches rarely make."""
    a = list(args)
    if name == "_residuals":  # ranges anywhere near the targets and walls
        a[1] = a[1] + rng.normal(0.0, 80.0, size=a[1].shape)
    elif name == "_grid_runs":  # shifts off the grid, cells off the job's grid
        a[2] = a[2] + rng.normal(0.0, 0.5, size=a[2].shape)
        a[3] = rng.random(a[3].shape) < 0.8
    elif name == "_scene_checks":  # any evidence, residuals, background sums
        a[0] = a[0] * rng.uniform(0.0, 2.0, size=a[0].shape)
        a[2] = rng.normal(0.0, 20.0, size=a[2].shape)
        a[4] = a[4] + rng.normal(0.0, 100.0, size=a[4].shape)
    elif name == "_layout":  # grids of any step and size per job
        job = a[1][:, _JOB].astype(np.intp)
        n_jobs = int(job.max()) + 1
        a[1] = a[1].copy()
        a[1][:, _STEP] = rng.uniform(0.01, 0.2, size=n_jobs)[job]
        a[1][:, _HALF] = rng.integers(0, 30, size=n_jobs)[job].astype(np.float64)
    elif name == "_window":  # any heading, windows anywhere (across 0/360), split or not
        a[3] = float(rng.uniform(0.0, 360.0))
        b0 = rng.integers(0, 720, size=a[5].shape[0])
        width = rng.integers(1, 60, size=b0.shape)
        b1 = b0 + width
        over = b1 > 720
        a[5] = np.stack(
            [b0, np.minimum(b1, 720), np.zeros_like(b0), np.where(over, b1 - 720, 0)], axis=1
        ).astype(np.intp)
        a[4] = (b0 + width / 2) / 2.0 + rng.normal(0.0, 1.0, size=b0.shape)
        a[6] = rng.random(b0.shape) < 0.5
    elif name == "_predict_refs":  # priors anywhere near, chunks, walls looked for
        a[2] = np.abs(a[2] + rng.normal(0.0, 1.0, size=a[2].shape) * [3000, 3000, 30, 20, 1])
        a[9] = a[9].copy()
        a[9][3:5] = (rng.uniform(1500.0, 8000.0), rng.uniform(100.0, 1500.0))  # sensor range
        a[4] = bool(rng.random() < 0.5)
        a[7] = float(rng.uniform(0.5, 9.0))
        a[8] = float(rng.uniform(0.5, 2.0)) if rng.random() < 0.5 else math.nan
    else:  # _select: any posterior, best shift, detection and suspicion
        post = rng.random(a[0].shape) ** 8
        a[0] = post / post.sum(axis=1, keepdims=True)
        a[3] = a[3] + rng.normal(0.0, 0.3, size=a[3].shape)
        a[4] = rng.random(a[4].shape) < 0.5
        a[5] = rng.random(a[5].shape) < 0.5
    return tuple(np.ascontiguousarray(x) if isinstance(x, np.ndarray) else x for x in a)


@pytest.mark.kernel
@pytest.mark.parametrize(
    ("name", "oracle"),
    [
        ("_predict_refs", naive_predict),
        ("_window", naive_window),
        ("_layout", naive_layout),
        ("_residuals", naive_residuals),
        ("_grid_runs", naive_grid_runs),
        ("_scene_checks", naive_scene_checks),
        ("_select", naive_select),
    ],
)
def test_the_stage_kernels_are_the_numpy_oracles(
    monkeypatch: pytest.MonkeyPatch, name: str, oracle: Any
) -> None:
    """The template's inputs, the scene checks and the selection give exactly 0.4.2's
    whole-array numpy (tests/core/_naive_extraction.py), on the arguments of real searches
    and on the same with seeded random changes."""
    from lidar_ips.core import extraction

    calls = _template_inputs(monkeypatch, name)
    monkeypatch.undo()
    kernel = getattr(extraction, name)
    rng = np.random.default_rng(8)
    cases = calls + [_perturbed(name, c, rng) for c in calls for _ in range(3)]
    assert len(calls) >= 8
    flips = 0
    for args in cases:
        got = kernel(*args)
        want = oracle(*args)
        got, want = (got, want) if isinstance(got, tuple) else ((got,), (want,))
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            assert g.shape == w.shape, (name, k)
            assert g.dtype == w.dtype, (name, k)
            assert _same(np.asarray(g), np.asarray(w)), (name, k)
        flips += sum(int(np.asarray(g).dtype == np.bool_ and np.asarray(g).any()) for g in got)
    if name == "_window":
        assert any(
            bool(np.asarray(c[6]).any()) and bool(np.asarray(c[5])[:, 3].any()) for c in cases
        ), "no wrap, split"
    elif name == "_predict_refs":
        verdicts = {float(v) for c in cases for v in kernel(*c)[:, _NPRED]}
        assert {0.0, 1.0, 2.0} <= verdicts, "not every verdict reached"
    elif name not in ("_grid_runs", "_layout"):
        assert flips > 0, "no flag ever set: the branches are not exercised"


@pytest.mark.kernel
def test_the_fused_score_kernel_runs_the_stage_kernels_in_turn(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``_score_batch`` is exactly its stage kernels called in turn as 0.4.2's ``_score``
    called their numpy versions (``naive_score_batch`` with the kernels as its stages), and
    the same as the numpy oracles themselves up to the posterior's rounding (numba's exp
    and numpy's differ in the last bit), on the arguments of real searches."""
    from lidar_ips.core import extraction

    calls = _template_inputs(monkeypatch, "_score_batch")
    monkeypatch.undo()
    assert len(calls) >= 8
    assert any(int(np.asarray(c[5]).shape[0]) > 1 for c in calls), "no multi-job batch"
    kernels = {k: getattr(extraction, k) for k in NAIVE_STAGES}
    cols = extraction._N_TABLE
    for args in calls:
        got = extraction._score_batch(*args)  # type: ignore[arg-type]
        assert got.shape == (np.asarray(args[4]).shape[0], cols)
        assert _same(got, naive_score_batch(*args, stages=kernels))  # type: ignore[arg-type]
        want = naive_score_batch(*args)  # type: ignore[arg-type]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.kernel
def test_the_batch_kernel_prepares_then_scores_its_jobs(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_extract_batch`` is exactly ``_predict_window`` per job, then ``_score_batch``
    over the jobs with returns stacked as the Python of 0.4.2's ``_batch`` stacked them
    (``naive_extract_batch`` with the kernels as its halves), and the numpy oracles up to the
    posterior's rounding, on the batches of real searches: one job, a wide search's chunks
    (one revolution), several revolutions and maps."""
    from lidar_ips.core import extraction

    calls = _template_inputs(monkeypatch, "_extract_batch")
    monkeypatch.undo()
    assert len(calls) >= 8
    assert any(np.asarray(c[7]).shape[0] > 1 for c in calls), "no multi-job batch"
    assert any(np.unique(np.asarray(c[7])[:, 0]).shape[0] > 1 for c in calls), "one revolution"
    assert any(np.unique(np.asarray(c[7])[:, 2]).shape[0] > 1 for c in calls), "one map"
    stages = {k: getattr(extraction, k) for k in _BATCH_STAGES}
    for args in calls:
        got = extraction._extract_batch(*args)  # type: ignore[arg-type]
        exact = naive_extract_batch(*args, stages=stages)  # type: ignore[arg-type]
        assert got.shape == exact.shape
        assert _same(got, exact)
        oracle = naive_extract_batch(*args)  # type: ignore[arg-type]
        np.testing.assert_allclose(got, oracle, rtol=1e-9, atol=1e-12)


@pytest.mark.kernel
def test_the_decision_kernel_is_the_python_oracle(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_decide_targets`` gives exactly 0.4.2's plain-Python verdicts and observations
    (``naive_decide_targets``) on the tables of real searches, and on the same with the
    score tables' figures moved at random (seeded): every verdict is reached."""
    from lidar_ips.core import extraction

    calls = _template_inputs(monkeypatch, "_decide_targets")
    monkeypatch.undo()
    rng = np.random.default_rng(13)
    cases = list(calls)
    for args in calls:
        for _ in range(6):
            a = list(args)
            tab = np.asarray(a[4]).copy()
            if tab.shape[0]:
                tab[:, _EV] = rng.normal(0.0, 15.0, size=tab.shape[0])
                tab[:, _GAP] = rng.uniform(0.0, 4.0, size=tab.shape[0])
                for col in (_OCCL, _MISM, _SUSPECT):
                    tab[:, col] = np.less(rng.random(tab.shape[0]), 0.2)
                counts = tab[:, _FIT_N:]
                counts[:] = rng.integers(0, 4, size=counts.shape)
                tab[:, _FIT] += rng.choice([0.0, 2000.0], size=tab.shape[0])  # off the gate
            a[4] = tab
            # References not visible (faces away, out of range), windows with no returns.
            pred = np.asarray(a[0]).copy()
            hide = np.less(rng.random(pred.shape[0]), 0.2)
            pred[hide, _NPRED] = rng.choice([1.0, 2.0], size=int(hide.sum()))
            pred[hide, _NPRED + 1] = rng.uniform(-1.0, 9000.0, size=int(hide.sum()))
            a[0] = pred
            a[1] = np.where(rng.random(pred.shape[0]) < 0.2, 0, np.asarray(a[1]))
            cases.append(tuple(a))
    seen: set[float] = set()
    for args in cases:
        got = extraction._decide_targets(*args)  # type: ignore[arg-type]
        want = naive_decide_targets(*args)  # type: ignore[arg-type]
        assert got.shape == want.shape
        assert _same(got, want)
        seen |= set(got[:, 0].tolist())
    assert set(range(16)) - {3.0} <= seen, sorted(seen)


@pytest.mark.kernel
def test_the_fused_preparation_kernel_is_its_stages_in_turn(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``_predict_window`` is exactly the prediction and the windows called in turn as
    0.4.2's ``_prepare`` called them (``naive_predict_window``), with the kernels as its
    stages and with the oracles, on the arguments of real searches."""
    from lidar_ips.core import extraction

    calls = _template_inputs(monkeypatch, "_predict_window")
    monkeypatch.undo()
    assert len(calls) >= 8
    stages = {k: getattr(extraction, k) for k in ("_predict_refs", "_window")}
    for args in calls:
        got = extraction._predict_window(*args)  # type: ignore[arg-type]
        for want in (
            naive_predict_window(*args, stages=stages),  # type: ignore[arg-type]
            naive_predict_window(*args),  # type: ignore[arg-type]
        ):
            for k, (g, w) in enumerate(zip(got, want, strict=True)):
                assert g.shape == w.shape, k
                assert g.dtype == w.dtype, k
                assert _same(np.asarray(g), np.asarray(w)), k
