"""Reference point updates: the paper's RPUM and our observable online updater.

Room frame, millimetres, seconds on the node clock. Pure numpy.

:class:`PaperRPUM` (``--method paper``)
    The paper's per-revolution pipeline (§3.2, "The Reference Point Update Method (RPUM)
    algorithm"): EMA of the distances (alpha 0.5, accuracy.md §5(c)) -> distance calibration by
    the nearest region's EC offsets -> linear trilateration (§2.3) -> position calibration of
    the nearest region -> and, from the abstract, "continuously corrects reference point
    coordinates using a moving average of recent residuals". The listing gives no formula for
    that last step; our reading is the most literal one that does not wind up:

        keep the last N (fix_k, d_ik) pairs per reference (d_ik = calibrated range),
        e_i = mean_k (d_ik - |fix_k - p_i|)            (moving average of recent residuals)
        p_i <- p_i + e_i * (p_i - fix) / |p_i - fix|    (along the line of sight)

    re-evaluating the window's residuals against the current ``p_i`` each time (adding the
    moving average of *stored* residuals every revolution counts each residual N times and
    diverges). What the paper's text (§3.2, §4.2) shows is that the large dynamic improvement
    came from adding region points (N1..N6 around each region centre) where C's uneven surface
    made the offsets position dependent, i.e. denser EC, which :class:`PaperRPUM` gets from a
    :class:`~lidar_ips.core.calibration.PaperEC` fitted on more points (reproduced in
    tests/core/test_rpum.py). The moving-average correction itself cannot observe a reference
    error: with 3 references the linear solution satisfies the three circles up to a common
    term in r^2, so moving every p_i onto its circle around the current fix leaves that fix
    unchanged; over time the coordinates random-walk along the unobservable (gauge) directions
    and drag the good references (accuracy.md §5, reading 4). It is kept for fidelity, with
    ``update_references=False`` to switch it off.

:class:`OnlineReferenceUpdater` (ours)
    Reference coordinates and biases ``theta = [p_0x, p_0y, ..., b_0, ...]`` as slowly varying
    parameters with the calibration posterior as prior and a random-walk process noise
    ``Q = q dt I``. Each epoch's node pose is a nuisance parameter: linearised at the given
    ``epoch_xy`` and eliminated with its independent prior ``epoch_cov`` (None: no prior, the
    pose is determined by these ranges alone), which leaves only the *redundant* information
    (Woodbury)::

        W = R^-1 - R^-1 Hx (Hx^T R^-1 Hx + Px^-1)^-1 Hx^T R^-1       (rank m - 2 if no prior)
        y = L^T (r - h(x0, theta)),  G = L^T Ht,  with L L^T = W      (reduced measurement)

    With 3 references and an unknown pose that is one number per epoch; with 4, two; on a
    known point (``epoch_cov`` = mark covariance) all m. The EKF update uses (y, G) with unit
    noise, Huber-inflated (accuracy.md §4). No EMA on the ranges: it adds (1-alpha)/alpha
    revolutions of lag while moving (accuracy.md §3).

    Detection (a windowed generalised likelihood ratio, the sliding-window form of a CUSUM
    test): over the last ``window`` epochs, for each reference i the whitened innovations
    ``nu = S^-1/2 y`` (Huber-clipped at ``clip_sigma`` so that outliers cannot trigger it) are
    regressed on the columns of reference i (``[p_ix, p_iy, b_i]``)::

        A_i = sum Gw_i^T Gw_i,  c_i = sum Gw_i^T nu,  T_i = c_i^T A_i^+ c_i  ~ chi2(rank A_i)

    ``A_i^+`` keeps only the directions the window observes (the rest of a move is not
    estimable from these data; a far reference seen from a narrow sector has rank 2: its bias
    and line-of-sight coordinate are one number). ``T_best - T_j`` is twice the log-likelihood
    ratio of "best moved" against "j moved"; if the best passes the chi-square threshold (false
    alarm 1e-6 per test) and beats every other by ``isolation_margin``, the move is isolated:
    reported ("reference B appears moved by ~48 mm"), applied in the observed subspace
    (``delta = A_i^+ c_i``), its covariance re-opened, and for ``settle_epochs`` only that
    reference is updated (the others are held), then a "corrected" event gives the total
    change. Otherwise the event is "ambiguous": reported, nothing corrected.

    Not dragging good references: the slow update is *deferred*: an epoch updates the
    parameters only after it has spent ``defer_epochs`` in a window that tests consistent
    (relinearised, ``y - G (theta - theta_k)``), and the update pauses while the window test
    exceeds ``suspect_fraction`` of its threshold, so a move is never absorbed before it is
    detected. Epochs whose innovation exceeds the 1e-6 chi-square quantile are rejected as
    gross outliers (accuracy.md §4); when most of a window is rejected that is reported too.

    Observability. With 4 references (two redundant ranges per epoch) a single moved reference
    is isolated from a walk within about one window. With exactly 3 the single redundant range
    per epoch is shared by all three: the data show that the triangle is inconsistent, but a
    move of A, of B or of C (after the rigid-motion gauge of range-only maps) explains it
    nearly as well, so the usual outcome is an "ambiguous" event naming the candidates and no
    correction; only the observable component could be corrected and it is not attributable.
    Standing on a known point (``epoch_cov`` = the mark's covariance) makes every range
    informative and isolates the move with 3 references too.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from lidar_ips.core.calibration import (
    Calibration,
    PaperEC,
    ResidualField,
)
from lidar_ips.core.trilateration import linear_trilateration_or_nan
from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]

STATE_KIND = "lidar_ips.online_reference_updater"
STATE_VERSION = 1

# Chi-square quantiles at false-alarm probability 1e-6 for 1..3 degrees of freedom (the test
# runs every epoch on a sliding window, so per-test false alarms must be rare).
CHI2_1E6 = (23.928, 27.631, 30.665)


def chi2_sf(x: float, dof: int) -> float:
    """Chi-square survival function P(X > x) for integer ``dof`` (closed forms).

    Even k: ``exp(-x/2) sum_{j<k/2} (x/2)^j / j!``; odd k: ``erfc(sqrt(x/2)) +
    sqrt(2x/pi) exp(-x/2) sum_{j=1}^{(k-1)/2} x^(j-1) / (1 3 5 ... (2j-1))``
    (Abramowitz & Stegun 26.4.4-26.4.5).
    """
    if x <= 0.0:
        return 1.0
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for j in range(1, dof // 2):
            term *= (x / 2.0) / j
            total += term
        return math.exp(-x / 2.0) * total
    term, total = 1.0, 0.0
    for j in range(1, (dof - 1) // 2 + 1):
        total += term
        term *= x / (2 * j + 1)
    return math.erfc(math.sqrt(x / 2.0)) + math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0) * total


@functools.lru_cache(maxsize=64)
def chi2_quantile(dof: int, p: float = 1e-6) -> float:
    """The x with ``chi2_sf(x, dof) = p`` (bisection; exact to 1e-9 relative)."""
    if dof < 1:
        return math.inf
    lo, hi = 0.0, 10.0 * dof + 200.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_sf(mid, dof) > p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-9 * hi:
            break
    return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------
# The paper's RPUM
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RpumInfo:
    """Per-revolution diagnostics of :class:`PaperRPUM`.

    ``raw_xy``: linear fix before position calibration; ``region``: index of the EC region
    used (None without EC); ``used``: references that entered the fix; ``residuals_mm``:
    (n_refs,) calibrated range - |fix - p_i| (NaN when missing); ``ref_shift_mm``: (n_refs,)
    how far each reference has moved from its initial coordinates.
    """

    t_s: float
    ok: bool
    raw_xy: F64
    region: int | None
    used: tuple[int, ...]
    residuals_mm: F64
    ref_shift_mm: F64


class PaperRPUM:
    """The paper's RPUM, one revolution at a time (module docstring for the reading).

    ``ref_xy``: (n_refs, 2) reference coordinates to start from (the survey, as in the paper);
    ``ec``: the paper's EC (None: no distance/position calibration); ``alpha``: EMA weight of
    the newest range; ``window``: N fixes in the moving average of residuals;
    ``update_references``: the abstract's coordinate correction on/off.
    """

    def __init__(
        self,
        ref_xy: F64,
        ec: PaperEC | None = None,
        *,
        alpha: float = 0.5,
        window: int = 10,
        update_references: bool = True,
        position_calibration: bool = True,
    ) -> None:
        p = np.asarray(ref_xy, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
            raise EstimationError(f"ref_xy must be (n >= 3, 2), got {p.shape}")
        if not 0.0 < alpha <= 1.0:
            raise EstimationError(f"EMA alpha must be in (0, 1], got {alpha}")
        if window < 1:
            raise EstimationError(f"window must be >= 1, got {window}")
        if ec is not None and ec.offsets_mm.shape[1] != p.shape[0]:
            raise EstimationError("EC offsets and reference coordinates disagree on n_refs")
        self.n_refs = int(p.shape[0])
        self._p0 = p.copy()
        self._p = p.copy()
        self.ec = ec
        self.alpha = float(alpha)
        self.window = int(window)
        self.update_references = update_references
        self.position_calibration = position_calibration
        self._ema = np.full(self.n_refs, np.nan)
        self._prev: F64 | None = None
        self._win: list[deque[tuple[float, float, float]]] = [
            deque(maxlen=self.window) for _ in range(self.n_refs)
        ]

    @staticmethod
    def from_calibration(cal: Calibration, **kwargs: Any) -> PaperRPUM:
        """Start from a paper-method calibration (surveyed coordinates plus its EC)."""
        return PaperRPUM(cal.ref_xy(), cal.paper_ec, **kwargs)

    def ref_xy(self) -> F64:
        """(n_refs, 2) current (RPUM-corrected) reference coordinates."""
        return self._p.copy()

    def step(self, ranges_mm: F64, t_s: float) -> tuple[F64, RpumInfo]:
        """One revolution: ``ranges_mm`` (n_refs,) raw ranges, NaN where missing.

        Returns the position (2,) (NaN when fewer than 3 references have a range yet) and
        :class:`RpumInfo`.
        """
        r = np.asarray(ranges_mm, dtype=np.float64)
        if r.shape != (self.n_refs,):
            raise EstimationError(f"ranges must have shape ({self.n_refs},), got {r.shape}")
        # Step 2: EMA of each distance, ema = alpha r + (1 - alpha) ema_prev
        have = np.isfinite(r)
        fresh = have & ~np.isfinite(self._ema)
        self._ema[fresh] = r[fresh]
        upd = have & ~fresh
        self._ema[upd] = self.alpha * r[upd] + (1.0 - self.alpha) * self._ema[upd]
        ok = np.isfinite(self._ema) & have
        used = tuple(int(i) for i in np.flatnonzero(ok))
        nan2 = np.full(2, np.nan)
        if len(used) < 3:
            return nan2, RpumInfo(
                t_s, False, nan2, None, used, np.full(self.n_refs, np.nan), self._shift()
            )
        idx = np.flatnonzero(ok)
        # Distance calibration by the region of the previous position (or a raw first fix)
        region: int | None = None
        d = self._ema.copy()
        if self.ec is not None:
            where = self._prev
            if where is None or not np.all(np.isfinite(where)):
                where = linear_trilateration_or_nan(self._p[idx], self._ema[idx])
            if np.all(np.isfinite(where)):
                region = self.ec.region(where)
                d = self._ema - self.ec.offsets_mm[region]
        # Step 3: linear trilateration, then position calibration of the fix's region
        raw = linear_trilateration_or_nan(self._p[idx], d[idx])
        if not np.all(np.isfinite(raw)):
            return nan2, RpumInfo(
                t_s, False, raw, region, used, np.full(self.n_refs, np.nan), self._shift()
            )
        fix = raw.copy()
        if self.ec is not None and self.position_calibration:
            fix = raw - self.ec.position_offset(raw)
        self._prev = fix
        res = np.full(self.n_refs, np.nan)
        res[idx] = d[idx] - np.hypot(*(fix[None, :] - self._p[idx]).T)
        if self.update_references:
            for i in idx:
                self._win[i].append((float(fix[0]), float(fix[1]), float(d[i])))
                w = np.array(self._win[i])
                e = float(
                    np.mean(w[:, 2] - np.hypot(w[:, 0] - self._p[i, 0], w[:, 1] - self._p[i, 1]))
                )
                los = self._p[i] - fix
                self._p[i] = self._p[i] + e * los / max(float(np.hypot(*los)), 1e-9)
        return fix, RpumInfo(t_s, True, raw, region, used, res, self._shift())

    def _shift(self) -> F64:
        return np.asarray(np.hypot(*(self._p - self._p0).T), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Ours: observable online updates
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UpdaterOptions:
    """Settings of :class:`OnlineReferenceUpdater` (mm, s, chi-square units)."""

    process_noise_mm2_per_s: float = 1e-3  # random walk of each p coordinate and bias
    window: int = 60  # epochs in the detection window (10 s at 6 Hz)
    min_window: int = 30  # epochs before the first test
    chi2_threshold: tuple[float, float, float] = CHI2_1E6
    isolation_margin: float = 30.0  # T_best - T_j below this: j explains the data as well
    suspect_fraction: float = 0.5  # window test above this x threshold: slow update paused
    defer_epochs: int = 30  # an epoch updates the parameters after this many clean epochs
    clip_sigma: float = 2.0  # whitened innovations clipped for the test (Huber psi, outliers)
    huber_k: float = 3.0  # update: noise inflated beyond k sigma (normalised innovation)
    reopen_sigma_mm: float = 30.0  # re-opened 1-sigma of a moved reference (p and b)
    settle_epochs: int = 120  # epochs after a detection before the "corrected" report
    observable_eig_ratio: float = 1e-4  # eigenvalues of A_i below this x max are unobserved


@dataclass(frozen=True)
class ReferenceEvent:
    """Something the updater concluded about one reference.

    ``kind``: "moved" (detected and isolated; correction applied), "ambiguous" (inconsistent
    ranges that several references explain; not corrected), "corrected" (a moved reference
    has settled: total change since before the detection). ``displacement_mm``: (dx, dy)
    estimated (observable part); ``bias_change_mm``: db; ``candidates``: references that
    explain the data about as well as ``ref_index`` (itself first).
    """

    kind: Literal["moved", "ambiguous", "corrected"]
    ref_index: int
    ref_id: str
    t_s: float
    displacement_mm: tuple[float, float]
    bias_change_mm: float
    magnitude_mm: float
    statistic: float
    threshold: float
    candidates: tuple[int, ...]
    message: str


@dataclass
class _Settling:
    ref_index: int
    theta_before: list[float]
    epochs: int
    t_detect: float


class _DetectionWindow:
    """The detection window's epochs ``(A (n, 3, 3), c (n, 3), craw (n, 3))``, oldest first,
    at most ``size``: a deque of them, mirrored in three stacked arrays in the same order so
    that their sums over the window are one reduction over contiguous memory. The same sums,
    bit for bit, as ``np.sum`` over the list of epochs (which stacks them the same way
    first), at a tenth of the cost: the list's conversion was most of it (23 us of an
    epoch's 260 us test at 60 epochs)."""

    def __init__(self, size: int, n_refs: int) -> None:
        self._epochs: deque[tuple[F64, F64, F64]] = deque(maxlen=size)
        self._a = np.empty((size, n_refs, 3, 3))
        self._c = np.empty((size, n_refs, 3))
        self._r = np.empty((size, n_refs, 3))

    def __len__(self) -> int:
        return len(self._epochs)

    def __iter__(self) -> Iterator[tuple[F64, F64, F64]]:
        return iter(self._epochs)

    def append(self, epoch: tuple[F64, F64, F64]) -> None:
        k = len(self._epochs)
        if k == self._a.shape[0]:  # full: the oldest leaves, the others move up one
            self._a[:-1] = self._a[1:]
            self._c[:-1] = self._c[1:]
            self._r[:-1] = self._r[1:]
            k -= 1
        self._epochs.append(epoch)
        self._a[k], self._c[k], self._r[k] = epoch

    def clear(self) -> None:
        self._epochs.clear()

    def sums(self) -> tuple[F64, F64, F64]:
        """The window's sums of A, c and craw (the window must not be empty)."""
        k = len(self._epochs)
        return (
            np.sum(self._a[:k], axis=0),
            np.sum(self._c[:k], axis=0),
            np.sum(self._r[:k], axis=0),
        )


