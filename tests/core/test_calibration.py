"""Tests of lidar_ips.core.calibration on synthetic installations of the paper's room.

The installations come from tests/core/_installation.py (research/accuracy.md §1's draw).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from _installation import (
    MARKS,
    REV_S,
    SURVEY,
    BiasFn,
    F,
    Truth,
    loop_path,
    make_site,
    make_truth,
    measure,
    point_captures,
    standing,
)

from lidar_ips.core.calibration import (
    Calibration,
    IncrementalCalibration,
    JointOptions,
    ModelParameters,
    PaperEC,
    PointCapture,
    WalkCapture,
    WalkEpoch,
    _facings,
    calibrate,
    solve_linearised_batch,
)
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.site import ReferencePoint, Site
from lidar_ips.errors import CalibrationError

HELD_OUT = {
    "D": (2523.0, 4419.0),
    "I": (3386.0, 3733.0),
    "J": (2587.0, 3720.0),
    "K": (1751.0, 3703.0),
    "M": (2603.0, 3058.0),
}
AREA = (1748.0, 3394.0, 3035.0, 4433.0)


def walk_capture(
    truth: Truth, rng: np.random.Generator, *, noise: bool = True, bias_fn: BiasFn | None = None
) -> WalkCapture:
    pos, period = loop_path()
    revs = measure(
        truth,
        lambda t: pos(t - 100.0),
        100.0,
        int(period / REV_S),
        rng,
        noise=noise,
        bias_fn=bias_fn,
    )
    return WalkCapture(tuple(WalkEpoch(tuple(r)) for r in revs), "walk.x2t")


def static_error(
    cal: Calibration, truth: Truth, xy: F, rng: np.random.Generator, bias_fn: BiasFn | None = None
) -> float:
    """Error of the fix from 120 averaged revolutions (20 s standing still) at ``xy``."""
    revs = measure(truth, lambda t: xy, 0.0, 120, rng, bias_fn=bias_fn)
    n = truth.ref_xy.shape[0]
    mean = np.array(
        [np.mean([o.range_mm for r in revs for o in r if o.ref_index == i]) for i in range(n)]
    )
    return float(np.hypot(*(cal.locate_static(mean) - xy)))


def area_grid(m: int = 15) -> F:
    gx, gy = np.meshgrid(np.linspace(AREA[0], AREA[1], m), np.linspace(AREA[2], AREA[3], m))
    return np.column_stack([gx.ravel(), gy.ravel()])


def range_model_error_rms(cal: Calibration, truth: Truth) -> float:
    """RMS over the test area and references of calibrated minus true expected range."""
    g = area_grid()
    errs = []
    for i in range(truth.ref_xy.shape[0]):
        true_r = (1 + truth.scale) * np.hypot(*(g - truth.ref_xy[i]).T) + truth.bias[i]
        model = np.array(
            [cal.range_model(i, float(np.hypot(*(x - cal.ref_xy()[i]))), x) for x in g]
        )
        errs.append(model - true_r)
    return float(np.sqrt(np.mean(np.square(errs))))


# ------------------------------------------------------------------------------------------


def test_joint_calibration_reaches_millimetres_on_held_out_points() -> None:
    held, uncal, model_rms, predicted = [], [], [], []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        site = make_site()
        truth = make_truth(site, rng)
        caps, _ = point_captures(truth, rng)
        cal = calibrate(site, caps, [walk_capture(truth, rng)])
        assert cal.method == "joint"
        assert cal.solver is not None and cal.solver.converged
        assert cal.not_determined == ()
        none = Calibration.uncalibrated(site)
        for xy in HELD_OUT.values():
            held.append(static_error(cal, truth, np.array(xy), rng))
            uncal.append(static_error(none, truth, np.array(xy), rng))
        model_rms.append(range_model_error_rms(cal, truth))
        assert cal.range_sigma_rms_mm is not None
        predicted.append(cal.range_sigma_rms_mm)
        for p in cal.points:  # the averaged captures themselves
            assert p.error_after_mm < p.error_before_mm
            assert p.n_revolutions == 18 and p.sources == (f"{p.point_id}.x2t",)
    # accuracy.md §7 goal: static <= 4 mm mean on held-out points; uncalibrated ~30-60 mm
    assert np.mean(held) < 4.0
    assert np.mean(uncal) > 25.0
    # a few mm of predicted-range error, and the posterior sigma says so (+-3 mm marks limit it)
    assert np.mean(model_rms) < 3.5
    assert 1.0 < np.mean(predicted) < 3.5
    assert np.mean(model_rms) < 2.0 * np.mean(predicted)


def test_predicted_range_sigma_matches_the_fisher_information_of_the_study() -> None:
    # accuracy.md §4 (marks treated as exact): 4 marks x 3 s -> 1.17 mm, + one loop -> 1.05 mm
    rng = np.random.default_rng(11)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng)
    exact = [replace(c, sigma_mm=0.01) for c in caps]
    walk = walk_capture(truth, rng)
    alone = calibrate(site, exact).range_sigma_rms_mm
    looped = calibrate(site, exact, [walk]).range_sigma_rms_mm
    with_marks = calibrate(site, caps, [walk]).range_sigma_rms_mm
    assert alone is not None and looped is not None and with_marks is not None
    assert 0.9 < alone < 1.4
    assert 0.85 < looped < alone
    assert with_marks > looped  # the +-3 mm marks fix the gauge less tightly


def test_paper_ec_works_at_its_training_points_and_less_well_between_them() -> None:
    train, held, joint_held = [], [], []
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        site = make_site()
        truth = make_truth(site, rng)
        caps200, true_xy = point_captures(truth, rng, n_rev=200)  # the paper: 200 scans a point
        paper = calibrate(site, caps200, method="paper")
        assert paper.method == "paper" and paper.paper_ec is not None
        for pid, mk in MARKS.items():
            # the node put back where it was trained; EC maps that placement onto its mark
            revs = measure(truth, standing(true_xy[pid]), 0.0, 120, rng)
            mean = np.array(
                [
                    np.mean([o.range_mm for r in revs for o in r if o.ref_index == i])
                    for i in range(3)
                ]
            )
            train.append(float(np.hypot(*(paper.locate_static(mean) - np.array(mk)))))
        caps18, _ = point_captures(truth, rng)
        joint = calibrate(site, caps18, [walk_capture(truth, rng)])
        for xy in HELD_OUT.values():
            held.append(static_error(paper, truth, np.array(xy), rng))
            joint_held.append(static_error(joint, truth, np.array(xy), rng))
    assert np.mean(train) < 2.0
    assert np.mean(held) > 2.0 * np.mean(train)
    assert np.mean(joint_held) < np.mean(held)


def test_paper_ec_offsets_and_position_offsets_follow_the_definition() -> None:
    rng = np.random.default_rng(3)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng, n_rev=5)
    ec = PaperEC.fit(caps, site)
    for k, pc in enumerate(caps):
        for i in range(3):
            rs = [o.range_mm for o in pc.observations if o.ref_index == i]
            true_d = float(np.hypot(*(pc.xy - site.ref_xy()[i])))
            assert ec.offsets_mm[k, i] == pytest.approx(np.mean(rs) - true_d, abs=1e-9)
    assert ec.region(np.array([1800.0, 3100.0])) == 0  # nearest to N
    corrected = ec.correct(np.array([4000.0, 4000.0, 4000.0]), np.array([3300.0, 4400.0]))
    np.testing.assert_allclose(corrected, 4000.0 - ec.offsets_mm[2])
    assert np.all(np.abs(ec.position_offsets_mm) < 10.0)
    back = PaperEC.from_document(json.loads(json.dumps(ec.to_document())))
    np.testing.assert_array_equal(back.offsets_mm, ec.offsets_mm)


def test_noise_free_data_recover_the_truth_exactly() -> None:
    # With the survey prior made uninformative the gauge is fixed by the (exact) marks alone,
    # so noise-free data must give back the true parameters.
    rng = np.random.default_rng(5)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng, noise=False)

    def line(x0: float, y0: float, vx: float, vy: float, t0: float) -> Callable[[float], F]:
        return lambda t: np.array([x0 + vx * (t - t0), y0 + vy * (t - t0)])

    walks = [
        WalkCapture(tuple(WalkEpoch(tuple(r)) for r in measure(truth, f, t0, 12, rng, noise=False)))
        for f, t0 in (
            (line(1500, 3300, 1000, 0, 100), 100.0),
            (line(3700, 2900, 0, 800, 200), 200.0),
        )
    ]
    weak = JointOptions(survey_sigma_mm=1e6, bias_sigma_mm=1e6, scale_sigma=1.0)
    for w in ([], walks):
        cal = calibrate(site, caps, w, options=weak)
        np.testing.assert_allclose(cal.ref_xy(), truth.ref_xy, atol=1e-3)
        np.testing.assert_allclose(cal.bias(), truth.bias, atol=1e-3)
        assert cal.scale == pytest.approx(truth.scale, abs=1e-8)
        assert cal.residual_field is not None
        assert np.max(np.abs(cal.residual_field.offsets_at(area_grid()))) < 1e-3


def test_converges_to_the_same_optimum_from_perturbed_starts_with_monotone_cost() -> None:
    rng = np.random.default_rng(7)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng)
    walk = walk_capture(truth, rng)
    ref = calibrate(site, caps, [walk])
    assert ref.solver is not None
    history = np.array(ref.solver.cost_history)
    assert np.all(np.diff(history) <= 1e-12 * history[0])
    for _ in range(3):
        start = ModelParameters(
            site.ref_xy() + rng.normal(0.0, 40.0, (3, 2)),
            rng.normal(0.0, 30.0, 3),
            float(rng.normal(0.0, 0.003)),
        )
        cal = calibrate(site, caps, [walk], initial=start)
        assert cal.solver is not None and cal.solver.converged
        assert np.all(np.diff(cal.solver.cost_history) <= 1e-12 * cal.solver.cost_history[0])
        np.testing.assert_allclose(cal.ref_xy(), ref.ref_xy(), atol=1e-4)
        np.testing.assert_allclose(cal.bias(), ref.bias(), atol=1e-4)
        assert cal.scale == pytest.approx(ref.scale, abs=1e-9)


def test_batch_and_incremental_linearised_solutions_agree() -> None:
    rng = np.random.default_rng(8)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng)
    walk = walk_capture(truth, rng)
    walk = WalkCapture(walk.epochs[:20], walk.source)
    poses = np.column_stack([1500.0 + 170.0 * np.arange(20), np.full(20, 2800.0)])
    lin = ModelParameters(site.ref_xy() + 5.0, np.full(3, 10.0), 0.001)
    inc = IncrementalCalibration(site, lin)
    for pc in reversed(caps):  # order must not matter
        inc.add_point(pc)
    inc.add_walk(walk, poses)
    d_inc, cov_inc = inc.solve()
    d_bat, cov_bat = solve_linearised_batch(site, lin, caps, [(walk, poses)])
    np.testing.assert_allclose(d_inc, d_bat, rtol=1e-9, atol=1e-9 * np.max(np.abs(d_bat)))
    np.testing.assert_allclose(cov_inc, cov_bat, rtol=1e-9, atol=1e-9 * np.max(np.abs(cov_bat)))
    # points only, split in two accumulators and added: information is additive
    a = IncrementalCalibration(site, lin)
    b = IncrementalCalibration(site, lin)
    for pc in caps[:2]:
        a.add_point(pc)
    for pc in caps[2:]:
        b.add_point(pc)
    a.information += b.information
    a.eta += b.eta
    d_pts, _ = solve_linearised_batch(site, lin, caps)
    np.testing.assert_allclose(a.solve()[0], d_pts, rtol=1e-9, atol=1e-9 * np.max(np.abs(d_pts)))


def test_too_few_points_raise_or_warn() -> None:
    rng = np.random.default_rng(9)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng)
    with pytest.raises(CalibrationError, match="need at least 2"):
        calibrate(site, caps[:1])
    with pytest.raises(CalibrationError, match="need at least"):
        calibrate(site, [replace(c, observations=()) for c in caps])
    cal = calibrate(site, caps[:1], [walk_capture(truth, rng)], options=JointOptions(min_points=1))
    assert any("only 1 known point" in w for w in cal.warnings)


def test_unseen_reference_is_reported_and_left_at_its_survey() -> None:
    rng = np.random.default_rng(10)
    site = make_site({"E": (0.0, 4300.0)})
    truth = make_truth(site, rng)
    caps = []
    for j, (pid, mk) in enumerate(MARKS.items()):
        revs = measure(truth, standing(np.array(mk)), 10.0 * j, 18, rng, visible=(0, 1, 2))
        caps.append(PointCapture(pid, mk[0], mk[1], tuple(o for r in revs for o in r)))
    cal = calibrate(site, caps)
    assert {"E.x", "E.y", "E.bias"} <= set(cal.not_determined)
    assert any("reference E was never observed" in w for w in cal.warnings)
    assert cal.references[3].xy == (0.0, 4300.0)
    assert cal.references[3].bias_sigma_mm == pytest.approx(60.0)
    assert cal.references[3].samples_used == 0


def test_parameters_the_data_cannot_reduce_are_reported_not_guessed() -> None:
    # E is only seen from one mark: one range direction, so its coordinate across the line of
    # sight keeps (almost) its prior sigma and is left at the survey value.
    rng = np.random.default_rng(12)
    site = make_site({"E": (0.0, 4300.0)})
    truth = make_truth(site, rng)
    caps = []
    for j, (pid, mk) in enumerate(MARKS.items()):
        vis = (0, 1, 2, 3) if pid == "H" else (0, 1, 2)
        revs = measure(truth, standing(np.array(mk)), 10.0 * j, 18, rng, visible=vis)
        caps.append(PointCapture(pid, mk[0], mk[1], tuple(o for r in revs for o in r)))
    cal = calibrate(site, caps)
    flagged = [p for p in cal.not_determined if p.startswith("E.")]
    assert flagged, cal.not_determined
    assert all(p.startswith("E.") for p in cal.not_determined)
    assert any(
        "not determined by the data" in w and "left at survey value" in w for w in cal.warnings
    )
    names = {"E.x": 0, "E.y": 1}
    for p in flagged:
        if p in names:
            assert cal.references[3].xy[names[p]] == SURVEY.get("E", (0.0, 4300.0))[names[p]]


def curved_c_bias(i: int, x: F) -> float:
    """C's surface: a bias that is quadratic in the bearing seen from C (20-60 mm)."""
    if i != 2:
        return 0.0
    ang = math.degrees(math.atan2(x[1] - 1406.0, x[0] - 5970.0))
    return 30.0 * ((ang - 145.0) / 14.0) ** 2


