from __future__ import annotations

import numpy as np

from lidar_ips.core.metrics import (
    along_cross_track,
    cdf,
    ellipse_coverage,
    errors_mm,
    summarise,
)


def test_summary_of_known_errors() -> None:
    s = summarise(np.arange(1, 101, dtype=float))
    assert s.n == 100
    assert s.mean == 50.5
    assert s.median == 50.5
    assert abs(s.p95 - 95.05) < 1e-9
    assert s.ce95 == s.p95
    assert s.max == 100.0


def test_summary_ignores_nan_and_handles_empty() -> None:
    assert summarise([np.nan, 3.0]).mean == 3.0
    assert summarise([]).n == 0


def test_errors_and_along_cross_track_signs() -> None:
    true = np.array([[0.0, 0.0], [0.0, 0.0]])
    est = np.array([[3.0, 4.0], [-2.0, 1.0]])
    assert np.allclose(errors_mm(est, true), [5.0, np.sqrt(5.0)])
    v = np.array([[1000.0, 0.0], [0.0, 0.0]])
    ac = along_cross_track(est, true, v)
    assert np.allclose(ac[0], [3.0, 4.0])  # ahead and to the left of +x motion
    assert np.all(np.isnan(ac[1]))


def test_ellipse_coverage_of_gaussian_draws_is_95_percent() -> None:
    rng = np.random.default_rng(7)
    cov = np.array([[9.0, 2.0], [2.0, 4.0]])
    e = rng.multivariate_normal([0.0, 0.0], cov, size=20000)
    covs = np.broadcast_to(cov, (e.shape[0], 2, 2))
    frac = ellipse_coverage(e, np.zeros_like(e), covs)
    assert 0.94 < frac < 0.96
    # an over-confident covariance covers far less
    assert ellipse_coverage(e, np.zeros_like(e), covs / 4) < 0.6


def test_cdf_is_monotone_to_one() -> None:
    x, p = cdf([3.0, 1.0, 2.0])
    assert list(x) == [1.0, 2.0, 3.0]
    assert p[-1] == 1.0
