"""Trilateration: ranges to fixed reference points -> one position fix (room frame, mm).

Three solvers, from the paper's to the one the engine (re)initialises its tracker with:

* :func:`linear_trilateration` (and :func:`linear_trilateration_batch`): the paper's method
  (section 2.3, equations 2-7). Subtracting the first circle equation
  ``(x - x_1)^2 + (y - y_1)^2 = r_1^2`` from the others removes the quadratic terms::

      2 (x_i - x_1) x + 2 (y_i - y_1) y = r_1^2 - r_i^2 + x_i^2 - x_1^2 + y_i^2 - y_1^2

  and the ``(n - 1) x 2`` system is solved in least squares. Exact with exact ranges, but it
  weights the equations arbitrarily and squanders redundancy (accuracy.md section 2: 6 %
  above the CRLB with 3 references, 31 % with 4).
* :func:`solve_position`: weighted Gauss-Newton on the ranges themselves (residual
  ``r_i - |x - p_i|``, weight ``1 / sigma_i^2``), which attains the Cramer-Rao bound
  (accuracy.md section 2: 10.25 mm RMS against a CRLB of 10.25), with covariance, GDOP,
  residuals, a chi-square consistency test, single-outlier rejection (Baarda's data snooping)
  and an optional prior (a pseudo-measurement from a track).
* :func:`crlb_cov` and :func:`gdop`: the bounds (Kay 1993; Langley 1999).

Frames and units: room frame, millimetres; ``ref_xy`` is ``(n_refs, 2)``, ranges and sigmas
``(n_refs,)``, all float64. Pure numpy and the standard library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.core.geometry import sym2_eigenvalues
from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]
BOOL = npt.NDArray[np.bool_]

NOMINAL_SIGMA0_MM = 2.0
"""Range-independent part of the nominal X2 range noise (accuracy.md section 1)."""
NOMINAL_K_MM_PER_M2 = 0.5
"""d^2 coefficient of the nominal X2 range noise (triangulation: error ~ d^2 / (f b))."""
DEFAULT_MAX_CONDITION = 1e6
"""Above this condition number the reference geometry is called degenerate (collinear)."""
DEFAULT_REJECT_SIGMA = 4.0
"""|w| above which the worst reference is a rejection candidate (false alarm ~1e-4 per ref)."""
DEFAULT_ALPHA = 1e-3
"""Significance of the chi-square consistency test of a fix."""


# --------------------------------------------------------------------------- noise law


def range_sigma_mm(
    distance_mm: npt.ArrayLike,
    sigma0_mm: float = NOMINAL_SIGMA0_MM,
    k_mm_per_m2: float = NOMINAL_K_MM_PER_M2,
) -> F64:
    """1-sigma range noise of the X2 at ``distance_mm``: ``sqrt(sigma0^2 + (k d^2)^2)``, d in m.

    The X2's data sheet gives no accuracy (accuracy.md section 1); this is the study's
    *assumed* law. A triangulation range error grows as d^2 (a constant spot-centroid error
    through the disparity derivative), plus a floor. Nominal: sigma0 = 2 mm, k = 0.5 mm/m^2
    (4.9 / 8.2 / 12.7 mm at 3 / 4 / 5 m; 3 sigma at 4 m = 0.6 % of range, inside the class's
    "< 1 % of distance"). Pessimistic: sigma0 = 3, k = 1.0. Replace by a measured table.

    ``distance_mm``: any shape; returns float64 of the same shape (mm).
    """
    d_m = np.asarray(distance_mm, dtype=np.float64) / 1000.0
    return np.asarray(np.hypot(sigma0_mm, k_mm_per_m2 * d_m * d_m), dtype=np.float64)


# --------------------------------------------------------------------------- input checks


def _as_refs(ref_xy: npt.ArrayLike, minimum: int) -> F64:
    p = np.asarray(ref_xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise EstimationError(f"ref_xy must have shape (n_refs, 2), got {p.shape}")
    if p.shape[0] < minimum:
        raise EstimationError(
            f"trilateration needs at least {minimum} reference points, got {p.shape[0]}"
        )
    if not np.all(np.isfinite(p)):
        raise EstimationError("ref_xy contains non-finite coordinates")
    return p


def _as_vector(name: str, values: npt.ArrayLike, n: int) -> F64:
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 0:
        v = np.full(n, float(v))
    if v.shape != (n,):
        raise EstimationError(f"{name} must have shape ({n},), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise EstimationError(f"{name} contains non-finite values: {v.tolist()}")
    return v


def _as_point(name: str, values: npt.ArrayLike) -> F64:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise EstimationError(f"{name} must be a finite (2,) point, got {v!r}")
    return v


# --------------------------------------------------------------------------- linear (paper)


def _linear_system(p: F64, max_condition: float) -> tuple[F64, F64]:
    """The paper's design matrix, relative to the first reference, and its pseudo-inverse.

    Working in coordinates relative to ``p_1`` (``q_i = p_i - p_1``, ``y = x - p_1``) gives the
    same equations, ``2 q_i . y = r_1^2 - r_i^2 + |q_i|^2``, with right-hand sides of the size
    of the ranges' squares instead of the coordinates' (better rounding). ``A = 2 q`` has two
    columns, so ``A^+ = (A^T A)^-1 A^T`` with a closed-form 2x2 inverse, and
    ``cond(A) = sqrt(lambda_max / lambda_min)`` of ``A^T A``.
    """
    q = p[1:] - p[0]
    a = 2.0 * q  # (n-1, 2)
    ata = a.T @ a
    a00, a01, a11 = float(ata[0, 0]), float(ata[0, 1]), float(ata[1, 1])
    lmin, lmax = sym2_eigenvalues(a00, a01, a11)
    cond = math.sqrt(lmax / lmin) if lmin > 0.0 else math.inf
    if not cond <= max_condition:
        raise EstimationError(
            f"degenerate reference geometry: the {p.shape[0]} reference points are (nearly) "
            f"collinear (condition number {cond:.3g} > {max_condition:.3g})"
        )
    det = a00 * a11 - a01 * a01
    inv = np.array([[a11, -a01], [-a01, a00]]) / det
    return q, inv @ a.T


def linear_trilateration_batch(
    ref_xy: npt.ArrayLike,
    ranges_mm: npt.ArrayLike,
    *,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> F64:
    """The paper's linear least-squares fix (section 2.3) for many range sets at once.

    ``ref_xy``: (n_refs, 2) float64, room frame, mm, n_refs >= 3, not collinear.
    ``ranges_mm``: (n_fixes, n_refs) ranges to those references, mm.
    Returns (n_fixes, 2) float64 positions, room frame, mm. A row with a non-finite range
    gives a NaN row (the others are unaffected). Raises :class:`EstimationError` for fewer
    than three references or a degenerate geometry.

    The design matrix depends on the references only, so its pseudo-inverse is computed once
    and applied to every right-hand side: ``y = A^+ b``, ``b_i = r_1^2 - r_i^2 + |q_i|^2``.
    """
    p = _as_refs(ref_xy, 3)
    r = np.asarray(ranges_mm, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != p.shape[0]:
        raise EstimationError(f"ranges_mm must have shape (n_fixes, {p.shape[0]}), got {r.shape}")
    q, a_pinv = _linear_system(p, max_condition)
    r2 = r * r
    b = r2[:, :1] - r2[:, 1:] + np.sum(q * q, axis=1)  # (m, n-1)
    return np.asarray(b @ a_pinv.T + p[0], dtype=np.float64)


def linear_trilateration(
    ref_xy: npt.ArrayLike,
    ranges_mm: npt.ArrayLike,
    *,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> F64:
    """The paper's linear least-squares fix (section 2.3, equations 5-7) for one range set.

    ``ref_xy``: (n_refs, 2), ``ranges_mm``: (n_refs,), mm, room frame. Returns (2,) float64.
    Raises :class:`EstimationError` for n_refs < 3, non-finite ranges or collinear references.
    Identical (same code path) to one row of :func:`linear_trilateration_batch`.
    """
    p = _as_refs(ref_xy, 3)
    r = _as_vector("ranges_mm", ranges_mm, p.shape[0])
    out: F64 = linear_trilateration_batch(p, r[None, :], max_condition=max_condition)[0]
    return out


def linear_trilateration_or_nan(ref_xy: F64, ranges_mm: F64) -> F64:
    """:func:`linear_trilateration`, NaN (2,) instead of an error for a set it cannot solve
    (fewer than three references, a non-finite range, collinear references): for the
    calibration's and RPUM's loops over many subsets, where such a set is skipped."""
    try:
        return linear_trilateration(ref_xy, ranges_mm)
    except EstimationError:
        return np.full(2, np.nan)


# --------------------------------------------------------------------------- bounds


def _unit_vectors(p: F64, xy: F64) -> F64:
    d = xy[None, :] - p
    rho = np.hypot(d[:, 0], d[:, 1])
    if np.any(rho <= 0.0):
        raise EstimationError("the position coincides with a reference point; no direction")
    return np.asarray(d / rho[:, None], dtype=np.float64)


def crlb_cov(ref_xy: npt.ArrayLike, xy: npt.ArrayLike, sigmas_mm: npt.ArrayLike) -> F64:
    """Cramer-Rao bound of a range-only position fix (Kay 1993; Patwari et al. 2005).

    Fisher information ``J = sum_i u_i u_i^T / sigma_i^2`` with ``u_i`` the unit vector from
    reference i to ``xy``; the bound is ``J^-1`` (:func:`range_information_inverse`).
    ``ref_xy`` (n, 2), ``xy`` (2,), ``sigmas_mm`` (n,) or a scalar; returns (2, 2) mm^2.
    Raises for a singular J (fewer than two non-parallel lines of sight).
    """
    p = _as_refs(ref_xy, 1)
    x = _as_point("xy", xy)
    s = _as_vector("sigmas_mm", sigmas_mm, p.shape[0])
    _unit_vectors(p, x)  # raises when the position coincides with a reference
    ok, cov = range_information_inverse(p, float(x[0]), float(x[1]), s * s)
    if not ok:
        raise EstimationError("singular Fisher information: the lines of sight are parallel")
    return cov


@kernel
def range_information_inverse(ref_xy: F64, x: float, y: float, variance: F64) -> tuple[bool, F64]:
    """``(ok, J^-1)``: the inverse (2, 2) mm^2 of the Fisher information of ranges to the
    references ``ref_xy`` (n, 2) from ``(x, y)`` (room frame, mm) with variances ``variance``
    (n,) mm^2 (floored at 1e-6): ``J = sum_i u_i u_i' / var_i``, ``u_i`` the unit vector from
    reference i (its distance floored at 1 mm), inverted in closed form. ``ok`` False (and
    zeros) when J is singular: ``det J <= 1e-12 tr(J)^2`` (parallel lines of sight)."""
    a = 0.0
    b = 0.0
    c = 0.0
    for i in range(ref_xy.shape[0]):
        dx = x - ref_xy[i, 0]
        dy = y - ref_xy[i, 1]
        d = max(math.hypot(dx, dy), 1.0)
        ux = dx / d
        uy = dy / d
        w = 1.0 / max(variance[i], 1e-6)
        a += ux * ux * w
        b += ux * uy * w
        c += uy * uy * w
    out = np.zeros((2, 2))
    det = a * c - b * b
    tr = a + c
    if not det > 1e-12 * tr * tr:
        return False, out
    out[0, 0] = c / det
    out[0, 1] = -b / det
    out[1, 0] = -b / det
    out[1, 1] = a / det
    return True, out


@warmup_case
def _warm() -> None:
    refs = np.array([[0.0, 0.0], [4000.0, 0.0], [2000.0, 3000.0]])
    range_information_inverse(refs, 1000.0, 1000.0, np.full(3, 4.0))


def gdop(ref_xy: npt.ArrayLike, xy: npt.ArrayLike) -> float:
    """Geometric dilution of precision ``sqrt(tr((H^T H)^-1))`` at ``xy`` (Langley 1999).

    ``H`` rows are the unit lines of sight (unit range sigma). ``inf`` when singular.
    """
    p = _as_refs(ref_xy, 1)
    x = _as_point("xy", xy)
    u = _unit_vectors(p, x)
    return _gdop_from_h(u)


def _gdop_from_h(h: F64) -> float:
    a = h.T @ h
    det = float(a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0])
    tr = float(a[0, 0] + a[1, 1])
    if det <= 1e-12 * tr * tr:
        return math.inf
    return math.sqrt(tr / det)  # tr(A^-1) = tr(A) / det(A) for 2x2


# --------------------------------------------------------------------------- chi-square


def chi2_threshold(dof: int, alpha: float = DEFAULT_ALPHA) -> float:
    """Upper ``1 - alpha`` quantile of the chi-square distribution with ``dof`` degrees.

    Exact for dof 1 (``z_{alpha/2}^2``) and 2 (``-2 ln alpha``); Wilson-Hilferty above
    (within 2 % for dof >= 3 at alpha = 1e-3). ``inf`` for dof <= 0 (nothing to test).
    """
    if dof <= 0:
        return math.inf
    if dof == 1:
        z = NormalDist().inv_cdf(1.0 - alpha / 2.0)
        return z * z
    if dof == 2:
        return -2.0 * math.log(alpha)
    z = NormalDist().inv_cdf(1.0 - alpha)
    c = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - c + z * math.sqrt(c)) ** 3)


# --------------------------------------------------------------------------- Gauss-Newton


@dataclass(frozen=True, eq=False)
class Fix:
    """One position fix from :func:`solve_position` (room frame, mm).

    ``xy`` (2,) position; ``cov`` (2, 2) its covariance ``(H^T W H + P0^-1)^-1`` (mm^2,
    including the prior if one was given); ``gdop`` ``sqrt(tr((H^T H)^-1))`` of the used
    references (geometry only, no prior; ``inf`` if singular). Per reference, (n_refs,):
    ``residuals_mm`` ``r_i - |xy - p_i|``; ``normalised_residuals`` Baarda's w statistic
    ``e_i / (sigma_i sqrt(1 - h_ii))`` for used references (0 where the redundancy is zero)
    and the predictive ``e_i / sqrt(sigma_i^2 + u_i cov u_i^T)`` for rejected ones; ``used``
    which references the fix uses; ``rejected`` indices of references dropped as outliers.
    ``chi2`` weighted squared residuals (+ prior term), ``dof`` its degrees of freedom
    (used refs + 2 for a prior - 2), ``consistent`` the chi-square test at ``alpha``
    (True when dof = 0: nothing to test). ``iterations`` / ``converged`` of the final solve.
    """

    xy: F64
    cov: F64
    gdop: float
    residuals_mm: F64
    normalised_residuals: F64
    used: BOOL
    rejected: list[int] = field(default_factory=list)
    chi2: float = 0.0
    dof: int = 0
    consistent: bool = True
    iterations: int = 0
    converged: bool = False

    @property
    def sigma_mm(self) -> float:
        """Semi-major axis of the 1-sigma error ellipse, mm (sqrt of cov's largest eigenvalue)."""
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov)[-1], 0.0)))