def test_residual_field_is_continuous_across_the_paper_region_borders() -> None:
    rng = np.random.default_rng(13)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng, bias_fn=curved_c_bias)
    cal = calibrate(site, caps, [walk_capture(truth, rng, bias_fn=curved_c_bias)])
    paper = calibrate(site, caps, method="paper")
    field = cal.residual_field
    assert field is not None and field.amplitude_mm[2] > 1.0  # C's remainder is seen
    # along a line crossing the N|L border (x = 2579) and the N|H border (y = 3723)
    xs = np.linspace(2300.0, 2900.0, 601)
    line = np.column_stack([xs, np.full_like(xs, 3063.0)])
    ys = np.linspace(3400.0, 4000.0, 601)
    col = np.column_stack([np.full_like(ys, 1756.0), ys])
    for pts in (line, col):
        vals = field.offsets_at(pts)
        assert np.max(np.abs(np.diff(vals, axis=0))) < 0.05  # 1 mm steps: no jump
        paper_vals = np.array([paper.paper_ec.offsets_mm[paper.paper_ec.region(p)] for p in pts])  # type: ignore[union-attr]
        assert np.max(np.abs(np.diff(paper_vals, axis=0))) > 1.0  # nearest region jumps
    assert field.offset(2, np.array([2500.0, 3700.0])) == pytest.approx(
        float(field.offsets_at(np.array([2500.0, 3700.0]))[2])
    )


