"""Calibration of the range model: the paper's error cancellation (EC) and our joint estimation.

Room frame, millimetres, seconds on the node clock. Pure numpy.

Two methods produce one :class:`Calibration`:

``method="paper"`` (:class:`PaperEC`, paper §3.1 and the RPUM listing of §3.2)
    Per calibration point ("region") and reference: offset = mean measured range - true
    distance from the *surveyed* reference coordinates. At run time the region is the
    calibration point nearest the raw position and its offsets are subtracted from the ranges
    ("Apply Distance Calibration"); after the linear trilateration the region's mean position
    error is subtracted ("Apply Position Calibration").

``method="joint"`` (:func:`fit_joint`, research/accuracy.md §4 and §6.2)
    One prior-augmented, robust least-squares problem over everything the data can tell::

        r_j = (1 + s) * |x_j - p_i| + b_i + e_j,    e_j ~ N(0, sigma_j^2)        (model)
        x_j = X_k + v_k * (t_j - t_k)                                           (pose of obs j)
        p_i ~ N(p_i_survey, 30^2 I),  b_i ~ N(0, 60^2),  s ~ N(0, 0.005^2)       (priors)
        X_k ~ N(mark_k, 3^2 I) on a calibration point; X_k free on a walk epoch

    Unknowns: reference coordinates ``p_i`` (2 each), range biases ``b_i``, the unit's range
    scale error ``s`` (the *global* parameters, ``theta``) and one 2-D pose ``X_k`` per
    calibration point or walk epoch (the *local* parameters).

    Motion within a revolution (accuracy.md §3: 167 mm per revolution at 1 m/s). Each walk
    epoch's pose ``X_k`` holds at ``t_k``, the mean sample time of its observations; an
    observation at ``t_j`` sees the pose interpolated linearly in time between the two
    neighbouring epochs (``t_{k-1} <= t_j < t_k`` or ``t_k <= t_j < t_{k+1}``; extrapolated at
    a walk's ends; held at ``X_k`` across gaps > ``interpolation_max_gap_s``)::

        x_j = (1 - lam_j) X_a + lam_j X_{a+1},   lam_j = (t_j - t_a) / (t_{a+1} - t_a)

    This is exact for piecewise-constant velocity between epochs and costs no unknowns (a
    per-epoch velocity would add 2 unknowns to the 2 of the pose while an epoch with 3 refs
    gives only 3 ranges). On a curve of radius R at speed v it leaves at most the chord error
    ``v^2 dt^2 / (8 R)`` (3.5 mm at 1 m/s, R = 1 m, dt = 1/6 s), absorbed by the robust weights.

    Structure. Static points touch one pose, walk observations two consecutive ones, so the
    pose part of the normal matrix is block tridiagonal (2x2 blocks; block diagonal on the
    calibration points) with a dense ``theta`` border. Each Levenberg-Marquardt step eliminates
    the poses by the Schur complement (bundle adjustment's reduced system, Triggs et al. 2000,
    §6.1) with a block-Thomas solve of the tridiagonal part::

        S = H_tt - H_tX T^-1 H_Xt,   S dtheta = g_t - H_tX T^-1 g_X
        dX = T^-1 (g_X - H_Xt dtheta)

    ``S^-1`` at the optimum is the marginal posterior covariance of ``theta``.

    Robustness: a plain least-squares solve, then Huber weights (Huber 1964, k = 3 sigma) by
    iteratively reweighted least squares; a step is only accepted when the robust cost does
    not increase, so the cost history is monotone.

    Gauge: ranges are invariant to a rigid motion of map plus trajectory (accuracy.md §4),
    and with the scale error in the model also to a common dilation ``(p, X, 1+s) ->
    (k p, k X, (1+s)/k)``: so s is fixed only by the spread of the known marks and by the
    survey prior, not by ranges alone. The +-3 mm marks and the survey prior fix these four
    directions; noise-free data therefore give the truth exactly only when the priors are
    uninformative (tests), otherwise the MAP estimate. Parameters whose posterior sigma is not
    below ``determined_ratio`` x prior sigma are reported as "not determined by the data" and
    fixed at their prior (survey) value; references never observed likewise.

    Facing angles of the plates: the range model has no incidence term, so ranges carry no
    information on them; the plates' fitted faces do. Every plate observation carries the
    facing of its face line fitted from its returns alone (the extraction's prior on the
    surveyed facing removed, ``RangeObservation.facing_deg``); :func:`_facings` averages them
    per capture (each worth at most ``facing_floor_deg``: its revolutions share one view) and
    combines the captures robustly (Huber at ``huber_k``) with the surveyed facing as the
    prior (``facing_sigma_deg``). Nothing else in the model depends on the facing (a
    separate block of the information matrix), so this is the joint estimate's facing part.
    A facing whose posterior sigma is not below ``determined_ratio`` x its prior's stays as
    surveyed and is reported as not determined. An incidence-dependent remainder of the
    ranges ends up in the residual field.

    After the fit, a :class:`ResidualField` interpolates each reference's remaining mean
    residual between the calibration points smoothly (regularised Gaussian RBF / simple
    kriging, so it is continuous everywhere, equals the offsets where they are well measured
    and decays to zero away from the points), instead of the paper's nearest-region jumps.

:class:`IncrementalCalibration` accumulates the same linearised problem one capture at a time
in information form; :func:`solve_linearised_batch` solves it as one dense stacked least
squares. They agree to rounding (the equivalence test in tests/core/test_calibration.py).

The paper's linear fix is ``core/trilateration.py``'s (one implementation for the engine,
the calibration and RPUM: it subtracts the first circle from the others; a private copy here
subtracted the last, which agrees only with exactly three references). ``_trilaterate_gn`` is
a private helper for initial poses and reports.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from lidar_ips.core import limits
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.site import ReferenceKind, Site
from lidar_ips.core.trilateration import linear_trilateration_or_nan
from lidar_ips.errors import CalibrationError, CalibrationMismatchError

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B8 = npt.NDArray[np.bool_]

SCHEMA_VERSION = 2
"""2 (0.5): the document records the survey it was made against (``survey``). Version 1
documents are still read; their fit to a site can be checked by site name, reference ids
and surveyed positions only (:meth:`Calibration.for_site` warns so)."""
READABLE_VERSIONS = (1, 2)
DOCUMENT_KIND = "lidar_ips.calibration"
SURVEY_CHANGE_TOLERANCE_MM = 1.0
"""A reference whose surveyed position now differs by more than this (mm) from the one the
calibration was made against has moved, or been re-surveyed, since: applying the
calibration warns, naming it (documents round to the millimetre)."""

CalibrationMethod = Literal["paper", "joint", "none"]


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointCapture:
    """Static captures on one calibration point (a surveyed floor mark).

    ``x, y``: the mark's surveyed position, room frame, mm; ``sigma_mm``: its 1-sigma error per
    coordinate (floor marks: about 3 mm). ``observations``: every range observed while the
    node stood there (all revolutions, all references). ``sources``: file names or capture ids
    the observations came from (reported, not read).
    """

    point_id: str
    x: float
    y: float
    observations: tuple[RangeObservation, ...]
    sigma_mm: float = 3.0
    sources: tuple[str, ...] = ()

    @property
    def xy(self) -> F64:
        return np.array([self.x, self.y], dtype=np.float64)


@dataclass(frozen=True)
class WalkEpoch:
    """The observations of one revolution while walking; the pose is unknown.

    ``initial_xy``: optional rough pose (room frame, mm) at the epoch's mean sample time; when
    absent it is trilaterated from the initial (surveyed) references.
    """

    observations: tuple[RangeObservation, ...]
    initial_xy: tuple[float, float] | None = None


@dataclass(frozen=True)
class WalkCapture:
    """A walk through the area: consecutive revolutions (epochs) in time order."""

    epochs: tuple[WalkEpoch, ...]
    source: str = ""


@dataclass(frozen=True)
class JointOptions:
    """Priors and solver settings of the joint calibration (units: mm, s, dimensionless)."""

    survey_sigma_mm: float = 30.0  # per coordinate, accuracy.md §1 (tape/laser survey)
    bias_sigma_mm: float = 60.0
    scale_sigma: float = 0.005
    estimate_scale: bool = True
    huber_k: float = 3.0  # in sigmas; math.inf for plain least squares
    max_iterations: int = 100
    interpolation_max_gap_s: float = 0.5  # epochs further apart are not interpolated
    min_points: int = 2
    determined_ratio: float = 0.9
    residual_field: bool = True
    field_length_scale_mm: float = 1500.0
    field_amplitude_mm: float | None = None  # None: estimated per reference from the data
    field_at: Literal["mark", "pose"] = "mark"
    field_min_sigma_mm: float = 0.5
    area_mm: tuple[float, float, float, float] | None = None  # xmin, xmax, ymin, ymax
    area_margin_mm: float = 0.0
    area_grid: int = 21
    facing_sigma_deg: float = 5.0  # a plate's mounted facing about its surveyed one
    facing_floor_deg: float = 1.0  # one capture's mean facing: the view's geometric error


@dataclass(frozen=True, eq=False)
class ModelParameters:
    """Parameters of the range model ``r = (1 + s)|x - p_i| + b_i``.

    ``ref_xy``: (n_refs, 2) float64 room frame, mm; ``bias_mm``: (n_refs,); ``scale``: s.
    The parameter vector order (everywhere in this module) is
    ``[p_0x, p_0y, p_1x, p_1y, ..., b_0, ..., b_{n-1}, s]``.
    """

    ref_xy: F64
    bias_mm: F64
    scale: float = 0.0

    @property
    def n_refs(self) -> int:
        return int(self.ref_xy.shape[0])

    def to_vector(self) -> F64:
        return np.concatenate([self.ref_xy.reshape(-1), self.bias_mm, [self.scale]]).astype(
            np.float64
        )

    @staticmethod
    def from_vector(vector: F64, n_refs: int) -> ModelParameters:
        v = np.asarray(vector, dtype=np.float64)
        if v.shape != (3 * n_refs + 1,):
            raise CalibrationError(f"parameter vector has shape {v.shape}, not ({3 * n_refs + 1},)")
        return ModelParameters(
            ref_xy=v[: 2 * n_refs].reshape(n_refs, 2).copy(),
            bias_mm=v[2 * n_refs : 3 * n_refs].copy(),
            scale=float(v[3 * n_refs]),
        )

    @staticmethod
    def survey(site: Site) -> ModelParameters:
        n = len(site.reference_points)
        return ModelParameters(site.ref_xy(), np.zeros(n), 0.0)


def parameter_names(site: Site) -> tuple[str, ...]:
    """Names of the parameter vector entries: ``A.x, A.y, ..., A.bias, ..., scale``."""
    ids = [r.id for r in site.reference_points]
    names = [f"{i}.{c}" for i in ids for c in ("x", "y")]
    names += [f"{i}.bias" for i in ids]
    return (*names, "scale")


# --------------------------------------------------------------------------------------------
# Small private solvers (trilateration for initial poses and reports)
# --------------------------------------------------------------------------------------------


def _trilaterate_gn(
    ref_xy: F64,
    ranges: F64,
    sigmas: F64 | None = None,
    *,
    x0: F64 | None = None,
    offsets_t: F64 | None = None,
    velocity: F64 | None = None,
    iterations: int = 20,
) -> F64:
    """Weighted Gauss-Newton position fix minimising ``sum ((r_i - |x + v dt_i - p_i|)/s_i)^2``.

    ``ref_xy``: (m, 2); ``ranges``, ``sigmas``, ``offsets_t`` (dt_i, s): (m,); ``velocity``:
    (2,) mm/s for de-skew. Starts from ``x0`` or the linear solution. Returns (2,) (NaN when
    fewer than 2 ranges or a singular geometry).
    """
    m = ranges.shape[0]
    if m < 2:
        return np.full(2, np.nan)
    w = np.ones(m) if sigmas is None else 1.0 / np.asarray(sigmas) ** 2
    shift = np.zeros((m, 2))
    if offsets_t is not None and velocity is not None:
        shift = offsets_t[:, None] * velocity[None, :]
    if x0 is None or not np.all(np.isfinite(x0)):
        x = (
            linear_trilateration_or_nan(ref_xy - shift, ranges)
            if m >= 3
            else np.mean(ref_xy, axis=0)
        )
        if not np.all(np.isfinite(x)):
            return np.full(2, np.nan)
    else:
        x = np.asarray(x0, dtype=np.float64).copy()
    for _ in range(iterations):
        diff = x[None, :] + shift - ref_xy
        d = np.maximum(np.hypot(diff[:, 0], diff[:, 1]), 1e-9)
        J = diff / d[:, None]
        e = ranges - d
        H = J.T @ (w[:, None] * J)
        if abs(np.linalg.det(H)) < 1e-12 * max(float(np.trace(H)) ** 2, 1e-300):
            return np.full(2, np.nan)
        dx = np.linalg.solve(H, J.T @ (w * e))
        x = x + dx
        if float(np.max(np.abs(dx))) < 1e-10:
            break
    return np.asarray(x, dtype=np.float64)


def _solve_spd(S: F64, rhs: F64) -> F64:
    """Solve ``S x = rhs`` for symmetric positive definite S with Jacobi scaling.

    The scale error column is about 4000x the others (d in mm), so unscaled Cholesky would lose
    about 7 digits; scaling by ``1/sqrt(diag S)`` keeps the solve at full precision.
    """
    dg = np.sqrt(np.maximum(np.diag(S), 1e-300))
    Ss = S / dg[:, None] / dg[None, :]
    try:
        L = np.linalg.cholesky(Ss)
        y = np.linalg.solve(L, rhs / dg)
        xs = np.linalg.solve(L.T, y)
    except np.linalg.LinAlgError:
        xs = np.linalg.lstsq(Ss, rhs / dg, rcond=None)[0]
    return np.asarray(xs / dg, dtype=np.float64)


def _inv_spd(S: F64) -> F64:
    dg = np.sqrt(np.maximum(np.diag(S), 1e-300))
    Ss = S / dg[:, None] / dg[None, :]
    inv = np.linalg.pinv(Ss, hermitian=True)
    out = inv / dg[:, None] / dg[None, :]
    return np.asarray(0.5 * (out + out.T), dtype=np.float64)


def _sd(variance: float) -> float:
    """Standard deviation from a variance that rounding may have pushed slightly below 0."""
    return math.sqrt(max(variance, 0.0))


def _huber_weights(z: F64, k: float) -> F64:
    if math.isinf(k):
        return np.ones_like(z)
    a = np.abs(z)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))


def _huber_cost(z: F64, k: float) -> float:
    a = np.abs(z)
    if math.isinf(k):
        return float(0.5 * np.sum(a * a))
    return float(np.sum(np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)))


# --------------------------------------------------------------------------------------------
# Observation tables
# --------------------------------------------------------------------------------------------


def _check_observations(obs: Sequence[RangeObservation], n_refs: int, where: str) -> None:
    for o in obs:
        if not 0 <= o.ref_index < n_refs:
            raise CalibrationError(
                f"{where}: observation of reference index {o.ref_index}, site has {n_refs}"
            )
        if not (math.isfinite(o.range_mm) and o.range_mm > 0.0):
            raise CalibrationError(f"{where}: range {o.range_mm!r} mm is not a positive number")
        if not (math.isfinite(o.sigma_mm) and o.sigma_mm > 0.0):
            raise CalibrationError(f"{where}: sigma {o.sigma_mm!r} mm is not a positive number")
        if not math.isfinite(o.t_s):
            raise CalibrationError(f"{where}: time {o.t_s!r} s is not finite")


def _mean_ranges(obs: Sequence[RangeObservation], n_refs: int) -> tuple[F64, F64, I64]:
    """Per reference: plain mean range (the paper averages), its standard error, the count.

    Returns three (n_refs,) arrays; NaN mean for a reference with no observation.
    """
    ref = np.array([o.ref_index for o in obs], dtype=np.int64)
    r = np.array([o.range_mm for o in obs], dtype=np.float64)
    sg = np.array([o.sigma_mm for o in obs], dtype=np.float64)
    cnt = (
        np.bincount(ref, minlength=n_refs).astype(np.int64)
        if len(obs)
        else np.zeros(n_refs, np.int64)
    )
    s1 = np.bincount(ref, weights=r, minlength=n_refs) if len(obs) else np.zeros(n_refs)
    s2 = np.bincount(ref, weights=sg**2, minlength=n_refs) if len(obs) else np.zeros(n_refs)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > 0, s1 / np.maximum(cnt, 1), np.nan)
        se = np.where(cnt > 0, np.sqrt(s2) / np.maximum(cnt, 1), np.nan)
    return mean, se, cnt


def _revolution_table(obs: Sequence[RangeObservation], n_refs: int) -> F64:
    """(n_rev, n_refs) ranges of a *static* capture, NaN where missing.

    Row k holds the k-th observation in time order of each reference. On a static point the
    pose does not change, so pairing the k-th samples is enough to form per-scan fixes.
    """
    per_ref: list[list[float]] = [[] for _ in range(n_refs)]
    for o in sorted(obs, key=lambda q: q.t_s):
        per_ref[o.ref_index].append(o.range_mm)
    n_rev = max((len(v) for v in per_ref), default=0)
    table = np.full((n_rev, n_refs), np.nan)
    for i, v in enumerate(per_ref):
        table[: len(v), i] = v
    return table


# --------------------------------------------------------------------------------------------
# The paper's error cancellation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PaperEC:
    """The paper's EC (§3.1) plus RPUM's position calibration (§3.2 step 3), by region.

    ``point_ids``: (k,) names; ``point_xy``: (k, 2) the calibration points (region centres),
    room frame, mm; ``offsets_mm``: (k, n_refs) mean measured range - |point - p_i_survey|;
    ``position_offsets_mm``: (k, 2) mean of the per-scan fixes (EC-corrected ranges, linear
    trilateration) minus the point; ``ref_xy``: (n_refs, 2) the surveyed coordinates.
    """

    point_ids: tuple[str, ...]
    point_xy: F64
    offsets_mm: F64
    position_offsets_mm: F64
    ref_xy: F64
    warnings: tuple[str, ...] = ()

    @staticmethod
    def fit(points: Sequence[PointCapture], site: Site) -> PaperEC:
        """Average each point's captures and take offsets against the surveyed distances."""
        n = len(site.reference_points)
        if not points:
            raise CalibrationError("paper EC needs at least one calibration point, got none")
        ref_xy = site.ref_xy()
        ids: list[str] = []
        pxy: list[F64] = []
        offs: list[F64] = []
        poffs: list[F64] = []
        warnings: list[str] = []
        for pc in points:
            _check_observations(pc.observations, n, f"calibration point {pc.point_id}")
            mean, _, cnt = _mean_ranges(pc.observations, n)
            true_d = np.hypot(*(pc.xy[None, :] - ref_xy).T)
            off = mean - true_d
            for i in np.flatnonzero(cnt == 0):
                warnings.append(
                    f"point {pc.point_id}: reference {site.reference_points[i].id} never seen; "
                    "its EC offset there is 0 (not determined)"
                )
            off = np.where(np.isfinite(off), off, 0.0)
            # Position calibration: per-scan fixes with the EC-corrected ranges (paper §3.2).
            table = _revolution_table(pc.observations, n) - off[None, :]
            fixes = []
            for row in table:
                ok = np.isfinite(row)
                if int(np.sum(ok)) >= 3:
                    fx = linear_trilateration_or_nan(ref_xy[ok], row[ok])
                    if np.all(np.isfinite(fx)):
                        fixes.append(fx)
            poff = np.mean(fixes, axis=0) - pc.xy if fixes else np.zeros(2)
            if not fixes:
                warnings.append(
                    f"point {pc.point_id}: no scan with 3 references, no position offset"
                )
            ids.append(pc.point_id)
            pxy.append(pc.xy)
            offs.append(off)
            poffs.append(np.asarray(poff, dtype=np.float64))
        return PaperEC(
            point_ids=tuple(ids),
            point_xy=np.array(pxy),
            offsets_mm=np.array(offs),
            position_offsets_mm=np.array(poffs),
            ref_xy=ref_xy,
            warnings=tuple(warnings),
        )

    def region(self, raw_xy: F64) -> int:
        """Index of the calibration point nearest ``raw_xy`` (2,) (the paper's region)."""
        d2 = np.sum((self.point_xy - np.asarray(raw_xy)[None, :]) ** 2, axis=1)
        return int(np.argmin(d2))

    def correct(self, ranges_mm: F64, raw_xy: F64) -> F64:
        """EC-corrected ranges: ``ranges_mm`` (n_refs,) minus the nearest region's offsets."""
        out = np.asarray(ranges_mm, dtype=np.float64) - self.offsets_mm[self.region(raw_xy)]
        return np.asarray(out, dtype=np.float64)

    def position_offset(self, raw_xy: F64) -> F64:
        """(2,) mean position error of the region nearest ``raw_xy``; subtract it from a fix."""
        return np.array(self.position_offsets_mm[self.region(raw_xy)], dtype=np.float64)

    def to_document(self) -> dict[str, Any]:
        return {
            "point_ids": list(self.point_ids),
            "point_xy": _jl(self.point_xy),
            "offsets_mm": _jl(self.offsets_mm),
            "position_offsets_mm": _jl(self.position_offsets_mm),
            "ref_xy": _jl(self.ref_xy),
            "warnings": list(self.warnings),
        }

    @staticmethod
    def from_document(doc: Mapping[str, Any]) -> PaperEC:
        return PaperEC(
            point_ids=tuple(str(v) for v in _req(doc, "point_ids")),
            point_xy=_arr(_req(doc, "point_xy"), (-1, 2)),
            offsets_mm=_arr(_req(doc, "offsets_mm")),
            position_offsets_mm=_arr(_req(doc, "position_offsets_mm"), (-1, 2)),
            ref_xy=_arr(_req(doc, "ref_xy"), (-1, 2)),
            warnings=tuple(str(v) for v in doc.get("warnings", [])),
        )