@dataclass(frozen=True, eq=False)
class _Solve:
    xy: F64
    n_inv: F64  # (2, 2) covariance
    h: F64  # (n_used, 2) lines of sight at xy
    e: F64  # (n_used,) residuals
    chi2: float
    iterations: int
    converged: bool


def _inv2(a: F64, max_condition: float, what: str) -> F64:
    """Inverse of a symmetric 2x2 with a conditioning check (closed form: no LAPACK call)."""
    a00, a01, a11 = float(a[0, 0]), float(a[0, 1]), float(a[1, 1])
    lmin, lmax = sym2_eigenvalues(a00, a01, a11)
    if not (lmin > 0.0 and lmax / lmin <= max_condition * max_condition):
        raise EstimationError(
            f"{what}: the normal matrix is singular or ill-conditioned (eigenvalues "
            f"{lmin:.3g}, {lmax:.3g}); the geometry cannot determine a position"
        )
    det = a00 * a11 - a01 * a01
    return np.array([[a11 / det, -a01 / det], [-a01 / det, a00 / det]], dtype=np.float64)


def _gauss_newton(
    p: F64,
    r: F64,
    s: F64,
    x0: F64,
    *,
    mu: F64 | None,
    lam: F64 | None,
    max_iter: int,
    tol_mm: float,
    max_condition: float,
) -> _Solve:
    """Minimise ``sum w_i (r_i - |x - p_i|)^2 + (x - mu)^T Lam (x - mu)``, ``w_i = 1/s_i^2``.

    Gauss-Newton step ``N dx = H^T W e + Lam (mu - x)``, ``N = H^T W H + Lam`` with
    ``H_i = (x - p_i)^T / |x - p_i|`` (Bar-Shalom, Li, Kirubarajan 2001, section 3.4). A step
    that raises the cost is halved (ranges are far larger than their noise, so this is rare);
    the residuals that test it are the next iteration's, so no extra evaluations. Converged
    when a step is shorter than ``tol_mm``; the returned H, residuals and covariance are
    evaluated at the final point.
    """
    w = 1.0 / (s * s)
    x = x0.copy()
    x_prev = x
    dx = np.zeros(2)
    step = 1.0
    prev_cost = math.inf
    converged = False
    it = 0
    halvings = 0
    while True:
        d = x[None, :] - p
        rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        h = d / rho[:, None]
        e = r - rho
        cost = float(w @ (e * e))
        dmu = None
        if mu is not None and lam is not None:
            dmu = x - mu
            cost += float(dmu @ lam @ dmu)
        if cost > prev_cost * (1.0 + 1e-12) + 1e-300 and halvings < 30:
            step *= 0.5
            halvings += 1
            x = x_prev + step * dx
            continue
        hw = h * w[:, None]
        n_mat = hw.T @ h
        if lam is not None:
            n_mat = n_mat + lam
        if it > 0 and step * math.hypot(float(dx[0]), float(dx[1])) < tol_mm:
            converged = True
            break
        if it >= max_iter:
            break
        g = hw.T @ e
        if dmu is not None and lam is not None:
            g = g - lam @ dmu
        dx = _inv2(n_mat, max_condition, "Gauss-Newton") @ g
        x_prev = x
        prev_cost = cost
        step = 1.0
        halvings = 0
        x = x + dx
        it += 1
    n_inv = _inv2(n_mat, max_condition, "covariance")
    return _Solve(x, n_inv, h, e, cost, it, converged)