def test_residual_field_reduces_a_position_dependent_remainder_at_the_marks() -> None:
    with_f, without_f = [], []
    for seed in range(3):
        rng = np.random.default_rng(20 + seed)
        site = make_site()
        truth = make_truth(site, rng)
        caps, true_xy = point_captures(truth, rng, bias_fn=curved_c_bias)
        walk = walk_capture(truth, rng, bias_fn=curved_c_bias)
        on = calibrate(site, caps, [walk])
        off = calibrate(site, caps, [walk], options=JointOptions(residual_field=False))
        for pid in MARKS:
            with_f.append(static_error(on, truth, true_xy[pid], rng, curved_c_bias))
            without_f.append(static_error(off, truth, true_xy[pid], rng, curved_c_bias))
    assert np.mean(with_f) < 0.8 * np.mean(without_f)


def test_range_model_and_correction_are_inverse() -> None:
    rng = np.random.default_rng(14)
    site = make_site()
    truth = make_truth(site, rng)
    caps, _ = point_captures(truth, rng)
    for cal in (calibrate(site, caps), calibrate(site, caps, method="paper")):
        xy = np.array([2500.0, 3700.0])
        for i in range(3):
            measured = cal.range_model(i, 4000.0, xy)
            assert cal.correct_range(i, measured, xy) == pytest.approx(4000.0, abs=1e-9)
        out = cal.correct_ranges(np.array([4000.0, np.nan, 3000.0]), xy)
        assert np.isnan(out[1]) and np.isfinite(out[0])