# --------------------------------------------------------------------------------------------
# Smooth residual field
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ResidualField:
    """Smooth per-reference range offsets between calibration points (simple kriging).

    For reference i with residual means ``y_i`` (k,) and standard errors ``se_i`` (k,) at the
    centres ``X`` (k, 2)::

        K_ab = a_i^2 exp(-|X_a - X_b|^2 / (2 l^2))                   (Gaussian RBF kernel)
        alpha_i = (K + diag(se_i^2))^-1 y_i,   offset_i(x) = k_i(x, X) alpha_i

    (Rasmussen & Williams 2006, eq. 2.25). Continuous and infinitely differentiable in x, close
    to ``y_i`` where ``se_i << a_i``, shrunk towards 0 where the offsets are within their noise
    and away (>> l) from the centres. The amplitude ``a_i`` is given or, by default, estimated
    from the data by the method of moments, ``a_i^2 = max(0, mean(y_i^2) - mean(se_i^2))``: a
    reference whose residuals are explained by noise gets no field at all. Units: mm;
    ``centres_xy`` room frame.
    """

    centres_xy: F64  # (k, 2)
    alpha: F64  # (k, n_refs)
    values_mm: F64  # (k, n_refs) the residual means it was built from (NaN = unseen)
    sigma_mm: F64  # (k, n_refs) their standard errors
    length_scale_mm: float
    amplitude_mm: F64  # (n_refs,)

    @staticmethod
    def build(
        centres_xy: F64,
        values_mm: F64,
        sigma_mm: F64,
        length_scale_mm: float = 1500.0,
        amplitude_mm: float | None = None,
    ) -> ResidualField:
        """Fit the field; NaN values (reference unseen at a centre) are left out for that ref."""
        X = np.asarray(centres_xy, dtype=np.float64).reshape(-1, 2)
        Y = np.asarray(values_mm, dtype=np.float64)
        S = np.asarray(sigma_mm, dtype=np.float64)
        k, n = Y.shape
        alpha = np.zeros((k, n))
        amp = np.zeros(n)
        for i in range(n):
            ok = np.isfinite(Y[:, i]) & np.isfinite(S[:, i])
            if not np.any(ok):
                continue
            if amplitude_mm is None:
                amp[i] = math.sqrt(max(0.0, float(np.mean(Y[ok, i] ** 2 - S[ok, i] ** 2))))
            else:
                amp[i] = float(amplitude_mm)
            if amp[i] == 0.0:
                continue
            A = _rbf(X[ok], X[ok], length_scale_mm, amp[i]) + np.diag(S[ok, i] ** 2)
            alpha[ok, i] = np.linalg.solve(A, Y[ok, i])
        return ResidualField(X, alpha, Y, S, float(length_scale_mm), amp)

    @property
    def n_refs(self) -> int:
        return int(self.alpha.shape[1])

    def offsets_at(self, xy: F64) -> F64:
        """(m, n_refs) offsets in mm at the positions ``xy`` (m, 2) (or (n_refs,) for (2,))."""
        q = np.asarray(xy, dtype=np.float64)
        single = q.ndim == 1
        kx = _rbf(q.reshape(-1, 2), self.centres_xy, self.length_scale_mm, 1.0)
        out = (kx @ self.alpha) * self.amplitude_mm[None, :] ** 2
        return np.asarray(out[0] if single else out, dtype=np.float64)

    def offset(self, ref_index: int, xy: F64) -> float:
        """Range offset (mm) of reference ``ref_index`` at position ``xy`` (2,)."""
        return float(self.offsets_at(np.asarray(xy, dtype=np.float64).reshape(2))[ref_index])

    def to_document(self) -> dict[str, Any]:
        return {
            "centres_xy": _jl(self.centres_xy),
            "alpha": _jl(self.alpha),
            "values_mm": _jl(self.values_mm),
            "sigma_mm": _jl(self.sigma_mm),
            "length_scale_mm": self.length_scale_mm,
            "amplitude_mm": _jl(self.amplitude_mm),
        }

    @staticmethod
    def from_document(doc: Mapping[str, Any]) -> ResidualField:
        return ResidualField(
            centres_xy=_arr(_req(doc, "centres_xy"), (-1, 2)),
            alpha=_arr(_req(doc, "alpha")),
            values_mm=_arr(_req(doc, "values_mm")),
            sigma_mm=_arr(_req(doc, "sigma_mm")),
            length_scale_mm=float(_req(doc, "length_scale_mm")),
            amplitude_mm=_arr(_req(doc, "amplitude_mm")),
        )