class OnlineReferenceUpdater:
    """Observable online updates of reference coordinates and biases (module docstring).

    ``ref_xy``: (n, 2) and ``bias_mm``: (n,) starting values (the calibration);
    ``covariance``: (3n, 3n) prior covariance of ``[p_0x, p_0y, ..., b_0, ...]`` (the
    calibration posterior, with its correlations; they carry the fact that biases and
    line-of-sight coordinates are individually uncertain but their predicted range is not);
    ``scale``: the unit's range scale error (fixed); ``field``: optional residual field
    whose offsets are removed from the measured ranges.
    """

    def __init__(
        self,
        ref_ids: Sequence[str],
        ref_xy: F64,
        bias_mm: F64,
        covariance: F64,
        *,
        scale: float = 0.0,
        field: ResidualField | None = None,
        options: UpdaterOptions = UpdaterOptions(),
    ) -> None:
        n = len(ref_ids)
        p = np.asarray(ref_xy, dtype=np.float64)
        b = np.asarray(bias_mm, dtype=np.float64)
        P = np.asarray(covariance, dtype=np.float64)
        if p.shape != (n, 2) or b.shape != (n,) or P.shape != (3 * n, 3 * n):
            raise EstimationError(
                f"updater needs ref_xy ({n}, 2), bias ({n},), covariance ({3 * n}, {3 * n}); "
                f"got {p.shape}, {b.shape}, {P.shape}"
            )
        if n < 3:
            raise EstimationError(f"updater needs at least 3 references, got {n}")
        self.ref_ids = tuple(ref_ids)
        self.n_refs = n
        self.options = options
        self.scale = float(scale)
        self.field = field
        self._theta = np.concatenate([p.reshape(-1), b])
        self._P = 0.5 * (P + P.T)
        self._t_last: float | None = None
        self._win = _DetectionWindow(options.window, n)
        self._settling: list[_Settling] = []
        self._ambiguous_hold = 0
        self._pending: deque[tuple[F64, F64, F64]] = deque()
        self._rejects: deque[bool] = deque(maxlen=options.window)
        self.epochs = 0

    @staticmethod
    def from_calibration(
        cal: Calibration, options: UpdaterOptions = UpdaterOptions()
    ) -> OnlineReferenceUpdater:
        """Start from a joint calibration: its coordinates, biases, posterior and field."""
        n = cal.n_refs
        if cal.covariance is None:
            raise EstimationError(
                "the online updater needs a calibration with a covariance (method 'joint')"
            )
        cov = np.asarray(cal.covariance, dtype=np.float64)[: 3 * n, : 3 * n]
        return OnlineReferenceUpdater(
            [r.ref_id for r in cal.references],
            cal.ref_xy(),
            cal.bias(),
            cov,
            scale=cal.scale,
            field=cal.residual_field,
            options=options,
        )

    # ---- read-out ----------------------------------------------------------------------

    def current_ref_xy(self) -> F64:
        """(n_refs, 2) current reference coordinates, room frame, mm."""
        return np.array(self._theta[: 2 * self.n_refs].reshape(self.n_refs, 2), dtype=np.float64)

    def current_bias(self) -> F64:
        """(n_refs,) current range biases, mm."""
        return np.array(self._theta[2 * self.n_refs :], dtype=np.float64)

    def covariance(self) -> F64:
        """(3n, 3n) current covariance of ``[p (2n), b (n)]``."""
        return np.array(self._P, dtype=np.float64)

    def _cols(self, i: int) -> list[int]:
        return [2 * i, 2 * i + 1, 2 * self.n_refs + i]

    # ---- update ------------------------------------------------------------------------

    def observe(  # noqa: PLR0917 - the engine's call signature
        self,
        epoch_xy: F64,
        epoch_cov: F64 | None,
        ref_indices: Sequence[int] | npt.NDArray[np.int64],
        ranges: F64,
        sigmas: F64,
        t_s: float | F64,
        *,
        epoch_t_s: float | None = None,
        velocity_mm_s: F64 | None = None,
    ) -> list[ReferenceEvent]:
        """Use one epoch's ranges; returns the events it triggered (usually none).

        ``epoch_xy`` (2,): the node's pose at ``epoch_t_s`` (default: mean of ``t_s``), used
        as the linearisation point; ``epoch_cov`` (2, 2): covariance of an *independent* prior
        on that pose (a known mark: 3^2 I; a tracker's prediction before these ranges), None
        when the pose came from these ranges; ``ref_indices``, ``ranges`` (measured, mm),
        ``sigmas`` (mm), ``t_s`` (s, scalar or per range): the observations;
        ``velocity_mm_s`` (2,): de-skew, the pose of range j is epoch_xy + v (t_j - epoch_t).
        """
        refs = np.asarray(ref_indices, dtype=np.int64).reshape(-1)
        r = np.asarray(ranges, dtype=np.float64).reshape(-1)
        sg = np.asarray(sigmas, dtype=np.float64).reshape(-1)
        m = refs.shape[0]
        if r.shape[0] != m or sg.shape[0] != m:
            raise EstimationError("ref_indices, ranges and sigmas must have the same length")
        if m and (refs.min() < 0 or refs.max() >= self.n_refs):
            raise EstimationError(f"reference index out of range 0..{self.n_refs - 1}")
        ok = np.isfinite(r) & np.isfinite(sg) & (sg > 0.0)
        refs, r, sg = refs[ok], r[ok], sg[ok]
        t = np.broadcast_to(np.asarray(t_s, dtype=np.float64), ok.shape)[ok]
        m = refs.shape[0]
        x0 = np.asarray(epoch_xy, dtype=np.float64).reshape(2)
        if m == 0 or not np.all(np.isfinite(x0)):
            return []
        te = float(np.mean(t)) if epoch_t_s is None else float(epoch_t_s)
        events: list[ReferenceEvent] = []
        # Predict: random walk of the parameters, P += q dt I
        if self._t_last is not None and te > self._t_last:
            self._P[np.diag_indices_from(self._P)] += self.options.process_noise_mm2_per_s * (
                te - self._t_last
            )
        self._t_last = te if self._t_last is None else max(self._t_last, te)

        n = self.n_refs
        v = np.zeros(2) if velocity_mm_s is None else np.asarray(velocity_mm_s, dtype=np.float64)
        xj = x0[None, :] + (t - te)[:, None] * v[None, :]
        if self.field is not None:
            r = r - self.field.offsets_at(x0)[refs]
        p = self._theta[: 2 * n].reshape(n, 2)
        b = self._theta[2 * n :]
        diff = xj - p[refs]
        dist = np.maximum(np.hypot(diff[:, 0], diff[:, 1]), 1e-9)
        u = diff / dist[:, None]
        z = r - ((1.0 + self.scale) * dist + b[refs])
        Hx = (1.0 + self.scale) * u
        Ht = np.zeros((m, 3 * n))
        rows = np.arange(m)
        Ht[rows, 2 * refs] = -(1.0 + self.scale) * u[:, 0]
        Ht[rows, 2 * refs + 1] = -(1.0 + self.scale) * u[:, 1]
        Ht[rows, 2 * n + refs] = 1.0
        # Eliminate the pose (Woodbury): W = R^-1 - R^-1 Hx (Hx^T R^-1 Hx + Px^-1)^-1 Hx^T R^-1
        Rinv = 1.0 / sg**2
        Ax = Hx.T @ (Rinv[:, None] * Hx)
        if epoch_cov is not None and np.all(np.isfinite(epoch_cov)):
            Ax = Ax + np.linalg.inv(np.asarray(epoch_cov, dtype=np.float64))
        if abs(np.linalg.det(Ax)) <= 1e-12 * max(float(np.trace(Ax)) ** 2, 1e-300):
            return []
        RH = Rinv[:, None] * Hx
        W = np.diag(Rinv) - RH @ np.linalg.solve(Ax, RH.T)
        lam, V = np.linalg.eigh(0.5 * (W + W.T))
        keep = lam > 1e-9 * max(float(lam.max()), 1e-300)
        if not np.any(keep):
            return []
        L = V[:, keep] * np.sqrt(lam[keep])[None, :]
        y = L.T @ z
        G = L.T @ Ht
        k = y.shape[0]
        # Innovation covariance and whitening: S = G P G^T + I, nu = chol(S)^-1 y
        S = G @ self._P @ G.T + np.eye(k)
        Ls = np.linalg.cholesky(S)
        nu = np.linalg.solve(Ls, y)
        Gw = np.linalg.solve(Ls, G)
        self.epochs += 1
        events += self._advance_settling(te)
        if self._ambiguous_hold > 0:
            self._ambiguous_hold -= 1
        # Gross outliers (occlusions, mixed pixels; accuracy.md §4: "5 sigma rejection"): the
        # epoch is dropped. Many dropped epochs in a row are reported: a reference may have
        # moved by far more than the window test is tuned for.
        rejected = float(nu @ nu) > chi2_quantile(k)
        self._rejects.append(rejected)
        if rejected:
            n_rej = sum(self._rejects)
            if (
                len(self._rejects) >= self.options.min_window
                and n_rej > len(self._rejects) // 2
                and self._ambiguous_hold == 0
            ):
                self._ambiguous_hold = self.options.settle_epochs
                events.append(
                    ReferenceEvent(
                        kind="ambiguous",
                        ref_index=int(refs[int(np.argmax(np.abs(z) / sg))]),
                        ref_id=self.ref_ids[int(refs[int(np.argmax(np.abs(z) / sg))])],
                        t_s=te,
                        displacement_mm=(math.nan, math.nan),
                        bias_change_mm=math.nan,
                        magnitude_mm=math.nan,
                        statistic=float(n_rej),
                        threshold=float(len(self._rejects) // 2),
                        candidates=tuple(range(n)),
                        message=(
                            f"{n_rej} of the last {len(self._rejects)} epochs were rejected as "
                            "grossly inconsistent (largest residual on reference "
                            f"{self.ref_ids[int(refs[int(np.argmax(np.abs(z) / sg))])]}): a "
                            "reference may have moved by much more than the window test covers, "
                            "or is occluded; not corrected"
                        ),
                    )
                )
            return events
        # Detection window: per-reference information and score of the clipped innovations
        nuc = np.clip(nu, -self.options.clip_sigma, self.options.clip_sigma)
        A = np.zeros((n, 3, 3))
        c = np.zeros((n, 3))
        craw = np.zeros((n, 3))
        for i in range(n):
            Gi = Gw[:, self._cols(i)]
            A[i] = Gi.T @ Gi
            c[i] = Gi.T @ nuc
            craw[i] = Gi.T @ nu
        self._win.append((A, c, craw))
        suspect = self._ambiguous_hold > 0
        # The gate runs from the first epoch, detection once the window holds min_window
        # epochs: an inconsistency that is not (yet) explained must not be absorbed by the
        # slow update, that is how a moved reference drags the good ones.
        self._pending.append((y, G, self._theta.copy()))
        test_events, level = self._test(te, detect=len(self._win) >= self.options.min_window)
        events += test_events
        suspect = suspect or level > self.options.suspect_fraction or bool(test_events)
        if suspect:
            return events
        # Deferred slow update: an epoch updates the parameters only once it has been inside a
        # consistent window for ``defer_epochs`` epochs (relinearised: y - G (theta - theta_k)).
        while len(self._pending) > self.options.defer_epochs:
            yk, Gk, thk = self._pending.popleft()
            self._update(yk - Gk @ (self._theta - thk), Gk)
        return events

    def _update(self, y: F64, G: F64) -> None:
        """Huber-inflated EKF update (Joseph form), noise ``f I``, ``f = max(1, |nu|/(k sqrt m))``.

        While a detected reference settles, only its parameters are updated (the others are
        held), so re-estimating it cannot drag the good ones.
        """
        n3 = 3 * self.n_refs
        cols = (
            np.array(sorted({j for s in self._settling for j in self._cols(s.ref_index)}))
            if self._settling
            else np.arange(n3)
        )
        Gs = G[:, cols]
        Ps = self._P[np.ix_(cols, cols)]
        k = y.shape[0]
        S = Gs @ Ps @ Gs.T + np.eye(k)
        nu = np.linalg.solve(np.linalg.cholesky(S), y)
        f = max(1.0, float(np.linalg.norm(nu)) / (self.options.huber_k * math.sqrt(k)))
        Sf = Gs @ Ps @ Gs.T + f * np.eye(k)
        K = np.zeros((n3, k))
        K[cols] = np.linalg.solve(Sf, Gs @ Ps).T  # gain of the held parameters is 0
        IKG = np.eye(n3) - K @ G
        self._theta = self._theta + K @ y
        P = IKG @ self._P @ IKG.T + f * (K @ K.T)
        self._P = 0.5 * (P + P.T)

    def _glr(self) -> tuple[F64, F64, list[int]]:
        """Per reference over the window: T_i, the change estimate (3,) and rank of A_i."""
        A, c, craw = self._win.sums()
        n = self.n_refs
        T = np.zeros(n)
        delta = np.zeros((n, 3))
        ranks: list[int] = []
        # One call for every reference's 3x3 block: the same LAPACK routine per matrix as one
        # call each (bit for bit), without the per-call overhead.
        lams, vecs = np.linalg.eigh(A)
        for i in range(n):
            lam, V = lams[i], vecs[i]
            obs = lam > self.options.observable_eig_ratio * max(float(lam.max()), 1e-300)
            Ap = (V[:, obs] / lam[obs][None, :]) @ V[:, obs].T  # A_i^+ on the observed subspace
            T[i] = float(c[i] @ Ap @ c[i])
            delta[i] = Ap @ craw[i]
            ranks.append(int(np.sum(obs)))
        return T, delta, ranks

    def _test(self, t: float, *, detect: bool) -> tuple[list[ReferenceEvent], float]:
        """Run the window test; returns events and max_i T_i / threshold_i."""
        T, delta, ranks = self._glr()
        thr = np.array(
            [self.options.chi2_threshold[max(0, min(rk, 3) - 1)] if rk else np.inf for rk in ranks]
        )
        level = float(np.max(T / thr))
        order = np.argsort(-(T - thr))
        best = int(order[0])
        settling = any(s.ref_index == best for s in self._settling)
        if not detect or T[best] <= thr[best] or settling:
            if level < self.options.suspect_fraction and len(self._win) == self.options.window:
                self._ambiguous_hold = 0  # consistent again
            return [], level
        # T_best - T_j is the log-likelihood ratio (x2) of "best moved" against "j moved".
        cands = tuple(
            int(j) for j in np.argsort(-T) if T[best] - T[j] < self.options.isolation_margin
        )
        d = delta[best]
        mag = float(np.hypot(d[0], d[1]))
        rid = self.ref_ids[best]
        if len(cands) == 1:
            msg = (
                f"reference {rid} appears moved by ~{mag:.0f} mm (dx {d[0]:+.0f}, dy "
                f"{d[1]:+.0f} mm; bias change {d[2]:+.0f} mm; GLR {T[best]:.0f} > "
                f"{thr[best]:.0f}); corrected in the observed directions"
            )
            before = self._theta.copy()
            cols = self._cols(best)
            self._theta[cols] += d
            self._P[cols, :] = 0.0
            self._P[:, cols] = 0.0
            self._P[np.ix_(cols, cols)] = np.eye(3) * self.options.reopen_sigma_mm**2
            self._settling.append(_Settling(best, [float(x) for x in before[cols]], 0, t))
            self._win.clear()
            self._pending.clear()
            kind: Literal["moved", "ambiguous"] = "moved"
        else:
            if self._ambiguous_hold > 0:
                return [], level
            names = ", ".join(self.ref_ids[j] for j in cands)
            msg = (
                f"ranges inconsistent (GLR {T[best]:.0f} > {thr[best]:.0f}): reference {rid} "
                f"appears moved by ~{mag:.0f} mm, but {names} explain the data about as well; "
                "not corrected (stand on a calibration mark, re-survey or recalibrate)"
            )
            self._ambiguous_hold = self.options.settle_epochs
            kind = "ambiguous"
        event = ReferenceEvent(
            kind=kind,
            ref_index=best,
            ref_id=rid,
            t_s=t,
            displacement_mm=(float(d[0]), float(d[1])),
            bias_change_mm=float(d[2]),
            magnitude_mm=mag,
            statistic=float(T[best]),
            threshold=float(thr[best]),
            candidates=cands,
            message=msg,
        )
        return [event], level

    def _advance_settling(self, t: float) -> list[ReferenceEvent]:
        events: list[ReferenceEvent] = []
        keep: list[_Settling] = []
        for s in self._settling:
            s.epochs += 1
            if s.epochs < self.options.settle_epochs:
                keep.append(s)
                continue
            cols = self._cols(s.ref_index)
            d = self._theta[cols] - np.array(s.theta_before)
            mag = float(np.hypot(d[0], d[1]))
            rid = self.ref_ids[s.ref_index]
            events.append(
                ReferenceEvent(
                    "corrected",
                    s.ref_index,
                    rid,
                    t,
                    (float(d[0]), float(d[1])),
                    float(d[2]),
                    mag,
                    0.0,
                    0.0,
                    (s.ref_index,),
                    f"reference {rid} re-estimated: moved by {mag:.0f} mm (dx {d[0]:+.0f}, dy "
                    f"{d[1]:+.0f} mm; bias {d[2]:+.0f} mm) since {s.t_detect:.1f} s",
                )
            )
        self._settling = keep
        return events

    # ---- state -------------------------------------------------------------------------

    def to_state(self) -> dict[str, Any]:
        """JSON-safe state (restoring it continues bit-for-bit)."""
        return {
            "kind": STATE_KIND,
            "version": STATE_VERSION,
            "ref_ids": list(self.ref_ids),
            "theta": self._theta.tolist(),
            "covariance": self._P.tolist(),
            "scale": self.scale,
            "field": None if self.field is None else self.field.to_document(),
            "options": {
                k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.options).items()
            },
            "t_last": self._t_last,
            "epochs": self.epochs,
            "window": [[w[0].tolist(), w[1].tolist(), w[2].tolist()] for w in self._win],
            "settling": [asdict(s) for s in self._settling],
            "ambiguous_hold": self._ambiguous_hold,
            "rejects": list(self._rejects),
            "pending": [[y.tolist(), g.tolist(), th.tolist()] for y, g, th in self._pending],
        }

    @staticmethod
    def from_state(state: Mapping[str, Any]) -> OnlineReferenceUpdater:
        """Inverse of :meth:`to_state`; ``EstimationError`` for a foreign or malformed state."""
        if state.get("kind") != STATE_KIND or state.get("version") != STATE_VERSION:
            raise EstimationError(
                f"not an updater state of version {STATE_VERSION} "
                f"(kind={state.get('kind')!r}, version={state.get('version')!r})"
            )
        try:
            ids = [str(x) for x in state["ref_ids"]]
            n = len(ids)
            theta = np.array(state["theta"], dtype=np.float64)
            opts_doc = dict(state["options"])
            opts_doc["chi2_threshold"] = tuple(float(x) for x in opts_doc["chi2_threshold"])
            options = UpdaterOptions(**opts_doc)
            field_doc = state.get("field")
            up = OnlineReferenceUpdater(
                ids,
                theta[: 2 * n].reshape(n, 2),
                theta[2 * n :],
                np.array(state["covariance"], dtype=np.float64),
                scale=float(state["scale"]),
                field=None if field_doc is None else ResidualField.from_document(field_doc),
                options=options,
            )
            up._P = np.array(state["covariance"], dtype=np.float64)
            up._t_last = None if state["t_last"] is None else float(state["t_last"])
            up.epochs = int(state["epochs"])
            for a, c, cr in state["window"]:
                up._win.append(
                    (
                        np.array(a, dtype=np.float64),
                        np.array(c, dtype=np.float64),
                        np.array(cr, dtype=np.float64),
                    )
                )
            up._ambiguous_hold = int(state.get("ambiguous_hold", 0))
            up._rejects.extend(bool(x) for x in state.get("rejects", []))
            for y, g, th in state.get("pending", []):
                up._pending.append(
                    (
                        np.array(y, dtype=np.float64),
                        np.array(g, dtype=np.float64).reshape(len(y), -1),
                        np.array(th, dtype=np.float64),
                    )
                )
            up._settling = [
                _Settling(
                    int(s["ref_index"]),
                    [float(x) for x in s["theta_before"]],
                    int(s["epochs"]),
                    float(s["t_detect"]),
                )
                for s in state["settling"]
            ]
        except (KeyError, TypeError, ValueError) as exc:
            raise EstimationError(f"malformed updater state: {exc}") from exc
        return up


__all__ = [
    "CHI2_1E6",
    "OnlineReferenceUpdater",
    "PaperRPUM",
    "ReferenceEvent",
    "RpumInfo",
    "UpdaterOptions",
    "chi2_quantile",
    "chi2_sf",
]
