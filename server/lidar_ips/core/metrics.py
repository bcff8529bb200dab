"""Accuracy metrics for positioning results (ISO/IEC 18305 style), room frame, mm.

All functions take truth and estimates at the same instants: ``est_xy``/``true_xy`` are
(n, 2) float64 in mm. Errors are 2-D Euclidean (horizontal) errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

CHI2_2DOF_95 = 5.991464547107979
"""95 % quantile of the chi-square distribution with 2 degrees of freedom (-2 ln 0.05)."""


@dataclass(frozen=True)
class ErrorSummary:
    """Summary of 2-D errors in mm. ``ce95`` is the circular error containing 95 % of the
    fixes (ISO/IEC 18305 section 5.2: CE95 = 95th percentile of the horizontal error), so for
    one set of fixes it equals ``p95``; it is kept under its standard name for reports."""

    n: int
    mean: float
    median: float
    p95: float
    ce95: float
    rms: float
    max: float

    def row(self) -> tuple[float, float, float, float]:
        return (self.mean, self.median, self.p95, self.ce95)


def errors_mm(est_xy: npt.ArrayLike, true_xy: npt.ArrayLike) -> F64:
    """(n,) Euclidean errors in mm."""
    e = np.asarray(est_xy, np.float64) - np.asarray(true_xy, np.float64)
    return np.asarray(np.hypot(e[:, 0], e[:, 1]), np.float64)


def summarise(errors: npt.ArrayLike) -> ErrorSummary:
    """Mean, median, p95, CE95, RMS and max of (n,) errors; NaN fields for an empty set."""
    e = np.asarray(errors, np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        nan = float("nan")
        return ErrorSummary(0, nan, nan, nan, nan, nan, nan)
    p95 = float(np.percentile(e, 95))
    return ErrorSummary(
        n=int(e.size),
        mean=float(e.mean()),
        median=float(np.median(e)),
        p95=p95,
        ce95=p95,
        rms=float(np.sqrt(np.mean(e**2))),
        max=float(e.max()),
    )


def along_cross_track(
    est_xy: npt.ArrayLike, true_xy: npt.ArrayLike, velocity: npt.ArrayLike
) -> F64:
    """(n, 2) signed along-track and cross-track errors in mm.

    ``velocity``: (n, 2) true velocity at each instant; the along-track axis is its direction
    (a positive along-track error is ahead of the truth). Rows with zero speed are NaN.
    """
    e = np.asarray(est_xy, np.float64) - np.asarray(true_xy, np.float64)
    v = np.asarray(velocity, np.float64)
    speed = np.hypot(v[:, 0], v[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        u = v / speed[:, None]
    along = np.sum(e * u, axis=1)
    cross = u[:, 0] * e[:, 1] - u[:, 1] * e[:, 0]
    out = np.stack([along, cross], axis=1)
    out[speed <= 0] = np.nan
    return out


def ellipse_coverage(est_xy: npt.ArrayLike, true_xy: npt.ArrayLike, cov: npt.ArrayLike) -> float:
    """Fraction of fixes whose truth lies inside their own 95 % error ellipse.

    ``cov``: (n, 2, 2) covariances in mm^2. Inside means e' C^-1 e <= chi2_2(0.95). An honest
    filter gives about 0.95.
    """
    e = np.asarray(est_xy, np.float64) - np.asarray(true_xy, np.float64)
    c = np.asarray(cov, np.float64)
    if e.shape[0] == 0:
        return float("nan")
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(c), e)
    return float(np.mean(d2 <= CHI2_2DOF_95))


def cdf(errors: npt.ArrayLike) -> tuple[F64, F64]:
    """Empirical CDF: sorted errors and their cumulative probabilities (for plots)."""
    e = np.sort(np.asarray(errors, np.float64))
    p = np.arange(1, e.size + 1, dtype=np.float64) / max(e.size, 1)
    return e, p