def _rbf(a: F64, b: F64, length: float, amplitude: float) -> F64:
    d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=2)
    return np.asarray(amplitude**2 * np.exp(-0.5 * d2 / length**2), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SurveyedReference:
    """A reference as the site surveyed it when a calibration was made (mm, deg, room
    frame). ``size_mm``: a plate's width or a pole's radius; ``facing_deg`` None for
    poles."""

    id: str
    kind: ReferenceKind
    x: float
    y: float
    facing_deg: float | None
    size_mm: float


@dataclass(frozen=True)
class Survey:
    """The survey a calibration was made against: the site's name and references."""

    site_name: str
    references: tuple[SurveyedReference, ...]

    @staticmethod
    def of(site: Site) -> Survey:
        return Survey(
            site.name,
            tuple(
                SurveyedReference(
                    r.id,
                    r.kind,
                    float(r.x),
                    float(r.y),
                    None if r.facing_deg is None else float(r.facing_deg),
                    float(r.plate_width_mm if r.kind == "plate" else (r.radius_mm or 0.0)),
                )
                for r in site.reference_points
            ),
        )

    @property
    def fingerprint(self) -> str:
        """``sha256:`` of the references' ids, kinds, positions, facings and sizes, in id
        order (so independent of the site's order), as canonical JSON."""
        rows = sorted([r.id, r.kind, r.x, r.y, r.facing_deg, r.size_mm] for r in self.references)
        text = json.dumps(rows, separators=(",", ":"), allow_nan=False)
        return "sha256:" + hashlib.sha256(text.encode()).hexdigest()

    def to_document(self) -> dict[str, Any]:
        return {
            "site_name": self.site_name,
            "fingerprint": self.fingerprint,
            "references": [
                {
                    "id": r.id,
                    "kind": r.kind,
                    "x": r.x,
                    "y": r.y,
                    "facing_deg": r.facing_deg,
                    "size_mm": r.size_mm,
                }
                for r in self.references
            ],
        }


@dataclass(frozen=True)
class ReferenceCalibration:
    """Calibrated parameters of one reference (mm; sigmas are posterior 1-sigma, None = n/a)."""

    ref_id: str
    surveyed_xy: tuple[float, float]
    xy: tuple[float, float]
    xy_sigma_mm: tuple[float, float] | None
    bias_mm: float
    bias_sigma_mm: float | None
    facing_deg: float | None
    facing_estimated: bool
    residual_rms_mm: float | None
    samples_used: int
    facing_sigma_deg: float | None = None


@dataclass(frozen=True)
class PointReport:
    """One calibration point: where its data came from and the static fix error before/after.

    ``error_before_mm``: error of the linear trilateration of the point's averaged ranges with
    the surveyed references; ``error_after_mm``: the same ranges through the calibrated model
    (NaN when fewer than 3 references were seen).
    """

    point_id: str
    xy: tuple[float, float]
    n_observations: int
    n_revolutions: int
    duration_s: float
    sources: tuple[str, ...]
    error_before_mm: float
    error_after_mm: float


@dataclass(frozen=True)
class WalkReport:
    """One walk: epochs given, epochs used (>= 3 references and an initial fix)."""

    source: str
    n_epochs: int
    n_epochs_used: int
    n_observations: int
    duration_s: float


@dataclass(frozen=True)
class SolverReport:
    """LM diagnostics: total iterations, phases (1: least squares, 2: then Huber)."""

    iterations: int
    phases: int
    converged: bool
    final_cost: float
    cost_history: tuple[float, ...]  # robust cost after each accepted step of the final solve


@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated range model for one site, applied by the engine at run time.

    Run time (joint)::  corrected_i = (measured_i - b_i - field_i(xy)) / (1 + s)
    then trilaterate against :meth:`ref_xy` (the calibrated coordinates). Run time (paper):
    corrected_i = measured_i - EC offset of the nearest region, trilaterate against the
    surveyed coordinates, subtract :meth:`position_offset`.

    ``covariance``: (3n+1, 3n+1) posterior covariance of the parameter vector
    (``ModelParameters`` order; fixed parameters carry their prior variance), joint only.
    """

    method: CalibrationMethod
    site_name: str
    references: tuple[ReferenceCalibration, ...]
    scale: float
    scale_sigma: float | None
    points: tuple[PointReport, ...] = ()
    walks: tuple[WalkReport, ...] = ()
    warnings: tuple[str, ...] = ()
    not_determined: tuple[str, ...] = ()
    covariance: F64 | None = None
    residual_field: ResidualField | None = None
    paper_ec: PaperEC | None = None
    range_sigma_rms_mm: float | None = None
    area_mm: tuple[float, float, float, float] | None = None
    solver: SolverReport | None = None
    survey: Survey | None = None
    """The survey it was made against (None: read from a version 1 document)."""

    # ---- run time ----------------------------------------------------------------------

    @staticmethod
    def uncalibrated(site: Site) -> Calibration:
        """The identity model: surveyed coordinates, zero bias and scale."""
        refs = tuple(
            ReferenceCalibration(
                ref_id=r.id,
                surveyed_xy=(r.x, r.y),
                xy=(r.x, r.y),
                xy_sigma_mm=None,
                bias_mm=0.0,
                bias_sigma_mm=None,
                facing_deg=r.facing_deg,
                facing_estimated=False,
                residual_rms_mm=None,
                samples_used=0,
            )
            for r in site.reference_points
        )
        return Calibration(
            method="none",
            site_name=site.name,
            references=refs,
            scale=0.0,
            scale_sigma=None,
            survey=Survey.of(site),
        )

    @property
    def n_refs(self) -> int:
        return len(self.references)

    def ref_xy(self) -> F64:
        """(n_refs, 2) reference coordinates to trilaterate against, room frame, mm."""
        return np.array([r.xy for r in self.references], dtype=np.float64).reshape(-1, 2)

    def facing_deg(self) -> F64:
        """(n_refs,) plate facings, room frame, deg (calibrated where estimated, else as
        surveyed); NaN for poles."""
        return np.array(
            [math.nan if r.facing_deg is None else r.facing_deg for r in self.references],
            dtype=np.float64,
        )

    def bias(self) -> F64:
        """(n_refs,) constant range biases b_i, mm (0 for the paper's region offsets)."""
        return np.array([r.bias_mm for r in self.references], dtype=np.float64)

    def parameters(self) -> ModelParameters:
        return ModelParameters(self.ref_xy(), self.bias(), self.scale)

    def _offsets(self, xy: F64 | None) -> F64:
        n = self.n_refs
        if xy is None:
            return np.zeros(n)
        q = np.asarray(xy, dtype=np.float64).reshape(2)
        if self.paper_ec is not None:
            return np.asarray(self.paper_ec.offsets_mm[self.paper_ec.region(q)], dtype=np.float64)
        if self.residual_field is not None:
            return self.residual_field.offsets_at(q)
        return np.zeros(n)

    def range_model(self, ref_index: int, true_distance_mm: float, xy: F64 | None = None) -> float:
        """Expected measured range (mm) to ``ref_index`` at true distance ``true_distance_mm``.

        ``(1 + s) d + b_i (+ field_i(xy) or the paper's region offset when xy is given)``.
        """
        off = float(self._offsets(xy)[ref_index])
        return (
            (1.0 + self.scale) * true_distance_mm + float(self.references[ref_index].bias_mm) + off
        )

    def correct_range(self, ref_index: int, measured_range_mm: float, xy: F64) -> float:
        """Corrected range (mm): ``(measured - b_i - offset_i(xy)) / (1 + s)``."""
        off = float(self._offsets(xy)[ref_index])
        b = float(self.references[ref_index].bias_mm)
        return (measured_range_mm - b - off) / (1.0 + self.scale)

    def correct_ranges(self, ranges_mm: F64, xy: F64) -> F64:
        """Vectorised :meth:`correct_range`: ``ranges_mm`` (n_refs,) (NaN passes through)."""
        r = np.asarray(ranges_mm, dtype=np.float64)
        return np.asarray(
            (r - self.bias() - self._offsets(xy)) / (1.0 + self.scale), dtype=np.float64
        )

    def position_offset(self, raw_xy: F64) -> F64:
        """(2,) the paper's position calibration for ``raw_xy``; zeros for other methods."""
        if self.paper_ec is None:
            return np.zeros(2)
        return self.paper_ec.position_offset(np.asarray(raw_xy, dtype=np.float64))

    def locate_static(self, mean_ranges_mm: F64, x0: F64 | None = None) -> F64:
        """(2,) fix from averaged raw ranges (n_refs,) (NaN = unseen) through this model."""
        r = np.asarray(mean_ranges_mm, dtype=np.float64)
        ok = np.isfinite(r)
        if int(np.sum(ok)) < 3:
            return np.full(2, np.nan)
        ref = self.ref_xy()
        if self.method == "paper":
            raw = linear_trilateration_or_nan(ref[ok], r[ok])
            corr = self.correct_ranges(r, raw)
            fix = linear_trilateration_or_nan(ref[ok], corr[ok])
            return np.asarray(fix - self.position_offset(fix), dtype=np.float64)
        xy = _trilaterate_gn(ref[ok], self.correct_ranges(r, np.zeros(2) if x0 is None else x0)[ok])
        for _ in range(3):  # the field depends (smoothly, weakly) on where we are
            if not np.all(np.isfinite(xy)):
                break
            xy = _trilaterate_gn(ref[ok], self.correct_ranges(r, xy)[ok], x0=xy)
        return xy

    def range_sigma_at(self, xy: F64) -> F64:
        """(m, n_refs) posterior 1-sigma (mm) of the model's predicted range at ``xy`` (m, 2)."""
        if self.covariance is None:
            raise CalibrationError("this calibration has no covariance (method is not 'joint')")
        q = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return _predicted_range_sigma(self.parameters(), self.covariance, q)

    # ---- documents ---------------------------------------------------------------------

    def to_document(self) -> dict[str, Any]:
        """A JSON-safe dict (no NaN/inf: those become None) with ``schema_version``."""
        return {
            "kind": DOCUMENT_KIND,
            "schema_version": SCHEMA_VERSION,
            "method": self.method,
            "site_name": self.site_name,
            "references": [
                {
                    "id": r.ref_id,
                    "surveyed_xy": _jl(r.surveyed_xy),
                    "xy": _jl(r.xy),
                    "xy_sigma_mm": _jl(r.xy_sigma_mm),
                    "bias_mm": _jf(r.bias_mm),
                    "bias_sigma_mm": _jf(r.bias_sigma_mm),
                    "facing_deg": _jf(r.facing_deg),
                    "facing_sigma_deg": _jf(r.facing_sigma_deg),
                    "facing_estimated": r.facing_estimated,
                    "residual_rms_mm": _jf(r.residual_rms_mm),
                    "samples_used": r.samples_used,
                }
                for r in self.references
            ],
            "scale": _jf(self.scale),
            "scale_sigma": _jf(self.scale_sigma),
            "points": [
                {
                    "id": p.point_id,
                    "xy": _jl(p.xy),
                    "n_observations": p.n_observations,
                    "n_revolutions": p.n_revolutions,
                    "duration_s": _jf(p.duration_s),
                    "sources": list(p.sources),
                    "error_before_mm": _jf(p.error_before_mm),
                    "error_after_mm": _jf(p.error_after_mm),
                }
                for p in self.points
            ],
            "walks": [
                {
                    "source": w.source,
                    "n_epochs": w.n_epochs,
                    "n_epochs_used": w.n_epochs_used,
                    "n_observations": w.n_observations,
                    "duration_s": _jf(w.duration_s),
                }
                for w in self.walks
            ],
            "warnings": list(self.warnings),
            "not_determined": list(self.not_determined),
            "covariance": None if self.covariance is None else _jl(self.covariance),
            "residual_field": None
            if self.residual_field is None
            else self.residual_field.to_document(),
            "paper_ec": None if self.paper_ec is None else self.paper_ec.to_document(),
            "range_sigma_rms_mm": _jf(self.range_sigma_rms_mm),
            "area_mm": _jl(self.area_mm),
            "solver": None
            if self.solver is None
            else {
                "iterations": self.solver.iterations,
                "phases": self.solver.phases,
                "converged": self.solver.converged,
                "final_cost": _jf(self.solver.final_cost),
                "cost_history": [_jf(c) for c in self.solver.cost_history],
            },
            "survey": None if self.survey is None else self.survey.to_document(),
        }

    @staticmethod
    def from_document(doc: object) -> Calibration:
        """Inverse of :meth:`to_document` for any parsed JSON value: a :class:`Calibration`
        or a :class:`CalibrationError` whose message names the field (``references[1].xy:
        ...``), never another exception. The documented limits
        (:mod:`lidar_ips.core.limits`) are checked before anything is built; every number is
        finite (``null`` where the document allows "not available") and within its range."""
        _check_limits(doc, "", 0)
        try:
            return _from_document(_obj(doc, "document"))
        except CalibrationError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            # Not reached by the checks above (a bug there); still ours.
            raise CalibrationError(f"malformed calibration document: {exc!r}") from exc

    # ---- fit to a site ------------------------------------------------------------------

    def reordered(self, ids: Sequence[str]) -> Calibration:
        """The same calibration with its references in the order ``ids`` (a permutation of
        its reference ids): covariance, residual field and paper offsets follow."""
        index = {r.ref_id: k for k, r in enumerate(self.references)}
        perm = [index[i] for i in ids]
        if perm == list(range(self.n_refs)):
            return self
        n = self.n_refs
        cov = self.covariance
        if cov is not None:
            idx = [q for j in perm for q in (2 * j, 2 * j + 1)] + [2 * n + j for j in perm]
            idx.append(3 * n)
            cov = cov[np.ix_(idx, idx)]
        rf = self.residual_field
        if rf is not None:
            rf = replace(
                rf,
                alpha=rf.alpha[:, perm],
                values_mm=rf.values_mm[:, perm],
                sigma_mm=rf.sigma_mm[:, perm],
                amplitude_mm=rf.amplitude_mm[perm],
            )
        pe = self.paper_ec
        if pe is not None:
            pe = replace(pe, offsets_mm=pe.offsets_mm[:, perm], ref_xy=pe.ref_xy[perm])
        return replace(
            self,
            references=tuple(self.references[j] for j in perm),
            covariance=cov,
            residual_field=rf,
            paper_ec=pe,
        )

    def for_site(self, site: Site) -> tuple[Calibration, list[str]]:
        """This calibration matched to ``site`` by reference id, and warnings.

        Refused (:class:`CalibrationMismatchError`, naming what differs): another site's
        name, reference ids that differ (missing or extra), a reference whose kind differs
        (a pole's calibration applied to a plate). Warned, naming the reference: a survey
        that changed since the calibration (a position moved by more than
        :data:`SURVEY_CHANGE_TOLERANCE_MM`, a size or facing changed), and a version 1
        document, which records no kinds or sizes to check. The engine and the gateway
        apply a calibration only through this.
        """
        if self.site_name != site.name:
            raise CalibrationMismatchError(
                f"the calibration was made for site {self.site_name!r}, not {site.name!r}"
            )
        mine = [r.ref_id for r in self.references]
        theirs = [r.id for r in site.reference_points]
        missing = [i for i in theirs if i not in set(mine)]
        extra = [i for i in mine if i not in set(theirs)]
        if missing or extra or len(mine) != len(theirs):
            parts = []
            if missing:
                parts.append(f"it has no reference {', '.join(map(repr, missing))}")
            if extra:
                parts.append(f"the site has no reference {', '.join(map(repr, extra))}")
            if not parts:
                parts.append("it lists a reference id twice")
            raise CalibrationMismatchError(
                f"the calibration does not fit site {site.name!r}: {'; '.join(parts)}"
            )
        cal = self.reordered(theirs)
        warnings: list[str] = []
        now = Survey.of(site)
        if cal.survey is None:
            warnings.append(
                "the calibration document (schema_version 1) records no survey: reference "
                "kinds and sizes cannot be checked against the site (recalibrate to record "
                "them)"
            )
            then_xy = {r.ref_id: r.surveyed_xy for r in cal.references}
            for r in now.references:
                _moved(warnings, r.id, then_xy[r.id], (r.x, r.y))
            return cal, warnings
        if cal.survey.fingerprint == now.fingerprint:
            return cal, warnings
        then = {r.id: r for r in cal.survey.references}
        for r in now.references:
            old = then.get(r.id)
            if old is None:
                raise CalibrationMismatchError(
                    f"the calibration's survey has no reference {r.id!r}"
                )
            if old.kind != r.kind:
                raise CalibrationMismatchError(
                    f"reference {r.id!r} is a {r.kind} in site {site.name!r}, but the "
                    f"calibration was made with it as a {old.kind}"
                )
            _moved(warnings, r.id, (old.x, old.y), (r.x, r.y))
            if abs(old.size_mm - r.size_mm) > SURVEY_CHANGE_TOLERANCE_MM:
                what = "width" if r.kind == "plate" else "radius"
                warnings.append(
                    f"reference {r.id}: its {what} changed since the calibration "
                    f"({old.size_mm:g} -> {r.size_mm:g} mm)"
                )
            if (old.facing_deg is None) != (r.facing_deg is None) or (
                old.facing_deg is not None
                and r.facing_deg is not None
                and abs(_wrap_deg(old.facing_deg - r.facing_deg)) > 0.1
            ):
                warnings.append(
                    f"reference {r.id}: its surveyed facing changed since the calibration "
                    f"({old.facing_deg} -> {r.facing_deg} deg)"
                )
        return cal, warnings


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _moved(
    warnings: list[str], ref_id: str, then: tuple[float, float], now: tuple[float, float]
) -> None:
    d = math.hypot(now[0] - then[0], now[1] - then[1])
    if not d <= SURVEY_CHANGE_TOLERANCE_MM:
        warnings.append(
            f"reference {ref_id} moved {d:.1f} mm since the calibration (surveyed at "
            f"({then[0]:g}, {then[1]:g}) then, ({now[0]:g}, {now[1]:g}) now): its "
            "calibration no longer describes it; recalibrate"
        )


# ---- reading documents ------------------------------------------------------------------

_TOP_FIELDS = frozenset(
    {
        "kind", "schema_version", "method", "site_name", "references", "scale", "scale_sigma",
        "points", "walks", "warnings", "not_determined", "covariance", "residual_field",
        "paper_ec", "range_sigma_rms_mm", "area_mm", "solver", "survey",
    }
)  # fmt: skip


def _check_limits(value: object, path: str, depth: int) -> None:
    """The size limits over the whole parsed document, before anything is built: nesting,
    list lengths (the covariance's by the reference limit), string lengths."""
    where = path or "document"
    if depth > limits.MAX_CALIBRATION_DEPTH:
        raise CalibrationError(
            f"{where}: nested deeper than {limits.MAX_CALIBRATION_DEPTH} (documented limit)"
        )
    if isinstance(value, str):
        if len(value) > limits.MAX_CALIBRATION_STRING_LENGTH:
            raise CalibrationError(
                f"{where}: a string of {len(value)} characters (at most "
                f"{limits.MAX_CALIBRATION_STRING_LENGTH}, documented limit)"
            )
    elif isinstance(value, list | tuple):
        most = limits.MAX_CALIBRATION_ITEMS
        if path.startswith("covariance"):
            most = 3 * limits.MAX_REFERENCE_POINTS + 1
        elif path == "references" or path.endswith("amplitude_mm") or path.endswith("ref_xy"):
            most = limits.MAX_REFERENCE_POINTS
        if len(value) > most:
            raise CalibrationError(
                f"{where}: {len(value)} items (at most {most}, documented limit)"
            )
        for k, item in enumerate(value):
            _check_limits(item, f"{path}[{k}]", depth + 1)
    elif isinstance(value, Mapping):
        if len(value) > 64:
            raise CalibrationError(f"{where}: {len(value)} fields (at most 64)")
        for key, item in value.items():
            if not isinstance(key, str):
                raise CalibrationError(f"{where}: keys must be strings, got {key!r}")
            _check_limits(item, f"{path}.{key}" if path else key, depth + 1)


def _jtype(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int | float):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, Mapping):
        return "object"
    if isinstance(v, list | tuple):
        return "array"
    return type(v).__name__


def _obj(v: object, path: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise CalibrationError(f"{path}: expected an object, got {_jtype(v)}")
    return v


def _field(doc: Mapping[str, Any], key: str, path: str) -> Any:
    if key not in doc:
        raise CalibrationError(f"{_p(path, key)}: required field missing")
    return doc[key]


def _p(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path and path != "document" else key


def _num(
    v: object,
    path: str,
    *,
    lo: float = -math.inf,
    hi: float = math.inf,
    null: bool = False,
    lo_open: bool = False,
) -> float:
    """A finite number in [lo, hi] (``(lo, hi]`` with ``lo_open``); None -> NaN if ``null``."""
    if v is None and null:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise CalibrationError(f"{path}: expected a number, got {_jtype(v)}")
    try:
        f = float(v)
    except OverflowError:
        raise CalibrationError(f"{path}: number too large: {v}") from None
    if not math.isfinite(f):
        raise CalibrationError(f"{path}: must be a finite number, got {f}")
    if f < lo or f > hi or (lo_open and f == lo):
        left = "(" if lo_open else "["
        raise CalibrationError(f"{path}: must be within {left}{lo:g}, {hi:g}], got {f:g}")
    return f


def _int(v: object, path: str, *, hi: int = 10**12) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
        raise CalibrationError(f"{path}: expected an integer in [0, {hi}], got {v!r}")
    return v


def _bool(v: object, path: str) -> bool:
    if not isinstance(v, bool):
        raise CalibrationError(f"{path}: expected true or false, got {_jtype(v)}")
    return v


def _str(v: object, path: str) -> str:
    if not isinstance(v, str):
        raise CalibrationError(f"{path}: expected a string, got {_jtype(v)}")
    return v


def _list(v: object, path: str) -> list[Any]:
    if not isinstance(v, list | tuple):
        raise CalibrationError(f"{path}: expected an array, got {_jtype(v)}")
    return list(v)


_C = limits.MAX_COORDINATE_MM
_B = limits.MAX_ABS_BIAS_MM


def _xy(v: object, path: str, *, null: bool = False, lo: float = -_C) -> tuple[float, float]:
    items = _list(v, path)
    if len(items) != 2:
        raise CalibrationError(f"{path}: expected [x, y], got {len(items)} item(s)")
    return (
        _num(items[0], f"{path}[0]", lo=lo, hi=_C, null=null),
        _num(items[1], f"{path}[1]", lo=lo, hi=_C, null=null),
    )


def _matrix(
    v: object, path: str, shape: tuple[int, int], *, lo: float, hi: float, null: bool = False
) -> F64:
    rows = _list(v, path)
    if len(rows) != shape[0]:
        raise CalibrationError(f"{path}: expected {shape[0]} rows, got {len(rows)}")
    out = np.empty(shape)
    for i, row in enumerate(rows):
        items = _list(row, f"{path}[{i}]")
        if len(items) != shape[1]:
            raise CalibrationError(f"{path}[{i}]: expected {shape[1]} items, got {len(items)}")
        for j, x in enumerate(items):
            out[i, j] = _num(x, f"{path}[{i}][{j}]", lo=lo, hi=hi, null=null)
    return out


def _vector(v: object, path: str, n: int, *, lo: float, hi: float) -> F64:
    items = _list(v, path)
    if len(items) != n:
        raise CalibrationError(f"{path}: expected {n} items, got {len(items)}")
    return np.array([_num(x, f"{path}[{k}]", lo=lo, hi=hi) for k, x in enumerate(items)])


def _opt(doc: Mapping[str, Any], key: str) -> Any:
    return doc.get(key)


def _from_document(doc: Mapping[str, Any]) -> Calibration:
    unknown = sorted(k for k in doc if k not in _TOP_FIELDS)
    if unknown:
        raise CalibrationError(f"{unknown[0]}: unknown field")
    if doc.get("kind") != DOCUMENT_KIND:
        raise CalibrationError(
            f"kind: not a calibration document (expected {DOCUMENT_KIND!r}, got "
            f"{_short_repr(doc.get('kind'))})"
        )
    version = doc.get("schema_version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise CalibrationError(
            f"schema_version: {_short_repr(version)} is not supported (this lidar-ips reads "
            f"{', '.join(map(str, READABLE_VERSIONS))})"
        )
    method = _field(doc, "method", "")
    if method not in ("paper", "joint", "none"):
        raise CalibrationError(f"method: must be paper, joint or none, got {_short_repr(method)}")
    site_name = _str(_field(doc, "site_name", ""), "site_name")
    refs_raw = _list(_field(doc, "references", ""), "references")
    if not refs_raw:
        raise CalibrationError("references: must not be empty")
    refs: list[ReferenceCalibration] = []
    seen: set[str] = set()
    for k, raw in enumerate(refs_raw):
        path = f"references[{k}]"
        r = _obj(raw, path)
        ident = _str(_field(r, "id", path), f"{path}.id")
        if ident in seen:
            raise CalibrationError(f"{path}.id: duplicate id {ident!r}")
        seen.add(ident)
        sig = r.get("xy_sigma_mm")
        refs.append(
            ReferenceCalibration(
                ref_id=ident,
                surveyed_xy=_xy(_field(r, "surveyed_xy", path), f"{path}.surveyed_xy"),
                xy=_xy(_field(r, "xy", path), f"{path}.xy"),
                xy_sigma_mm=None if sig is None else _xy(sig, f"{path}.xy_sigma_mm", lo=0.0),
                bias_mm=_num(_field(r, "bias_mm", path), f"{path}.bias_mm", lo=-_B, hi=_B),
                bias_sigma_mm=_nn(
                    _num(r.get("bias_sigma_mm"), f"{path}.bias_sigma_mm", lo=0, hi=_B, null=True)
                ),
                facing_deg=_nn(
                    _num(
                        r.get("facing_deg"),
                        f"{path}.facing_deg",
                        lo=-limits.MAX_ANGLE_DEG,
                        hi=limits.MAX_ANGLE_DEG,
                        null=True,
                    )
                ),
                facing_estimated=_bool(
                    r.get("facing_estimated", False), f"{path}.facing_estimated"
                ),
                residual_rms_mm=_nn(
                    _num(
                        r.get("residual_rms_mm"), f"{path}.residual_rms_mm", lo=0, hi=_B, null=True
                    )
                ),
                samples_used=_int(r.get("samples_used", 0), f"{path}.samples_used"),
                facing_sigma_deg=_nn(
                    _num(
                        r.get("facing_sigma_deg"),
                        f"{path}.facing_sigma_deg",
                        lo=0,
                        hi=360,
                        null=True,
                    )
                ),
            )
        )
    n = len(refs)
    scale = _num(
        _field(doc, "scale", ""), "scale", lo=-limits.MAX_ABS_SCALE, hi=limits.MAX_ABS_SCALE
    )
    scale_sigma = _nn(_num(doc.get("scale_sigma"), "scale_sigma", lo=0, hi=1, null=True))
    points = []
    for k, raw in enumerate(_list(doc.get("points", []), "points")):
        path = f"points[{k}]"
        q = _obj(raw, path)
        points.append(
            PointReport(
                point_id=_str(_field(q, "id", path), f"{path}.id"),
                xy=_xy(_field(q, "xy", path), f"{path}.xy"),
                n_observations=_int(_field(q, "n_observations", path), f"{path}.n_observations"),
                n_revolutions=_int(_field(q, "n_revolutions", path), f"{path}.n_revolutions"),
                duration_s=_num(q.get("duration_s"), f"{path}.duration_s", lo=0, null=True),
                sources=tuple(
                    _str(x, f"{path}.sources[{j}]")
                    for j, x in enumerate(_list(q.get("sources", []), f"{path}.sources"))
                ),
                error_before_mm=_num(
                    q.get("error_before_mm"), f"{path}.error_before_mm", lo=0, null=True
                ),
                error_after_mm=_num(
                    q.get("error_after_mm"), f"{path}.error_after_mm", lo=0, null=True
                ),
            )
        )
    walks = []
    for k, raw in enumerate(_list(doc.get("walks", []), "walks")):
        path = f"walks[{k}]"
        w = _obj(raw, path)
        walks.append(
            WalkReport(
                source=_str(w.get("source", ""), f"{path}.source"),
                n_epochs=_int(_field(w, "n_epochs", path), f"{path}.n_epochs"),
                n_epochs_used=_int(_field(w, "n_epochs_used", path), f"{path}.n_epochs_used"),
                n_observations=_int(_field(w, "n_observations", path), f"{path}.n_observations"),
                duration_s=_num(w.get("duration_s"), f"{path}.duration_s", lo=0, null=True),
            )
        )
    strings = {
        key: tuple(_str(x, f"{key}[{j}]") for j, x in enumerate(_list(doc.get(key, []), key)))
        for key in ("warnings", "not_determined")
    }
    cov_raw = doc.get("covariance")
    m = 3 * n + 1
    cov = None if cov_raw is None else _matrix(cov_raw, "covariance", (m, m), lo=-1e12, hi=1e12)
    rf_raw = doc.get("residual_field")
    rf = None if rf_raw is None else _read_residual_field(_obj(rf_raw, "residual_field"), n)
    pe_raw = doc.get("paper_ec")
    pe = None if pe_raw is None else _read_paper_ec(_obj(pe_raw, "paper_ec"), n)
    if method == "paper" and pe is None:
        raise CalibrationError("paper_ec: required for method 'paper'")
    area_raw = doc.get("area_mm")
    area = None
    if area_raw is not None:
        a = _vector(area_raw, "area_mm", 4, lo=-_C, hi=_C)
        area = (float(a[0]), float(a[1]), float(a[2]), float(a[3]))
    sv = doc.get("solver")
    solver = None
    if sv is not None:
        so = _obj(sv, "solver")
        solver = SolverReport(
            iterations=_int(_field(so, "iterations", "solver"), "solver.iterations"),
            phases=_int(_field(so, "phases", "solver"), "solver.phases"),
            converged=_bool(_field(so, "converged", "solver"), "solver.converged"),
            final_cost=_num(so.get("final_cost"), "solver.final_cost", null=True),
            cost_history=tuple(
                _num(c, f"solver.cost_history[{j}]", null=True)
                for j, c in enumerate(_list(so.get("cost_history", []), "solver.cost_history"))
            ),
        )
    survey = None
    if version >= 2:
        survey = _read_survey(_obj(_field(doc, "survey", ""), "survey"), [r.ref_id for r in refs])
        if survey.site_name != site_name:
            raise CalibrationError(
                f"survey.site_name: {survey.site_name!r} is not the document's site_name "
                f"{site_name!r}"
            )
    range_rms = _nn(
        _num(doc.get("range_sigma_rms_mm"), "range_sigma_rms_mm", lo=0, hi=_B, null=True)
    )
    return Calibration(
        method=method,
        site_name=site_name,
        references=tuple(refs),
        scale=scale,
        scale_sigma=scale_sigma,
        points=tuple(points),
        walks=tuple(walks),
        warnings=strings["warnings"],
        not_determined=strings["not_determined"],
        covariance=cov,
        residual_field=rf,
        paper_ec=pe,
        range_sigma_rms_mm=range_rms,
        area_mm=area,
        solver=solver,
        survey=survey,
    )


def _nn(f: float) -> float | None:
    """NaN (a ``null`` read by :func:`_num`) -> None."""
    return None if math.isnan(f) else f


def _short_repr(v: object) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _read_residual_field(d: Mapping[str, Any], n: int) -> ResidualField:
    path = "residual_field"
    centres_raw = _list(_field(d, "centres_xy", path), f"{path}.centres_xy")
    k = len(centres_raw)
    return ResidualField(
        centres_xy=_matrix(centres_raw, f"{path}.centres_xy", (k, 2), lo=-_C, hi=_C),
        alpha=_matrix(_field(d, "alpha", path), f"{path}.alpha", (k, n), lo=-1e12, hi=1e12),
        values_mm=_matrix(
            _field(d, "values_mm", path), f"{path}.values_mm", (k, n), lo=-_B, hi=_B, null=True
        ),
        sigma_mm=_matrix(
            _field(d, "sigma_mm", path), f"{path}.sigma_mm", (k, n), lo=0, hi=_B, null=True
        ),
        length_scale_mm=_num(
            _field(d, "length_scale_mm", path),
            f"{path}.length_scale_mm",
            lo=0.0,
            lo_open=True,
            hi=limits.MAX_LENGTH_SCALE_MM,
        ),
        amplitude_mm=_vector(
            _field(d, "amplitude_mm", path), f"{path}.amplitude_mm", n, lo=0, hi=_B
        ),
    )


def _read_paper_ec(d: Mapping[str, Any], n: int) -> PaperEC:
    path = "paper_ec"
    ids_raw = _list(_field(d, "point_ids", path), f"{path}.point_ids")
    k = len(ids_raw)
    if k == 0:
        raise CalibrationError(f"{path}.point_ids: must not be empty")
    return PaperEC(
        point_ids=tuple(_str(x, f"{path}.point_ids[{j}]") for j, x in enumerate(ids_raw)),
        point_xy=_matrix(_field(d, "point_xy", path), f"{path}.point_xy", (k, 2), lo=-_C, hi=_C),
        offsets_mm=_matrix(
            _field(d, "offsets_mm", path), f"{path}.offsets_mm", (k, n), lo=-_B, hi=_B
        ),
        position_offsets_mm=_matrix(
            _field(d, "position_offsets_mm", path),
            f"{path}.position_offsets_mm",
            (k, 2),
            lo=-_B,
            hi=_B,
        ),
        ref_xy=_matrix(_field(d, "ref_xy", path), f"{path}.ref_xy", (n, 2), lo=-_C, hi=_C),
        warnings=tuple(
            _str(x, f"{path}.warnings[{j}]")
            for j, x in enumerate(_list(d.get("warnings", []), f"{path}.warnings"))
        ),
    )


def _read_survey(d: Mapping[str, Any], ids: Sequence[str]) -> Survey:
    refs = []
    for k, raw in enumerate(_list(_field(d, "references", "survey"), "survey.references")):
        path = f"survey.references[{k}]"
        r = _obj(raw, path)
        kind = _field(r, "kind", path)
        if kind not in ("plate", "pole"):
            raise CalibrationError(f"{path}.kind: must be plate or pole, got {_short_repr(kind)}")
        facing = r.get("facing_deg")
        refs.append(
            SurveyedReference(
                id=_str(_field(r, "id", path), f"{path}.id"),
                kind=kind,
                x=_num(_field(r, "x", path), f"{path}.x", lo=-_C, hi=_C),
                y=_num(_field(r, "y", path), f"{path}.y", lo=-_C, hi=_C),
                facing_deg=None
                if facing is None
                else _num(
                    facing, f"{path}.facing_deg", lo=-limits.MAX_ANGLE_DEG, hi=limits.MAX_ANGLE_DEG
                ),
                size_mm=_num(_field(r, "size_mm", path), f"{path}.size_mm", lo=0, hi=_C),
            )
        )
    survey = Survey(_str(_field(d, "site_name", "survey"), "survey.site_name"), tuple(refs))
    if sorted(r.id for r in refs) != sorted(ids):
        raise CalibrationError("survey.references: ids differ from the document's references")
    fp = _field(d, "fingerprint", "survey")
    if fp != survey.fingerprint:
        raise CalibrationError(
            "survey.fingerprint: does not match the survey's references (the document was "
            "edited or damaged)"
        )
    return survey


# ---- JSON helpers -----------------------------------------------------------------------


def _jf(v: float | None) -> float | None:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _jl(v: Any) -> Any:
    """Nested lists of floats (NaN -> None) from an array, tuple or None."""
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        return _jf(float(a))
    return [_jl(x) for x in a]


def _req(doc: Mapping[str, Any], key: str) -> Any:
    if key not in doc:
        raise CalibrationError(f"calibration document lacks {key!r}")
    return doc[key]


def _fo(v: Any) -> float | None:
    return None if v is None else float(v)


def _fnan(v: Any) -> float:
    return math.nan if v is None else float(v)


def _pair(v: Any) -> tuple[float, float]:
    if len(v) != 2:
        raise CalibrationError(f"expected an (x, y) pair, got {v!r}")
    return (_fnan(v[0]), _fnan(v[1]))


def _nan_lists(v: Any) -> Any:
    if isinstance(v, list | tuple):
        return [_nan_lists(x) for x in v]
    return _fnan(v)


def _arr(v: Any, shape: tuple[int, ...] | None = None) -> F64:
    """Array from nested lists (None -> NaN), optionally reshaped."""
    a = np.array(_nan_lists(v), dtype=np.float64)
    if shape is not None:
        a = a.reshape(shape)
    return a


# --------------------------------------------------------------------------------------------
# The joint problem
# --------------------------------------------------------------------------------------------


@dataclass
class _Data:
    """Stacked observations and pose blocks of the joint problem (module docstring).

    Observation j sees the pose ``(1 - lam_j) X[ka_j] + lam_j X[kb_j]`` with ``kb = ka + 1``
    inside a walk (linear interpolation in time between the epochs' poses; extrapolation at a
    walk's ends) and ``ka = kb``, ``lam = 0`` on a calibration point. Blocks of one walk are
    consecutive and in time order, so the pose part of the normal matrix is block tridiagonal.
    """

    n_refs: int
    ka: I64  # (M,)
    kb: I64  # (M,)
    lam: F64  # (M,)
    ref: I64  # (M,)
    t: F64  # (M,) s
    r: F64  # (M,) measured range, mm
    sigma: F64  # (M,) mm
    block_t: F64  # (B,) the time each pose holds at
    prior_xy: F64  # (B, 2) pose prior mean (0 where none)
    prior_inv_var: F64  # (B,) 1/sigma^2 of the pose prior (0 on walk epochs)
    chain: I64  # (B,) walk number, -1 for calibration points

    @property
    def n_blocks(self) -> int:
        return int(self.block_t.shape[0])

    @property
    def n_params(self) -> int:
        return 3 * self.n_refs + 1


_Block = tuple[Sequence[RangeObservation], F64 | None, float, int]
"""(observations, pose prior mean or None, prior sigma, chain: -1 point, >= 0 walk)."""


def _stack(blocks: Sequence[_Block], n_refs: int, max_gap_s: float) -> _Data:
    """Stack blocks; walk epochs must come in time order, grouped by chain."""
    ref, tt, rr, sg, own = [], [], [], [], []
    bt, pxy, piv, chain = [], [], [], []
    for k, (obs, prior, psig, ch) in enumerate(blocks):
        t = [o.t_s for o in obs]
        bt.append(float(np.mean(t)) if t else 0.0)
        pxy.append(np.zeros(2) if prior is None else np.asarray(prior, dtype=np.float64))
        piv.append(0.0 if prior is None else 1.0 / psig**2)
        chain.append(ch)
        for o in obs:
            ref.append(o.ref_index)
            tt.append(o.t_s)
            rr.append(o.range_mm)
            sg.append(o.sigma_mm)
            own.append(k)
    block_t = np.array(bt, dtype=np.float64)
    ch_arr = np.array(chain, dtype=np.int64)
    own_a = np.array(own, dtype=np.int64)
    t_a = np.array(tt, dtype=np.float64)
    B = block_t.shape[0]
    # neighbour in the same walk, within max_gap_s (else the pose is held constant)
    same_next = np.zeros(B, dtype=bool)
    if B > 1:
        same_next[:-1] = (ch_arr[:-1] == ch_arr[1:]) & (ch_arr[:-1] >= 0)
        same_next[:-1] &= np.abs(block_t[1:] - block_t[:-1]) <= max_gap_s
        same_next[:-1] &= block_t[1:] > block_t[:-1]
    has_next = same_next
    has_prev = np.zeros(B, dtype=bool)
    has_prev[1:] = same_next[:-1]
    ka = own_a.copy()
    lam = np.zeros(own_a.shape[0])
    if own_a.size:
        dt = t_a - block_t[own_a]
        use_prev = ((dt < 0.0) & has_prev[own_a]) | (
            (dt >= 0.0) & ~has_next[own_a] & has_prev[own_a]
        )
        use_next = ~use_prev & (has_next[own_a])
        ka = np.where(use_prev, own_a - 1, own_a)
        kb = np.where(use_prev | use_next, ka + 1, ka)
        span = np.where(kb > ka, block_t[np.minimum(kb, B - 1)] - block_t[ka], 1.0)
        lam = np.where(kb > ka, (t_a - block_t[ka]) / span, 0.0)
    else:
        kb = ka.copy()
    return _Data(
        n_refs=n_refs,
        ka=ka.astype(np.int64),
        kb=kb.astype(np.int64),
        lam=lam.astype(np.float64),
        ref=np.array(ref, dtype=np.int64),
        t=t_a,
        r=np.array(rr, dtype=np.float64),
        sigma=np.array(sg, dtype=np.float64),
        block_t=block_t,
        prior_xy=np.array(pxy, dtype=np.float64).reshape(-1, 2),
        prior_inv_var=np.array(piv, dtype=np.float64),
        chain=ch_arr,
    )


@dataclass(frozen=True)
class _Prior:
    mean: F64  # (P,)
    sigma: F64  # (P,)
    free: B8  # (P,)


def _predict(d: _Data, theta: F64, X: F64) -> tuple[F64, F64, F64]:
    """Predicted ranges h (M,), distances (M,), unit vectors u (M, 2) from reference to pose."""
    n = d.n_refs
    p = theta[: 2 * n].reshape(n, 2)
    b = theta[2 * n : 3 * n]
    s = theta[3 * n]
    xj = (1.0 - d.lam)[:, None] * X[d.ka] + d.lam[:, None] * X[d.kb]
    diff = xj - p[d.ref]
    dist = np.maximum(np.hypot(diff[:, 0], diff[:, 1]), 1e-9)
    u = diff / dist[:, None]
    h = (1.0 + s) * dist + b[d.ref]
    return h, dist, u


def _cost(d: _Data, pr: _Prior, theta: F64, X: F64, *, k: float) -> tuple[float, F64]:
    """Robust MAP cost: sum Huber(z_j) + pose priors/2 + parameter priors/2; IRLS weights."""
    h, _, _ = _predict(d, theta, X)
    z = (d.r - h) / d.sigma
    c = _huber_cost(z, k)
    c += 0.5 * float(np.sum(d.prior_inv_var * np.sum((X - d.prior_xy) ** 2, axis=1)))
    zt = ((theta - pr.mean) / pr.sigma)[pr.free]
    c += 0.5 * float(zt @ zt)
    return c, _huber_weights(z, k)


@dataclass
class _Normal:
    """Information form: pose blocks D (B,2,2), couplings E (B,2,2) (E[k] joins k and k+1),
    pose-parameter blocks F (B,2,P), gradients gx (B,2), parameter block Ht (P,P), gt (P,)."""

    D: F64
    E: F64
    F: F64
    gx: F64
    Ht: F64
    gt: F64


def _normal_equations(
    d: _Data, pr: _Prior, theta: F64, X: F64, w: F64, *, with_priors: bool = True
) -> _Normal:
    """Gauss-Newton ``J^T C J`` and ``J^T C e`` with ``C = diag(w_j / sigma_j^2)``.

    Jacobians of ``h = (1+s)|x - p| + b``: dh/dx = (1+s) u^T, dh/dp = -(1+s) u^T, dh/db = 1,
    dh/ds = |x - p|; dx/dX_ka = (1 - lam) I, dx/dX_kb = lam I. Fixed parameters get an
    identity row and a zero gradient, so their step is exactly 0.
    """
    n, P, B, M = d.n_refs, d.n_params, d.n_blocks, d.r.shape[0]
    h, dist, u = _predict(d, theta, X)
    s = theta[3 * n]
    e = d.r - h
    c = w / d.sigma**2
    Jx = (1.0 + s) * u
    Jt = np.zeros((M, P))
    rows = np.arange(M)
    Jt[rows, 2 * d.ref] = -(1.0 + s) * u[:, 0]
    Jt[rows, 2 * d.ref + 1] = -(1.0 + s) * u[:, 1]
    Jt[rows, 2 * n + d.ref] = 1.0
    Jt[:, 3 * n] = dist
    Jt[:, ~pr.free] = 0.0
    wa = 1.0 - d.lam
    wb = d.lam
    JJ = c[:, None, None] * Jx[:, :, None] * Jx[:, None, :]
    JT = c[:, None, None] * Jx[:, :, None] * Jt[:, None, :]
    Je = (c * e)[:, None] * Jx
    D = np.zeros((B, 2, 2))
    E = np.zeros((B, 2, 2))
    F = np.zeros((B, 2, P))
    gx = np.zeros((B, 2))
    two = d.kb > d.ka
    np.add.at(D, d.ka, (wa**2)[:, None, None] * JJ)
    np.add.at(D, d.kb[two], (wb[two] ** 2)[:, None, None] * JJ[two])
    np.add.at(E, d.ka[two], (wa[two] * wb[two])[:, None, None] * JJ[two])
    np.add.at(F, d.ka, wa[:, None, None] * JT)
    np.add.at(F, d.kb[two], wb[two][:, None, None] * JT[two])
    np.add.at(gx, d.ka, wa[:, None] * Je)
    np.add.at(gx, d.kb[two], wb[two][:, None] * Je[two])
    Ht = Jt.T @ (c[:, None] * Jt)
    gt = Jt.T @ (c * e)
    if with_priors:
        D[:, 0, 0] += d.prior_inv_var
        D[:, 1, 1] += d.prior_inv_var
        gx += d.prior_inv_var[:, None] * (d.prior_xy - X)
        iv = np.where(pr.free, 1.0 / pr.sigma**2, 0.0)
        Ht[np.diag_indices(P)] += iv
        gt += iv * (pr.mean - theta)
    fixed = ~pr.free
    Ht[fixed, :] = 0.0
    Ht[:, fixed] = 0.0
    Ht[fixed, fixed] = 1.0
    gt[fixed] = 0.0
    return _Normal(D, E, F, gx, Ht, gt)


def _tridiag_solve(D: F64, E: F64, R: F64, coupled: B8) -> F64:
    """Solve the block-tridiagonal SPD system ``T Y = R`` (block Thomas algorithm).

    ``T`` has diagonal blocks D (B,2,2), upper blocks E[k] = T[k, k+1] and lower E[k]^T;
    ``coupled[k]`` says whether E[k] can be non-zero. R: (B, 2, q). Uncoupled blocks (the
    calibration points) are solved in one vectorised call; only walks run the recursion.
    """
    B = D.shape[0]
    Y = np.zeros_like(R)
    in_chain = coupled.copy()
    in_chain[1:] |= coupled[:-1]
    lone = ~in_chain
    if np.any(lone):
        Y[lone] = np.linalg.solve(D[lone], R[lone])
    k = 0
    while k < B:
        if not in_chain[k]:
            k += 1
            continue
        start = k
        while k < B - 1 and coupled[k]:
            k += 1
        stop = k + 1  # blocks start..stop-1 form one chain
        Dp = np.empty((stop - start, 2, 2))
        Rp = np.empty((stop - start, *R.shape[1:]))
        Dp[0] = D[start]
        Rp[0] = R[start]
        for j in range(1, stop - start):
            Ek = E[start + j - 1]
            G = np.linalg.solve(Dp[j - 1], Ek)  # D'^-1 E
            Dp[j] = D[start + j] - Ek.T @ G
            Rp[j] = R[start + j] - G.T @ Rp[j - 1]
        Y[stop - 1] = np.linalg.solve(Dp[-1], Rp[-1])
        for j in range(stop - start - 2, -1, -1):
            Y[start + j] = np.linalg.solve(Dp[j], Rp[j] - E[start + j] @ Y[start + j + 1])
        k = stop
    return Y


def _coupled(d: _Data) -> B8:
    c = np.zeros(d.n_blocks, dtype=bool)
    two = d.kb > d.ka
    c[d.ka[two]] = True
    return c


def _schur(ne: _Normal, coupled: B8, lam: float = 0.0) -> tuple[F64, F64, F64]:
    """Eliminate the poses: ``S = Ht - F^T T^-1 F``, ``rhs = gt - F^T T^-1 gx`` (Schur).

    Returns (S, rhs, Y) with ``Y = T^-1 [F | gx]`` (B, 2, P+1) for the back-substitution.
    ``lam``: Marquardt damping, diagonal entries scaled by (1 + lam).
    """
    D = ne.D.copy()
    Ht = ne.Ht.copy()
    if lam > 0.0:
        D[:, 0, 0] *= 1.0 + lam
        D[:, 1, 1] *= 1.0 + lam
        Ht[np.diag_indices(Ht.shape[0])] *= 1.0 + lam
    R = np.concatenate([ne.F, ne.gx[:, :, None]], axis=2)
    Y = _tridiag_solve(D, ne.E, R, coupled)
    P = ne.F.shape[2]
    S = Ht - np.einsum("bkp,bkq->pq", ne.F, Y[:, :, :P])
    rhs = ne.gt - np.einsum("bkp,bk->p", ne.F, Y[:, :, P])
    return 0.5 * (S + S.T), rhs, Y


def _solve_step(ne: _Normal, coupled: B8, lam: float) -> tuple[F64, F64]:
    S, rhs, Y = _schur(ne, coupled, lam)
    dtheta = _solve_spd(S, rhs)
    P = ne.F.shape[2]
    dX = Y[:, :, P] - np.einsum("bkp,p->bk", Y[:, :, :P], dtheta)  # T^-1 (gx - F dtheta)
    return dtheta, dX


@dataclass
class _LMResult:
    theta: F64
    X: F64
    weights: F64
    cost: float
    history: list[float]
    iterations: int
    converged: bool


def _levenberg_marquardt(
    d: _Data, pr: _Prior, theta0: F64, X0: F64, *, k: float, max_iter: int
) -> _LMResult:
    """Robust LM (IRLS weights inside); a step is kept only if the robust cost does not rise."""
    theta, X = theta0.copy(), X0.copy()
    coupled = _coupled(d)
    cost, w = _cost(d, pr, theta, X, k=k)
    history = [cost]
    lam = 1e-4
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported
        ne = _normal_equations(d, pr, theta, X, w)
        accepted = False
        c_new, w_new = cost, w
        dtheta = np.zeros_like(theta)
        dX = np.zeros_like(X)
        while lam < 1e10:
            dtheta, dX = _solve_step(ne, coupled, lam)
            if np.all(np.isfinite(dtheta)) and np.all(np.isfinite(dX)):
                c_new, w_new = _cost(d, pr, theta + dtheta, X + dX, k=k)
                if c_new <= cost:
                    accepted = True
                    break
            lam *= 10.0
        if not accepted:
            converged = True  # no descent left at machine precision
            break
        step = max(
            float(np.max(np.abs(dX))) if dX.size else 0.0,
            float(np.max(np.abs(dtheta[: 3 * d.n_refs]))),
        )
        decrease = cost - c_new
        theta, X, cost, w = theta + dtheta, X + dX, c_new, w_new
        history.append(cost)
        lam = max(lam / 10.0, 1e-9)
        if step < 1e-9 or decrease <= 1e-15 * (1.0 + cost):
            converged = True
            break
    return _LMResult(theta, X, w, cost, history, it, converged)


def _predicted_range_sigma(params: ModelParameters, cov: F64, xy: F64) -> F64:
    """(m, n_refs) 1-sigma of ``(1+s)|x-p_i| + b_i`` at ``xy`` (m, 2) given the covariance."""
    n = params.n_refs
    P = 3 * n + 1
    diff = xy[:, None, :] - params.ref_xy[None, :, :]  # (m, n, 2)
    dist = np.hypot(diff[..., 0], diff[..., 1])
    u = diff / dist[..., None]
    out = np.zeros(dist.shape)
    for i in range(n):
        J = np.zeros((xy.shape[0], P))
        J[:, 2 * i : 2 * i + 2] = -(1.0 + params.scale) * u[:, i, :]
        J[:, 2 * n + i] = 1.0
        J[:, 3 * n] = dist[:, i]
        out[:, i] = np.sqrt(np.maximum(np.einsum("mp,pq,mq->m", J, cov, J), 0.0))
    return out


# --------------------------------------------------------------------------------------------
# Incremental (information form) vs batch: the linearised problem
# --------------------------------------------------------------------------------------------


def _prior_from_options(site: Site, options: JointOptions) -> _Prior:
    n = len(site.reference_points)
    mean = ModelParameters.survey(site).to_vector()
    sigma = np.concatenate(
        [
            np.full(2 * n, options.survey_sigma_mm),
            np.full(n, options.bias_sigma_mm),
            [options.scale_sigma],
        ]
    )
    free = np.ones(3 * n + 1, dtype=bool)
    free[3 * n] = options.estimate_scale
    return _Prior(mean, sigma, free)


def _walk_blocks(walk: WalkCapture, chain: int) -> list[_Block]:
    eps = sorted(walk.epochs, key=lambda e: float(np.mean([o.t_s for o in e.observations])))
    return [(ep.observations, None, 1.0, chain) for ep in eps]


class IncrementalCalibration:
    """Information-form accumulation of the linearised joint problem, one capture at a time.

    Linearised about ``linearisation`` (theta0) and the given poses, with unit robust weights.
    Each :meth:`add_point` (one 2x2 pose block) or :meth:`add_walk` (one block-tridiagonal
    chain of poses) eliminates its own poses and adds the Schur-reduced information::

        Lambda += Ht_c - F_c^T T_c^-1 F_c,   eta += gt_c - F_c^T T_c^-1 gx_c

    Captures share no pose, so the sum is exact and order-independent, and only the (P, P)
    information is kept (recursive least squares in information form). :meth:`solve` adds the
    parameter prior and returns the Gauss-Newton step and its covariance; it equals
    :func:`solve_linearised_batch` to rounding.
    """

    def __init__(
        self, site: Site, linearisation: ModelParameters, options: JointOptions = JointOptions()
    ) -> None:
        self.n_refs = len(site.reference_points)
        self.options = options
        self.theta0 = linearisation.to_vector()
        self.prior = _prior_from_options(site, options)
        P = 3 * self.n_refs + 1
        self.information = np.zeros((P, P))
        self.eta = np.zeros(P)
        self.n_captures = 0

    def _add(self, blocks: Sequence[_Block], X0: F64) -> None:
        d = _stack(blocks, self.n_refs, self.options.interpolation_max_gap_s)
        ne = _normal_equations(
            d, self.prior, self.theta0, X0, np.ones(d.r.shape[0]), with_priors=False
        )
        # pose priors belong to the capture; the parameter prior is added once in solve()
        ne.D[:, 0, 0] += d.prior_inv_var
        ne.D[:, 1, 1] += d.prior_inv_var
        ne.gx += d.prior_inv_var[:, None] * (d.prior_xy - X0)
        fixed = ~self.prior.free
        ne.Ht[fixed, fixed] = 0.0
        S, rhs, _ = _schur(ne, _coupled(d))
        self.information += S
        self.eta += rhs
        self.n_captures += 1

    def add_point(self, capture: PointCapture, pose_xy: F64 | None = None) -> None:
        """Add a calibration point (pose prior N(mark, sigma^2 I)), linearised at ``pose_xy``."""
        _check_observations(
            capture.observations, self.n_refs, f"calibration point {capture.point_id}"
        )
        X0 = capture.xy if pose_xy is None else np.asarray(pose_xy, dtype=np.float64)
        self._add([(capture.observations, capture.xy, capture.sigma_mm, -1)], X0.reshape(1, 2))

    def add_walk(self, walk: WalkCapture, poses_xy: F64) -> None:
        """Add a walk (poses free), linearised at ``poses_xy`` (n_epochs, 2) in time order."""
        for ep in walk.epochs:
            _check_observations(ep.observations, self.n_refs, f"walk {walk.source}")
        X0 = np.asarray(poses_xy, dtype=np.float64).reshape(-1, 2)
        if X0.shape[0] != len(walk.epochs):
            raise CalibrationError(f"{X0.shape[0]} poses for {len(walk.epochs)} walk epochs")
        self._add(_walk_blocks(walk, 0), X0)

    def solve(self) -> tuple[F64, F64]:
        """(dtheta (P,), covariance (P, P)) of the prior-augmented linearised problem."""
        pr = self.prior
        iv = np.where(pr.free, 1.0 / pr.sigma**2, 0.0)
        Lam = self.information + np.diag(iv)
        eta = self.eta + iv * (pr.mean - self.theta0)
        fixed = ~pr.free
        Lam[fixed, :] = 0.0
        Lam[:, fixed] = 0.0
        Lam[fixed, fixed] = 1.0
        eta[fixed] = 0.0
        return _solve_spd(Lam, eta), _inv_spd(Lam)


def solve_linearised_batch(
    site: Site,
    linearisation: ModelParameters,
    points: Sequence[PointCapture],
    walks: Sequence[tuple[WalkCapture, F64]] = (),
    options: JointOptions = JointOptions(),
) -> tuple[F64, F64]:
    """Dense stacked least squares of the linearised problem (no Schur complement, no recursion).

    Unknowns ``[dtheta_free, dX_0, ..., dX_{B-1}]``; rows: whitened observations, pose priors,
    parameter priors; solved by column-scaled QR. ``walks``: (walk, linearisation poses
    (n_epochs, 2) in time order). Returns ``(dtheta, covariance of theta)`` as
    :meth:`IncrementalCalibration.solve` does.
    """
    n = len(site.reference_points)
    pr = _prior_from_options(site, options)
    blocks: list[_Block] = []
    X0l: list[F64] = []
    for pc in points:
        _check_observations(pc.observations, n, f"calibration point {pc.point_id}")
        blocks.append((pc.observations, pc.xy, pc.sigma_mm, -1))
        X0l.append(pc.xy)
    for w_i, (wc, poses) in enumerate(walks):
        blocks += _walk_blocks(wc, w_i)
        X0l += list(np.asarray(poses, dtype=np.float64).reshape(-1, 2))
    d = _stack(blocks, n, options.interpolation_max_gap_s)
    theta0 = linearisation.to_vector()
    X0 = np.array(X0l).reshape(-1, 2)
    P, B, M = d.n_params, d.n_blocks, d.r.shape[0]
    h, dist, u = _predict(d, theta0, X0)
    s = theta0[3 * n]
    rr = np.arange(M)
    A_obs = np.zeros((M, P + 2 * B))
    A_obs[rr, 2 * d.ref] = -(1.0 + s) * u[:, 0]
    A_obs[rr, 2 * d.ref + 1] = -(1.0 + s) * u[:, 1]
    A_obs[rr, 2 * n + d.ref] = 1.0
    A_obs[:, 3 * n] = dist
    for kk, wgt in ((d.ka, 1.0 - d.lam), (d.kb, d.lam)):
        A_obs[rr, P + 2 * kk] += wgt * (1.0 + s) * u[:, 0]
        A_obs[rr, P + 2 * kk + 1] += wgt * (1.0 + s) * u[:, 1]
    A_rows = [A_obs / d.sigma[:, None]]
    b_rows = [(d.r - h) / d.sigma]
    for kb in np.flatnonzero(d.prior_inv_var > 0.0):
        sq = math.sqrt(float(d.prior_inv_var[kb]))
        blk = np.zeros((2, P + 2 * B))
        blk[0, P + 2 * kb] = sq
        blk[1, P + 2 * kb + 1] = sq
        A_rows.append(blk)
        b_rows.append(sq * (d.prior_xy[kb] - X0[kb]))
    free = np.flatnonzero(pr.free)
    nf = free.shape[0]
    pri = np.zeros((nf, P + 2 * B))
    pri[np.arange(nf), free] = 1.0 / pr.sigma[free]
    A_rows.append(pri)
    b_rows.append((pr.mean[free] - theta0[free]) / pr.sigma[free])
    cols = np.concatenate([free, P + np.arange(2 * B)])
    A = np.vstack(A_rows)[:, cols]
    bvec = np.concatenate(b_rows)
    norms = np.linalg.norm(A, axis=0)
    _, R = np.linalg.qr(A / norms[None, :])
    Qtb = np.linalg.solve(R.T, (A / norms[None, :]).T @ bvec)  # R^T R x = A^T b
    sol = np.linalg.solve(R, Qtb) / norms
    Rinv = np.linalg.inv(R)
    cov_s = (Rinv @ Rinv.T) / norms[:, None] / norms[None, :]
    dtheta = np.zeros(P)
    dtheta[free] = sol[:nf]
    cov = np.zeros((P, P))
    cov[np.ix_(free, free)] = cov_s[:nf, :nf]
    fixed = np.flatnonzero(~pr.free)
    cov[fixed, fixed] = 1.0
    return dtheta, cov


# --------------------------------------------------------------------------------------------
# Calibrate
# --------------------------------------------------------------------------------------------


def calibrate(
    site: Site,
    points: Sequence[PointCapture],
    walks: Sequence[WalkCapture] = (),
    *,
    method: Literal["paper", "joint"] = "joint",
    options: JointOptions = JointOptions(),
    initial: ModelParameters | None = None,
) -> Calibration:
    """Calibrate ``site`` from static captures on calibration points (and walks for "joint")."""
    if method == "paper":
        cal = _calibrate_paper(site, points)
    elif method == "joint":
        cal = fit_joint(site, points, walks, options=options, initial=initial)
    else:
        raise CalibrationError(f"unknown calibration method {method!r} (paper|joint)")
    return replace(cal, survey=Survey.of(site))


def _point_reports(
    site: Site, points: Sequence[PointCapture], cal_for_after: Calibration | None
) -> tuple[PointReport, ...]:
    n = len(site.reference_points)
    out = []
    survey = site.ref_xy()
    for pc in points:
        mean, _, cnt = _mean_ranges(pc.observations, n)
        ok = np.isfinite(mean)
        before = math.nan
        after = math.nan
        if int(np.sum(ok)) >= 3:
            fx = linear_trilateration_or_nan(survey[ok], mean[ok])
            before = float(np.hypot(*(fx - pc.xy)))
            if cal_for_after is not None:
                fa = cal_for_after.locate_static(mean, x0=fx)
                after = float(np.hypot(*(fa - pc.xy)))
        ts = [o.t_s for o in pc.observations]
        out.append(
            PointReport(
                point_id=pc.point_id,
                xy=(pc.x, pc.y),
                n_observations=len(pc.observations),
                n_revolutions=int(np.max(cnt)) if cnt.size else 0,
                duration_s=float(max(ts) - min(ts)) if ts else 0.0,
                sources=pc.sources,
                error_before_mm=before,
                error_after_mm=after,
            )
        )
    return tuple(out)


def _calibrate_paper(site: Site, points: Sequence[PointCapture]) -> Calibration:
    ec = PaperEC.fit(points, site)
    refs = []
    for i, r in enumerate(site.reference_points):
        res: list[float] = []
        for k, pc in enumerate(points):
            true_d = float(np.hypot(*(pc.xy - r.xy)))
            res += [
                o.range_mm - true_d - float(ec.offsets_mm[k, i])
                for o in pc.observations
                if o.ref_index == i
            ]
        refs.append(
            ReferenceCalibration(
                ref_id=r.id,
                surveyed_xy=(r.x, r.y),
                xy=(r.x, r.y),
                xy_sigma_mm=None,
                bias_mm=0.0,
                bias_sigma_mm=None,
                facing_deg=r.facing_deg,
                facing_estimated=False,
                residual_rms_mm=float(np.sqrt(np.mean(np.square(res)))) if res else None,
                samples_used=len(res),
            )
        )
    warnings = list(ec.warnings)
    seen = {o.ref_index for pc in points for o in pc.observations}
    not_det = []
    for i, r in enumerate(site.reference_points):
        if i not in seen:
            not_det.append(f"{r.id}.offsets")
            warnings.append(f"reference {r.id} was never observed at any calibration point")
    base = Calibration(
        method="paper",
        site_name=site.name,
        references=tuple(refs),
        scale=0.0,
        scale_sigma=None,
        warnings=tuple(warnings),
        not_determined=tuple(not_det),
        paper_ec=ec,
    )
    return replace(base, points=_point_reports(site, points, base))


def _facings(
    site: Site, captures: Sequence[Sequence[RangeObservation]], options: JointOptions
) -> list[tuple[float | None, float | None, bool]]:
    """Per reference ``(facing_deg, sigma_deg, estimated)`` (module docstring).

    A plate's observed facings minus its surveyed one ``f_s`` (wrapped) are averaged per
    capture (a point, a walk): a capture sees the plate from one view (or a few) in every
    revolution, so its revolutions share the extraction's geometric error at that view and
    its mean is worth at most ``facing_floor_deg`` (added in quadrature to the mean's own
    sigma). The captures' means are combined with the survey as the prior, ``f_hat = f_s +
    sum w_k m_k / (1 / sigma_p^2 + sum w_k)``, Huber-weighted (IRLS at ``huber_k``). Poles:
    ``(None, None, False)``; a plate not determined keeps its surveyed facing."""
    out: list[tuple[float | None, float | None, bool]] = []
    prior_info = 1.0 / options.facing_sigma_deg**2
    for i, r in enumerate(site.reference_points):
        if r.kind != "plate" or r.facing_deg is None:
            out.append((r.facing_deg, None, False))
            continue
        fs = float(r.facing_deg)
        means: list[float] = []
        variances: list[float] = []
        for obs in captures:
            rows = [
                (math.remainder(o.facing_deg - fs, 360.0), 1.0 / o.sigma_facing_deg**2)
                for o in obs
                if o.ref_index == i and math.isfinite(o.facing_deg) and o.sigma_facing_deg > 0.0
            ]
            if rows:
                wsum = sum(w for _, w in rows)
                means.append(sum(e * w for e, w in rows) / wsum)
                variances.append(1.0 / wsum + options.facing_floor_deg**2)
        if not means:
            out.append((fs, None, False))
            continue
        e = np.array(means)
        w0 = 1.0 / np.array(variances)
        w = w0
        mean = 0.0
        for _ in range(10):
            mean = float(np.sum(w * e) / (prior_info + np.sum(w)))
            w_new = w0 * _huber_weights((e - mean) * np.sqrt(w0), options.huber_k)
            if np.allclose(w_new, w):
                break
            w = w_new
        sigma = 1.0 / math.sqrt(prior_info + float(np.sum(w)))
        if sigma >= options.determined_ratio * options.facing_sigma_deg:
            out.append((fs, sigma, False))
        else:
            out.append((fs + mean, sigma, True))
    return out


def fit_joint(
    site: Site,
    points: Sequence[PointCapture],
    walks: Sequence[WalkCapture] = (),
    *,
    options: JointOptions = JointOptions(),
    initial: ModelParameters | None = None,
) -> Calibration:
    """Joint robust MAP estimate of reference coordinates, biases and scale (module docstring).

    ``points``: static captures on surveyed marks (at least ``options.min_points`` with data,
    else ``CalibrationError``; lowering ``min_points`` below 2 turns that into a warning).
    ``walks``: optional walks (poses unknown). ``initial``: start of the iteration (default:
    the survey). Walk epochs with fewer than 3 distinct references are not used.
    """
    n = len(site.reference_points)
    if n < 3:
        raise CalibrationError(f"site {site.name!r} has {n} reference point(s); need at least 3")
    ids = [r.id for r in site.reference_points]
    warnings: list[str] = []
    not_det: list[str] = []

    for pc in points:
        _check_observations(pc.observations, n, f"calibration point {pc.point_id}")
        if not pc.observations:
            warnings.append(f"calibration point {pc.point_id} has no observations; not used")
        if not (math.isfinite(pc.sigma_mm) and pc.sigma_mm > 0.0):
            raise CalibrationError(f"calibration point {pc.point_id}: sigma_mm must be > 0")
    pts = [pc for pc in points if pc.observations]
    if len(pts) < options.min_points or not pts:
        raise CalibrationError(
            f"{len(pts)} calibration point(s) with data, need at least "
            f"{max(options.min_points, 1)}: with fewer known points the map's rotation (and with "
            "none its translation) is fixed only by the survey prior (research/accuracy.md §4)"
        )
    if len(pts) < 2:
        warnings.append(
            f"only {len(pts)} known point: the map's rotation about it is determined by the "
            "survey prior, not by the data"
        )

    init = ModelParameters.survey(site) if initial is None else initial
    if init.n_refs != n:
        raise CalibrationError(f"initial parameters have {init.n_refs} references, site has {n}")

    blocks: list[_Block] = [(pc.observations, pc.xy, pc.sigma_mm, -1) for pc in pts]
    X0l: list[F64] = [pc.xy for pc in pts]
    walk_reports = []
    for w_i, wc in enumerate(walks):
        used = 0
        nobs = 0
        ts_all: list[float] = []
        keep: list[WalkEpoch] = []
        for ep in wc.epochs:
            _check_observations(ep.observations, n, f"walk {wc.source or w_i}")
            nobs += len(ep.observations)
            ts_all += [o.t_s for o in ep.observations]
            if len({o.ref_index for o in ep.observations}) >= 3:
                keep.append(ep)
        for ep in sorted(keep, key=lambda e: float(np.mean([o.t_s for o in e.observations]))):
            if ep.initial_xy is not None:
                x0 = np.array(ep.initial_xy, dtype=np.float64)
            else:
                mean, se, _ = _mean_ranges(ep.observations, n)
                ok = np.isfinite(mean)
                corr = (mean - init.bias_mm) / (1.0 + init.scale)
                x0 = _trilaterate_gn(init.ref_xy[ok], corr[ok], se[ok])
            if not np.all(np.isfinite(x0)):
                continue
            blocks.append((ep.observations, None, 1.0, w_i))
            X0l.append(x0)
            used += 1
        walk_reports.append(
            WalkReport(
                source=wc.source,
                n_epochs=len(wc.epochs),
                n_epochs_used=used,
                n_observations=nobs,
                duration_s=float(max(ts_all) - min(ts_all)) if ts_all else 0.0,
            )
        )
        if used < len(wc.epochs):
            warnings.append(
                f"walk {wc.source or w_i}: {len(wc.epochs) - used} of {len(wc.epochs)} epochs had "
                "fewer than 3 references (or no initial fix) and were not used"
            )
    data = _stack(blocks, n, options.interpolation_max_gap_s)
    X0 = np.array(X0l, dtype=np.float64).reshape(-1, 2)

    pr = _prior_from_options(site, options)
    free = pr.free.copy()
    seen = np.bincount(data.ref, minlength=n)
    for iu in np.flatnonzero(seen == 0):
        free[2 * iu : 2 * iu + 2] = False
        free[2 * n + iu] = False
        warnings.append(
            f"reference {ids[iu]} was never observed: not determined by the data, "
            "left at survey value"
        )
        not_det += [f"{ids[iu]}.x", f"{ids[iu]}.y", f"{ids[iu]}.bias"]
    theta0 = np.where(free, init.to_vector(), pr.mean)

    names = parameter_names(site)
    solve = _solve_joint(data, _Prior(pr.mean, pr.sigma, free), theta0, X0, options)
    # Parameters the data do not determine: report them, fix them at the prior, solve again.
    post_sigma = np.sqrt(np.maximum(np.diag(solve.cov), 0.0))
    ratio = np.where(free, post_sigma / pr.sigma, 0.0)
    undetermined = np.flatnonzero(free & (ratio > options.determined_ratio))
    if undetermined.size:
        for j in undetermined:
            not_det.append(names[j])
            warnings.append(
                f"{names[j]}: not determined by the data (posterior sigma {post_sigma[j]:.3g} "
                f"vs prior {pr.sigma[j]:.3g}), left at survey value"
            )
        free[undetermined] = False
        theta_restart = np.where(free, solve.theta, pr.mean)
        solve = _solve_joint(data, _Prior(pr.mean, pr.sigma, free), theta_restart, solve.X, options)
    theta, X, cov = solve.theta, solve.X, solve.cov
    params = ModelParameters.from_vector(theta, n)

    h, _, _ = _predict(data, theta, X)
    res = data.r - h
    rms: list[float | None] = []
    for i in range(n):
        m = data.ref == i
        rms.append(float(np.sqrt(np.mean(res[m] ** 2))) if np.any(m) else None)
    field_obj = (
        _residual_field(data, theta=theta, X=X, weights=solve.weights, pts=pts, options=options)
        if options.residual_field
        else None
    )

    if options.area_mm is not None:
        area = options.area_mm
    else:  # the calibration points' bounding box (the "test area")
        pxy = np.array([pc.xy for pc in pts])
        mg = options.area_margin_mm
        area = (
            float(pxy[:, 0].min() - mg),
            float(pxy[:, 0].max() + mg),
            float(pxy[:, 1].min() - mg),
            float(pxy[:, 1].max() + mg),
        )
    gx, gy = np.meshgrid(
        np.linspace(area[0], area[1], options.area_grid),
        np.linspace(area[2], area[3], options.area_grid),
    )
    rs = _predicted_range_sigma(params, cov, np.column_stack([gx.ravel(), gy.ravel()]))
    range_rms = float(np.sqrt(np.mean(rs[:, seen > 0] ** 2)))

    by_capture = [pc.observations for pc in pts] + [
        [o for ep in w.epochs for o in ep.observations] for w in walks
    ]
    facings = _facings(site, by_capture, options)
    for i, (r, (_, _, estimated)) in enumerate(zip(site.reference_points, facings, strict=True)):
        # A plate without a surveyed facing faces the node: nothing to estimate.
        if r.facing_deg is not None and not estimated and int(seen[i]) > 0:
            not_det.append(f"{r.id}.facing")
    refs = []
    for i, r in enumerate(site.reference_points):
        refs.append(
            ReferenceCalibration(
                ref_id=r.id,
                surveyed_xy=(r.x, r.y),
                xy=(float(params.ref_xy[i, 0]), float(params.ref_xy[i, 1])),
                xy_sigma_mm=(
                    _sd(float(cov[2 * i, 2 * i])),
                    _sd(float(cov[2 * i + 1, 2 * i + 1])),
                ),
                bias_mm=float(params.bias_mm[i]),
                bias_sigma_mm=_sd(float(cov[2 * n + i, 2 * n + i])),
                facing_deg=facings[i][0],
                facing_estimated=facings[i][2],
                residual_rms_mm=rms[i],
                samples_used=int(seen[i]),
                facing_sigma_deg=facings[i][1],
            )
        )
    base = Calibration(
        method="joint",
        site_name=site.name,
        references=tuple(refs),
        scale=params.scale,
        scale_sigma=_sd(float(cov[3 * n, 3 * n])),
        walks=tuple(walk_reports),
        warnings=tuple(warnings),
        not_determined=tuple(not_det),
        covariance=cov,
        residual_field=field_obj,
        range_sigma_rms_mm=range_rms,
        area_mm=area,
        solver=SolverReport(
            iterations=solve.iterations,
            phases=solve.phases,
            converged=solve.converged,
            final_cost=solve.cost,
            cost_history=tuple(solve.history),
        ),
    )
    return replace(base, points=_point_reports(site, pts, base))


def _residual_field(
    d: _Data,
    *,
    theta: F64,
    X: F64,
    weights: F64,
    pts: Sequence[PointCapture],
    options: JointOptions,
) -> ResidualField:
    """Per calibration point and reference: weighted mean residual -> :class:`ResidualField`.

    Residuals are taken at the marks (``field_at="mark"``), not at the fitted poses: a static
    point's pose absorbs 2 of its 3 range residuals, so a position-dependent bias would mostly
    vanish into the pose. The mark's own error then enters as extra noise (sigma_mark^2).
    """
    n = d.n_refs
    K = len(pts)
    Xm = X.copy()
    if options.field_at == "mark":
        Xm[:K] = d.prior_xy[:K]
    h, _, _ = _predict(d, theta, Xm)
    res = d.r - h
    wgt = weights / d.sigma**2
    vals = np.full((K, n), np.nan)
    ses = np.full((K, n), np.nan)
    for kb in range(K):
        extra = pts[kb].sigma_mm ** 2 if options.field_at == "mark" else 0.0
        for i in range(n):
            m = (d.ka == kb) & (d.ref == i)
            if np.any(m):
                sw = float(np.sum(wgt[m]))
                vals[kb, i] = float(np.sum(wgt[m] * res[m]) / sw)
                ses[kb, i] = max(math.sqrt(1.0 / sw + extra), options.field_min_sigma_mm)
    return ResidualField.build(
        d.prior_xy[:K], vals, ses, options.field_length_scale_mm, options.field_amplitude_mm
    )


@dataclass
class _JointSolution:
    theta: F64
    X: F64
    cov: F64
    weights: F64
    cost: float
    history: list[float]
    iterations: int
    phases: int
    converged: bool


def _solve_joint(
    d: _Data, pr: _Prior, theta0: F64, X0: F64, options: JointOptions
) -> _JointSolution:
    """Plain least squares first (robust weights from a far start would be tiny), then Huber."""
    first = _levenberg_marquardt(d, pr, theta0, X0, k=math.inf, max_iter=options.max_iterations)
    res = first
    phases = 1
    if not math.isinf(options.huber_k):
        res = _levenberg_marquardt(
            d, pr, first.theta, first.X, k=options.huber_k, max_iter=options.max_iterations
        )
        phases = 2
    ne = _normal_equations(d, pr, res.theta, res.X, res.weights)
    S, _, _ = _schur(ne, _coupled(d))
    cov = _inv_spd(S)
    fixed = ~pr.free
    cov[fixed, :] = 0.0
    cov[:, fixed] = 0.0
    cov[fixed, fixed] = np.where(np.arange(d.n_params)[fixed] == 3 * d.n_refs, 0.0, 1.0) * (
        pr.sigma[fixed] ** 2
    )
    if not options.estimate_scale:
        cov[3 * d.n_refs, 3 * d.n_refs] = 0.0
    return _JointSolution(
        theta=res.theta,
        X=res.X,
        cov=cov,
        weights=res.weights,
        cost=res.cost,
        history=res.history,
        iterations=first.iterations + (res.iterations if res is not first else 0),
        phases=phases,
        converged=res.converged,
    )
