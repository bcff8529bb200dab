"""Reference extraction: one X2 revolution -> a range (and bearing) to each reference.

The X2 has no intensity channel, so a reference is found by *geometry*: where it is
predicted to be from the current pose, its kind and size, and the surface it stands on.

Frames and units (see ``lidar_ips.core.x2`` and ``lidar_ips.core.site``): room frame in
mm, bearings CCW from +x in degrees; X2 angles grow clockwise; a return at X2 angle ``a``
from a node with heading ``h`` lies at room bearing ``h - a``. Times are node-clock seconds.

Per reference, per revolution (:func:`extract`):

1. **Prediction.** From the prior pose ``s`` and the reference point ``r``: range
   ``D = |r - s|``, room bearing ``beta``, and the target's angular extent seen from ``s``
   (plate: the bearings of its two edges; pole: ``+-asin(R / D)``). A plate whose face
   looks away (incidence above ``max_incidence_deg``), a target out of the sensor's range,
   or one behind an outline wall is ``not_visible``.
2. **Window.** Returns whose room bearing (at the prior heading) lies within the extent
   widened by ``U = k * sigma_angle`` (the prior's angular uncertainty at range ``D``,
   ``sigma_angle^2 = sigma_heading^2 + (sigma_xy / D)^2``) plus ``context_deg`` of
   background on each side. Boolean masks over the whole revolution, wrap-safe at 0/360.
3. **Template posterior.** For each heading correction ``delta`` on a grid over
   ``[-U, U]`` (one correction per target: it absorbs heading error and the lateral part
   of the position error) each window return is assigned to the target's *core* (its
   extent shrunk by ``edge_margin_mm`` against mixed pixels), the edge band (ignored), or
   the background. Core returns are compared with the target surface (plate line, pole
   circle), background returns with the outline wall behind the target; each group gets a
   free range offset (position error along the line of sight, a surface's bias), and the
   cost is a truncated quadratic ``sum min(z^2, T^2) - 1``. With a Gaussian prior on
   ``delta`` this gives a posterior over where the target is (a likelihood-field template
   match, cf. Olson, "Real-time correlative scan matching", ICRA 2009, in one dimension).
   The *evidence* is the cost of "everything is background" minus the best cost.
4. **Selection.** With evidence (the target is distinguishable from its wall) the
   returns are the core at the best ``delta``; the measured centre bearing is the local
   posterior mean. Without evidence (a plate whose rough-surface bias puts its returns
   level with its wall, or a person in front) returns are selected purely by *where the
   target is predicted to be*: the core shrunk by ``U`` at ``delta = 0``, i.e. returns that
   hit the target whatever the true pose inside the prior's ``k``-sigma region. A
   candidate surface is never required to *look* like a target, so a bias that places the
   returns level with or behind the wall line does not lose the target.
5. **Fit** (all references at once, vectorised). Plate: the line of the face, fitted by
   IRLS (Huber, hard rejection) in the plate's own frame with its orientation held near
   the surveyed ``facing_deg`` (a Gaussian prior on the slope), so a single return already
   gives the face line (perpendicular offset along the known normal). Pole: the circle of
   known radius, by Gauss-Newton over its centre in polar form ``(D, psi)`` with the
   template posterior as prior on ``psi``. Both start from a mode-seeking seed (the return
   with most neighbours within 3 sigma), so a second surface inside the gate cannot drag
   the start; a second surface as large as the first is reported ``ambiguous``.

**Observation semantics** (``RangeObservation``):

* ``range_mm``: distance from the X2's rotation axis to the reference point. Pole: the
  fitted axis, ``|c - s|``. Plate: the point where the line of sight towards the face
  centre meets the fitted face line; the line of sight is the predicted centre bearing
  corrected by the template's ``delta``. An error ``e`` in that bearing moves the point
  along the face and changes the range by ``D * e * tan(incidence)`` (small for plates
  facing the node), which is included in ``sigma_mm``.
* ``x2_angle_deg``: X2 angle of the centre, ``h + delta - beta`` (pole: ``- psi`` too);
  ``sigma_angle_deg`` is the posterior std. When the edges were not resolved it is the
  prior's ``sigma_angle``: the bearing was then *not* measured.
* ``t_s``: the time at which the beam pointed at the centre: each used return's time
  moved by its angular distance to the centre over the rotation rate, averaged. The
  returns of one target span 1-3 beams (0.3-1 ms at 3 kHz); at 1.4 m/s that is <= 1.4 mm
  of travel, below the range noise, so they are treated as simultaneous. Different
  targets are seen up to a revolution (1/6 s, 233 mm) apart, hence a time per observation.
* ``sigma_mm``: ``sqrt(max(1, chi2/dof) * sigma_fit^2 + sigma_lateral^2)``, where
  ``sigma_fit`` is the fit's covariance with per-return noise
  ``sigma(d) = sqrt(sigma0^2 + (k d_m^2)^2)`` (so ``~ sigma(d) / sqrt(n_eff)``, ``n_eff`` the
  sum of robust weights) and ``chi2/dof`` inflates it when the residuals exceed the law.
* ``fit_rms_mm``: weighted RMS of the used returns' residuals to the fitted surface,
  along the beam. ``n_samples``: returns with non-zero robust weight.

Returns split across the revolution boundary (a target at X2 angle ~0) are one
revolution apart in time; only the part containing the return nearest the predicted
centre is kept. Input must be at most one revolution.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from lidar_ips.core.observations import RangeObservation, ReferenceStatus, RejectReason
from lidar_ips.core.site import Site

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
BOOL = npt.NDArray[np.bool_]

NOMINAL_RATE_DEG_S = 6.0 * 360.0
"""X2 rotation rate at its typical 6 Hz, used when a revolution is too short to measure it."""


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class PosePrior:
    """The pose expected at this revolution and its 1-sigma uncertainty.

    ``x_mm, y_mm``: room frame; ``heading_deg``: room bearing of the X2's 0 mark;
    ``sigma_xy_mm``: per-axis position std; ``sigma_heading_deg``: heading std. The
    uncertainties set the search windows and gates, so they should be honest (a tracker's
    covariance, or generous values after a gap).
    """

    x_mm: float
    y_mm: float
    heading_deg: float
    sigma_xy_mm: float = 30.0
    sigma_heading_deg: float = 1.0

    def __post_init__(self) -> None:
        for name in ("x_mm", "y_mm", "heading_deg", "sigma_xy_mm", "sigma_heading_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PosePrior.{name} must be finite, got {getattr(self, name)}")
        if self.sigma_xy_mm < 0 or self.sigma_heading_deg < 0:
            raise ValueError("PosePrior sigmas must be >= 0")

    def scaled(self, factor: float) -> PosePrior:
        """The same pose with both uncertainties multiplied by ``factor``."""
        return PosePrior(
            self.x_mm,
            self.y_mm,
            self.heading_deg,
            self.sigma_xy_mm * factor,
            self.sigma_heading_deg * factor,
        )


@dataclass(frozen=True)
class ExtractionConfig:
    """Tunables of :func:`extract` (defaults suit the X2 and 160 mm plates / 60 mm poles).

    Sensor: ``noise_sigma0_mm`` and ``noise_k_mm_per_m2`` are the range-noise law
    ``sigma(d) = sqrt(s0^2 + (k d_m^2)^2)`` (accuracy study section 1, nominal model);
    ``surface_sigma_mm`` is added in quadrature for target texture. ``min_range_mm`` /
    ``max_range_mm``: the X2's specified 0.12-8 m. ``max_incidence_deg``: a plate seen more
    obliquely than this is not used (few returns, spot-smear bias).

    Windows and gates: ``gate_sigmas`` (k) scales the prior's uncertainty into the
    angular search half-width and into the range gate ``range_gate_mm + k sigma_xy +
    k sigma(d)``; ``range_gate_mm`` covers survey error and surface bias (the study's C
    bias is up to 60 mm). ``context_deg``: background kept either side of the target (two
    beams at 6 Hz). ``edge_margin_mm``: the target's extent is shrunk by this much at each
    edge before returns count as "on target" (beam footprint, mixed pixels).
    ``grid_step_deg``/``max_grid``: resolution and size of the heading-correction grid.

    Decision: ``truncation_sigmas`` (T) caps a return's cost; ``evidence_min`` is the cost
    drop (in chi-square units) that counts as "target distinguishable from background";
    ``ambiguity_margin`` the log-posterior gap below which a second location makes the
    target ambiguous; ``background_cost`` is a background return's cost when the site has
    no outline to predict the wall.

    Fit: ``min_samples_plate``/``min_samples_pole`` used returns (1 is enough with the
    known facing / known radius: the fit is regularised); ``facing_sigma_deg`` is the prior
    std of a plate's orientation around ``facing_deg``; ``huber_k`` and ``reject_sigmas``
    are the IRLS weights (Huber threshold, hard rejection); ``wall_tolerance_mm``: an
    outline wall this much nearer than the target hides it.
    """

    noise_sigma0_mm: float = 2.0
    noise_k_mm_per_m2: float = 0.5
    surface_sigma_mm: float = 1.0
    min_range_mm: float = 120.0
    max_range_mm: float = 8000.0
    max_incidence_deg: float = 75.0
    gate_sigmas: float = 3.0
    range_gate_mm: float = 150.0
    context_deg: float = 1.5
    edge_margin_mm: float = 12.0
    grid_step_deg: float = 0.05
    max_grid: int = 401
    truncation_sigmas: float = 3.0
    evidence_min: float = 6.0
    ambiguity_margin: float = 2.0
    select_probability: float = 0.9
    band_penalty: float = 1.0
    background_cost: float = 4.0
    min_samples_plate: int = 1
    min_samples_pole: int = 1
    facing_sigma_deg: float = 5.0
    huber_k: float = 1.5
    reject_sigmas: float = 4.0
    wall_tolerance_mm: float = 100.0
    irls_iterations: int = 3

    def __post_init__(self) -> None:
        positive = (
            "noise_sigma0_mm",
            "max_range_mm",
            "max_incidence_deg",
            "gate_sigmas",
            "grid_step_deg",
            "truncation_sigmas",
            "facing_sigma_deg",
            "huber_k",
            "reject_sigmas",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"ExtractionConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.max_grid < 3:
            raise ValueError("ExtractionConfig.max_grid must be >= 3")
        if self.min_samples_plate < 1 or self.min_samples_pole < 1:
            raise ValueError("ExtractionConfig.min_samples_* must be >= 1")
        if self.irls_iterations < 1:
            raise ValueError("ExtractionConfig.irls_iterations must be >= 1")


DEFAULT_CONFIG = ExtractionConfig()


def noise_sigma_mm(distance_mm: npt.ArrayLike, config: ExtractionConfig = DEFAULT_CONFIG) -> F64:
    """Range std of one X2 return, ``sigma(d) = sqrt(s0^2 + (k d_m^2)^2)`` mm, elementwise."""
    d_m = np.asarray(distance_mm, dtype=np.float64) * 1e-3
    return np.sqrt(config.noise_sigma0_mm**2 + (config.noise_k_mm_per_m2 * d_m * d_m) ** 2)


@dataclass(frozen=True, eq=False)
class ReferenceMap:
    """The site's targets and walls as arrays, built once per site (``from_site``).

    ``ref_xy``: (n, 2) reference points (plate face centre / pole axis), room frame, mm;
    ``is_pole``: (n,); ``radius_mm``: (n,) (0 for plates); ``width_mm``: (n,) (0 for poles);
    ``facing_deg``: (n,) plate facing, NaN = "faces the node"; ``walls``: (e, 2, 2) outline
    edges (empty without an outline).
    """

    ref_xy: F64
    is_pole: BOOL
    radius_mm: F64
    width_mm: F64
    facing_deg: F64
    walls: F64

    @property
    def n_refs(self) -> int:
        return int(self.ref_xy.shape[0])

    @classmethod
    def from_site(cls, site: Site, ref_xy: npt.ArrayLike | None = None) -> ReferenceMap:
        """Arrays of ``site``; ``ref_xy`` (n, 2), if given, replaces the surveyed points."""
        refs = site.reference_points
        xy = site.ref_xy() if ref_xy is None else np.asarray(ref_xy, dtype=np.float64)
        if xy.shape != (len(refs), 2):
            raise ValueError(f"ref_xy must have shape ({len(refs)}, 2), got {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("ref_xy must be finite")
        is_pole = np.array([r.kind == "pole" for r in refs], dtype=np.bool_)
        radius = np.array(
            [(r.radius_mm or 0.0) if r.kind == "pole" else 0.0 for r in refs], dtype=np.float64
        )
        if np.any(is_pole & ~(radius > 0)):
            bad = [r.id for r in refs if r.kind == "pole" and not (r.radius_mm or 0) > 0]
            raise ValueError(f"poles need radius_mm > 0: {bad}")
        width = np.array(
            [r.plate_width_mm if r.kind == "plate" else 0.0 for r in refs], dtype=np.float64
        )
        facing = np.array(
            [math.nan if r.facing_deg is None else float(r.facing_deg) for r in refs],
            dtype=np.float64,
        )
        outline = site.outline_array()
        if outline is None or outline.shape[0] < 2:
            walls = np.zeros((0, 2, 2), dtype=np.float64)
        else:
            walls = np.stack([outline, np.roll(outline, -1, axis=0)], axis=1)
        return cls(
            xy.reshape(-1, 2).copy(), is_pole, radius, width, facing, walls.astype(np.float64)
        )

    def with_ref_xy(self, ref_xy: npt.ArrayLike) -> ReferenceMap:
        xy = np.asarray(ref_xy, dtype=np.float64)
        if xy.shape != self.ref_xy.shape:
            raise ValueError(f"ref_xy must have shape {self.ref_xy.shape}, got {xy.shape}")
        return ReferenceMap(
            xy.copy(), self.is_pole, self.radius_mm, self.width_mm, self.facing_deg, self.walls
        )


# --------------------------------------------------------------------------- helpers


def _wrap180(x: F64) -> F64:
    return np.asarray((x + 180.0) % 360.0 - 180.0, dtype=np.float64)


def _group_starts(sorted_ids: I64) -> tuple[I64, I64]:
    """Start offsets of the runs of equal values in ``sorted_ids`` and each element's run."""
    k = sorted_ids.shape[0]
    change = np.empty(k, dtype=np.bool_)
    change[0] = True
    np.not_equal(sorted_ids[1:], sorted_ids[:-1], out=change[1:])
    starts = np.flatnonzero(change)
    run = np.cumsum(change) - 1
    return starts, run