def two_circle_intersection(
    p1: npt.ArrayLike, r1: float, p2: npt.ArrayLike, r2: float, near_xy: npt.ArrayLike
) -> F64:
    """The intersection of two range circles nearest ``near_xy`` (room frame, mm).

    With noisy ranges the circles may miss each other (apart, or one inside the other); the
    midpoint of their closest approach on the line of centres is returned then.
    """
    a_pt = _as_point("p1", p1)
    b_pt = _as_point("p2", p2)
    near = _as_point("near_xy", near_xy)
    base = b_pt - a_pt
    dist = float(np.hypot(*base))
    if dist <= 0.0:
        raise EstimationError("two-circle intersection: the two reference points coincide")
    ex = base / dist
    ey = np.array([-ex[1], ex[0]])
    if dist > r1 + r2:  # apart: midway between the two near points
        return np.asarray(a_pt + 0.5 * (dist + r1 - r2) * ex, dtype=np.float64)
    if dist < abs(r1 - r2):  # nested: midway between the two points on the same side
        s = 0.5 * (r1 + dist + r2) if r1 >= r2 else 0.5 * (dist - r2 - r1)
        return np.asarray(a_pt + s * ex, dtype=np.float64)
    a = (dist * dist + r1 * r1 - r2 * r2) / (2.0 * dist)
    h = math.sqrt(max(r1 * r1 - a * a, 0.0))
    # np.asarray pins the dtype numpy's stubs lose in the mixed scalar-array arithmetic.
    c1 = np.asarray(a_pt + a * ex + h * ey, dtype=np.float64)
    c2 = np.asarray(a_pt + a * ex - h * ey, dtype=np.float64)
    return c1 if float(np.sum((c1 - near) ** 2)) <= float(np.sum((c2 - near) ** 2)) else c2


