"""Tests of lidar_ips.core.trilateration: closed forms, solver equivalence, bounds, robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidar_ips.core.trilateration import (
    Fix,
    chi2_threshold,
    crlb_cov,
    gdop,
    linear_trilateration,
    linear_trilateration_batch,
    range_information_inverse,
    range_sigma_mm,
    solve_position,
    two_circle_intersection,
)
from lidar_ips.errors import EstimationError

# The paper's room (Table 2): references A, B, C and the nine test points.
REFS = np.array([[0.0, 1406.0], [2536.0, 7647.0], [5970.0, 1406.0]])
POINTS = {
    "D": (2523.0, 4419.0),
    "G": (3352.0, 4433.0),
    "H": (1748.0, 4411.0),
    "I": (3386.0, 3733.0),
    "J": (2587.0, 3720.0),
    "K": (1751.0, 3703.0),
    "L": (3394.0, 3092.0),
    "M": (2603.0, 3058.0),
    "N": (1764.0, 3035.0),
}
# accuracy.md section 2: per-scan CRLB RMS at each point, nominal noise.
CRLB_RMS = {
    "D": 10.6,
    "G": 11.1,
    "H": 13.5,
    "I": 9.4,
    "J": 8.9,
    "K": 11.1,
    "L": 8.9,
    "M": 8.6,
    "N": 10.3,
}


def exact_ranges(refs: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return np.asarray(np.hypot(*(np.asarray(xy) - refs).T))


# --------------------------------------------------------------------------- noise law


def test_range_sigma_nominal_values_of_the_study() -> None:
    # accuracy.md section 1: 4.9 / 8.2 / 12.7 mm at 3 / 4 / 5 m; pessimistic 9.5 / 16.3 / 25.2.
    s = range_sigma_mm([3000.0, 4000.0, 5000.0])
    np.testing.assert_allclose(s, [4.92, 8.25, 12.66], atol=0.01)
    p = range_sigma_mm(np.array([3000.0, 4000.0, 5000.0]), sigma0_mm=3.0, k_mm_per_m2=1.0)
    np.testing.assert_allclose(p, [9.49, 16.28, 25.18], atol=0.01)
    assert range_sigma_mm(0.0) == pytest.approx(2.0)
    assert range_sigma_mm(np.zeros((2, 3))).shape == (2, 3)


# --------------------------------------------------------------------------- linear


def test_linear_equilateral_closed_form() -> None:
    # Equilateral triangle of side L; the centroid is at distance L / sqrt(3) from each vertex.
    side = 4000.0
    refs = np.array([[0.0, 0.0], [side, 0.0], [side / 2, side * math.sqrt(3) / 2]])
    centroid = refs.mean(axis=0)
    r = np.full(3, side / math.sqrt(3))
    np.testing.assert_allclose(linear_trilateration(refs, r), centroid, atol=1e-9)


def test_linear_rectangle_closed_form() -> None:
    # Rectangle corners, ranges to (x, y): the linear equations give x and y directly:
    # x = (r1^2 - r2^2 + W^2) / (2W), y = (r1^2 - r4^2 + H^2) / (2H).
    w, h = 6000.0, 4000.0
    refs = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    xy = np.array([1234.5, 2987.25])
    r = exact_ranges(refs, xy)
    x = (r[0] ** 2 - r[1] ** 2 + w * w) / (2 * w)
    y = (r[0] ** 2 - r[3] ** 2 + h * h) / (2 * h)
    np.testing.assert_allclose(linear_trilateration(refs, r), [x, y], atol=1e-9)
    np.testing.assert_allclose(linear_trilateration(refs, r), xy, atol=1e-9)


def test_linear_matches_paper_equation_form() -> None:
    # The paper's own (un-shifted) system 2(x_i - x_1) x + 2(y_i - y_1) y = b_i.
    rng = np.random.default_rng(3)
    r = exact_ranges(REFS, np.array(POINTS["G"])) + rng.normal(0.0, 10.0, 3)
    a = 2.0 * (REFS[1:] - REFS[0])
    b = r[0] ** 2 - r[1:] ** 2 + np.sum(REFS[1:] ** 2, axis=1) - np.sum(REFS[0] ** 2)
    expected = np.linalg.lstsq(a, b, rcond=None)[0]
    np.testing.assert_allclose(linear_trilateration(REFS, r), expected, atol=1e-8)


def test_batch_equals_single() -> None:
    rng = np.random.default_rng(7)
    refs = np.vstack([REFS, [[0.0, 4300.0]]])
    truth = rng.uniform([1000.0, 2500.0], [5000.0, 6000.0], size=(200, 2))
    ranges = np.hypot(truth[:, None, 0] - refs[:, 0], truth[:, None, 1] - refs[:, 1])
    ranges += rng.normal(0.0, 8.0, ranges.shape)
    batch = linear_trilateration_batch(refs, ranges)
    single = np.array([linear_trilateration(refs, row) for row in ranges])
    assert batch.shape == (200, 2)
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-9)  # BLAS may order sums apart


def test_batch_nan_row_stays_local() -> None:
    ranges = np.array([exact_ranges(REFS, np.array(p)) for p in POINTS.values()])
    ranges[3, 1] = np.nan
    out = linear_trilateration_batch(REFS, ranges)
    assert np.all(np.isnan(out[3]))
    ok = np.delete(np.arange(len(POINTS)), 3)
    np.testing.assert_allclose(out[ok], np.array(list(POINTS.values()))[ok], atol=1e-8)


@pytest.mark.parametrize(
    ("refs", "ranges", "match"),
    [
        (REFS[:2], [1.0, 2.0], "at least 3"),
        (np.array([[0.0, 0.0], [1000.0, 1000.0], [3000.0, 3000.0]]), [1.0, 2.0, 3.0], "collinear"),
        (np.array([[0.0, 0.0], [1000.0, 0.0], [2000.0, 1e-4]]), [1.0, 2.0, 3.0], "collinear"),
        (REFS, [1.0, 2.0], "shape"),
        (REFS, [1.0, np.inf, 2.0], "non-finite"),
        (np.zeros((3, 3)), [1.0, 2.0, 3.0], "shape"),
    ],
)
def test_linear_errors_name_the_problem(refs: np.ndarray, ranges: list[float], match: str) -> None:
    with pytest.raises(EstimationError, match=match):
        linear_trilateration(refs, ranges)


# --------------------------------------------------------------------------- Gauss-Newton


@pytest.mark.parametrize("name", list(POINTS))
def test_gauss_newton_exact_on_noise_free_data_and_agrees_with_linear(name: str) -> None:
    xy = np.array(POINTS[name])
    r = exact_ranges(REFS, xy)
    s = range_sigma_mm(r)
    fix = solve_position(REFS, r, s)
    assert fix.converged
    np.testing.assert_allclose(fix.xy, xy, atol=1e-9)
    np.testing.assert_allclose(fix.xy, linear_trilateration(REFS, r), atol=1e-9)
    np.testing.assert_allclose(fix.residuals_mm, 0.0, atol=1e-9)
    assert fix.chi2 < 1e-18 and fix.dof == 1 and fix.consistent
    assert fix.used.all() and fix.rejected == []


def test_gauss_newton_converges_from_a_far_start() -> None:
    xy = np.array(POINTS["K"])
    r = exact_ranges(REFS, xy)
    fix = solve_position(REFS, r, 5.0, x0=[5000.0, 7000.0])
    assert fix.converged and fix.iterations > 2
    np.testing.assert_allclose(fix.xy, xy, atol=1e-9)


def test_gauss_newton_covariance_matches_monte_carlo_and_crlb() -> None:
    rng = np.random.default_rng(11)
    xy = np.array(POINTS["D"])
    r0 = exact_ranges(REFS, xy)
    s = range_sigma_mm(r0)
    n = 3000
    est = np.empty((n, 2))
    for i in range(n):
        est[i] = solve_position(REFS, r0 + rng.normal(0.0, s), s).xy
    mc = np.cov(est.T)
    fix = solve_position(REFS, r0, s)
    crlb = crlb_cov(REFS, xy, s)
    np.testing.assert_allclose(fix.cov, crlb, rtol=1e-9)  # at the truth: H^T W H = J
    # Monte-Carlo spread (n = 3000: ~2.6 % sampling error per variance) within 10 %.
    np.testing.assert_allclose(np.diag(mc), np.diag(fix.cov), rtol=0.10)
    assert abs(mc[0, 1] - fix.cov[0, 1]) < 0.1 * math.sqrt(fix.cov[0, 0] * fix.cov[1, 1])
    np.testing.assert_allclose(est.mean(axis=0), xy, atol=0.6)  # bias << sigma (~10 mm)


def test_crlb_and_gdop_reproduce_the_accuracy_study() -> None:
    rms = {}
    for name, p in POINTS.items():
        xy = np.array(p)
        s = range_sigma_mm(exact_ranges(REFS, xy))
        rms[name] = math.sqrt(np.trace(crlb_cov(REFS, xy, s)))
        assert rms[name] == pytest.approx(CRLB_RMS[name], abs=0.06)
    assert np.mean(list(rms.values())) == pytest.approx(10.25, abs=0.02)
    assert gdop(REFS, POINTS["D"]) == pytest.approx(1.23, abs=0.005)
    assert gdop(REFS, POINTS["M"]) == pytest.approx(1.16, abs=0.006)
    fix = solve_position(REFS, exact_ranges(REFS, np.array(POINTS["D"])), 1.0)
    assert fix.gdop == pytest.approx(gdop(REFS, POINTS["D"]), rel=1e-9)


def test_gdop_closed_form_square_centre() -> None:
    # Four references on the axes at equal distance: H^T H = 2 I, GDOP = sqrt(2 * 1/2) = 1.
    refs = np.array([[1000.0, 0.0], [0.0, 1000.0], [-1000.0, 0.0], [0.0, -1000.0]])
    assert gdop(refs, [0.0, 0.0]) == pytest.approx(1.0)
    # Two references seen along the same line: no cross-range information.
    assert gdop(refs[[0, 2]], [0.0, 0.0]) == math.inf
    with pytest.raises(EstimationError, match="parallel"):
        crlb_cov(refs[[0, 2]], [0.0, 0.0], 1.0)


def test_chi2_threshold_known_quantiles() -> None:
    assert chi2_threshold(1, 0.05) == pytest.approx(3.841, abs=1e-3)
    assert chi2_threshold(2, 0.05) == pytest.approx(5.991, abs=1e-3)
    assert chi2_threshold(3, 1e-3) == pytest.approx(16.27, rel=0.02)
    assert chi2_threshold(10, 0.05) == pytest.approx(18.31, rel=0.02)
    assert chi2_threshold(0) == math.inf


# --------------------------------------------------------------------------- robustness


def test_four_refs_outlier_is_rejected_and_named() -> None:
    refs = np.vstack([REFS, [[0.0, 4300.0]]])
    xy = np.array(POINTS["J"])
    r = exact_ranges(refs, xy)
    s = range_sigma_mm(r)
    rng = np.random.default_rng(5)
    for bad in range(4):
        noisy = r + rng.normal(0.0, s)
        noisy[bad] += 150.0  # mixed pixel: > 10 sigma
        fix = solve_position(refs, noisy, s)
        assert fix.rejected == [bad]
        assert not fix.used[bad] and fix.used.sum() == 3
        assert abs(fix.normalised_residuals[bad]) > 5.0
        assert fix.dof == 1 and fix.consistent
        err = np.hypot(*(fix.xy - xy))
        # Without the rejection the estimate is pulled away by the bad range.
        plain = solve_position(refs, noisy, s, reject_sigma=math.inf)
        assert plain.rejected == [] and not plain.consistent
        assert err < 25.0 and np.hypot(*(plain.xy - xy)) > err + 15.0


def test_four_refs_clean_data_rejects_nothing() -> None:
    refs = np.vstack([REFS, [[0.0, 4300.0]]])
    rng = np.random.default_rng(8)
    xy = np.array(POINTS["L"])
    r = exact_ranges(refs, xy)
    s = range_sigma_mm(r)
    n_rejected = sum(
        len(solve_position(refs, r + rng.normal(0.0, s), s).rejected) for _ in range(300)
    )
    assert n_rejected <= 3  # |w| > 4 false alarms: ~1e-4 per reference


def test_three_refs_inconsistency_detected_not_isolated() -> None:
    xy = np.array(POINTS["M"])
    r = exact_ranges(REFS, xy)
    s = range_sigma_mm(r)
    bad = r.copy()
    bad[2] += 120.0
    fix = solve_position(REFS, bad, s)
    assert fix.rejected == [] and fix.used.all()
    assert fix.dof == 1 and not fix.consistent
    assert fix.chi2 > chi2_threshold(1)
    # One redundancy: every w statistic has the same magnitude, nothing to isolate.
    np.testing.assert_allclose(np.abs(fix.normalised_residuals), abs(fix.normalised_residuals[0]))


def test_three_refs_with_prior_isolate_the_outlier() -> None:
    xy = np.array(POINTS["M"])
    r = exact_ranges(REFS, xy)
    s = range_sigma_mm(r)
    bad = r.copy()
    bad[0] -= 200.0  # occlusion
    fix = solve_position(
        REFS, bad, s, prior_xy=xy + np.array([3.0, -2.0]), prior_cov=np.eye(2) * 100.0
    )
    assert fix.rejected == [0]
    assert np.hypot(*(fix.xy - xy)) < 15.0


def test_two_refs_with_prior_give_a_fix() -> None:
    # "A fix survives two visible references with the track's help."
    xy = np.array(POINTS["N"])
    r = exact_ranges(REFS, xy)[[0, 2]]
    s = range_sigma_mm(r)
    prior = xy + np.array([20.0, -15.0])
    fix = solve_position(REFS[[0, 2]], r, s, prior_xy=prior, prior_cov=np.eye(2) * 30.0**2)
    assert fix.converged and fix.dof == 2
    # Along the two lines of sight the ranges win: the fix is far closer than the prior.
    assert np.hypot(*(fix.xy - xy)) < 5.0
    assert np.all(np.linalg.eigvalsh(fix.cov) < 30.0**2)
    # Exact: the prior pulls less than its own error.
    exact = solve_position(REFS[[0, 2]], r, s, prior_xy=xy, prior_cov=np.eye(2) * 30.0**2)
    np.testing.assert_allclose(exact.xy, xy, atol=1e-9)


def test_two_refs_with_x0_choose_the_nearer_intersection() -> None:
    xy = np.array(POINTS["D"])
    refs = REFS[[0, 2]]  # A and C: mirror solution below the line y = 1406
    r = exact_ranges(refs, xy)
    fix = solve_position(refs, r, 5.0, x0=[3000.0, 3000.0])
    np.testing.assert_allclose(fix.xy, xy, atol=1e-9)
    mirror = solve_position(refs, r, 5.0, x0=[3000.0, 0.0])
    np.testing.assert_allclose(mirror.xy, [xy[0], 2 * 1406.0 - xy[1]], atol=1e-9)
    assert fix.dof == 0 and fix.consistent
    with pytest.raises(EstimationError, match="x0 or a prior"):
        solve_position(refs, r, 5.0)


def test_two_circle_intersection_missing_circles() -> None:
    # Circles 1000 mm apart with radii 400 and 500 miss by 100: midway, at 450.
    p = two_circle_intersection([0.0, 0.0], 400.0, [1000.0, 0.0], 500.0, [0.0, 10.0])
    np.testing.assert_allclose(p, [450.0, 0.0])
    # Nested: radius 1500 around the origin, 300 around (1000, 0): 1500 and 1300 -> 1400.
    p = two_circle_intersection([0.0, 0.0], 1500.0, [1000.0, 0.0], 300.0, [0.0, 10.0])
    np.testing.assert_allclose(p, [1400.0, 0.0])
    p = two_circle_intersection([1000.0, 0.0], 300.0, [0.0, 0.0], 1500.0, [0.0, 10.0])
    np.testing.assert_allclose(p, [1400.0, 0.0])
    # Intersecting: (0, 0) r 5 and (8, 0) r 5 meet at (4, +-3).
    np.testing.assert_allclose(
        two_circle_intersection([0.0, 0.0], 5.0, [8.0, 0.0], 5.0, [4.0, -10.0]), [4.0, -3.0]
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ref_xy": REFS[:1], "ranges_mm": [1.0], "sigmas_mm": 1.0}, "at least 2"),
        ({"ref_xy": REFS, "ranges_mm": [1.0, 2.0, 3.0], "sigmas_mm": 0.0}, "> 0"),
        ({"ref_xy": REFS, "ranges_mm": [1.0, np.nan, 3.0], "sigmas_mm": 1.0}, "non-finite"),
        (
            {"ref_xy": REFS, "ranges_mm": [1.0, 2.0, 3.0], "sigmas_mm": 1.0, "prior_xy": [0, 0]},
            "together",
        ),
        (
            {
                "ref_xy": np.array([[0.0, 0.0], [1000.0, 0.0], [3000.0, 0.0]]),
                "ranges_mm": [1000.0, 1.0, 2000.0],
                "sigmas_mm": 1.0,
            },
            "collinear",
        ),
    ],
)
def test_solve_position_errors(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(EstimationError, match=match):
        solve_position(**kwargs)  # type: ignore[arg-type]


def test_fix_sigma_is_semi_major_axis() -> None:
    xy = np.array(POINTS["D"])
    fix: Fix = solve_position(REFS, exact_ranges(REFS, xy), range_sigma_mm(exact_ranges(REFS, xy)))
    assert fix.sigma_mm == pytest.approx(math.sqrt(np.linalg.eigvalsh(fix.cov)[-1]))
    # Upper row of the test area: the ellipse is elongated in x (accuracy.md section 2).
    assert fix.cov[0, 0] > 2.0 * fix.cov[1, 1]


@pytest.mark.kernel
@pytest.mark.parametrize("seed", range(8))
def test_range_information_inverse_is_numpy_s_inverse(seed: int) -> None:
    rng = np.random.default_rng(seed)
    refs = rng.uniform(0.0, 6000.0, (int(rng.integers(2, 6)), 2))
    x, y = rng.uniform(0.0, 6000.0, 2)
    var = np.asarray(rng.uniform(1.0, 900.0, refs.shape[0]), np.float64)
    d = np.array([x, y]) - refs
    u = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1.0)[:, None]
    j = (u / var[:, None]).T @ u
    ok, cov = range_information_inverse(refs, float(x), float(y), var)
    assert ok
    np.testing.assert_allclose(cov, np.linalg.inv(j), rtol=1e-9, atol=1e-12)
    # Parallel lines of sight: singular, reported, zeros.
    line = np.array([[0.0, 0.0], [1000.0, 0.0], [2000.0, 0.0]])
    ok, cov = range_information_inverse(line, 3000.0, 0.0, np.ones(3))
    assert not ok and not cov.any()