def test_document_round_trip_is_json_safe_and_lossless() -> None:
    rng = np.random.default_rng(15)
    site = make_site({"E": (0.0, 4300.0)})
    truth = make_truth(site, rng)
    caps = []
    for j, (pid, mk) in enumerate(MARKS.items()):
        revs = measure(truth, standing(np.array(mk)), 10.0 * j, 18, rng, visible=(0, 1, 2))
        caps.append(
            PointCapture(pid, mk[0], mk[1], tuple(o for r in revs for o in r), 3.0, ("a.x2t",))
        )
    for cal in (calibrate(site, caps), calibrate(site, caps, method="paper")):
        doc = cal.to_document()
        text = json.dumps(doc, allow_nan=False)
        back = Calibration.from_document(json.loads(text))
        assert back.to_document() == doc
        xy = np.array([2400.0, 3800.0])
        r = np.array([3900.0, 4100.0, 4300.0, np.nan])
        np.testing.assert_array_equal(back.correct_ranges(r, xy), cal.correct_ranges(r, xy))
        np.testing.assert_array_equal(back.ref_xy(), cal.ref_xy())
    doc = calibrate(site, caps).to_document()
    assert doc["schema_version"] == 2
    with pytest.raises(CalibrationError, match="schema_version"):
        Calibration.from_document({**doc, "schema_version": 99})
    with pytest.raises(CalibrationError, match="not a calibration document"):
        Calibration.from_document({"kind": "x"})
    with pytest.raises(CalibrationError, match="references: required field missing"):
        Calibration.from_document({k: v for k, v in doc.items() if k != "references"})