def solve_position(
    ref_xy: npt.ArrayLike,
    ranges_mm: npt.ArrayLike,
    sigmas_mm: npt.ArrayLike,
    x0: npt.ArrayLike | None = None,
    *,
    max_iter: int = 20,
    tol_mm: float = 1e-6,
    reject_sigma: float = DEFAULT_REJECT_SIGMA,
    alpha: float = DEFAULT_ALPHA,
    prior_xy: npt.ArrayLike | None = None,
    prior_cov: npt.ArrayLike | None = None,
    max_condition: float = DEFAULT_MAX_CONDITION,
) -> Fix:
    """Weighted Gauss-Newton position fix from ranges (room frame, mm).

    ``ref_xy`` (n_refs, 2); ``ranges_mm`` (n_refs,); ``sigmas_mm`` (n_refs,) or a scalar, the
    1-sigma range noise (e.g. :func:`range_sigma_mm`). ``x0`` (2,) optional starting point;
    without it the start is :func:`linear_trilateration` (n_refs >= 3) or, with two
    references, the circle intersection nearest the prior. ``prior_xy`` / ``prior_cov``
    (2,) / (2, 2): an optional pseudo-measurement of the position (e.g. a track's prediction),
    which makes two references enough and lets three references isolate an outlier.

    Robustness (Baarda's data snooping): when the fit has at least two degrees of freedom
    (four references, or three plus a prior) and the largest |w| exceeds ``reject_sigma``,
    that single reference is dropped if the remaining ones pass the chi-square test at
    ``alpha``; its index goes to ``Fix.rejected``. With three references and no prior (one
    degree of freedom, all |w| equal) an inconsistency is only *detected*
    (``Fix.consistent`` False), never isolated.

    Raises :class:`EstimationError` for malformed input, fewer than two references, two
    references without ``x0`` or a prior, or a geometry that cannot determine a position.
    """
    p = _as_refs(ref_xy, 2)
    n = p.shape[0]
    r = _as_vector("ranges_mm", ranges_mm, n)
    s = _as_vector("sigmas_mm", sigmas_mm, n)
    if np.any(s <= 0.0):
        raise EstimationError(f"sigmas_mm must be > 0, got {s.tolist()}")
    if (prior_xy is None) != (prior_cov is None):
        raise EstimationError("prior_xy and prior_cov must be given together")
    mu: F64 | None = None
    lam: F64 | None = None
    if prior_xy is not None and prior_cov is not None:
        mu = _as_point("prior_xy", prior_xy)
        pc = np.asarray(prior_cov, dtype=np.float64)
        if pc.shape != (2, 2) or not np.all(np.isfinite(pc)):
            raise EstimationError(f"prior_cov must be a finite (2, 2) matrix, got {pc!r}")
        pc = 0.5 * (pc + pc.T)
        lam = _inv2(pc, 1e12, "prior_cov")
    start: F64
    if x0 is not None:
        start = _as_point("x0", x0)
        if n == 2:
            start = two_circle_intersection(p[0], float(r[0]), p[1], float(r[1]), start)
    elif n >= 3:
        try:
            start = linear_trilateration(p, r, max_condition=max_condition)
        except EstimationError:
            if mu is None:
                raise
            start = mu.copy()
    elif mu is not None:
        start = two_circle_intersection(p[0], float(r[0]), p[1], float(r[1]), mu)
    else:
        raise EstimationError(
            "two reference points give two candidate positions: pass x0 or a prior "
            "(prior_xy, prior_cov) to choose one"
        )

    used = np.ones(n, dtype=bool)
    prior_dof = 0 if mu is None else 2

    def gauss_newton(keep: BOOL, x_start: F64) -> _Solve:
        return _gauss_newton(
            p[keep],
            r[keep],
            s[keep],
            x_start,
            mu=mu,
            lam=lam,
            max_iter=max_iter,
            tol_mm=tol_mm,
            max_condition=max_condition,
        )

    fit = gauss_newton(used, start)
    dof = n + prior_dof - 2
    rejected: list[int] = []
    if dof >= 2:
        w_stat = _w_statistics(fit, s)
        worst = int(np.argmax(np.abs(w_stat)))
        if abs(float(w_stat[worst])) > reject_sigma:
            keep = used.copy()
            keep[worst] = False
            refit = gauss_newton(keep, fit.xy)
            if refit.chi2 <= chi2_threshold(dof - 1, alpha):
                fit, used, dof = refit, keep, dof - 1
                rejected = [worst]
    return _make_fix(p, r, s, used=used, rejected=rejected, fit=fit, dof=dof, alpha=alpha)