class _Raw(NamedTuple):
    """Per considered reference (aligned with ``refs``): what :func:`_run` found."""

    refs: I64
    used: BOOL
    reason: list[RejectReason | None]
    detail: list[str]
    evidence: F64
    range_mm: F64
    x2_angle_deg: F64
    t_s: F64
    sigma_mm: F64
    sigma_angle_deg: F64
    n_samples: I64
    fit_rms_mm: F64


def _as_1d(name: str, x: npt.ArrayLike) -> F64:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    return a


# --------------------------------------------------------------------------- core


def _run(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    rmap: ReferenceMap,
    prior: PosePrior,
    config: ExtractionConfig,
    search_scale: float,
    only: Iterable[int] | None,
) -> _Raw:
    t_all = _as_1d("t_s", t_s)
    a_all = _as_1d("angle_deg", angle_deg)
    d_all = _as_1d("distance_mm", distance_mm)
    if not (t_all.shape == a_all.shape == d_all.shape):
        raise ValueError(
            f"t_s, angle_deg and distance_mm must have equal shapes, got "
            f"{t_all.shape}, {a_all.shape}, {d_all.shape}"
        )
    if not search_scale > 0:
        raise ValueError(f"search_scale must be > 0, got {search_scale}")
    if only is None:
        refs = np.arange(rmap.n_refs, dtype=np.int64)
    else:
        refs = np.unique(np.asarray(list(only), dtype=np.int64))
        if refs.size and (refs[0] < 0 or refs[-1] >= rmap.n_refs):
            raise ValueError(f"reference indices out of range 0..{rmap.n_refs - 1}: {refs}")
    n = refs.shape[0]
    cfg = config
    k_sig = cfg.gate_sigmas
    nan = np.full(n, np.nan)
    used = np.zeros(n, dtype=np.bool_)
    reason: list[RejectReason | None] = [None] * n
    detail = [""] * n
    evidence = nan.copy()
    out_range, out_angle, out_t = nan.copy(), nan.copy(), nan.copy()
    out_sigma, out_sigma_a, out_rms = nan.copy(), nan.copy(), nan.copy()
    out_n = np.zeros(n, dtype=np.int64)

    def result() -> _Raw:
        return _Raw(
            refs, used, reason, detail, evidence, out_range, out_angle, out_t,
            out_sigma, out_sigma_a, out_n, out_rms,
        )  # fmt: skip

    if n == 0:
        return result()

    # ---- 1. prediction (all considered refs at once)
    sx, sy, h = prior.x_mm, prior.y_mm, prior.heading_deg
    sig_xy = prior.sigma_xy_mm * search_scale
    sig_h = prior.sigma_heading_deg * search_scale
    rxy = rmap.ref_xy[refs]
    rel = rxy - np.array([sx, sy])
    D = np.hypot(rel[:, 0], rel[:, 1])
    D = np.maximum(D, 1e-6)
    beta = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    pole = rmap.is_pole[refs]
    R = rmap.radius_mm[refs]
    width = rmap.width_mm[refs]
    facing = rmap.facing_deg[refs]
    facing = np.where(np.isnan(facing), beta + 180.0, facing)
    # Plate normal relative to the line of sight; incidence alpha: cos(alpha) = -cos(nu).
    nu = _wrap180(facing - beta)
    nu_r = np.radians(nu)
    cos_nu, sin_nu = np.cos(nu_r), np.sin(nu_r)
    cos_alpha = np.where(pole, 1.0, -cos_nu)
    f_r = np.radians(facing)
    tx, ty = -np.sin(f_r) * width / 2, np.cos(f_r) * width / 2
    xi_e1 = _wrap180(np.degrees(np.arctan2(rel[:, 1] + ty, rel[:, 0] + tx)) - beta)
    xi_e2 = _wrap180(np.degrees(np.arctan2(rel[:, 1] - ty, rel[:, 0] - tx)) - beta)
    half_pole = np.degrees(np.arcsin(np.clip(R / D, 0.0, 1.0)))
    ext_lo = np.where(pole, -half_pole, np.minimum(xi_e1, xi_e2))
    ext_hi = np.where(pole, half_pole, np.maximum(xi_e1, xi_e2))
    margin = np.degrees(cfg.edge_margin_mm * np.where(pole, 1.0, np.abs(cos_alpha)) / D)
    core_lo = ext_lo + margin
    core_hi = ext_hi - margin
    mid = (ext_lo + ext_hi) / 2
    thin = core_lo > core_hi
    core_lo = np.where(thin, mid, core_lo)
    core_hi = np.where(thin, mid, core_hi)
    sig_a = np.sqrt(sig_h**2 + np.degrees(sig_xy / D) ** 2)
    U = k_sig * sig_a
    gate = np.full(n, cfg.range_gate_mm + k_sig * sig_xy)

    surface_range = D - R
    out_of_range = (surface_range > cfg.max_range_mm) | (surface_range < cfg.min_range_mm)
    away = ~pole & (cos_alpha < math.cos(math.radians(cfg.max_incidence_deg)))

    # Outline: the wall behind each target (background model) and walls in front (hidden).
    p_w = np.full(n, np.nan)
    nu_w = np.zeros(n)
    blocked = np.zeros(n, dtype=np.bool_)
    if rmap.walls.shape[0]:
        P = rmap.walls[:, 0, :]
        E = rmap.walls[:, 1, :] - P
        ux, uy = (rel[:, 0] / D)[:, None], (rel[:, 1] / D)[:, None]
        wx, wy = (P[:, 0] - sx)[None, :], (P[:, 1] - sy)[None, :]
        ex, ey = E[None, :, 0], E[None, :, 1]
        den = ux * ey - uy * ex  # u x e
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (wx * ey - wy * ex) / den  # (w x e) / (u x e)
            mu = (wx * uy - wy * ux) / den  # (w x u) / (u x e)
        hit = (np.abs(den) > 1e-12) & (mu >= 0) & (mu <= 1) & (lam > 0)
        front = D[:, None] - cfg.wall_tolerance_mm
        blocked = np.any(hit & (lam < front), axis=1)
        behind = hit & (lam >= front)
        lam_b = np.where(behind, lam, np.inf)
        j = np.argmin(lam_b, axis=1)
        has = np.isfinite(lam_b[np.arange(n), j])
        # Normal of edge j oriented away from the sensor; p_w its distance from the sensor.
        nx, ny = E[j, 1], -E[j, 0]
        nl = np.hypot(nx, ny)
        nx, ny = nx / nl, ny / nl
        flip = (nx * ux[:, 0] + ny * uy[:, 0]) < 0
        nx, ny = np.where(flip, -nx, nx), np.where(flip, -ny, ny)
        pw = nx * (P[j, 0] - sx) + ny * (P[j, 1] - sy)
        p_w = np.where(has, pw, np.nan)
        nu_w = _wrap180(np.degrees(np.arctan2(ny, nx)) - beta)

    visible = ~(out_of_range | away | blocked)
    for i in np.flatnonzero(~visible).tolist():
        reason[i] = RejectReason.NOT_VISIBLE
        if out_of_range[i]:
            detail[i] = f"predicted range {surface_range[i]:.0f} mm outside the sensor's range"
        elif away[i]:
            inc = math.degrees(math.acos(max(-1.0, min(1.0, float(cos_alpha[i])))))
            detail[i] = f"plate faces away (incidence {inc:.0f} deg)"
        else:
            detail[i] = "an outline wall lies between the node and the target"
    cand = np.flatnonzero(visible)
    if cand.size == 0:
        return result()

    # ---- 2. windows (wrap-safe masks over the whole revolution)
    ok = (d_all > 0) & np.isfinite(d_all) & np.isfinite(a_all)
    phi = h - a_all  # room bearing of each return at the prior heading
    XI = _wrap180(phi[None, :] - beta[cand, None])
    win_lo = ext_lo[cand] - U[cand] - cfg.context_deg
    win_hi = ext_hi[cand] + U[cand] + cfg.context_deg
    mask = (XI >= win_lo[:, None]) & (XI <= win_hi[:, None]) & ok[None, :]
    gi, ki = np.nonzero(mask)
    if gi.size == 0:
        for i in cand.tolist():
            reason[i] = RejectReason.TOO_FEW_SAMPLES
            detail[i] = "no returns in the search window"
        return result()
    xi = XI[gi, ki]
    ci = cand[gi]  # considered-ref index of each window return
    d = d_all[ki]
    t = t_all[ki]

    # Rotation rate: X2 angles grow with time; 500 samples per revolution at 6 Hz.
    span_t = float(t_all[-1] - t_all[0]) if t_all.size > 1 else 0.0
    if t_all.size > 100 and span_t > 0:
        rate = float(np.mod(a_all[-1] - a_all[0], 360.0)) / span_t
        if not 0.3 * NOMINAL_RATE_DEG_S < rate < 3.0 * NOMINAL_RATE_DEG_S:
            rate = NOMINAL_RATE_DEG_S
    else:
        rate = NOMINAL_RATE_DEG_S
    # Time at which the beam pointed at the predicted centre, from each return.
    t_c = t + xi / rate
    starts, grp = _group_starts(ci)
    absxi = np.abs(xi)
    nearest = absxi == np.minimum.reduceat(absxi, starts)[grp]
    t_ref = np.add.reduceat(t_c * nearest, starts) / np.add.reduceat(nearest, starts)
    same_sweep = np.abs(t_c - t_ref[grp]) < 0.25 * 360.0 / rate
    if not np.all(same_sweep):  # the window straddles the revolution boundary
        xi, ci, d, t, t_c = xi[same_sweep], ci[same_sweep], d[same_sweep], t[same_sweep], t_c[same_sweep]
        starts, grp = _group_starts(ci)
    K = xi.shape[0]
    gref = ci[starts]  # considered-ref index of each group
    ng = gref.shape[0]
    for i in np.setdiff1d(cand, gref).tolist():
        reason[i] = RejectReason.TOO_FEW_SAMPLES
        detail[i] = "no returns in the search window"

    sig = np.sqrt(noise_sigma_mm(d, cfg) ** 2 + cfg.surface_sigma_mm**2)
    gate_k = gate[ci] + k_sig * sig
    pole_k = pole[ci]
    D_k = D[ci]

    # ---- 3. template posterior over the heading correction delta (deg)
    Umax = float(np.max(U[gref]))
    step = cfg.grid_step_deg
    if Umax < step / 2:
        half = 0
    else:
        half = math.ceil(Umax / step)
        if 2 * half + 1 > cfg.max_grid:
            half = (cfg.max_grid - 1) // 2
            step = Umax / half
    delta = step * np.arange(-half, half + 1, dtype=np.float64)
    G = delta.shape[0]
    delta_full = np.append(delta, 0.0)  # last column: the "no target" hypothesis
    dr = np.radians(delta_full)
    cd, sd = np.cos(dr), np.sin(dr)
    X = xi[:, None] + delta_full[None, :]
    on = (X >= core_lo[ci, None]) & (X <= core_hi[ci, None])
    on[:, -1] = False
    band = (X > (ext_lo - margin)[ci, None]) & (X < (ext_hi + margin)[ci, None]) & ~on
    band[:, -1] = False
    off = ~(on | band)

    # Target range along each (shifted) beam: plate line rho = D cos(nu) / cos(X - nu),
    # cos(X - nu) = cos(xi - nu) cos(delta) - sin(xi - nu) sin(delta).
    a1 = np.radians(xi - nu[ci])
    den_t = np.cos(a1)[:, None] * cd - np.sin(a1)[:, None] * sd
    with np.errstate(divide="ignore", invalid="ignore"):
        rho_t = (D_k * cos_nu[ci])[:, None] / den_t
        if np.any(pole_k):
            # Circle: rho = D cos X - sqrt(R^2 - D^2 sin^2 X); |X| is a few degrees, so the
            # small-angle forms are exact to < 0.01 mm.
            Xr = np.radians(X)
            Dp = D_k[:, None]
            rho_p = Dp * (1 - 0.5 * Xr * Xr) - np.sqrt(
                np.maximum(R[ci, None] ** 2 - (Dp * Xr) ** 2, 0.0)
            )
            rho_t = np.where(pole_k[:, None], rho_p, rho_t)
        # Background: the wall behind, rho_w = p_w / cos(X - nu_w) (only facing rays).
        a2 = np.radians(xi - nu_w[ci])
        den_w = np.cos(a2)[:, None] * cd - np.sin(a2)[:, None] * sd
        rho_w = np.where(den_w > 0.05, p_w[ci, None] / den_w, np.inf)
    e_t = d[:, None] - rho_t
    e_w = d[:, None] - rho_w
    gk = gate_k[:, None]
    in_t = on & (np.abs(e_t) <= gk)
    in_w = off & (np.abs(e_w) <= gk)
    # Free range offsets per group and hypothesis: gated means (robust to occluders).
    c_t = np.add.reduceat(np.where(in_t, e_t, 0.0), starts, axis=0) / np.maximum(
        np.add.reduceat(in_t, starts, axis=0), 1
    )
    c_w = np.add.reduceat(np.where(in_w, e_w, 0.0), starts, axis=0) / np.maximum(
        np.add.reduceat(in_w, starts, axis=0), 1
    )
    inv_sig = (1.0 / sig)[:, None]
    T2 = cfg.truncation_sigmas**2
    z_t = (e_t - c_t[grp]) * inv_sig
    zt2 = np.fmin(z_t * z_t, T2)
    z_w = (e_w - c_w[grp]) * inv_sig
    zw2 = np.fmin(z_w * z_w, T2)
    nowall = np.isnan(p_w[ci])
    if np.any(nowall):
        zw2 = np.where(nowall[:, None], cfg.background_cost, zw2)
    # Edge band: either explanation, plus a penalty so the template prefers the shifts that
    # put the target's returns in its core (the band is where we are unsure).
    cost = np.where(on, zt2, np.where(band, np.fmin(zt2, zw2) + cfg.band_penalty, zw2)) - 1.0
    L = np.add.reduceat(cost, starts, axis=0)  # (ng, G + 1)
    L_null = L[:, -1]
    sa_g = sig_a[gref]
    with np.errstate(divide="ignore", invalid="ignore"):
        prior_pen = np.where(sa_g[:, None] > 0, (delta[None, :] / sa_g[:, None]) ** 2, 0.0)
    logp = -0.5 * L[:, :-1] - 0.5 * prior_pen
    valid_cell = np.abs(delta)[None, :] <= U[gref, None] + 1e-9
    logp = np.where(valid_cell, logp, -np.inf)
    rows = np.arange(ng)
    jstar = np.argmax(logp, axis=1)
    lbest = logp[rows, jstar]
    ev = L_null - L[rows, jstar]
    evidence[gref] = ev
    post = np.exp(logp - lbest[:, None])  # 0 outside the valid cells
    post /= post.sum(axis=1, keepdims=True)
    d_hat = (post * delta).sum(axis=1)
    s_hat = np.sqrt(np.maximum((post * delta * delta).sum(axis=1) - d_hat**2, 0.0))
    s_hat = np.maximum(s_hat, step / math.sqrt(12.0))
    # A second location as good as the best (farther than the target's own width).
    width_g = (ext_hi - ext_lo)[gref]
    local = np.abs(delta[None, :] - delta[jstar][:, None]) <= width_g[:, None]
    second = np.max(np.where(local | ~valid_cell, -np.inf, logp), axis=1, initial=-np.inf)
    amb_g = (ev >= cfg.evidence_min) & ((lbest - second) < cfg.ambiguity_margin)
    # The returns where the target should be are explained better by the wall alone.
    contradicted = ev <= -cfg.evidence_min

    # ---- 4. selection: returns on the target's core with posterior probability >= p_select.
    # With evidence the posterior is sharp (the template found the edges); without it, it
    # is the prior, and the selection is purely by where the target is predicted to be.
    p_on = np.einsum("kj,kj->k", on[:, :-1], post[grp])
    sel = p_on >= cfg.select_probability
    # With evidence, the best shift's core and band returns that fit the target are on it too
    # (the posterior may hesitate between equivalent shifts that move one into the band).
    detected = ev >= cfg.evidence_min
    kk = np.arange(K)
    js = jstar[grp]
    z_best = z_t[kk, js]
    sel |= detected[grp] & (on[kk, js] | band[kk, js]) & (np.abs(z_best) <= 3.0)
    sel &= ~(amb_g | contradicted)[grp]

    Xs = np.radians(xi + d_hat[grp])  # shifted beam angle, relative to predicted centre
    with np.errstate(divide="ignore", invalid="ignore"):
        rho_plate = D_k * cos_nu[ci] / np.cos(Xs - nu_r[ci])
        rho_pole = D_k * np.cos(Xs) - np.sqrt(
            np.maximum(R[ci] ** 2 - (D_k * np.sin(Xs)) ** 2, 0.0)
        )
    e_s = d - np.where(pole_k, rho_pole, rho_plate)
    ing = sel & (np.abs(e_s) <= gate_k)
    near = sel & (e_s < -gate_k)
    n_sel = np.bincount(grp, weights=sel, minlength=ng)
    n_in = np.bincount(grp, weights=ing, minlength=ng)
    n_near = np.bincount(grp, weights=near, minlength=ng)
    min_n = np.where(pole[gref], cfg.min_samples_pole, cfg.min_samples_plate)
    enough = n_in >= min_n
    for g in np.flatnonzero(~enough | amb_g).tolist():
        i = int(gref[g])
        if amb_g[g]:
            reason[i] = RejectReason.AMBIGUOUS
            detail[i] = (
                f"two candidate locations within the +-{U[i]:.2f} deg search "
                f"(posterior gap {lbest[g] - second[g]:.1f})"
            )
        elif contradicted[g]:
            reason[i] = RejectReason.TOO_FEW_SAMPLES
            detail[i] = (
                f"the returns where the target is predicted fit its wall better "
                f"(evidence {ev[g]:.1f}): not there"
            )
        elif n_near[g] > 0:
            reason[i] = RejectReason.OCCLUDED
            detail[i] = f"{int(n_near[g])} return(s) on the target's bearing are nearer than it"
        elif n_sel[g] == 0:
            reason[i] = RejectReason.AMBIGUOUS
            detail[i] = (
                f"location too uncertain to select returns (evidence {ev[g]:.1f}, "
                f"search +-{U[i]:.2f} deg)"
            )
        else:
            reason[i] = RejectReason.TOO_FEW_SAMPLES
            detail[i] = f"{int(n_in[g])} return(s) on the target, {int(min_n[g])} needed"
    fit_g = enough & ~amb_g & ~contradicted
    if not np.any(fit_g):
        return result()

    # ---- 5. fit: mode-seeking seed, then IRLS (plates) / Gauss-Newton (poles)
    idx = np.flatnonzero(ing & fit_g[grp])
    fg = grp[idx]  # group of each fitted return
    fe, fs, fd, fX = e_s[idx], sig[idx], d[idx], Xs[idx]
    same = fg[:, None] == fg[None, :]
    close = same & (np.abs(fe[:, None] - fe[None, :]) <= 3.0 * fs[None, :])
    score = close.sum(axis=1) - np.abs(fX) * 1e-3  # ties: prefer the return nearest the centre
    fstarts, fgrp = _group_starts(fg)
    best = score == np.maximum.reduceat(score, fstarts)[fgrp]
    seed = np.add.reduceat(fe * best, fstarts) / np.add.reduceat(best, fstarts)
    hw = (np.abs(fe - seed[fgrp]) <= 3.0 * fs).astype(np.float64)
    fref = gref[fg]  # considered-ref index of each fitted return
    fpole = pole[fref]
    nf = fstarts.shape[0]
    fgroups = fg[fstarts]  # group id of each fitted group
    fr = gref[fgroups]  # considered-ref of each fitted group
    Dg = D[fr]
    result_range = np.full(nf, np.nan)
    result_sigma = np.full(nf, np.nan)
    result_sang = np.full(nf, np.nan)
    result_psi = np.zeros(nf)
    result_rms = np.full(nf, np.nan)
    n_used = np.zeros(nf)
    n_rej = np.zeros(nf)
    hk, rej = cfg.huber_k, cfg.reject_sigmas

    def robust_weights(z: F64) -> F64:
        az = np.abs(z)
        return np.where(az > rej, 0.0, np.minimum(1.0, hk / np.maximum(az, 1e-12)))

    plate_f = ~fpole
    if np.any(plate_f):
        # Plate frame: origin at the predicted face centre (D, 0) of the shifted sensor frame,
        # normal n = (cos nu, sin nu), tangent (-sin nu, cos nu): o = n.(p - r), tau = t.(p - r).
        cn, sn = cos_nu[fref], sin_nu[fref]
        px = fd * np.cos(fX) - D[fref]
        py = fd * np.sin(fX)
        o = px * cn + py * sn
        tau = -px * sn + py * cn
        so = fs * np.abs(cos_alpha[fref])
        so = np.maximum(so, 1e-3)
        lam_m = 1.0 / math.tan(math.radians(cfg.facing_sigma_deg)) ** 2
        w_h = np.where(plate_f, hw, 0.0)
        c = np.zeros(nf)
        m = np.zeros(nf)
        a11 = a12 = a22 = np.zeros(nf)
        for it in range(cfg.irls_iterations):
            w = w_h / (so * so)
            a11 = np.bincount(fgrp, w, nf)
            a12 = np.bincount(fgrp, w * tau, nf)
            a22 = np.bincount(fgrp, w * tau * tau, nf) + lam_m
            b1 = np.bincount(fgrp, w * o, nf)
            b2 = np.bincount(fgrp, w * tau * o, nf)
            det = a11 * a22 - a12 * a12
            det = np.where(det > 0, det, np.inf)
            c = (a22 * b1 - a12 * b2) / det
            m = (a11 * b2 - a12 * b1) / det
            z = (o - c[fgrp] - m[fgrp] * tau) / so
            if it < cfg.irls_iterations - 1:
                w_h = np.where(plate_f, robust_weights(z), 0.0) * (hw > 0)
        r_perp = o - c[fgrp] - m[fgrp] * tau
        neff = np.bincount(fgrp, w_h, nf)
        chi2 = np.bincount(fgrp, w_h * (r_perp / so) ** 2, nf)
        dof = neff - 2.0
        infl = np.where(dof > 0.5, np.maximum(1.0, chi2 / np.maximum(dof, 1e-9)), 1.0)
        sig_c = np.sqrt(a22 / det * infl)
        # Line of sight (1, 0) from the sensor meets o = c + m tau at D + c / (cos nu + m sin nu).
        den_l = cos_nu[fr] + m * sin_nu[fr]
        rng = Dg + c / den_l
        tan_a = np.sqrt(np.maximum(1.0 - cos_alpha[fr] ** 2, 0.0)) / np.abs(cos_alpha[fr])
        s_lat = Dg * np.radians(s_hat[fgroups]) * tan_a
        is_pl = ~pole[fr]
        result_range = np.where(is_pl, rng, result_range)
        result_sigma = np.where(is_pl, np.hypot(sig_c / np.abs(den_l), s_lat), result_sigma)
        result_sang = np.where(is_pl, s_hat[fgroups], result_sang)
        rms = np.sqrt(
            np.bincount(fgrp, w_h * r_perp**2, nf) / np.maximum(neff, 1e-12)
        ) / np.abs(cos_alpha[fr])
        result_rms = np.where(is_pl, rms, result_rms)
        n_used = np.where(is_pl, np.bincount(fgrp, w_h > 0, nf), n_used)
        n_rej = np.where(is_pl, np.bincount(fgrp, (w_h == 0) & plate_f, nf), n_rej)

    if np.any(fpole):
        # Circle of known radius, centre in polar form (Dc, psi) of the shifted frame:
        # rho = Dc cos(th) - sqrt(R^2 - Dc^2 sin^2 th), th = X - psi; prior psi ~ N(0, s_hat).
        Rk = R[fref]
        Dc = Dg + seed
        psi = np.zeros(nf)
        spsi = np.radians(np.maximum(s_hat[fgroups], 1e-3))
        w_h = np.where(fpole, hw, 0.0)
        H11 = H12 = H22 = np.ones(nf)
        r = np.zeros_like(fd)
        for it in range(cfg.irls_iterations + 1):
            th = fX - psi[fgrp]
            st, ct = np.sin(th), np.cos(th)
            Dk = Dc[fgrp]
            q = np.sqrt(np.maximum(Rk * Rk - (Dk * st) ** 2, (0.1 * Rk) ** 2))
            r = fd - (Dk * ct - q)
            Jd = ct + Dk * st * st / q
            Jp = Dk * st - Dk * Dk * st * ct / q
            if it > 0:
                w_h = np.where(fpole, robust_weights(r / fs), 0.0) * (hw > 0)
            w = w_h / (fs * fs)
            H11 = np.bincount(fgrp, w * Jd * Jd, nf)
            H12 = np.bincount(fgrp, w * Jd * Jp, nf)
            H22 = np.bincount(fgrp, w * Jp * Jp, nf) + 1.0 / spsi**2
            g1 = np.bincount(fgrp, w * Jd * r, nf)
            g2 = np.bincount(fgrp, w * Jp * r, nf) - psi / spsi**2
            det = H11 * H22 - H12 * H12
            det = np.where(det > 0, det, np.inf)
            if it < cfg.irls_iterations:
                Dc = Dc + (H22 * g1 - H12 * g2) / det
                psi = psi + (H11 * g2 - H12 * g1) / det
        neff = np.bincount(fgrp, w_h, nf)
        chi2 = np.bincount(fgrp, w_h * (r / fs) ** 2, nf)
        dof = neff - 2.0
        infl = np.where(dof > 0.5, np.maximum(1.0, chi2 / np.maximum(dof, 1e-9)), 1.0)
        is_po = pole[fr]
        result_range = np.where(is_po, Dc, result_range)
        result_sigma = np.where(is_po, np.sqrt(H22 / det * infl), result_sigma)
        result_sang = np.where(is_po, np.degrees(np.sqrt(H11 / det)), result_sang)
        result_psi = np.where(is_po, psi, result_psi)
        rms = np.sqrt(np.bincount(fgrp, w_h * r**2, nf) / np.maximum(neff, 1e-12))
        result_rms = np.where(is_po, rms, result_rms)
        n_used = np.where(is_po, np.bincount(fgrp, w_h > 0, nf), n_used)
        n_rej = np.where(is_po, np.bincount(fgrp, (w_h == 0) & fpole, nf), n_rej)

    # Timing: each used return's time moved to the centre, a_c - a_k = xi_k + delta - psi.
    psi_deg = np.degrees(result_psi)
    used_k = n_used[fgrp] > 0
    fxi = xi[idx]
    ftc = t[idx] + (fxi + d_hat[fg] - psi_deg[fgrp]) / rate
    wt = (hw > 0) & used_k
    t_center = np.bincount(fgrp, ftc * wt, nf) / np.maximum(np.bincount(fgrp, wt, nf), 1)
    x2_angle = np.mod(h + d_hat[fgroups] - beta[fr] - psi_deg, 360.0)
    min_f = min_n[fgroups]
    for f in range(nf):
        i = int(fr[f])
        if n_used[f] < min_f[f] or not np.isfinite(result_range[f]):
            reason[i] = RejectReason.OUTLIER
            detail[i] = "returns on the target are inconsistent with its surface"
        elif n_rej[f] >= 2 and n_rej[f] >= n_used[f]:
            reason[i] = RejectReason.AMBIGUOUS
            detail[i] = (
                f"two surfaces inside the gate ({int(n_used[f])} vs {int(n_rej[f])} returns)"
            )
        elif abs(result_range[f] - D[i]) > gate[i] + k_sig * float(noise_sigma_mm(D[i], cfg)):
            reason[i] = RejectReason.OUTLIER
            detail[i] = f"range {result_range[f]:.0f} mm is outside the gate around {D[i]:.0f}"
        else:
            used[i] = True
            out_range[i] = result_range[f]
            out_angle[i] = x2_angle[f]
            out_t[i] = t_center[f]
            out_sigma[i] = result_sigma[f]
            out_sigma_a[i] = result_sang[f]
            out_n[i] = int(n_used[f])
            out_rms[i] = result_rms[f]
    return result()