def test_bad_observations_are_rejected_with_a_clear_message() -> None:
    site = make_site()
    bad = RangeObservation(5, 0.0, 3000.0, 0.0, 5.0, 0.5, 5, 1.0)
    with pytest.raises(CalibrationError, match="reference index 5"):
        calibrate(site, [PointCapture("N", 1.0, 2.0, (bad,))] * 2)
    bad = RangeObservation(0, 0.0, 3000.0, 0.0, 0.0, 0.5, 5, 1.0)
    with pytest.raises(CalibrationError, match="sigma"):
        calibrate(site, [PointCapture("N", 1.0, 2.0, (bad,))] * 2)
    with pytest.raises(CalibrationError, match="unknown calibration method"):
        calibrate(site, [], method="magic")  # type: ignore[arg-type]


def test_facings_combine_captures_with_the_survey_as_prior() -> None:
    """A plate's facing from its captures' face lines: each capture's mean worth at most
    ``facing_floor_deg`` (its revolutions share one view), the captures combined with the
    surveyed facing as the prior, a capture far off down-weighted (Huber); a plate whose
    observations carry no face line keeps its surveyed facing, not estimated."""
    site = Site(
        "s",
        (
            ReferencePoint("A", 0.0, 1406.0, "plate", 0.0, 160.0),
            ReferencePoint("B", 2536.0, 7647.0, "plate", 270.0, 160.0),
            ReferencePoint("P", 5970.0, 1406.0, "pole", None, None, 40.0),
        ),
    )
    rng = np.random.default_rng(2)

    def capture(ref: int, facing: float, n: int = 18) -> list[RangeObservation]:
        return [
            RangeObservation(ref, k / 6.0, 3000.0, 0.0, 3.0, 0.2, 3, 1.0,
                             facing + float(rng.normal(0.0, 3.0)), 3.0)
            for k in range(n)
        ]  # fmt: skip

    opts = JointOptions()
    # A mounted at 4 deg (surveyed 0), seen from four captures, one of them 15 deg off.
    caps = [capture(0, 4.0) for _ in range(3)] + [capture(0, 19.0)]
    caps.append([RangeObservation(1, 0.0, 3000.0, 0.0, 3.0, 0.2, 3, 1.0)])  # B: no face line
    (fa, sa, ea), (fb, sb, eb), (fp, sp, ep) = _facings(site, caps, opts)
    assert ea and fa is not None and sa is not None
    assert abs(fa - 4.0) < 1.5  # the 19 deg capture barely moves it
    assert 1.0 / math.sqrt(1.0 / 25.0 + 4.0 / (1.0 + 0.5)) < sa < 1.0
    assert (fb, sb, eb) == (270.0, None, False)
    assert (fp, sp, ep) == (None, None, False)
    # Wrapped: a facing of 359 deg surveyed as 1 deg is 2 deg off, not 358.
    near = Site("w", (ReferencePoint("A", 0.0, 1406.0, "plate", 1.0, 160.0),))
    ((fw, _, ew),) = _facings(near, [capture(0, -1.0) for _ in range(4)], opts)
    assert ew and fw is not None and abs(math.remainder(fw - 359.0, 360.0)) < 1.5