def _w_statistics(fit: _Solve, s: F64) -> F64:
    """Baarda's w: ``e_i / (s_i sqrt(1 - h_ii))``, ``h_ii = w_i H_i N^-1 H_i^T`` (hat matrix)."""
    h = fit.h
    c = fit.n_inv
    quad = (c[0, 0] * h[:, 0] + 2.0 * c[0, 1] * h[:, 1]) * h[:, 0] + c[1, 1] * h[:, 1] ** 2
    redundancy = 1.0 - quad / (s * s)
    out = np.zeros_like(fit.e)
    ok = redundancy > 1e-9
    out[ok] = fit.e[ok] / (s[ok] * np.sqrt(redundancy[ok]))
    return out


def _make_fix(
    p: F64,
    r: F64,
    s: F64,
    *,
    used: BOOL,
    rejected: list[int],
    fit: _Solve,
    dof: int,
    alpha: float,
) -> Fix:
    d = fit.xy[None, :] - p
    rho = np.hypot(d[:, 0], d[:, 1])
    residuals = r - rho
    normalised = np.zeros(p.shape[0])
    normalised[used] = _w_statistics(fit, s[used])
    if not np.all(used):
        u = d[~used] / np.maximum(rho[~used], 1e-9)[:, None]
        c = fit.n_inv
        quad = (c[0, 0] * u[:, 0] + 2.0 * c[0, 1] * u[:, 1]) * u[:, 0] + c[1, 1] * u[:, 1] ** 2
        normalised[~used] = residuals[~used] / np.sqrt(s[~used] ** 2 + quad)
    return Fix(
        xy=fit.xy,
        cov=0.5 * (fit.n_inv + fit.n_inv.T),
        gdop=_gdop_from_h(fit.h),
        residuals_mm=residuals,
        normalised_residuals=normalised,
        used=used,
        rejected=rejected,
        chi2=fit.chi2,
        dof=dof,
        consistent=fit.chi2 <= chi2_threshold(dof, alpha),
        iterations=fit.iterations,
        converged=fit.converged,
    )