def _as_map(site: Site | ReferenceMap, ref_xy: npt.ArrayLike | None) -> ReferenceMap:
    if isinstance(site, ReferenceMap):
        return site if ref_xy is None else site.with_ref_xy(ref_xy)
    return ReferenceMap.from_site(site, ref_xy)


def _package(raw: _Raw) -> tuple[list[RangeObservation], list[ReferenceStatus]]:
    obs: list[RangeObservation] = []
    status: list[ReferenceStatus] = []
    for i, ref in enumerate(raw.refs.tolist()):
        if raw.used[i]:
            obs.append(
                RangeObservation(
                    ref_index=ref,
                    t_s=float(raw.t_s[i]),
                    range_mm=float(raw.range_mm[i]),
                    x2_angle_deg=float(raw.x2_angle_deg[i]),
                    sigma_mm=float(raw.sigma_mm[i]),
                    sigma_angle_deg=float(raw.sigma_angle_deg[i]),
                    n_samples=int(raw.n_samples[i]),
                    fit_rms_mm=float(raw.fit_rms_mm[i]),
                )
            )
            status.append(ReferenceStatus(ref, True))
        else:
            status.append(ReferenceStatus(ref, False, raw.reason[i], raw.detail[i]))
    return obs, status


def extract(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    site: Site | ReferenceMap,
    prior: PosePrior,
    ref_xy: npt.ArrayLike | None = None,
    config: ExtractionConfig = DEFAULT_CONFIG,
    *,
    search_scale: float = 1.0,
    only: Iterable[int] | None = None,
) -> tuple[list[RangeObservation], list[ReferenceStatus]]:
    """Range observations of the site's references in one revolution.

    ``t_s``, ``angle_deg``, ``distance_mm``: (m,) float, one revolution (or less) of X2
    samples: node-clock seconds, corrected X2 angle (clockwise, deg), distance (mm; 0 = no
    return), e.g. a ``Revolution``'s arrays. ``site``: the site, or its ``ReferenceMap``
    (build it once when calling per revolution). ``prior``: the pose expected at this
    revolution. ``ref_xy``: (n_refs, 2) calibrated reference coordinates replacing the
    survey. ``search_scale`` multiplies the prior's uncertainties (wider windows and
    gates). ``only``: indices of the references to consider (default all).

    Returns the observations of the references used (in index order) and one status per
    considered reference. See the module docstring for what the fields mean.
    """
    raw = _run(t_s, angle_deg, distance_mm, _as_map(site, ref_xy), prior, config, search_scale, only)
    return _package(raw)


RETRY_REASONS = frozenset(
    {
        RejectReason.TOO_FEW_SAMPLES,
        RejectReason.AMBIGUOUS,
        RejectReason.OCCLUDED,
        RejectReason.OUTLIER,
    }
)
"""Failures that a wider search can cure (a target outside the window, a wrong prior)."""


def extract_widening(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    site: Site | ReferenceMap,
    prior: PosePrior,
    ref_xy: npt.ArrayLike | None = None,
    config: ExtractionConfig = DEFAULT_CONFIG,
    *,
    scales: Sequence[float] = (1.0, 3.0, 9.0),
) -> tuple[list[RangeObservation], list[ReferenceStatus]]:
    """:func:`extract`, re-searching the references not found with wider windows.

    Each reference rejected for a reason in :data:`RETRY_REASONS` at ``scales[i]`` is tried
    again at ``scales[i + 1]`` (``search_scale``); ``not_visible`` ones are not retried. A
    reference found on a retry is reported used; one never found keeps the reason of the
    first pass, with the widest scale tried named in ``detail``.
    """
    if not scales:
        raise ValueError("scales must not be empty")
    rmap = _as_map(site, ref_xy)
    obs, status = extract(
        t_s, angle_deg, distance_mm, rmap, prior, None, config, search_scale=scales[0]
    )
    by_ref = {s.ref_index: s for s in status}
    found = {o.ref_index: o for o in obs}
    pending = [s.ref_index for s in status if not s.used and s.reason in RETRY_REASONS]
    for scale in scales[1:]:
        if not pending:
            break
        o2, s2 = extract(
            t_s, angle_deg, distance_mm, rmap, prior, None, config,
            search_scale=scale, only=pending,
        )  # fmt: skip
        for o in o2:
            found[o.ref_index] = o
            by_ref[o.ref_index] = ReferenceStatus(o.ref_index, True, None, f"search x{scale:g}")
        pending = [s.ref_index for s in s2 if not s.used and s.reason in RETRY_REASONS]
        for i in pending:
            first = by_ref[i]
            by_ref[i] = ReferenceStatus(
                i, False, first.reason, f"{first.detail} (also not found at search x{scale:g})"
            )
    return [found[i] for i in sorted(found)], [by_ref[i] for i in sorted(by_ref)]


def reference_evidence(
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    site: Site | ReferenceMap,
    prior: PosePrior,
    config: ExtractionConfig = DEFAULT_CONFIG,
) -> F64:
    """(n_refs,) how clearly each reference stands out from its background at ``prior``.

    The template's cost drop "target present" vs "only background" (chi-square units, see
    the module docstring); NaN for references not visible or with no returns in the window.
    Used by initial localisation to tell symmetric poses apart.
    """
    a = _as_1d("angle_deg", angle_deg)
    t = np.arange(a.shape[0], dtype=np.float64) / 3000.0
    rmap = _as_map(site, None)
    raw = _run(t, a, distance_mm, rmap, prior, config, 1.0, None)
    out = np.full(rmap.n_refs, np.nan)
    out[raw.refs] = raw.evidence
    return out
