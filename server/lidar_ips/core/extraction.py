"""Reference extraction: one X2 revolution -> a range (and bearing) to each reference.

The X2 has no intensity channel, so a reference is found by *geometry*: where it is
predicted to be from the current pose, its kind and size, and the surface it stands on.

Frames and units (see ``lidar_ips.core.x2`` and ``lidar_ips.core.site``): room frame in
mm, bearings CCW from +x in degrees; X2 angles grow clockwise; a return at X2 angle ``a``
from a node with heading ``h`` lies at room bearing ``h - a``. Times are node-clock seconds.

Per reference, per revolution (:func:`extract`):

1. **Prediction** (per reference). From the prior pose ``s`` and the
   reference point ``r``: range ``D = |r - s|``, room bearing ``beta``, the target's angular
   extent seen from ``s`` (plate: the bearings of its two edges; pole: ``+-asin(R / D)``),
   and the outline wall it stands on. A plate whose face looks away (incidence above
   ``max_incidence_deg``), a target out of the sensor's range, or one behind an outline
   wall (non-convex rooms) is ``not_visible``.
2. **Window.** Returns whose room bearing (at the prior heading) lies within the extent
   widened by ``U = k sigma_a`` (``sigma_a^2 = sigma_heading^2 + (sigma_xy / D)^2``, the
   prior's angular uncertainty at range ``D``) plus ``context_deg`` of background each side,
   found through a 0.5-degree bin table (wrap-safe at 0/360).
3. **Template posterior.** For each heading correction ``delta`` on a grid over
   ``[-U, U]`` (one per target: it absorbs the heading error and the lateral part of the
   position error) the window's returns split into the target's *core* (its extent shrunk
   by ``edge_margin_mm`` against mixed pixels), an edge band, and the background. Core
   returns are compared with the target's surface (plate line, pole circle), background
   returns with the wall behind it; a shift changes each residual to first order by
   ``-g delta`` (``g = d rho / d xi``). Each side has a free range offset with a Gaussian
   prior (position error along the line of sight plus surface bias / outline survey
   error), solved in closed form; returns out of the gate and in the band cost ``T^2``.
   With the returns sorted by bearing every core is a contiguous run, so all shifts of all
   targets are scored at once from prefix sums (binary search for the run ends), and a
   second pass re-scores with the returns beyond ``T`` sigma of the best hypothesis as
   outliers (a truncated quadratic). With a Gaussian prior on ``delta`` this is a
   posterior over where the target is: a one-dimensional correlative match (Olson,
   "Real-time correlative scan matching", ICRA 2009). The *evidence* is the chi-square of
   "no target" (every return on the wall, offset and rotation free) minus the best one.
4. **Selection** by the posterior probability of each return being on the core
   (``>= select_probability``), plus, when there is evidence, the best shift's edge-band
   returns that fit the target better than the wall. Without evidence (a plate whose
   rough-surface bias puts its returns level with its wall) the posterior is the prior,
   and returns are selected purely by *where the target is predicted to be*, never by
   whether they look like a target: a bias that puts the returns level with or behind the
   wall line does not lose the target.
5. **Checks.** ``occluded``: returns where the target must be are nearer than it beyond
   the gate. A wrong prior rotates the whole scene: the wall then lies off its predicted
   offset, fits few background returns, or its residual trend implies a rotation outside
   the search; such a target is not found ("the prior is off"), and when one target says
   so, no other target is taken by its predicted location alone that revolution. Strong
   evidence at two distinct shifts is ``ambiguous``; evidence below ``-evidence_min`` says
   the target is not there.
6. **Fit** (a kernel, a handful of returns per target). Plate: the face line
   ``o = c + m tau`` in the plate's frame by weighted least squares with a Gaussian prior
   on the slope (orientation near the surveyed ``facing_deg``), so one return already gives
   the line (perpendicular offset along the known normal); IRLS (Huber, hard rejection at
   ``reject_sigmas``) when a residual is large. Pole: Gauss-Newton for the centre in polar
   form ``(D, psi)`` on the circle of known radius, prior on ``psi`` from the template.
   Both start from a mode-seeking seed (the return with most others within 3 sigma), so a
   second surface in the gate cannot drag the fit; one as large as the first is
   ``ambiguous``.

**The code.** Every stage runs in one kernel call per batch of jobs, :func:`_extract_batch`:
stages 1-2 per job (:func:`_predict_window`: :func:`_predict_refs` per reference, then
:func:`_window`), then stages 3-6 over the candidates of all jobs at once
(:func:`_score_batch`, which runs the stage kernels in turn: :func:`_layout`,
:func:`_residuals`, :func:`_grid_runs`, :func:`_template_search`, :func:`_scene_checks`,
:func:`_select`, :func:`_fit_targets`), then each reference's verdict and observation
(:func:`_decide_targets`), returned as one table (a kernel call's cost grows with the arrays
it takes and returns, and the Python that stacked the jobs between two kernels and decided
per target after them cost more than the kernels). Around it, :func:`_prepare` checks a
job, :func:`_stack` stacks the jobs' arrays, :func:`_raw_of` turns the table's columns into
a job's result and :func:`_why` words the reasons of the references not used. Every
kernel's docstring states its equations, frames and units;
``tests/core/_naive_extraction.py`` keeps the numpy and plain-Python code they replaced as
the oracles of their unit tests.

**Wide searches.** The first-order shift model holds for a couple of degrees. When ``U``
exceeds ``search_chunk_deg`` (a loose prior, ``search_scale``) the template runs around
trial headings ``search_chunk_deg`` apart; per target the detection with the best
``evidence / 2 - (delta / sigma_a)^2 / 2`` inside its trial's central part wins.
:func:`extract_widening` retries the references not found at growing ``search_scale``.

**Batches.** :func:`extract_many` scores many extractions at once (a wide search's chunks,
references searched with their own priors, other nodes' revolutions): their candidates share
one template pass, since the pass's fixed cost per call (its kernel calls and the Python
around them), not the returns, dominates a revolution's cost. Each job keeps its own prefix
sums and its own grid of shifts (padded, the padding outside the search), so every result is
bit for bit what the job gives alone.
:func:`serve` runs computations that yield extraction requests (the engine's revolutions) and
serves each round of their requests with one :func:`extract_many` call.

**Observation semantics** (``RangeObservation``):

* ``range_mm``: distance from the X2's rotation axis to the reference point. Pole: the
  fitted axis, ``|c - s|``. Plate: the point where the line of sight towards the face
  centre meets the fitted face line; the line of sight is the predicted centre bearing
  corrected by the template's ``delta``. An error ``e`` in that bearing moves the point
  along the face and changes the range by ``D * e * tan(incidence)`` (small for plates
  facing the node), which is included in ``sigma_mm``.
* ``x2_angle_deg``: X2 angle of the centre, ``h + delta - beta`` (pole: ``- psi`` too, from
  the circle fit). ``sigma_angle_deg``: the posterior std, floored at ``b / sqrt(24)``
  (``b`` the beam spacing: each edge is located only within a beam interval) and capped
  at the prior's ``sigma_a``: when the edges were not resolved the bearing was *not*
  measured and that is what it says.
* ``t_s``: the time at which the beam pointed at the centre: each used return's time
  moved by its angular distance to the centre over the rotation rate, averaged. The
  returns of one target span 1-3 beams (0.3-1 ms at 3 kHz); at 1.4 m/s that is <= 1.4 mm
  of travel, below the range noise, so they are treated as simultaneous. Different
  targets are seen up to a revolution (1/6 s, 233 mm) apart, hence a time per observation.
* ``sigma_mm``: ``sqrt(max(1, chi2/dof) * sigma_fit^2 + sigma_lateral^2)``, where
  ``sigma_fit`` is the fit's covariance with per-return noise
  ``sigma(d) = sqrt(sigma0^2 + (k d_m^2)^2 + surface^2)`` (so ``~ sigma(d) / sqrt(n_eff)``,
  ``n_eff`` the sum of robust weights), ``chi2/dof`` inflates it when the residuals exceed
  the law (times ``single_return_inflation`` for one return, which cannot check itself),
  and ``sigma_lateral = D sigma_angle tan(incidence)`` for plates (zero for poles).
* ``fit_rms_mm``: weighted RMS of the used returns' residuals to the fitted surface,
  along the beam. ``n_samples``: returns with non-zero robust weight.

Returns split across the revolution boundary (a target at X2 angle ~0) are one
revolution apart in time; only the part containing the return nearest the predicted
centre is kept. Input must be at most one revolution.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.core.observations import RangeObservation, ReferenceStatus, RejectReason
from lidar_ips.core.site import Site

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
BOOL = npt.NDArray[np.bool_]

X2_SAMPLE_RATE_HZ = 3000.0
"""Returns per second of the X2 (one every 0.72 deg at 6 Hz)."""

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

    Windows and gates: ``gate_sigmas`` (k) scales the prior's uncertainty into the angular
    search half-width ``U`` and the range gate ``k sqrt(sigma_xy^2 + bias_sigma^2) +
    k sigma(d)`` (+-150 mm at sigma_xy = 30 mm). ``bias_sigma_mm``: prior std of a target's
    surface bias (the study's rough C: 20-60 mm); ``outline_sigma_mm``: of the outline's
    survey. ``context_deg``: background kept either side of the target (two beams at 6 Hz).
    ``edge_margin_mm``: the target's extent is shrunk by this much at each edge before
    returns count as its core (beam footprint, mixed pixels). ``grid_step_deg`` /
    ``max_grid``: the heading-correction grid. ``search_chunk_deg``: half-width of one
    template pass; wider searches run several.

    Decision: ``truncation_sigmas`` (T): a return more than T sigma off costs ``T^2``;
    ``band_penalty``: the cost of a return in the edge band (``T^2``: it explains
    nothing). ``evidence_min``: the chi-square drop that counts as "target distinguishable
    from its wall" (a bare wall reaches ~9 at the 99th percentile in the tests' room).
    ``ambiguity_margin``: log-posterior gap below which a second location is ambiguous.
    ``select_probability``: posterior probability of being on the core for a return to be
    used. ``background_cost``: a background return's cost when the site has no outline.
    ``min_wall_fit``: share of background returns that must fit the wall, else the scene
    does not match the map.

    Fit: ``min_samples_plate`` / ``min_samples_pole`` used returns (1 is enough with the
    known facing / radius: the fits are regularised); ``facing_sigma_deg``: prior std of a
    plate's orientation around ``facing_deg``; ``huber_k`` and ``reject_sigmas``: IRLS
    (Huber threshold, hard rejection); ``single_return_inflation``: sigma factor for a
    one-return observation; ``wall_tolerance_mm``: an outline wall this much nearer than
    the target hides it; ``irls_iterations``: at most this many reweighting passes.
    """

    noise_sigma0_mm: float = 2.0
    noise_k_mm_per_m2: float = 0.5
    surface_sigma_mm: float = 1.0
    min_range_mm: float = 120.0
    max_range_mm: float = 8000.0
    max_incidence_deg: float = 75.0
    gate_sigmas: float = 3.0
    context_deg: float = 1.5
    edge_margin_mm: float = 12.0
    grid_step_deg: float = 0.05
    max_grid: int = 401
    truncation_sigmas: float = 3.0
    evidence_min: float = 10.0
    ambiguity_margin: float = 2.0
    select_probability: float = 0.9
    band_penalty: float = 9.0
    bias_sigma_mm: float = 40.0
    outline_sigma_mm: float = 30.0
    single_return_inflation: float = 1.5
    search_chunk_deg: float = 2.0
    min_wall_fit: float = 0.4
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


BACKGROUND_WALL_MAX_MM = 1500.0
"""A reference farther than this from every outline edge has no wall model behind it."""


@dataclass(frozen=True, eq=False)
class ReferenceMap:
    """The site's targets and walls, prepared once per site (``from_site``).

    ``ref_xy``: (n, 2) reference points (plate face centre / pole axis), room frame, mm;
    ``is_pole``: (n,); ``radius_mm``: (n,) (0 for plates); ``width_mm``: (n,) (0 for poles);
    ``facing_deg``: (n,) plate facing, NaN = "faces the node"; ``walls``: (e, 2, 2) outline
    edges (empty without an outline); ``wall_line``: (n, 3) the line ``n . p = c`` of the
    outline edge each target stands on (``[nx, ny, c]``, unit normal pointing out of the
    room; NaN when no edge is within :data:`BACKGROUND_WALL_MAX_MM`); ``convex``: the
    outline is convex, so no wall can hide a target inside it.
    """

    ref_xy: F64
    is_pole: BOOL
    radius_mm: F64
    width_mm: F64
    facing_deg: F64
    walls: F64
    wall_line: F64
    convex: bool

    @property
    def rows(self) -> list[tuple[float, float, bool, float, float, float, float, float, float]]:
        """Per reference, as Python floats: x, y, is_pole, radius, half width, facing (NaN
        = faces the node), wall normal x, y and offset (NaN without a wall)."""
        cached: list[tuple[float, float, bool, float, float, float, float, float, float]] | None
        cached = self.__dict__.get("_rows")
        if cached is None:
            cached = [
                (float(x), float(y), bool(p), float(r), float(w) / 2.0, float(f),
                 float(wl[0]), float(wl[1]), float(wl[2]))
                for (x, y), p, r, w, f, wl in zip(
                    self.ref_xy, self.is_pole, self.radius_mm, self.width_mm, self.facing_deg,
                    self.wall_line, strict=True,
                )
            ]  # fmt: skip
            object.__setattr__(self, "_rows", cached)
        return cached

    @property
    def table(self) -> F64:
        """:attr:`rows` as one (n, 9) array (is_pole 1 / 0), the prediction kernel's."""
        cached: F64 | None = self.__dict__.get("_table")
        if cached is None:
            cached = np.array(self.rows, dtype=np.float64).reshape(-1, 9)
            object.__setattr__(self, "_table", cached)
        return cached

    @property
    def n_refs(self) -> int:
        return int(self.ref_xy.shape[0])

    @classmethod
    def from_site(
        cls,
        site: Site,
        ref_xy: npt.ArrayLike | None = None,
        facing_deg: npt.ArrayLike | None = None,
    ) -> ReferenceMap:
        """Arrays of ``site``; ``ref_xy`` (n, 2) and ``facing_deg`` (n,) (NaN = as surveyed),
        if given, replace the surveyed points and plate facings (a calibration's)."""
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
        bad = [r.id for r in refs if r.kind == "pole" and not (r.radius_mm or 0) > 0]
        if bad:
            raise ValueError(f"poles need radius_mm > 0: {bad}")
        width = np.array(
            [r.plate_width_mm if r.kind == "plate" else 0.0 for r in refs], dtype=np.float64
        )
        facing = np.array(
            [math.nan if r.facing_deg is None else float(r.facing_deg) for r in refs],
            dtype=np.float64,
        )
        if facing_deg is not None:
            given = np.asarray(facing_deg, dtype=np.float64)
            if given.shape != facing.shape:
                raise ValueError(f"facing_deg must have shape {facing.shape}, got {given.shape}")
            plate = ~is_pole & np.isfinite(given)
            facing = np.where(plate, given, facing)
        outline = site.outline_array()
        walls = np.zeros((0, 2, 2), dtype=np.float64)
        convex = True
        if outline is not None and outline.shape[0] >= 3:
            walls = np.stack([outline, np.roll(outline, -1, axis=0)], axis=1)
            e = walls[:, 1] - walls[:, 0]
            turn = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
            convex = bool(np.all(turn >= 0) or np.all(turn <= 0))
        return cls(
            xy.reshape(-1, 2).copy(),
            is_pole,
            radius,
            width,
            facing,
            walls,
            _wall_lines(xy.reshape(-1, 2), walls),
            convex,
        )

    def with_ref_xy(self, ref_xy: npt.ArrayLike) -> ReferenceMap:
        """The same map with the reference points moved (e.g. calibrated coordinates)."""
        xy = np.asarray(ref_xy, dtype=np.float64)
        if xy.shape != self.ref_xy.shape:
            raise ValueError(f"ref_xy must have shape {self.ref_xy.shape}, got {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("ref_xy must be finite")
        return ReferenceMap(
            xy.copy(),
            self.is_pole,
            self.radius_mm,
            self.width_mm,
            self.facing_deg,
            self.walls,
            _wall_lines(xy, self.walls),
            self.convex,
        )


def _wall_lines(xy: F64, walls: F64) -> F64:
    """(n, 3) ``[nx, ny, c]`` of the outline edge nearest each point (outward normal)."""
    out = np.full((xy.shape[0], 3), np.nan)
    if walls.shape[0] == 0 or xy.shape[0] == 0:
        return out
    p0 = walls[:, 0]
    e = walls[:, 1] - p0
    ee = np.maximum(np.einsum("ij,ij->i", e, e), 1e-12)
    rel = xy[:, None, :] - p0[None, :, :]
    u = np.clip(np.einsum("nej,ej->ne", rel, e) / ee, 0.0, 1.0)
    dist = np.hypot(*np.moveaxis(rel - u[..., None] * e[None], -1, 0))
    j = np.argmin(dist, axis=1)
    # Outward normal: the polygon's signed area tells its orientation (shoelace formula).
    area2 = float(np.sum(p0[:, 0] * walls[:, 1, 1] - walls[:, 1, 0] * p0[:, 1]))
    sign = 1.0 if area2 > 0 else -1.0
    ej = e[j]
    n = sign * np.stack([ej[:, 1], -ej[:, 0]], axis=1) / np.sqrt(ee[j])[:, None]
    c = np.einsum("ij,ij->i", n, p0[j])
    near = dist[np.arange(xy.shape[0]), j] <= BACKGROUND_WALL_MAX_MM
    out[near] = np.column_stack([n, c])[near]
    return out


# --------------------------------------------------------------------------- helpers


class _Raw(NamedTuple):
    """Per considered reference (aligned with ``refs``): what :func:`_run` found."""

    refs: list[int]
    used: list[bool]
    reason: list[RejectReason | None]
    detail: list[str]
    evidence: list[float]
    range_mm: list[float]
    x2_angle_deg: list[float]
    t_s: list[float]
    sigma_mm: list[float]
    sigma_angle_deg: list[float]
    n_samples: list[int]
    fit_rms_mm: list[float]
    score: list[float]  # 0.5 evidence - 0.5 (delta / sigma_angle)^2, comparable across chunks
    delta_deg: list[float]  # heading correction found (incl. the chunk's offset)
    facing_deg: list[float]  # plates: the fitted face's facing from its returns alone
    sigma_facing_deg: list[float]


def _as_1d(name: str, x: npt.ArrayLike) -> F64:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    return a


# Columns of the per-candidate parameter table (one row per reference searched).
_D, _BETA, _CLO, _CHI, _BLO, _BHI, _U, _SIGA, _GATE, _NUR, _DCOSNU = range(11)
_POLE, _DMR, _CURV, _PW, _NUWR, _COSA, _R, _ELO, _EHI, _WIDTH = range(11, 21)
_SIGT, _WT, _GATEK, _LAMT, _LAMW = range(21, 26)
_STEP, _HALF, _DOFF, _RATE, _JOB = range(26, 31)  # the job's grid, chunk offset, rate, index

_BIN_PER_DEG = 2
_N_BINS = 360 * _BIN_PER_DEG


@kernel
def _blocked(walls: F64, rx: float, ry: float, sx: float, sy: float, tol: float) -> bool:  # noqa: PLR0917
    """An outline wall (``walls`` (e, 2, 2) mm) crosses the line of sight from the node
    ``(sx, sy)`` to the reference ``(rx, ry)`` (mm) nearer than ``tol`` mm before it: with
    ``u`` the unit sight line, ``w`` from the node to the wall's start and ``e`` along it,
    ``lambda = (w x e) / (u x e)`` along the sight, ``mu = (w x u) / (u x e)`` along the
    wall (non-convex rooms)."""
    dx = rx - sx
    dy = ry - sy
    D = _py_hypot(dx, dy)
    ux = dx / D
    uy = dy / D
    for k in range(walls.shape[0]):
        ex = walls[k, 1, 0] - walls[k, 0, 0]
        ey = walls[k, 1, 1] - walls[k, 0, 1]
        wx = walls[k, 0, 0] - sx
        wy = walls[k, 0, 1] - sy
        den = ux * ey - uy * ex  # u x e
        if abs(den) > 1e-12:
            lam = (wx * ey - wy * ex) / den
            mu = (wx * uy - wy * ux) / den
            if mu >= 0 and mu <= 1 and lam > 0 and lam < D - tol:
                return True
    return False


@kernel
def _py_hypot(x: float, y: float) -> float:
    """``math.hypot(x, y)`` of CPython 3.10-3.11 bit for bit (``Modules/mathmodule.c``,
    ``vector_norm``: the sum of squares in double-double with a final Newton correction),
    which numba's (the C library's) differs from in the last bit in ~0.5% of cases: the
    prediction's ranges and gates stay what the Python code gave."""
    x = abs(x)
    y = abs(y)
    if math.isinf(x) or math.isinf(y):
        return math.inf
    if math.isnan(x) or math.isnan(y):
        return math.nan
    mx = x if x > y else y
    if mx == 0.0:
        return mx
    max_e = math.frexp(mx)[1]
    t27 = 134217729.0  # 2^27 + 1: Veltkamp's split into halves of 26 bits
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    frac3 = 0.0
    if max_e < -1023:  # subnormal: divide by the largest instead of scaling
        for c in (x, y):
            v = c / mx
            v = v * v
            old = csum
            csum += v
            frac1 += (old - csum) + v
        return mx * math.sqrt(csum - 1.0 + frac1)
    scale = math.ldexp(1.0, -max_e)
    for c in (x, y):
        v = c * scale
        t = v * t27
        hi = t - (t - v)
        lo = v - hi
        v = hi * hi
        old = csum
        csum += v
        frac1 += (old - csum) + v
        v = 2.0 * hi * lo
        old = csum
        csum += v
        frac2 += (old - csum) + v
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    t = h * t27
    hi = t - (t - h)
    lo = h - hi
    v = -hi * hi
    old = csum
    csum += v
    frac1 += (old - csum) + v
    v = -2.0 * hi * lo
    old = csum
    csum += v
    frac2 += (old - csum) + v
    v = -lo * lo
    old = csum
    csum += v
    frac3 += (old - csum) + v
    v = csum - 1.0 + (frac1 + frac2 + frac3)
    return (h + v / (2.0 * h)) / scale


# --------------------------------------------------------------------------- core


class _Job(NamedTuple):
    """One template pass (see :func:`_run`): a revolution's returns under one prior."""

    t: F64
    a: F64
    d: F64
    rmap: ReferenceMap
    prior: PosePrior | Mapping[int, PosePrior]
    search_scale: float
    only: Iterable[int] | None
    chunk: tuple[float, float] | None


def _job(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    rmap: ReferenceMap,
    prior: PosePrior | Mapping[int, PosePrior],
    *,
    search_scale: float = 1.0,
    only: Iterable[int] | None = None,
    chunk: tuple[float, float] | None = None,
) -> _Job:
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
    return _Job(t_all, a_all, d_all, rmap, prior, search_scale, only, chunk)


def _run(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    rmap: ReferenceMap,
    prior: PosePrior | Mapping[int, PosePrior],
    *,
    cfg: ExtractionConfig,
    search_scale: float = 1.0,
    only: Iterable[int] | None = None,
    chunk: tuple[float, float] | None = None,
) -> _Raw:
    """The extraction proper. ``chunk = (offset_deg, half_width_deg)``: search only
    ``half_width`` around the prior heading (which the caller has moved by ``offset``),
    keeping the prior on the total correction ``offset + delta``.

    ``prior`` may map each reference to its own prior (a moving node's pose at the instant
    the beam passes that reference): each target's window, gates and offset priors then
    follow its own prior. Returns are binned at the first reference's heading ``h0``; a
    reference predicted at heading ``h_i`` has its centre bearing moved by ``h_i - h0``,
    which is the same window in X2 angles (``xi = h_i - a - beta_i``)."""
    job = _job(
        t_s, angle_deg, distance_mm, rmap, prior, search_scale=search_scale, only=only,
        chunk=chunk,
    )  # fmt: skip
    return _run_many([job], cfg)[0]


class _Prep(NamedTuple):
    """A job past its checks, ready to be stacked with others for :func:`_extract_batch`."""

    refs: list[int]
    job: _Job
    pri_rows: list[tuple[float, float, float, float, float]]  # x, y, h, sigma_xy, sigma_h
    h: float  # heading the returns are binned at (deg)
    chunk_u: float  # the chunk's half-width (deg; NaN: no chunk)
    d_off: float  # the chunk's offset (deg)
    coupled: bool  # the job's references share one prior


def _run_many(jobs: Sequence[_Job], cfg: ExtractionConfig) -> list[_Raw]:
    """:func:`_run` for several jobs at once (chunks of a wide search, references with their
    own priors, other nodes' revolutions): all their stages run in one kernel call, since
    its per-call cost, not the returns, dominates a revolution.
    Each job's result is the one it gets alone (up to rounding in the shared prefix sums)."""
    raws: list[_Raw | None] = []
    preps: list[_Prep] = []
    at: list[int] = []
    for k, job in enumerate(jobs):
        got = _prepare(job, cfg)
        if isinstance(got, _Prep):
            preps.append(got)
            at.append(k)
            raws.append(None)
        else:
            raws.append(got)
    if preps:
        for k, raw in zip(at, _score(preps, cfg), strict=True):
            raws[k] = raw
    return [r for r in raws if r is not None]


def _prepare(job: _Job, cfg: ExtractionConfig) -> _Prep | _Raw:
    """A job's references and priors, or its raw when nothing is left to search (the raw
    says why)."""
    t_all, _, _, rmap, prior, _, only, chunk = job
    refs = _refs(rmap, only)
    pri = _priors(prior, refs)
    if not refs or t_all.size == 0:
        raw = _blank_raw(refs)
        for i in range(len(refs)):
            raw.reason[i] = RejectReason.TOO_FEW_SAMPLES
            raw.detail[i] = "no returns in the search window"
        return raw
    rows = [(p.x_mm, p.y_mm, p.heading_deg, p.sigma_xy_mm, p.sigma_heading_deg) for p in pri]
    chunk_u, d_off = (math.nan, 0.0) if chunk is None else (chunk[1], chunk[0])
    # Returns are binned at the first reference's heading (see _run).
    h = pri[0].heading_deg
    return _Prep(refs, job, rows, h, chunk_u, d_off, isinstance(prior, PosePrior))


def _blank_raw(refs: list[int]) -> _Raw:
    """A raw for ``refs`` with nothing found yet."""
    n = len(refs)
    nan = math.nan
    return _Raw(
        refs, [False] * n, [None] * n, [""] * n, [nan] * n, [nan] * n, [nan] * n, [nan] * n,
        [nan] * n, [nan] * n, [0] * n, [nan] * n, [-math.inf] * n, [nan] * n, [nan] * n,
        [nan] * n,
    )  # fmt: skip


_NPRED = _LAMW + 1
"""Columns of a candidate's row from the prediction; :func:`_predict_refs` adds its
verdict (0 candidate, 1 plate faces away, 2 out of the sensor's range, 3 behind an outline
wall), the figure that says why (cos incidence, predicted range mm) and the split flag."""


def _per_config(build: Callable[[ExtractionConfig], F64]) -> Callable[[ExtractionConfig], F64]:
    """``build(cfg)`` kept on the config itself, built once per config (a cache keyed by
    the config would hash its 29 fields at every look-up)."""
    key = f"_{build.__name__}"

    @functools.wraps(build)
    def get(cfg: ExtractionConfig) -> F64:
        got: F64 | None = cfg.__dict__.get(key)
        if got is None:
            got = build(cfg)
            object.__setattr__(cfg, key, got)
        return got

    return get


@_per_config
def _predict_figures(cfg: ExtractionConfig) -> F64:
    """The figures of ``cfg`` as :func:`_predict_refs` takes them (built once per config)."""
    return _f64c(
        [cfg.gate_sigmas, math.cos(math.radians(cfg.max_incidence_deg)), cfg.edge_margin_mm,
         cfg.max_range_mm, cfg.min_range_mm, cfg.wall_tolerance_mm, cfg.noise_sigma0_mm,
         cfg.noise_k_mm_per_m2, cfg.surface_sigma_mm, cfg.bias_sigma_mm, cfg.bias_sigma_mm**2,
         cfg.outline_sigma_mm**2, cfg.context_deg, 2.0, cfg.grid_step_deg,
         float(cfg.max_grid)]
    )  # fmt: skip


_Extent = tuple[float, float, float, float, float, float, float]
"""A target seen from the node: its edges' bearings ``e_lo``, ``e_hi`` from the line of
sight (deg), its face normal relative to the line of sight ``nu`` (deg), ``cos nu``, the
cosine of incidence, the edge margin (deg) and the pole's curvature ``a`` (mm / rad^2)."""


@kernel
def _wrap180k(x: float) -> float:
    """``x`` (deg) wrapped to [-180, 180) (Python's float modulo, as numba's)."""
    return (x + 180.0) % 360.0 - 180.0


@kernel
def _mod360(x: float) -> float:
    """``x % 360.0`` (deg) exactly as Python's float modulo (``fmod``, then + 360 when the
    signs differ), with ``fmod`` skipped for ``0 < |x| < 360``, where it is the identity:
    the C library's ``fmod`` (~20 ns) was most of the windowing's time, once per return."""
    if 0.0 < x < 360.0:
        return x
    if -360.0 < x < 0.0:
        return x + 360.0
    return x % 360.0


@kernel
def _pole_extent(D: float, R: float, margin_mm: float) -> _Extent:
    """A pole of radius ``R`` at range ``D`` (mm): edges at ``+-asin(R / D)``; near the
    centre ``rho(X) ~ D - R + a X^2`` with ``a = (D^2 / R - D) / 2``."""
    half = math.degrees(math.asin(min(R / D, 1.0)))
    return -half, half, 180.0, -1.0, 1.0, math.degrees(margin_mm / D), (D * D / R - D) / 2.0


@kernel
def _plate_extent(  # noqa: PLR0917 - the prediction's scalars
    dx: float, dy: float, D: float, beta: float, facing: float, hw: float, margin_mm: float
) -> _Extent:
    """A plate of half width ``hw`` (mm) whose centre lies at ``(dx, dy)`` (mm, room frame,
    from the node; range ``D``, bearing ``beta`` deg), facing ``facing`` deg (NaN: the
    node): its edges' bearings, and the margin shrunk by the incidence."""
    if math.isnan(facing):
        facing = beta + 180.0
    nu = _wrap180k(facing - beta)
    cos_nu = math.cos(math.radians(nu))
    cos_a = -cos_nu  # cos(incidence)
    fr = math.radians(facing)
    tx = -math.sin(fr) * hw
    ty = math.cos(fr) * hw
    x1 = _wrap180k(math.degrees(math.atan2(dy + ty, dx + tx)) - beta)
    x2 = _wrap180k(math.degrees(math.atan2(dy - ty, dx - tx)) - beta)
    m = math.degrees(margin_mm * cos_a / D)
    return min(x1, x2), max(x1, x2), nu, cos_nu, cos_a, m, 0.0


@kernel
def _predict_refs(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    ref_tab: F64,
    idx: npt.NDArray[np.intp],
    pri_tab: F64,
    walls: F64,
    convex: bool,
    h: float,
    a_first: float,
    search_scale: float,
    chunk_u: float,
    figures: F64,
) -> F64:
    """Stage 1, per reference: where it is predicted, its extent, gates and offset priors.

    ``ref_tab`` (n_refs, 9) :attr:`ReferenceMap.table`; ``idx`` (nr,) the references
    considered; ``pri_tab`` (nr, 5) each one's prior: x, y (mm, room frame), heading (deg),
    sigma_xy (mm), sigma_heading (deg), both multiplied by ``search_scale``; ``walls`` (e,
    2, 2) the outline's edges, searched for a wall hiding the target unless ``convex``;
    ``h`` deg the heading the returns are binned at; ``a_first`` deg the revolution's first
    X2 angle; ``chunk_u`` deg the search half-width of a chunk (NaN: ``k sigma_a``);
    ``figures``: see :func:`_predict_figures` (the last, 2.0, is the exponent of the squares
    the Python code took with ``**``: a run-time exponent keeps the C library's ``pow``).

    From the prior ``s`` and the reference ``r``: ``D = |r - s|``, bearing ``beta``, the
    extent (:func:`_pole_extent`, :func:`_plate_extent`), the range gate ``k sqrt(sigma_xy^2
    + bias^2)``, the offsets' priors ``1 / (sigma_xy^2 + bias^2)`` (target) and ``1 /
    (sigma_xy^2 + outline^2)`` (wall), the angular uncertainty ``sigma_a = sqrt(sigma_h^2 +
    (sigma_xy / D)^2)`` (deg), the wall behind (distance ``p_w`` along its outward normal,
    its normal's bearing from the line of sight ``nu_w``), the target's noise ``sigma(D)``;
    ``beta`` is moved by ``h - heading`` (the bins are at ``h``). Returns (nr, _NPRED + 3):
    the candidate's row (columns ``_D`` ... ``_LAMW``), then its verdict, the figure that says
    why, and whether its window holds the revolution boundary.
    """
    k_sig = figures[0]
    cos_max = figures[1]
    margin = figures[2]
    two = figures[13]
    nr = idx.shape[0]
    out = np.zeros((nr, _NPRED + 3))
    for pos in range(nr):
        i = idx[pos]
        sx = pri_tab[pos, 0]
        sy = pri_tab[pos, 1]
        sig_xy = pri_tab[pos, 3] * search_scale
        sig_h = pri_tab[pos, 4] * search_scale
        # Range gate about the predicted range: k sigma of (position along the line of
        # sight, surface bias), plus k sigma(d) per return (about +-150 mm at sigma_xy =
        # 30 mm). Priors of the template's free range offsets (in 1 / (chi2 unit) of w = 1 /
        # sigma^2): position error along the line of sight plus the target's surface bias
        # / the outline's survey error.
        gate = k_sig * _py_hypot(sig_xy, figures[9])
        sig_xy2 = math.pow(sig_xy, two)
        lam_t = 1.0 / (sig_xy2 + figures[10])
        lam_w = 1.0 / (sig_xy2 + figures[11])
        h_shift = pri_tab[pos, 2] - h
        is_pole = ref_tab[i, 2] > 0
        R = ref_tab[i, 3]
        wnx = ref_tab[i, 6]
        wny = ref_tab[i, 7]
        dx = ref_tab[i, 0] - sx
        dy = ref_tab[i, 1] - sy
        D = max(_py_hypot(dx, dy), 1e-6)
        beta = math.degrees(math.atan2(dy, dx))
        if is_pole:
            e_lo, e_hi, nu, cos_nu, cos_a, m, curv = _pole_extent(D, R, margin)
        else:
            e_lo, e_hi, nu, cos_nu, cos_a, m, curv = _plate_extent(
                dx, dy, D, beta, ref_tab[i, 5], ref_tab[i, 4], margin
            )
            if cos_a < cos_max:
                out[pos, _NPRED] = 1.0
                out[pos, _NPRED + 1] = cos_a
                continue
        surface = D - R
        if surface > figures[3] or surface < figures[4]:
            out[pos, _NPRED] = 2.0
            out[pos, _NPRED + 1] = surface
            continue
        if not convex and _blocked(walls, ref_tab[i, 0], ref_tab[i, 1], sx, sy, figures[5]):
            out[pos, _NPRED] = 3.0
            continue
        c_lo = e_lo + m
        c_hi = e_hi - m
        if c_lo > c_hi:
            c_lo = c_hi = (e_lo + e_hi) / 2.0
        sig_a = max(_py_hypot(sig_h, math.degrees(sig_xy / D)), 1e-6)
        U = k_sig * sig_a if math.isnan(chunk_u) else chunk_u
        p_w = math.nan
        nu_w = 0.0
        if not math.isnan(wnx):  # the target stands on an outline wall
            pw = ref_tab[i, 8] - wnx * sx - wny * sy  # to the wall along its outward normal
            if pw > 0:
                p_w = pw
                nu_w = _wrap180k(math.degrees(math.atan2(wny, wnx)) - beta)
        s_t = _py_hypot(figures[6], figures[7] * math.pow(D * 1e-3, two))
        s_t = _py_hypot(s_t, figures[8])
        beta -= h_shift  # the bins are at heading h (see _run)
        row = out[pos]
        row[_D] = D
        row[_BETA] = beta
        row[_CLO] = c_lo
        row[_CHI] = c_hi
        row[_BLO] = e_lo - m
        row[_BHI] = e_hi + m
        row[_U] = U
        row[_SIGA] = sig_a
        row[_GATE] = gate
        row[_NUR] = math.radians(nu)
        row[_DCOSNU] = D * cos_nu
        row[_POLE] = 1.0 if is_pole else 0.0
        row[_DMR] = D - R
        row[_CURV] = curv
        row[_PW] = p_w
        row[_NUWR] = math.radians(nu_w)
        row[_COSA] = cos_a
        row[_R] = R
        row[_ELO] = e_lo
        row[_EHI] = e_hi
        row[_WIDTH] = e_hi - e_lo
        row[_SIGT] = s_t
        row[_WT] = 1.0 / (s_t * s_t)
        row[_GATEK] = gate + k_sig * s_t
        row[_LAMT] = lam_t
        row[_LAMW] = lam_w
        ctx = U + figures[12]
        x0 = _wrap180k(h - a_first - beta)
        row[_NPRED + 2] = 1.0 if e_lo - ctx < x0 < e_hi + ctx else 0.0
    return out


@warmup_case
def _warm_predict() -> None:
    """A plate and a pole, one of them behind a wall of a non-convex outline, through the
    prediction (the types :func:`_predict_window` passes)."""
    tab = _f64c(
        [[1000.0, 0.0, 0.0, 0.0, 80.0, math.nan, 1.0, 0.0, 1000.0],
         [0.0, 1000.0, 1.0, 30.0, 0.0, math.nan, math.nan, math.nan, math.nan]]
    )  # fmt: skip
    walls = _f64c([[[500.0, -100.0], [500.0, 100.0]]])
    out = _predict_refs(
        tab, _intc([0, 1]), _f64c([[0.0, 0.0, 0.0, 10.0, 0.2]] * 2), walls, False, 0.0, 0.0,
        1.0, math.nan, _predict_figures(DEFAULT_CONFIG),
    )  # fmt: skip
    if out[:, _NPRED].tolist() != [3.0, 0.0] or out[1, _D] != 1000.0:
        raise AssertionError("prediction warm-up: unexpected result")


@kernel
def _rotation_rate(t_all: F64, a_all: F64) -> float:
    """The X2's rotation rate (deg/s) over a revolution: X2 angles grow with time (500
    samples per revolution at 6 Hz); the nominal rate when it is too short to tell."""
    span_t = float(t_all[-1] - t_all[0])
    if t_all.shape[0] > 100 and span_t > 0:
        r_meas = ((float(a_all[-1]) - float(a_all[0])) % 360.0) / span_t
        if 0.3 * NOMINAL_RATE_DEG_S < r_meas < 3.0 * NOMINAL_RATE_DEG_S:
            return r_meas
    return NOMINAL_RATE_DEG_S


@kernel
def _bin_pieces(row: F64, context_deg: float, out: npt.NDArray[np.intp]) -> None:
    """The 0.5-degree bins of room bearing a candidate's window covers (its row ``row``):
    its extent widened by the search ``U`` and ``context_deg`` each side, as one or two
    ranges ``[b0, b1)`` of bins in ``[0, _N_BINS)`` (two when it holds bearing 0; the
    second empty otherwise), into ``out`` (4,)."""
    ctx = row[_U] + context_deg
    b0 = math.floor((row[_BETA] + row[_ELO] - ctx) * _BIN_PER_DEG)
    b1 = math.floor((row[_BETA] + row[_EHI] + ctx) * _BIN_PER_DEG) + 1
    out[2] = 0
    out[3] = 0
    if b1 - b0 >= _N_BINS:
        out[0] = 0
        out[1] = _N_BINS
        return
    b0 %= _N_BINS
    b1 = b0 + (b1 - b0 if b1 > b0 else b1 - b0 + _N_BINS)
    out[0] = b0
    if b1 <= _N_BINS:
        out[1] = b1
    else:
        out[1] = _N_BINS
        out[3] = b1 - _N_BINS


@kernel
def _grid(u_max: float, step: float, max_grid: int) -> tuple[float, int]:
    """The job's grid of heading corrections over its widest window ``u_max`` (deg), from
    the configured ``step`` (deg): the step (deg) and the cells each side of 0 (at most
    ``max_grid`` cells in all)."""
    n_half = 0 if u_max < step / 2 else math.ceil(u_max / step)
    if 2 * n_half + 1 > max_grid:
        n_half = (max_grid - 1) // 2
        step = u_max / n_half
    return step, n_half


@kernel
def _predict_window(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    t_all: F64,
    a_all: F64,
    d_all: F64,
    ref_tab: F64,
    idx: npt.NDArray[np.intp],
    pri_tab: F64,
    walls: F64,
    convex: bool,
    h: float,
    search_scale: float,
    chunk_u: float,
    figures: F64,
) -> tuple[F64, npt.NDArray[np.intp], F64, F64, F64, npt.NDArray[np.intp], F64]:
    """Stages 1-2 of one job, one kernel call: :func:`_predict_refs` (the revolution's
    first X2 angle ``a_all[0]``), then the candidates' (verdict 0, in order) windows
    (:func:`_bin_pieces`, :func:`_rotation_rate`, :func:`_window`) and the job's grid
    (:func:`_grid`). Arguments as theirs (``t_all``, ``a_all``, ``d_all`` (m,) the
    revolution, m > 0).

    Returns :func:`_predict_refs`' table (nr, _NPRED + 3), :func:`_window`'s ``gid``, ``xi``,
    ``t``, ``d`` (K,) and returns per candidate (nc,), and ``[rate (deg/s), grid step (deg),
    cells each side of 0]``.
    """
    out = _predict_refs(
        ref_tab, idx, pri_tab, walls, convex, h, a_all[0], search_scale, chunk_u, figures
    )
    nr = out.shape[0]
    nc = 0
    for pos in range(nr):
        if out[pos, _NPRED] == 0.0:
            nc += 1
    beta = np.empty(nc)
    pieces = np.empty((nc, 4), np.intp)
    split = np.empty(nc, np.bool_)
    c = 0
    u_max = -math.inf
    for pos in range(nr):
        if out[pos, _NPRED] == 0.0:
            beta[c] = out[pos, _BETA]
            _bin_pieces(out[pos], figures[12], pieces[c])
            split[c] = out[pos, _NPRED + 2] > 0.0
            u_max = max(u_max, out[pos, _U])
            c += 1
    rate = _rotation_rate(t_all, a_all)
    grid = np.zeros(3)
    grid[0] = rate
    grid[1] = figures[14]
    if nc == 0:
        return (
            out, np.empty(0, np.intp), np.empty(0), np.empty(0), np.empty(0),
            np.zeros(0, np.intp), grid,
        )  # fmt: skip
    gid, xi, t, d, counts = _window(t_all, a_all, d_all, h, beta, pieces, split, rate)
    step, n_half = _grid(u_max, figures[14], int(figures[15]))
    grid[1] = step
    grid[2] = n_half
    return out, gid, xi, t, d, counts, grid


@warmup_case
def _warm_predict_window() -> None:
    """A plate (no returns in its window) and a pole (its returns) through the prediction
    and the windows (the types :func:`_extract_batch` passes)."""
    tab = _f64c(
        [[1000.0, 0.0, 0.0, 0.0, 80.0, math.nan, 1.0, 0.0, 1000.0],
         [0.0, 1000.0, 1.0, 30.0, 0.0, math.nan, math.nan, math.nan, math.nan]]
    )  # fmt: skip
    a = _f64c(np.arange(0.0, 360.0, 0.72))
    d = np.zeros(a.shape)
    d[(a > 265.0) & (a < 275.0)] = 970.0  # X2 angle 270 = room bearing 90 at heading 0
    out, _, _, _, _, counts, grid = _predict_window(
        _f64c(np.arange(a.shape[0]) / X2_SAMPLE_RATE_HZ), a, _f64c(d), tab, _intc([0, 1]),
        _f64c([[0.0, 0.0, 0.0, 10.0, 0.2]] * 2), _f64c(np.zeros((0, 2, 2))), True, 0.0, 1.0,
        math.nan, _predict_figures(DEFAULT_CONFIG),
    )  # fmt: skip
    if out[:, _NPRED].tolist() != [0.0, 0.0] or counts[0] != 0 or counts[1] == 0:
        raise AssertionError("prediction and window warm-up: unexpected result")
    if not grid[2] > 0:
        raise AssertionError("prediction and window warm-up: no grid")


@kernel
def _window(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    t_all: F64,
    a_all: F64,
    d_all: F64,
    h: float,
    beta: F64,
    pieces: npt.NDArray[np.intp],
    split: BOOL,
    rate: float,
) -> tuple[npt.NDArray[np.intp], F64, F64, F64, npt.NDArray[np.intp]]:
    """Stage 2: each candidate's returns, sorted by candidate and bearing.

    ``t_all``, ``a_all``, ``d_all`` (m,) the revolution (s, X2 angle deg clockwise, mm; 0 =
    no return); ``h`` deg the heading the returns are binned at; ``beta`` (nc,) deg each
    candidate's predicted centre bearing (room frame, at ``h``); ``pieces`` (nc, 4) its bins
    ``[b0, b1)`` and ``[b2, b3)`` (see :func:`_bin_pieces`); ``split`` (nc,) its window
    holds the revolution boundary; ``rate`` deg/s the rotation rate.

    A return at X2 angle ``a`` lies at room bearing ``phi = (h - a) mod 360``, in bin
    ``floor(2 phi)`` (bin 720, phi rounded up to 360, is bin 0), at ``xi = phi - beta``
    (wrapped to [-180, 180)) from the candidate's centre. A window holding the revolution
    boundary has returns from both ends of the revolution, 1/f apart: only those within a
    quarter turn of the return nearest the centre are kept, by their time at the centre
    ``t + xi / rate``. Returns ``gid``, ``xi`` (deg), ``t`` (s), ``d`` (mm) (K,) sorted by
    ``1000 gid + xi`` (stable), and the returns per candidate (nc,).
    """
    m = a_all.shape[0]
    nc = beta.shape[0]
    phi = np.empty(m)
    bins = np.empty(m, np.intp)
    for i in range(m):
        phi[i] = _mod360(h - a_all[i])
        b = int(phi[i] * 2.0)
        bins[i] = 0 if b == 720 else b
    idx = np.empty(m * nc, np.intp)
    gid = np.empty(m * nc, np.intp)
    xi = np.empty(m * nc)
    key = np.empty(m * nc)
    n = 0
    for c in range(nc):
        for i in range(m):
            b = bins[i]
            if d_all[i] > 0 and (
                (pieces[c, 0] <= b < pieces[c, 1]) or (pieces[c, 2] <= b < pieces[c, 3])
            ):
                x = phi[i] - beta[c]
                x = _mod360(x + 180.0) - 180.0
                idx[n] = i
                gid[n] = c
                xi[n] = x
                key[n] = c * 1000.0 + x
                n += 1
    order = np.argsort(key[:n], kind="mergesort")
    gid_s = np.empty(n, np.intp)
    xi_s = np.empty(n)
    t_s = np.empty(n)
    d_s = np.empty(n)
    counts = np.zeros(nc, np.intp)
    kept = 0
    k = 0
    while k < n:
        c = gid[order[k]]
        end = k
        while end < n and gid[order[end]] == c:
            end += 1
        near = k  # the return nearest the centre (the first, in sorted order, of equals)
        for j in range(k + 1, end):
            if abs(xi[order[j]]) < abs(xi[order[near]]):
                near = j
        ref_t = t_all[idx[order[near]]] + xi[order[near]] / rate
        for j in range(k, end):
            o = order[j]
            if split[c] and not abs(t_all[idx[o]] + xi[o] / rate - ref_t) < 0.25 * 360.0 / rate:
                continue
            gid_s[kept] = c
            xi_s[kept] = xi[o]
            t_s[kept] = t_all[idx[o]]
            d_s[kept] = d_all[idx[o]]
            counts[c] += 1
            kept += 1
        k = end
    return gid_s[:kept], xi_s[:kept], t_s[:kept], d_s[:kept], counts


@kernel
def _template_pass(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    w: F64,
    gt: BOOL,
    gw: BOOL,
    u_t: F64,
    g_t: F64,
    u_w: F64,
    g_w: F64,
    row_k: npt.NDArray[np.intp],
    block_lo: npt.NDArray[np.intp],
    block_hi: npt.NDArray[np.intp],
    run_at: npt.NDArray[np.intp],
    tot_lo: npt.NDArray[np.intp],
    tot_hi: npt.NDArray[np.intp],
    dr: F64,
    dr2: F64,
    lam_t: F64,
    lam_w: F64,
    mu_t: F64,
    nowall: BOOL,
    figures: F64,
) -> tuple[F64, F64, F64]:
    """Stage 3's template score of every candidate at every heading shift, by prefix sums.

    The K returns (all jobs', sorted by candidate then bearing ``xi``) carry ``w`` (K,) 1 /
    mm^2, the gates ``gt``/``gw`` (K,) of the target and of the wall behind, the residuals
    ``u_t``/``u_w`` (K,) mm (measured - modelled range, sensor frame) and their slopes
    ``g_t``/``g_w`` (K,) mm/rad in the shift. Their 15 weighted sums (target block: w, w u,
    w u^2, out-of-gate, w g, w g^2, w g u, 1; wall block: w, w u, w u^2, out-of-gate, w g,
    w g^2, w g u) are prefix-summed per job (rows ``row_k`` of a table with a zero row
    starting each job's block ``[block_lo, block_hi)``), so the core of candidate c at
    shift g (the returns with xi in [c_lo - delta, c_hi - delta]) is the difference of
    rows ``run_at[c, 1, g]`` and ``run_at[c, 0, g]``, core plus edge band rows 3 and 2,
    and all its returns rows ``tot_hi[c]`` and ``tot_lo[c]``.

    With ``v = u - g delta`` (``dr`` (nc, G) the shift in rad, ``dr2`` its square) and the
    offset's Gaussian prior N(mu, 1 / lambda) (ridge; ``mu_t`` (nc, G) mm, ``lam_t``,
    ``lam_w`` (nc,) 1 / mm^2), each part's chi2 is

        min_c sum w (v - c)^2 + lambda (c - mu)^2 = S_vv + lambda mu^2
                                                  - (S_v + lambda mu)^2 / (S_w + lambda)

    plus T^2 per out-of-gate return; ``L = chi2(core) + chi2(background) + band_penalty *
    (band returns)``. "No target" (``chi_null``): every return on the wall, whose offset and
    rotation are free (a 2x2 least squares, closed form). Without a wall behind (``nowall``)
    the background costs ``background_cost`` per return. ``figures``: T^2, band_penalty,
    background_cost, any_nowall. Returns ``L`` (nc, G), ``chi_null`` (nc,), and the prefix
    sums ``M`` (rows, 15) (:func:`_sums_at` takes the core and background sums at a cell).
    """
    K = w.shape[0]
    nc, G = dr.shape
    T2 = figures[0]
    band_penalty = figures[1]
    background_cost = figures[2]
    any_nowall = figures[3] > 0.0
    M = np.zeros((K + block_lo.shape[0], 15))
    for i in range(K):
        fi = row_k[i]
        ft = 1.0 if gt[i] else 0.0
        fw = 1.0 if gw[i] else 0.0
        wt = w[i] * ft
        M[fi, 0] = wt
        M[fi, 1] = wt * u_t[i]
        M[fi, 2] = M[fi, 1] * u_t[i]
        M[fi, 3] = 1.0 - ft
        M[fi, 4] = wt * g_t[i]
        M[fi, 5] = M[fi, 4] * g_t[i]
        M[fi, 6] = M[fi, 4] * u_t[i]
        M[fi, 7] = 1.0
        ww = w[i] * fw
        M[fi, 8] = ww
        M[fi, 9] = ww * u_w[i]
        M[fi, 10] = M[fi, 9] * u_w[i]
        M[fi, 11] = 1.0 - fw
        M[fi, 12] = ww * g_w[i]
        M[fi, 13] = M[fi, 12] * g_w[i]
        M[fi, 14] = M[fi, 12] * u_w[i]
    # One block of prefix sums per job, each summed on its own: a job's sums, and so its
    # result, do not depend on the jobs scored with it.
    for b in range(block_lo.shape[0]):
        for r in range(block_lo[b] + 1, block_hi[b]):
            for q in range(15):
                M[r, q] += M[r - 1, q]
    L = np.empty((nc, G))
    chi_null = np.empty(nc)
    tot = np.empty(15)
    for c in range(nc):
        for q in range(15):
            tot[q] = M[tot_hi[c], q] - M[tot_lo[c], q]
        # "No target": minimise sum w (u - c - g r)^2 + lambda c^2 over the offset c and
        # the rotation r (unbounded: a scene turned by a wrong prior is the wall's alone).
        a11 = tot[8] + lam_w[c]
        a12 = tot[12]
        a22 = tot[13]
        b1 = tot[9]
        b2 = tot[14]
        det = a11 * a22 - a12 * a12
        if det > 1e-9 * a11 * a22:
            quad = (a22 * b1 * b1 - 2.0 * a12 * b1 * b2 + a11 * b2 * b2) / det
        else:
            quad = b1 * b1 / a11
        chi_null[c] = tot[10] - quad + T2 * tot[11]
        if any_nowall and nowall[c]:
            chi_null[c] = background_cost * tot[7]
        lt = lam_t[c]
        lw = lam_w[c]
        bare = any_nowall and nowall[c]
        for g in range(G):
            r0 = run_at[c, 0, g]
            r1 = run_at[c, 1, g]
            r2 = run_at[c, 2, g]
            r3 = run_at[c, 3, g]
            # The core's target sums (columns 0-7) and the background's wall sums (7-14),
            # as scalars (the same differences, kept in registers).
            on0 = M[r1, 0] - M[r0, 0]
            on1 = M[r1, 1] - M[r0, 1]
            on2 = M[r1, 2] - M[r0, 2]
            on3 = M[r1, 3] - M[r0, 3]
            on4 = M[r1, 4] - M[r0, 4]
            on5 = M[r1, 5] - M[r0, 5]
            on6 = M[r1, 6] - M[r0, 6]
            on7 = M[r1, 7] - M[r0, 7]
            in7 = M[r3, 7] - M[r2, 7]
            d1 = dr[c, g]
            d2 = dr2[c, g]
            mu = mu_t[c, g]
            sv = on1 - d1 * on4 + lt * mu
            svv = on2 - 2.0 * d1 * on6 + d2 * on5 + lt * mu * mu
            chi_on = svv - sv * sv / (on0 + lt) + T2 * on3
            if bare:
                chi_off = background_cost * (tot[7] - in7)
            else:
                off8 = tot[8] - (M[r3, 8] - M[r2, 8])
                off9 = tot[9] - (M[r3, 9] - M[r2, 9])
                off10 = tot[10] - (M[r3, 10] - M[r2, 10])
                off11 = tot[11] - (M[r3, 11] - M[r2, 11])
                off12 = tot[12] - (M[r3, 12] - M[r2, 12])
                off13 = tot[13] - (M[r3, 13] - M[r2, 13])
                off14 = tot[14] - (M[r3, 14] - M[r2, 14])
                sv = off9 - d1 * off12
                svv = off10 - 2.0 * d1 * off14 + d2 * off13
                chi_off = svv - sv * sv / (off8 + lw) + T2 * off11
            band = in7 - on7
            L[c, g] = chi_on + chi_off + band_penalty * band
    return L, chi_null, M


@kernel
def _sums_at(
    M: F64, run_at: npt.NDArray[np.intp], tot_lo: npt.NDArray[np.intp],
    tot_hi: npt.NDArray[np.intp], jstar: npt.NDArray[np.intp],
) -> tuple[F64, F64]:  # fmt: skip
    """The core's and the background's 15 sums (nc, 15) each at each candidate's cell
    ``jstar`` (nc,), from :func:`_template_pass`'s prefix sums ``M`` and runs: the core is
    rows ``run_at[c, 1]`` minus ``run_at[c, 0]``, the background all the candidate's
    returns (``tot_hi`` minus ``tot_lo``) minus core and band (``run_at[c, 3]`` minus
    ``run_at[c, 2]``)."""
    nc = jstar.shape[0]
    on = np.empty((nc, 15))
    off = np.empty((nc, 15))
    for c in range(nc):
        j = jstar[c]
        r0 = run_at[c, 0, j]
        r1 = run_at[c, 1, j]
        r2 = run_at[c, 2, j]
        r3 = run_at[c, 3, j]
        for q in range(15):
            on[c, q] = M[r1, q] - M[r0, q]
            off[c, q] = (M[tot_hi[c], q] - M[tot_lo[c], q]) - (M[r3, q] - M[r2, q])
    return on, off


@kernel
def _argmax(a: F64) -> int:
    """``np.argmax`` of ``a`` (G,): the first maximum, or the first NaN if any."""
    best = a[0]
    j = 0
    if math.isnan(best):
        return 0
    for g in range(1, a.shape[0]):
        v = a[g]
        if math.isnan(v):
            return g
        if v > best:
            best = v
            j = g
    return j


@kernel
def _template_search(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    w: F64,
    gt: BOOL,
    gw: BOOL,
    u_t: F64,
    g_t: F64,
    u_w: F64,
    g_w: F64,
    row_k: npt.NDArray[np.intp],
    block_lo: npt.NDArray[np.intp],
    block_hi: npt.NDArray[np.intp],
    run_at: npt.NDArray[np.intp],
    tot_lo: npt.NDArray[np.intp],
    tot_hi: npt.NDArray[np.intp],
    dr: F64,
    dr2: F64,
    lam_t: F64,
    lam_w: F64,
    mu_t: F64,
    nowall: BOOL,
    figures: F64,
    xi: F64,
    gid: npt.NDArray[np.intp],
    Pm: F64,
    delta: F64,
    beyond: BOOL,
    prior_pen: F64,
    search_figures: F64,
) -> tuple[BOOL, BOOL, F64, F64, npt.NDArray[np.intp], F64, F64, F64, F64, F64, F64, F64]:
    """Stage 3: the template search of every candidate over its grid of heading shifts.

    The first 20 arguments are :func:`_template_pass`'s; ``xi`` (K,) deg each return's
    bearing from its candidate's predicted centre, ``gid`` (K,) its candidate, ``Pm`` (nc,
    _NPAR) the candidates' parameter rows, ``delta`` (nc, G) the shifts in deg (``dr`` in
    rad), ``beyond`` (nc, G) cells outside the search, ``prior_pen`` (nc, G) the shift
    prior's ``((delta + d_off) / sigma_a)^2``; ``search_figures``: the truncation in sigmas
    T and the X2's sample rate (Hz).

    The log posterior of each shift is ``-(L + prior_pen) / 2`` (-inf beyond the search);
    at the best shift, the offset of the target ``c_t = (S_u - dr S_gu + lambda a dr^2) /
    (S_w + lambda)`` and of the wall ``c_w`` give each return's residual, and returns more
    than T sigma off (core: the target; outside core and band: the wall) leave the gates:
    the template is scored again without them (a truncated quadratic). Then the posterior
    ``p = exp(logp - max) / sum`` over the grid (sums in grid order) gives the shift's mean
    ``d_hat`` and spread ``s_hat = sqrt(max(var, step^2 / 12))``, floored at the beam
    interval ``rate / f_s / sqrt(24)`` and capped at the prior's sigma_a (deg), and the
    best log posterior farther than the target's width from the best (``second``).

    Returns the gates ``gt``, ``gw`` (K,) after the outliers left, the core and background
    sums at the best shift (nc, 15) each, the best cell ``jstar`` (nc,), the evidence
    ``chi_null - L`` and the best log posterior (nc,), the posterior (nc, G), ``d_hat``,
    ``s_hat``, the best shift ``d_star`` (deg) and ``second`` (nc,).
    """
    nc, G = delta.shape
    K = xi.shape[0]
    trunc = search_figures[0]
    L, chi_null, M = _template_pass(
        w, gt, gw, u_t, g_t, u_w, g_w, row_k, block_lo, block_hi, run_at, tot_lo, tot_hi,
        dr, dr2, lam_t, lam_w, mu_t, nowall, figures,
    )  # fmt: skip
    logp = np.empty((nc, G))
    jstar = np.empty(nc, np.intp)
    for c in range(nc):
        for g in range(G):
            logp[c, g] = -np.inf if beyond[c, g] else -0.5 * (L[c, g] + prior_pen[c, g])
        jstar[c] = _argmax(logp[c])
    c_t = np.empty(nc)
    c_w = np.empty(nc)
    on_j, off_j = _sums_at(M, run_at, tot_lo, tot_hi, jstar)
    for c in range(nc):
        j = jstar[c]
        drs = dr[c, j]
        lt = Pm[c, _LAMT]
        c_t[c] = (on_j[c, 1] - drs * on_j[c, 4] + lt * Pm[c, _CURV] * drs * drs) / (on_j[c, 0] + lt)
        c_w[c] = (off_j[c, 9] - drs * off_j[c, 12]) / (off_j[c, 8] + Pm[c, _LAMW])
    gt2 = gt.copy()
    gw2 = gw.copy()
    any_bad = False
    for i in range(K):
        c = gid[i]
        ds = delta[c, jstar[c]]
        drk = dr[c, jstar[c]]
        in_core = (xi[i] >= Pm[c, _CLO] - ds) and (xi[i] < Pm[c, _CHI] - ds)
        in_band = (not in_core) and (xi[i] >= Pm[c, _BLO] - ds) and (xi[i] < Pm[c, _BHI] - ds)
        lim = trunc * Pm[c, _SIGT]
        bad_t = in_core and gt[i] and abs(u_t[i] - g_t[i] * drk - c_t[c]) > lim
        bad_w = (
            (not in_core) and (not in_band) and gw[i]
            and abs(u_w[i] - g_w[i] * drk - c_w[c]) > lim
        )  # fmt: skip
        if bad_t or bad_w:
            gt2[i] = False
            gw2[i] = False
            any_bad = True
    if any_bad:
        L, chi_null, M = _template_pass(
            w, gt2, gw2, u_t, g_t, u_w, g_w, row_k, block_lo, block_hi, run_at, tot_lo,
            tot_hi, dr, dr2, lam_t, lam_w, mu_t, nowall, figures,
        )  # fmt: skip
        for c in range(nc):
            for g in range(G):
                logp[c, g] = -np.inf if beyond[c, g] else -0.5 * (L[c, g] + prior_pen[c, g])
            jstar[c] = _argmax(logp[c])
        on_j, off_j = _sums_at(M, run_at, tot_lo, tot_hi, jstar)
    ev = np.empty(nc)
    lbest = np.empty(nc)
    post = np.empty((nc, G))
    d_hat = np.empty(nc)
    s_hat = np.empty(nc)
    d_star = np.empty(nc)
    second = np.empty(nc)
    for c in range(nc):
        j = jstar[c]
        lbest[c] = logp[c, j]
        ev[c] = chi_null[c] - L[c, j]
        total = 0.0
        for g in range(G):
            post[c, g] = np.exp(logp[c, g] - lbest[c])
            total += post[c, g]
        mean = 0.0
        m2 = 0.0
        for g in range(G):
            post[c, g] /= total
            mean += post[c, g] * delta[c, g]
            m2 += post[c, g] * (delta[c, g] * delta[c, g])
        d_hat[c] = mean
        step = Pm[c, _STEP]
        spread = math.sqrt(max(m2 - mean * mean, (step * step) / 12.0))
        beam_floor = Pm[c, _RATE] / search_figures[1] / math.sqrt(24.0)
        s_hat[c] = min(max(spread, beam_floor), Pm[c, _SIGA])
        d_star[c] = delta[c, j]
        sec = -np.inf
        for g in range(G):
            v = logp[c, g] if abs(delta[c, g] - d_star[c]) > Pm[c, _WIDTH] else -np.inf
            if math.isnan(v):
                sec = v
                break
            sec = max(sec, v)
        second[c] = sec
    return gt2, gw2, on_j, off_j, jstar, ev, lbest, post, d_hat, s_hat, d_star, second


def _f64c(x: npt.ArrayLike) -> F64:
    """``x`` as a contiguous float64 array (a kernel is compiled for one layout)."""
    return np.ascontiguousarray(x, dtype=np.float64)


def _intc(x: npt.ArrayLike) -> npt.NDArray[np.intp]:
    return np.ascontiguousarray(x, dtype=np.intp)


def _boolc(x: npt.ArrayLike) -> BOOL:
    return np.ascontiguousarray(x, dtype=np.bool_)


@warmup_case
def _warm_template_pass() -> None:
    """One job of 4 returns, 2 candidates, 3 shifts, through the template pass and the
    search (the types :func:`_score_batch` passes)."""
    K, nc, G = 4, 2, 3
    ones = _f64c(np.ones(K))
    gates = _boolc(np.ones(K, dtype=np.bool_))
    run_at = _intc(np.tile(np.array([0, 2, 0, 4])[None, :, None], (nc, 1, G)))
    dr = _f64c(np.tile(np.radians([-1.0, 0.0, 1.0]), (nc, 1)))
    L, chi_null, _ = _template_pass(
        ones, gates, gates, ones, ones, ones, ones, _intc(np.arange(1, K + 1)),
        _intc([0]), _intc([K + 1]), run_at, _intc([0, 0]), _intc([K, K]), dr, dr * dr,
        _f64c([1.0, 1.0]), _f64c([1.0, 1.0]), _f64c(np.zeros((nc, G))),
        _boolc(np.zeros(nc, dtype=np.bool_)), _f64c([9.0, 1.0, 1.0, 0.0]),
    )  # fmt: skip
    if L.shape != (nc, G) or not np.isfinite(chi_null).all():
        raise AssertionError("template warm-up: unexpected result")
    Pm = np.zeros((nc, _RATE + 2))
    Pm[:, [_CLO, _BLO]] = -1.0
    Pm[:, [_CHI, _BHI, _LAMT, _LAMW, _SIGA, _WIDTH, _STEP, _SIGT]] = 1.0
    Pm[:, _RATE] = 2160.0
    delta = _f64c(np.tile([-1.0, 0.0, 1.0], (nc, 1)))
    got = _template_search(
        ones, gates, gates, ones, ones, ones, ones, _intc(np.arange(1, K + 1)),
        _intc([0]), _intc([K + 1]), run_at, _intc([0, 0]), _intc([K, K]), dr, dr * dr,
        _f64c([1.0, 1.0]), _f64c([1.0, 1.0]), _f64c(np.zeros((nc, G))),
        _boolc(np.zeros(nc, dtype=np.bool_)), _f64c([9.0, 1.0, 1.0, 0.0]),
        _f64c(np.zeros(K)), _intc([0, 0, 1, 1]), _f64c(Pm), delta,
        _boolc(np.zeros((nc, G), dtype=np.bool_)), _f64c(delta * delta), _f64c([3.0, 3000.0]),
    )  # fmt: skip
    if got[7].shape != (nc, G):
        raise AssertionError("template search warm-up: unexpected result")


@kernel
def _irls_weight(z: float, w: float, rej: float, hub: float) -> float:
    """The IRLS weight of a return of standardised residual ``z`` (dimensionless) whose
    weight was ``w``: 0 when it is out (``w = 0``) or beyond ``rej`` sigma (hard rejection),
    else Huber's ``min(1, hub / |z|)``."""
    if w == 0.0 or abs(z) > rej:
        return 0.0
    return min(1.0, hub / max(abs(z), 1e-12))


@kernel
def _fit_stats(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    wts: F64, z: F64, scale: F64, tc: F64, var: float, var_turn: float, to_range: float
) -> tuple[float, float, float, float, int]:
    """A fit's figures from its n returns' robust weights ``wts``, standardised residuals
    ``z`` (dimensionless), noise ``scale`` (mm, along the fit's residual) and centre times
    ``tc`` (s): the variances ``var`` (range, mm^2) and ``var_turn`` (rad^2) inflated by
    ``max(1, chi2 / dof)`` (``chi2 = sum w z^2``, ``dof = sum w - 2``) when ``dof > 0.5``;
    the weighted RMS residual ``to_range sqrt(sum w (z scale)^2 / sum w)`` (mm along the
    beam); the mean time of the used returns. Returns var, var_turn, rms, t, n used."""
    n = wts.shape[0]
    neff = 0.0
    chi2 = 0.0
    ss = 0.0
    t_sum = 0.0
    n_used = 0
    for j in range(n):
        neff += wts[j]
        chi2 += wts[j] * z[j] * z[j]
        zs = z[j] * scale[j]
        ss += wts[j] * (zs * zs)
        if wts[j] > 0:
            n_used += 1
            t_sum += tc[j]
    dof = neff - 2.0
    if dof > 0.5:
        var *= max(1.0, chi2 / dof)
        var_turn *= max(1.0, chi2 / dof)
    rms = to_range * math.sqrt(ss / max(neff, 1e-12))
    return var, var_turn, rms, t_sum / max(n_used, 1), n_used


@kernel
def _fit_plate(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    sig: F64,
    dd: F64,
    X: F64,
    tc: F64,
    wts: F64,
    D: float,
    nu: float,
    cos_a: float,
    sig_m2: float,
    rej: float,
    hub: float,
    iters: int,
    out: F64,
) -> int:
    """Face line ``o = c + m tau`` of a plate through its n returns, into ``out`` (see
    :func:`_fit_targets`); returns the number of returns used.

    Returns: noise ``sig`` (mm), range ``dd`` (mm), beam angle ``X`` (rad) from the
    corrected centre bearing, centre times ``tc`` (s), start weights ``wts`` (changed in
    place). Plate frame: origin at the predicted face centre (D, 0) of the corrected sensor
    frame (mm), ``o`` along the face normal (cos nu, sin nu), ``tau`` along the face. Weighted
    least squares with the slope prior ``m ~ N(0, sig_m2)``, the 2x2 normal equations solved
    in closed form::

        [S_w + 0       S_wt          ] [c]   [S_wo ]
        [S_wt          S_wtt + 1/sig_m2] [m] = [S_wto]

    (IRLS: Huber weights, hard rejection, at most ``iters`` passes); the line of sight (1, 0)
    meets the line at ``D + c / (cos nu + m sin nu)``. The face's turn from the returns
    alone (the prior's information removed) is ``-atan(m_d)``, its variance the slope's
    (``S_w / det``) through d atan.
    """
    n = sig.shape[0]
    cnu = math.cos(nu)
    snu = math.sin(nu)
    o = np.empty(n)
    tau = np.empty(n)
    so = np.empty(n)
    z = np.zeros(n)
    for j in range(n):
        px = dd[j] * math.cos(X[j]) - D
        py = dd[j] * math.sin(X[j])
        o[j] = px * cnu + py * snu
        tau[j] = py * cnu - px * snu
        so[j] = sig[j] * cos_a if sig[j] * cos_a > 1e-3 else 1e-3
    c = 0.0
    m = 0.0
    h11 = h12 = h22 = b1 = b2 = 0.0
    det = math.inf
    for it in range(iters):
        h11 = h12 = h22 = b1 = b2 = 0.0
        for j in range(n):
            if wts[j] != 0.0:
                ww = wts[j] / (so[j] * so[j])
                h11 += ww
                h12 += ww * tau[j]
                h22 += ww * tau[j] * tau[j]
                b1 += ww * o[j]
                b2 += ww * tau[j] * o[j]
        h22 += 1.0 / sig_m2
        det = h11 * h22 - h12 * h12
        if det <= 0:
            _fit_failed(out)
            return 0
        c = (h22 * b1 - h12 * b2) / det
        m = (h11 * b2 - h12 * b1) / det
        large = False
        for j in range(n):
            z[j] = (o[j] - c - m * tau[j]) / so[j]
            if wts[j] != 0.0 and abs(z[j]) > rej:
                large = True
        if it == iters - 1 or not large:
            break
        for j in range(n):
            wts[j] = _irls_weight(z[j], wts[j], rej, hub)
    den = cnu + m * snu
    h22d = h22 - 1.0 / sig_m2
    det_d = h11 * h22d - h12 * h12
    turn, var_turn = 0.0, -1.0
    if det_d > 1e-12 * h11 * h22d:
        m_d = (h11 * b2 - h12 * b1) / det_d
        g = 1.0 / (1.0 + m_d * m_d)
        turn, var_turn = -math.atan(m_d), h11 / det_d * g * g
    var, var_turn, rms, t, n_used = _fit_stats(
        wts, z, so, tc, h22 / det / (den * den), var_turn, 1.0 / cos_a
    )
    out[0] = D + c / den
    out[1] = var
    out[2] = math.nan
    out[3] = 0.0
    out[4] = rms
    out[5] = t
    out[6] = turn
    out[7] = var_turn
    return n_used


@kernel
def _fit_pole(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    sig: F64,
    dd: F64,
    X: F64,
    tc: F64,
    wts: F64,
    D0: float,
    R: float,
    sig_psi: float,
    rej: float,
    hub: float,
    iters: int,
    out: F64,
) -> int:
    """Circle of radius ``R`` (mm) through a pole's n returns, into ``out`` (see
    :func:`_fit_targets`); returns the number of returns used. Arguments as
    :func:`_fit_plate`'s.

    Centre ``(Dc, psi)`` (mm, rad) in polar form of the corrected sensor frame, started at
    ``(D0, 0)``. Gauss-Newton on ``rho = Dc cos th - sqrt(R^2 - Dc^2 sin^2 th)``,
    ``th = X - psi``, with the template's posterior ``psi ~ N(0, sig_psi^2)`` as prior (the
    2x2 step in closed form); IRLS weights as for plates, at most ``iters + 1`` steps, done
    when the range moves less than 0.05 mm. The bearing's std is ``sqrt(H11 / det)``.
    """
    n = sig.shape[0]
    Dc = D0
    psi = 0.0
    sig_psi = max(sig_psi, 1e-6)
    lam = 1.0 / (sig_psi * sig_psi)
    h11 = h12 = h22 = 0.0
    det = math.inf
    r = np.empty(n)
    z = np.zeros(n)
    q_min = (0.1 * R) * (0.1 * R)
    for it in range(iters + 1):
        h11 = h12 = h22 = g1 = g2 = 0.0
        for j in range(n):
            th = X[j] - psi
            sth = math.sin(th)
            cth = math.cos(th)
            ds = Dc * sth
            q = math.sqrt(max(R * R - ds * ds, q_min))
            r[j] = dd[j] - (Dc * cth - q)
            if wts[j] != 0.0:
                jd = cth + Dc * sth * sth / q  # d rho / d Dc
                jp = Dc * sth - Dc * Dc * sth * cth / q  # d rho / d psi
                ww = wts[j] / (sig[j] * sig[j])
                h11 += ww * jd * jd
                h12 += ww * jd * jp
                h22 += ww * jp * jp
                g1 += ww * jd * r[j]
                g2 += ww * jp * r[j]
        h22 += lam
        g2 -= lam * psi
        det = h11 * h22 - h12 * h12
        if det <= 0:
            _fit_failed(out)
            return 0
        d1 = (h22 * g1 - h12 * g2) / det
        d2 = (h11 * g2 - h12 * g1) / det
        Dc += d1
        psi += d2
        large = False
        for j in range(n):
            z[j] = r[j] / sig[j]
            if wts[j] != 0.0 and abs(z[j]) > rej:
                large = True
        if it < iters and large:
            for j in range(n):
                wts[j] = _irls_weight(z[j], wts[j], rej, hub)
        elif abs(d1) < 0.05:
            break
    var, _, rms, t, n_used = _fit_stats(wts, z, sig, tc, h22 / det, -1.0, 1.0)
    out[0] = Dc
    out[1] = var
    out[2] = math.degrees(math.sqrt(h11 / det))
    out[3] = psi
    out[4] = rms
    out[5] = t
    out[6] = 0.0
    out[7] = -1.0
    return n_used


@kernel
def _fit_failed(out: F64) -> None:
    """A fit whose normal matrix is singular: no range, infinite variance."""
    out[0] = math.nan
    out[1] = math.inf
    out[2] = math.nan
    out[3] = 0.0
    out[4] = math.nan
    out[5] = math.nan
    out[6] = 0.0
    out[7] = -1.0


@kernel
def _fit_targets(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    sel: BOOL,
    gid: npt.NDArray[np.intp],
    xi: F64,
    t: F64,
    d: F64,
    Pm: F64,
    d_hat: F64,
    s_hat: F64,
    fit_figures: F64,
) -> tuple[F64, npt.NDArray[np.intp]]:
    """Stage 6: gate, seed and fit each candidate's selected returns.

    ``sel`` (K,) the selected returns, ``gid`` (K,) their candidates (sorted), ``xi`` (K,)
    deg bearing from the predicted centre, ``t`` (K,) s, ``d`` (K,) mm; ``Pm`` (nc, _NPAR)
    the candidates' rows, ``d_hat``, ``s_hat`` (nc,) deg the template's posterior mean and
    std of the heading correction. ``fit_figures``: gate_sigmas k, noise_k_mm_per_m2,
    noise_sigma0^2 + surface_sigma^2 (mm^2), min_samples_plate, min_samples_pole, the slope
    prior's variance ``tan(facing_sigma)^2``, reject_sigmas, huber_k, irls_iterations, the
    X2's sample rate (Hz).

    Per return: its noise ``sigma(d) = sqrt((k_n d_m^2)^2 + s0^2 + surface^2)`` (mm), its
    beam angle ``X = xi + d_hat`` (rad) from the corrected centre, its residual
    ``e = d - rho(X)`` to the target (plate: ``rho = D cos nu / cos(X - nu)``; pole:
    ``rho = D cos X - sqrt(R^2 - D^2 sin^2 X)``) and the time the beam pointed at the centre
    ``t + (xi + d_hat) / rate``. Returns with ``e < -gate`` (``gate = gate_range + k sigma``)
    are nearer than the target; those within the gate are fitted (:func:`_fit_plate`,
    :func:`_fit_pole`) from a mode-seeking seed: when their residuals spread over more than
    3 sigma, the return with most others within 3 sigma of it (ties: nearest the centre)
    starts the fit, and only returns within 3 sigma of it count. The pole fit starts at
    ``D + mean(e)`` with the bearing's prior ``max(2 s_hat, 4 b / sqrt(24))`` (``b`` the beam
    spacing, deg).

    Returns per candidate ``fits`` (nc, 8): range (mm), range variance (mm^2), sigma_angle
    (deg; poles), psi (rad), rms (mm), t (s), the face's turn (rad, CCW; plates) and its
    variance (rad^2; -1: not measured), NaN when not fitted; and ``counts`` (nc, 5): returns
    selected, in the gate, nearer than the gate, used and rejected by the fit.
    """
    K = gid.shape[0]
    nc = Pm.shape[0]
    k_sig = fit_figures[0]
    noise_k = fit_figures[1]
    noise_c = fit_figures[2]
    rej = fit_figures[6]
    hub = fit_figures[7]
    iters = int(fit_figures[8])
    fits = np.full((nc, 8), np.nan)
    counts = np.zeros((nc, 5), np.intp)
    e = np.empty(K)
    sig = np.empty(K)
    dd = np.empty(K)
    X = np.empty(K)
    tc = np.empty(K)
    wts = np.empty(K)
    i = 0
    for c in range(nc):
        lo = i
        while i < K and gid[i] == c:
            i += 1
        is_pole = Pm[c, _POLE] > 0
        D = Pm[c, _D]
        R = Pm[c, _R]
        nu = Pm[c, _NUR]
        rate = Pm[c, _RATE]
        n = 0
        n_near = 0
        n_sel = 0
        for k in range(lo, i):
            if not sel[k]:
                continue
            n_sel += 1
            Xk = xi[k] * (math.pi / 180.0) + d_hat[c] * (math.pi / 180.0)
            if is_pole:
                sX = D * math.sin(Xk)
                rho = D * math.cos(Xk) - math.sqrt(max(R * R - sX * sX, 0.0))
            else:
                rho = Pm[c, _DCOSNU] / math.cos(Xk - nu)
            d_m = d[k] * 1e-3
            nk = noise_k * d_m * d_m
            s = math.sqrt(nk * nk + noise_c)
            gk = Pm[c, _GATE] + k_sig * s
            ek = d[k] - rho
            if ek < -gk:
                n_near += 1
            elif ek <= gk:
                e[n] = ek
                sig[n] = s
                dd[n] = d[k]
                X[n] = Xk
                tc[n] = t[k] + (xi[k] + d_hat[c]) / rate
                n += 1
        counts[c, 0] = n_sel
        counts[c, 1] = n
        counts[c, 2] = n_near
        need = fit_figures[4] if is_pole else fit_figures[3]
        if n < need:
            continue
        _seed_weights(e[:n], sig[:n], X[:n], wts[:n])
        if is_pole:
            e_sum = 0.0
            w_sum = 0.0
            for j in range(n):
                e_sum += e[j] * wts[j]
                w_sum += wts[j]
            # The template saw the same returns: a looser prior on the bearing, so the arc
            # decides where it can (double counting would pull the fit off the returns).
            beam_floor = rate / fit_figures[9] / math.sqrt(24.0)
            sig_psi = math.radians(max(2.0 * s_hat[c], 4.0 * beam_floor))
            n_used = _fit_pole(
                sig[:n], dd[:n], X[:n], tc[:n], wts[:n], D + e_sum / w_sum, R, sig_psi,
                rej, hub, iters, fits[c],
            )  # fmt: skip
        else:
            n_used = _fit_plate(
                sig[:n], dd[:n], X[:n], tc[:n], wts[:n], D, nu, Pm[c, _COSA], fit_figures[5],
                rej, hub, iters, fits[c],
            )  # fmt: skip
        counts[c, 3] = n_used
        counts[c, 4] = n - n_used
    return fits, counts


@kernel
def _seed_weights(e: F64, sig: F64, X: F64, wts: F64) -> None:
    """The fit's start weights ``wts`` (n,) of returns with residuals ``e`` (mm), noise
    ``sig`` (mm) and beam angles ``X`` (rad): all 1 when the residuals span at most 3 sigma
    (``sigma`` the smallest); else 1 for the returns within ``3 max(sigma, sigma_seed)`` of
    the seed, the return with most others within 3 of its sigma (less 1e-3 |X| to prefer
    the one nearest the centre), 0 for the others (a second surface in the gate)."""
    n = e.shape[0]
    e_min = e[0]
    e_max = e[0]
    s_min = sig[0]
    for j in range(1, n):
        e_min = min(e_min, e[j])
        e_max = max(e_max, e[j])
        s_min = min(s_min, sig[j])
    if e_max - e_min <= 3.0 * s_min:
        wts[:] = 1.0
        return
    best_j = 0
    best_s = -1.0
    for j in range(n):
        score = 0.0
        for j2 in range(n):
            if abs(e[j] - e[j2]) <= 3.0 * sig[j]:
                score += 1.0
        score -= abs(X[j]) * 1e-3
        if score > best_s:
            best_j = j
            best_s = score
    e0 = e[best_j]
    s0 = sig[best_j]
    for j in range(n):
        wts[j] = 1.0 if abs(e[j] - e0) <= 3.0 * max(sig[j], s0) else 0.0


@warmup_case
def _warm_fit_targets() -> None:
    """A plate and a pole of three returns each through the fits (the types
    :func:`_score_batch` passes)."""
    Pm = np.zeros((2, _JOB + 1))
    Pm[:, [_D, _GATE, _COSA, _RATE]] = (1000.0, 100.0, 1.0, 2160.0)
    Pm[0, [_NUR, _DCOSNU]] = (math.pi, -1000.0)
    Pm[1, [_POLE, _R]] = (1.0, 30.0)
    figures = _f64c([3.0, 0.5, 5.0, 1.0, 1.0, 0.0077, 4.0, 1.5, 3.0, X2_SAMPLE_RATE_HZ])
    fits, counts = _fit_targets(
        _boolc(np.ones(6, dtype=np.bool_)), _intc([0, 0, 0, 1, 1, 1]),
        _f64c([-0.5, 0.0, 0.5] * 2), _f64c(np.arange(6) / X2_SAMPLE_RATE_HZ),
        _f64c([1000.0, 1001.0, 999.0, 970.0, 971.0, 970.5]), _f64c(Pm), _f64c([0.0, 0.0]),
        _f64c([0.1, 0.1]), figures,
    )  # fmt: skip
    if not np.isfinite(fits[:, 0]).all() or counts[:, 3].tolist() != [3, 3]:
        raise AssertionError("fit warm-up: unexpected result")


@kernel
def _residuals(
    xi: F64, d: F64, gid: npt.NDArray[np.intp], Pm: F64
) -> tuple[F64, F64, F64, F64, F64, BOOL, BOOL]:
    """Stage 3's per-return inputs: each return's residual to its target and to the wall
    behind, their slopes in the heading shift, its weight and its gates.

    ``xi`` (K,) deg bearing from the candidate's predicted centre, ``d`` (K,) mm range,
    ``gid`` (K,) candidate, ``Pm`` (nc, _NPAR) the candidates' rows. With ``X = xi`` in rad,
    the target's range along the beam and its slope ``g = d rho / d xi`` (mm / rad), so that
    a shift delta changes the residual ``u = d - rho`` to first order by ``-g delta``:

    * plate: ``rho = D cos(nu) / cos(X - nu)``, ``g = rho tan(X - nu)``;
    * pole: ``rho ~ D - R + a X^2``, ``g = 2 a X`` (exact up to the constant ``a delta^2``,
      the mean of the offset's prior);
    * the wall behind: ``rho_w = p_w / cos(X - nu_w)``, ``g_w = rho_w tan(X - nu_w)``.

    Gates allow for the largest shift searched ``U``: target ``|u| <= gate_k + |g| U + a
    U^2``, wall ``|u_w| <= gate_k + |g_w| U`` (NaN without a wall, and grazing rays, fail;
    their ``u_w``, ``g_w`` are 0). Weight ``w = 1 / sigma(D)^2`` (1 / mm^2): the target's
    noise (returns in one window differ by a few %). Returns ``u_t``, ``g_t``, ``u_w``,
    ``g_w``, ``w`` (K,) and the gates ``gt``, ``gw`` (K,).
    """
    K = xi.shape[0]
    u_t = np.empty(K)
    g_t = np.empty(K)
    u_w = np.empty(K)
    g_w = np.empty(K)
    w = np.empty(K)
    gt = np.empty(K, np.bool_)
    gw = np.empty(K, np.bool_)
    for i in range(K):
        c = gid[i]
        xr = xi[i] * (math.pi / 180.0)
        curv = Pm[c, _CURV]
        if Pm[c, _POLE] > 0:
            u = d[i] - Pm[c, _DMR] - curv * xr * xr
            g = 2.0 * curv * xr
        else:
            a_t = xr - Pm[c, _NUR]
            rho = Pm[c, _DCOSNU] / math.cos(a_t)
            u = d[i] - rho
            g = rho * math.tan(a_t)
        a_w = xr - Pm[c, _NUWR]
        rho_w = Pm[c, _PW] / math.cos(a_w)
        uw = d[i] - rho_w
        gwi = rho_w * math.tan(a_w)
        gk = Pm[c, _GATEK]
        Ur = Pm[c, _U] * (math.pi / 180.0)
        u_t[i] = u
        g_t[i] = g
        w[i] = Pm[c, _WT]
        gt[i] = abs(u) <= gk + abs(g) * Ur + curv * Ur * Ur
        gw[i] = abs(uw) <= gk + abs(gwi) * Ur
        u_w[i] = uw if gw[i] else 0.0
        g_w[i] = gwi if gw[i] else 0.0
    return u_t, g_t, u_w, g_w, w, gt, gw


@kernel
def _grid_runs(
    key: F64, Pm: F64, delta: F64, cells: BOOL
) -> tuple[npt.NDArray[np.intp], F64, F64, F64, BOOL, F64]:
    """Stage 3's per-shift inputs: where each candidate's core and edge band begin and end
    at each heading shift, and the shift's prior.

    ``key`` (K,) ``1000 c + xi`` of the returns (sorted: by candidate, then bearing, deg),
    ``Pm`` (nc, _NPAR) the candidates' rows, ``delta`` (nc, G) deg the shifts of each
    candidate's job, ``cells`` (nc, G) the cells on that job's own grid. At shift delta the
    core holds the returns with ``xi`` in ``[c_lo - delta, c_hi - delta)``, core and band
    ``[b_lo - delta, b_hi - delta)``: contiguous runs, whose ends are ``np.searchsorted``'s
    (left; a binary search at the first shift, then a walk from shift to shift, since the
    ends move by a few returns) moved by the job's index (each job's prefix sums start
    with a zero row). Returns ``run_at`` (nc, 4, G), ``dr`` (nc, G) the shift in rad and
    ``dr2`` its square, ``mu_t`` (nc, G) the pole's offset prior mean ``a dr^2`` (mm; 0 for
    plates), ``beyond`` (nc, G) cells outside the search (``|delta| > U``, or off the job's
    grid) and ``prior_pen`` (nc, G) the shift prior's ``((delta + d_off) / sigma_a)^2``.
    """
    nc, G = delta.shape
    K = key.shape[0]
    run_at = np.empty((nc, 4, G), np.intp)
    dr = np.empty((nc, G))
    dr2 = np.empty((nc, G))
    mu_t = np.empty((nc, G))
    beyond = np.empty((nc, G), np.bool_)
    prior_pen = np.empty((nc, G))
    for c in range(nc):
        job = int(Pm[c, _JOB])
        for q in range(4):
            bound = Pm[c, _CLO + q] + c * 1000.0
            lo = 0
            hi = K
            v = bound - delta[c, 0]
            while lo < hi:  # binary search at the first shift
                mid = (lo + hi) // 2
                if key[mid] < v:
                    lo = mid + 1
                else:
                    hi = mid
            for g in range(G):
                # then a walk from the previous shift's end: the grid grows, the bound falls
                v = bound - delta[c, g]
                while lo > 0 and key[lo - 1] >= v:
                    lo -= 1
                while lo < K and key[lo] < v:
                    lo += 1
                run_at[c, q, g] = lo + job
        for g in range(G):
            dg = delta[c, g]
            r = dg * (math.pi / 180.0)
            dr[c, g] = r
            dr2[c, g] = r * r
            mu_t[c, g] = Pm[c, _CURV] * (r * r)
            beyond[c, g] = abs(dg) > Pm[c, _U] + 1e-9 or not cells[c, g]
            pen = (dg + Pm[c, _DOFF]) / Pm[c, _SIGA]
            prior_pen[c, g] = pen * pen
    return run_at, dr, dr2, mu_t, beyond, prior_pen


@kernel
def _scene_checks(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    off_j: F64,
    dr_j: F64,
    ev: F64,
    xi: F64,
    u_t: F64,
    gid: npt.NDArray[np.intp],
    Pm: F64,
    check_figures: F64,
) -> tuple[F64, F64, BOOL, BOOL, F64]:
    """Stage 5's checks of each candidate's scene at its best shift.

    ``off_j`` (nc, 15) the background sums at the best shift (see :func:`_template_pass`),
    ``dr_j`` (nc,) rad that shift, ``ev`` (nc,) the evidence; ``xi``, ``u_t``, ``gid`` (K,)
    the returns' bearings (deg), target residuals (mm) and candidates; ``check_figures``:
    gate_sigmas k, min_wall_fit, evidence_min.

    A wrong prior rotates the whole scene away: the wall then fits few background returns
    (``wall_fit``, the share of background weight in the wall's gate, below min_wall_fit),
    lies off its predicted offset (``c_w = (S_u - dr S_gu) / (S_w + lambda_w)`` beyond k
    sigma of its prior), or its residual trend implies a rotation outside the search (``v =
    u - g delta_w - c`` by least squares over the background returns, 2x2 normal equations
    from the same sums, ``|delta_w| > U + k sd``): ``mismatch`` (with 3 background returns
    or more, a wall behind). ``occluded``: no detection (evidence below evidence_min), and
    at least one and half of the returns where the target must be (its core whatever the
    shift) are nearer than it beyond the gate: something stands in front (not a sign of a
    wrong prior). Returns ``wall_fit``, ``c_w`` (mm), ``mismatch``, ``occluded`` and the
    number of nearer returns (nc,).
    """
    nc = Pm.shape[0]
    k_sig = check_figures[0]
    min_wall_fit = check_figures[1]
    evidence_min = check_figures[2]
    n_near = np.zeros(nc)
    n_where = np.zeros(nc)
    for i in range(xi.shape[0]):
        c = gid[i]
        U = Pm[c, _U]
        sure = xi[i] >= Pm[c, _CLO] + U and xi[i] <= Pm[c, _CHI] - U
        near = xi[i] >= Pm[c, _CLO] - U and xi[i] <= Pm[c, _CHI] + U and u_t[i] < -Pm[c, _GATEK]
        if near:
            n_near[c] += 1.0
        if sure or near:
            n_where[c] += 1.0
    wall_fit = np.empty(nc)
    c_wall = np.empty(nc)
    mismatch = np.empty(nc, np.bool_)
    occluded = np.empty(nc, np.bool_)
    for c in range(nc):
        s7 = off_j[c, 7]
        s8 = off_j[c, 8]
        s9 = off_j[c, 9]
        s12 = off_j[c, 12]
        s13 = off_j[c, 13]
        s14 = off_j[c, 14]
        lam_w = Pm[c, _LAMW]
        wall_fit[c] = s8 / (Pm[c, _WT] * max(s7, 1.0))
        c_wall[c] = (s9 - dr_j[c] * s12) / (s8 + lam_w)
        a11 = s8 + lam_w
        det_w = a11 * s13 - s12 * s12
        if det_w > 1e-12 * a11 * max(s13, 1e-300):
            d_wall = (a11 * s14 - s12 * s9) / det_w
            sd_wall = math.sqrt(max(a11 / det_w, 0.0))
        else:
            d_wall = 0.0
            sd_wall = math.inf
        rotated = abs(d_wall) > Pm[c, _U] * (math.pi / 180.0) + k_sig * sd_wall
        occluded[c] = ev[c] < evidence_min and n_near[c] >= max(1.0, 0.5 * n_where[c])
        mismatch[c] = (
            not math.isnan(Pm[c, _PW])
            and s7 >= 3
            and (wall_fit[c] < min_wall_fit or abs(c_wall[c]) * math.sqrt(lam_w) > k_sig or rotated)
            and not occluded[c]
        )
    return wall_fit, c_wall, mismatch, occluded, n_near


@kernel
def _select(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    post: F64,
    on_j: F64,
    c_wall: F64,
    d_star: F64,
    detected: BOOL,
    suspect: BOOL,
    xi: F64,
    gid: npt.NDArray[np.intp],
    u_t: F64,
    g_t: F64,
    u_w: F64,
    g_w: F64,
    gw: BOOL,
    Pm: F64,
    select_probability: float,
) -> BOOL:
    """Stage 4: the returns each candidate's fit uses.

    ``post`` (nc, G) the posterior over each candidate's grid of shifts, ``on_j`` (nc, 15)
    the core sums at the best shift ``d_star`` (nc,) deg, ``c_wall`` (nc,) mm the wall's
    offset there, ``detected`` (nc,) evidence at least evidence_min, ``suspect`` (nc,) the
    candidate's prior is suspect (another target of its job does not match the map); the
    returns' ``xi`` (deg), ``gid``, residuals ``u_t``, ``u_w`` (mm), slopes ``g_t``, ``g_w``
    (mm / rad) and wall gate ``gw`` (K,).

    A return is selected when the posterior probability that it lies on the core is at
    least ``select_probability``: the posterior's CDF ``F`` over the grid between the cells
    that put the return's ``xi`` at the core's ends, ``j_hi = floor((c_hi - xi) / step +
    half + 1)``, ``j_lo = ceil((c_lo - xi) / step + half)``. A suspect prior selects only
    for detected candidates. With evidence, the best shift's core and band returns that fit
    the target (``|u - g d* - c_t| <= 3 sigma``, ``c_t = (S_u - d* S_gu + lambda a d*^2) /
    (S_w + lambda)``) better than the wall are selected too: the posterior may hesitate
    between equivalent shifts that move an edge return into the band. Returns ``sel`` (K,).
    """
    nc, G = post.shape
    K = xi.shape[0]
    F = np.zeros((nc, G + 1))
    for c in range(nc):
        acc = 0.0
        for g in range(G):
            acc += post[c, g]
            F[c, g + 1] = acc
    c_best = np.empty(nc)
    for c in range(nc):
        drs = d_star[c] * (math.pi / 180.0)
        lam = Pm[c, _LAMT]
        c_best[c] = (on_j[c, 1] - drs * on_j[c, 4] + lam * Pm[c, _CURV] * drs * drs) / (
            on_j[c, 0] + lam
        )
    sel = np.empty(K, np.bool_)
    for i in range(K):
        c = gid[i]
        inv_step = 1.0 / Pm[c, _STEP]
        half = Pm[c, _HALF]
        hi_x = (Pm[c, _CHI] - xi[i]) * inv_step + (half + 1 + 1e-9)
        lo_x = (Pm[c, _CLO] - xi[i]) * inv_step + (half - 1e-9)
        j_hi = int(min(max(hi_x, 0.0), G))
        j_lo = int(min(max(math.ceil(lo_x), 0.0), G))
        s = (F[c, j_hi] - F[c, j_lo]) >= select_probability
        if suspect[c] and not detected[c]:
            s = False
        if not s and detected[c]:
            ds_deg = d_star[c]
            ds = ds_deg * (math.pi / 180.0)
            z_t = abs(u_t[i] - g_t[i] * ds - c_best[c])
            z_w = abs(u_w[i] - g_w[i] * ds - c_wall[c])
            s = (
                xi[i] >= Pm[c, _BLO] - ds_deg
                and xi[i] <= Pm[c, _BHI] - ds_deg
                and z_t <= 3.0 * Pm[c, _SIGT]
                and (not gw[i] or z_t < z_w)
            )
        sel[i] = s
    return sel


@warmup_case
def _warm_stages() -> None:
    """A revolution through the windows; two candidates (a plate, a pole) of two returns
    each through the tables' layout, the template's inputs, the scene checks and the
    selection (the types :func:`_score_batch` passes them)."""
    nc, G = 2, 3
    Pm = np.zeros((nc, _JOB + 1))
    Pm[:, [_D, _CLO, _CHI, _BLO, _BHI, _U, _SIGA, _GATEK, _WT, _LAMT, _LAMW, _STEP, _HALF]] = (
        1000.0, -0.5, 0.5, -1.0, 1.0, 1.0, 1.0, 100.0, 0.25, 1e-3, 1e-3, 0.05, 1.0,
    )  # fmt: skip
    Pm[0, [_NUR, _DCOSNU, _PW, _NUWR]] = (math.pi, -1000.0, 1100.0, 0.0)
    Pm[1, [_POLE, _R, _DMR, _CURV, _PW]] = (1.0, 30.0, 970.0, 1e4, math.nan)
    a = _f64c(np.arange(0.0, 360.0, 0.72))
    _, _, _, _, counts = _window(
        _f64c(np.arange(a.shape[0]) / X2_SAMPLE_RATE_HZ), a, _f64c(np.full(a.shape, 1000.0)),
        0.0, _f64c([0.0, 90.0]), _intc([[718, 720, 0, 2], [178, 182, 0, 0]]),
        _boolc([True, False]), NOMINAL_RATE_DEG_S,
    )  # fmt: skip
    if counts.tolist() != [2, 3]:  # the split window keeps the sweep at the centre
        raise AssertionError("window warm-up: unexpected result")
    gid = _intc([0, 0, 1, 1])
    xi = _f64c([-0.2, 0.2, -0.2, 0.2])
    if _layout(gid, Pm, _intc([4]))[1].shape != (nc, G):
        raise AssertionError("layout warm-up: unexpected result")
    u_t, g_t, u_w, g_w, _, _, gw = _residuals(xi, _f64c([1000.0, 1001.0, 970.0, 971.0]), gid, Pm)
    delta = _f64c(np.tile([-0.05, 0.0, 0.05], (nc, 1)))
    _, dr, _, _, _, _ = _grid_runs(
        gid * 1000.0 + xi, Pm, delta, _boolc(np.ones((nc, G), dtype=np.bool_))
    )
    off_j = _f64c(np.ones((nc, 15)))
    ev = _f64c([20.0, 0.0])
    _, c_wall, _, _, _ = _scene_checks(
        off_j, _f64c(dr[:, 1]), ev, xi, u_t, gid, Pm, _f64c([3.0, 0.4, 10.0])
    )
    sel = _select(
        _f64c(np.full((nc, G), 1.0 / G)), off_j, c_wall, _f64c([0.0, 0.0]),
        _boolc([True, False]), _boolc([False, False]), xi, gid, u_t, g_t, u_w, g_w, gw, Pm,
        0.9,
    )  # fmt: skip
    if sel.shape != (4,):
        raise AssertionError("stage warm-up: unexpected result")


@_per_config
def _figures(cfg: ExtractionConfig) -> F64:
    """The figures of ``cfg`` as :func:`_score_batch` takes them (built once per config):
    :func:`_template_pass`'s T^2, band_penalty, background_cost, any_nowall (set by the
    kernel); :func:`_template_search`'s; :func:`_scene_checks`'; :func:`_fit_targets`';
    select_probability."""
    t2 = cfg.truncation_sigmas**2
    template = np.array([t2, cfg.band_penalty, cfg.background_cost, 0.0])
    search = np.array([cfg.truncation_sigmas, X2_SAMPLE_RATE_HZ])
    checks = np.array([cfg.gate_sigmas, cfg.min_wall_fit, cfg.evidence_min])
    fits = np.array(
        [cfg.gate_sigmas, cfg.noise_k_mm_per_m2,
         cfg.noise_sigma0_mm**2 + cfg.surface_sigma_mm**2, float(cfg.min_samples_plate),
         float(cfg.min_samples_pole), math.tan(math.radians(cfg.facing_sigma_deg)) ** 2,
         cfg.reject_sigmas, cfg.huber_k, float(cfg.irls_iterations), X2_SAMPLE_RATE_HZ]
    )  # fmt: skip
    return _f64c(np.concatenate([template, search, checks, fits, [cfg.select_probability]]))


@kernel
def _layout(gid: npt.NDArray[np.intp], Pm: F64, k_of: npt.NDArray[np.intp]) -> tuple[
    npt.NDArray[np.intp], F64, BOOL, npt.NDArray[np.intp], npt.NDArray[np.intp],
    npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp],
]:  # fmt: skip
    """Where a batch's candidates and returns lie in the template's tables.

    ``gid`` (K,) each return's candidate (sorted), ``Pm`` (nc, _NPAR) the candidates' rows
    (their job's grid step ``_STEP`` deg, half-width ``_HALF`` cells and index ``_JOB``),
    ``k_of`` (jobs,) each job's returns. The prefix sums hold one block per job, a zero row
    then its returns, so job j's block is ``[start_j + j, start_j + j + k_j + 1)`` and a
    return's row is its index + 1 + its job; a candidate's returns are the rows ``(tot_lo,
    tot_hi]``. Each candidate's shifts are its job's grid ``step (g - half)`` deg, padded to
    the longest grid with its last shift, the padding outside the job's ``cells``. Returns
    the returns per candidate (nc,), ``delta`` (nc, G), ``cells`` (nc, G), ``row_k`` (K,),
    ``block_lo``, ``block_hi`` (jobs,), ``tot_lo``, ``tot_hi`` (nc,).
    """
    K = gid.shape[0]
    nc = Pm.shape[0]
    n_jobs = k_of.shape[0]
    counts = np.zeros(nc, np.intp)
    for i in range(K):
        counts[gid[i]] += 1
    tot_lo = np.empty(nc, np.intp)
    tot_hi = np.empty(nc, np.intp)
    end = 0
    G = 1
    for c in range(nc):
        job = int(Pm[c, _JOB])
        tot_lo[c] = end + job
        end += counts[c]
        tot_hi[c] = end + job
        G = max(G, 2 * int(Pm[c, _HALF]) + 1)
    row_k = np.empty(K, np.intp)
    for i in range(K):
        row_k[i] = i + 1 + int(Pm[gid[i], _JOB])
    block_lo = np.empty(n_jobs, np.intp)
    block_hi = np.empty(n_jobs, np.intp)
    start = 0
    for j in range(n_jobs):
        block_lo[j] = start + j
        block_hi[j] = start + j + k_of[j] + 1
        start += k_of[j]
    delta = np.empty((nc, G))
    cells = np.zeros((nc, G), np.bool_)
    for c in range(nc):
        step = Pm[c, _STEP]
        half = int(Pm[c, _HALF])
        for g in range(G):
            if g < 2 * half + 1:
                delta[c, g] = step * float(g - half)
                cells[c, g] = True
            else:
                delta[c, g] = step * float(half)
    return counts, delta, cells, row_k, block_lo, block_hi, tot_lo, tot_hi


# Columns of :func:`_score_batch`'s table (one row per candidate).
_N_RET, _EV, _GAP, _OCCL, _N_NEAR, _MISM, _WALL_FIT, _C_WALL, _SUSPECT, _D_HAT, _S_HAT = range(11)
_FIT = 11  # _fit_targets' fits (8 columns), then its counts (5)
_FIT_N = _FIT + 8
_N_TABLE = _FIT_N + 5


@kernel
def _score_batch(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    gid: npt.NDArray[np.intp],
    xi: F64,
    t: F64,
    d: F64,
    Pm: F64,
    k_of: npt.NDArray[np.intp],
    coupled: BOOL,
    figures: F64,
) -> F64:
    """Stages 3-6 of a batch of jobs, one kernel call: :func:`_layout`,
    :func:`_residuals`, :func:`_grid_runs`, :func:`_template_search`, :func:`_scene_checks`,
    :func:`_select` and :func:`_fit_targets` in turn (see each one's docstring).

    ``gid`` (K,) each return's candidate (sorted), ``xi`` (K,) deg its bearing from the
    candidate's predicted centre, ``t`` (K,) s, ``d`` (K,) mm; ``Pm`` (nc, _NPAR) the
    candidates' rows, ``k_of`` (jobs,) the returns of each job, ``coupled`` (jobs,) the job's
    references share one prior: a heading error moves every target, so when one target's
    scene does not match the map the prior is suspect for all (per-reference priors are
    judged one by one). ``figures`` (20,): :func:`_template_pass`'s 4 (any_nowall set here),
    :func:`_template_search`'s 2, :func:`_scene_checks`' 3, :func:`_fit_targets`' 10,
    select_probability.

    Returns the table (nc, _N_TABLE): the returns per candidate, the evidence, the posterior
    gap (best log posterior minus the best farther than the target's width), occluded, the
    nearer returns, mismatch, wall_fit, c_wall (mm), suspect, ``d_hat``, ``s_hat`` (deg), the
    fits (8, from ``_FIT``) and the fit counts (5, from ``_FIT_N``); flags as 0 / 1.
    """
    nc = Pm.shape[0]
    K = gid.shape[0]
    n_jobs = k_of.shape[0]
    counts, delta, cells, row_k, block_lo, block_hi, tot_lo, tot_hi = _layout(gid, Pm, k_of)
    u_t, g_t, u_w, g_w, w, gt, gw = _residuals(xi, d, gid, Pm)
    key = np.empty(K)  # sorted: each job's returns are sorted by (gid, xi)
    for i in range(K):
        key[i] = gid[i] * 1000.0 + xi[i]
    run_at, dr, dr2, mu_t, beyond, prior_pen = _grid_runs(key, Pm, delta, cells)
    nowall = np.empty(nc, np.bool_)
    lam_t = np.empty(nc)
    lam_w = np.empty(nc)
    tfig = figures[0:4].copy()
    tfig[3] = 0.0
    for c in range(nc):
        nowall[c] = math.isnan(Pm[c, _PW])
        if nowall[c]:
            tfig[3] = 1.0
        lam_t[c] = Pm[c, _LAMT]
        lam_w[c] = Pm[c, _LAMW]
    # Robustness: returns more than T sigma off the best hypothesis are outliers (a mixed
    # pixel, a person): re-scored with them at the constant cost T^2 (a truncated quadratic,
    # which plain prefix sums cannot express in one pass); then the posterior over the grid.
    _, gw, on_j, off_j, jstar, ev, lbest, post, d_hat, s_hat, d_star, second = (
        _template_search(
            w, gt, gw, u_t, g_t, u_w, g_w, row_k, block_lo, block_hi, run_at, tot_lo,
            tot_hi, dr, dr2, lam_t, lam_w, mu_t, nowall, tfig, xi, gid, Pm, delta, beyond,
            prior_pen, figures[4:6].copy(),
        )
    )  # fmt: skip
    dr_j = np.empty(nc)
    for c in range(nc):
        dr_j[c] = dr[c, jstar[c]]
    # ---- 5. checks: does the scene match the map; is the target occluded
    check_figures = figures[6:9].copy()
    wall_fit, c_wall, mismatch, occluded, n_near = _scene_checks(
        off_j, dr_j, ev, xi, u_t, gid, Pm, check_figures
    )
    suspect_job = np.zeros(n_jobs, np.bool_)
    for c in range(nc):
        if mismatch[c]:
            suspect_job[int(Pm[c, _JOB])] = True
    suspect = np.empty(nc, np.bool_)
    detected = np.empty(nc, np.bool_)
    for c in range(nc):
        jb = int(Pm[c, _JOB])
        suspect[c] = coupled[jb] and suspect_job[jb]
        detected[c] = ev[c] >= check_figures[2]
    # ---- 4. selection: returns in the core with posterior probability >= select_probability
    # (posterior CDF over the grid). With evidence the posterior is sharp (the template found
    # the edges); without it, it is the prior, and returns are selected purely by where the
    # target is predicted to be.
    sel = _select(
        post, on_j, c_wall, d_star, detected, suspect, xi, gid, u_t, g_t, u_w, g_w, gw, Pm,
        figures[19],
    )  # fmt: skip
    # ---- 6. per target: gate, seed and fit
    fits, fit_counts = _fit_targets(sel, gid, xi, t, d, Pm, d_hat, s_hat, figures[9:19].copy())
    table = np.empty((nc, _N_TABLE))
    for c in range(nc):
        table[c, _N_RET] = counts[c]
        table[c, _EV] = ev[c]
        table[c, _GAP] = lbest[c] - second[c]
        table[c, _OCCL] = 1.0 if occluded[c] else 0.0
        table[c, _N_NEAR] = n_near[c]
        table[c, _MISM] = 1.0 if mismatch[c] else 0.0
        table[c, _WALL_FIT] = wall_fit[c]
        table[c, _C_WALL] = c_wall[c]
        table[c, _SUSPECT] = 1.0 if suspect[c] else 0.0
        table[c, _D_HAT] = d_hat[c]
        table[c, _S_HAT] = s_hat[c]
        for q in range(8):
            table[c, _FIT + q] = fits[c, q]
        for q in range(5):
            table[c, _FIT_N + q] = fit_counts[c, q]
    return table


@warmup_case
def _warm_score_batch() -> None:
    """Two jobs (a plate with a wall behind; a pole without) of two returns each through
    the fused stages 3-6 (the types :func:`_extract_batch` passes)."""
    Pm = np.zeros((2, _JOB + 1))
    Pm[:, [_D, _CLO, _CHI, _BLO, _BHI, _U, _SIGA, _SIGT, _GATE, _GATEK, _WT, _LAMT, _LAMW]] = (
        1000.0, -0.5, 0.5, -1.0, 1.0, 1.0, 1.0, 2.0, 100.0, 100.0, 0.25, 1e-3, 1e-3,
    )  # fmt: skip
    Pm[:, [_STEP, _HALF, _RATE, _COSA, _WIDTH]] = (0.05, 1.0, NOMINAL_RATE_DEG_S, 1.0, 1.0)
    Pm[0, [_NUR, _DCOSNU, _PW, _NUWR]] = (math.pi, -1000.0, 1100.0, 0.0)
    Pm[1, [_POLE, _R, _DMR, _CURV, _PW, _JOB]] = (1.0, 30.0, 970.0, 1e4, math.nan, 1.0)
    table = _score_batch(
        _intc([0, 0, 1, 1]), _f64c([-0.2, 0.2, -0.2, 0.2]), _f64c(np.arange(4) / 3000.0),
        _f64c([1000.0, 1001.0, 970.0, 971.0]), _f64c(Pm), _intc([2, 2]),
        _boolc([True, False]), _figures(DEFAULT_CONFIG),
    )  # fmt: skip
    if table.shape != (2, _N_TABLE) or table[:, _N_RET].tolist() != [2.0, 2.0]:
        raise AssertionError("score warm-up: unexpected result")


# Columns of :func:`_extract_batch`'s job tables: where each job's revolution, map and
# references lie in the stacked arrays (``job_at``, intp), then its scalars (``job_fig``).
_AT_REV0, _AT_REV1, _AT_REF0, _AT_REF1, _AT_WALL0, _AT_WALL1, _AT_IDX0, _AT_IDX1 = range(8)
_JF_H, _JF_SCALE, _JF_CHUNK_U, _JF_DOFF, _JF_CONVEX, _JF_COUPLED = range(6)


# Columns of :func:`_decide_targets`' table (one row per reference considered): the verdict
# (0: used, else a code of :data:`_WHY`), the raw's fields from ``evidence`` to
# ``sigma_facing_deg`` in their order, then up to two figures the verdict's detail names.
_O_WHY, _O_EV, _O_RANGE, _O_ANGLE, _O_T, _O_SIGMA, _O_SIGA, _O_N, _O_RMS, _O_SCORE = range(10)
_O_DELTA, _O_FACING, _O_SIGF, _O_F1, _O_F2 = range(10, 15)
_N_OUT = 15


@_per_config
def _decide_figures(cfg: ExtractionConfig) -> F64:
    """The figures of ``cfg`` as :func:`_decide_targets` takes them (built once per config):
    evidence_min, ambiguity_margin, min_samples_plate, min_samples_pole,
    single_return_inflation^2, gate_sigmas, and 2.0 (the exponent of the square the Python
    code took with ``**``: a run-time exponent keeps the C library's ``pow``)."""
    return _f64c(
        [cfg.evidence_min, cfg.ambiguity_margin, float(cfg.min_samples_plate),
         float(cfg.min_samples_pole), cfg.single_return_inflation**2, cfg.gate_sigmas, 2.0]
    )  # fmt: skip


@kernel
def _rejection_code(tab: F64, ev_min: float, ambiguity: float) -> int:
    """Why a scored candidate (its row ``tab`` of :func:`_score_batch`'s table) is not
    fitted, from its template and scene checks (a code of :data:`_WHY`); 0 when it goes on
    to the fit."""
    ev = tab[_EV]
    if ev >= ev_min and tab[_GAP] < ambiguity:
        return 5
    if ev <= -ev_min:
        return 6
    if tab[_OCCL] != 0.0:
        return 7
    if tab[_SUSPECT] != 0.0 and tab[_MISM] == 0.0 and ev < ev_min:
        return 8
    if tab[_MISM] != 0.0:
        return 9
    return 0


@kernel
def _decide_one(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    row: F64, tab: F64, h: float, d_off: float, rate: float, figures: F64, o: F64
) -> None:
    """One scored candidate's verdict and observation into ``o`` (its :data:`_N_OUT`
    columns): ``row`` its parameter row (``_D`` ... ``_LAMW``), ``tab`` its row of
    :func:`_score_batch`'s table, ``h`` deg the heading its returns were binned at,
    ``d_off`` deg its chunk's offset, ``rate`` deg/s the revolution's, ``figures``
    :func:`_decide_figures`.

    Range sigma ``sqrt(var_fit (x inflation^2 for one return) + s_lat^2)`` mm, with
    ``s_lat = D sigma_angle tan(incidence)`` for plates (an error ``e`` in the centre
    bearing moves the point on the face by ``D e / cos(alpha)`` and the range by ``D e
    tan(alpha)``); a pole's bearing sigma floored at the beam spacing over ``sqrt(24)``.
    X2 angle of the centre ``(h + delta - beta - psi) mod 360`` deg, its time ``t_c - psi /
    rate`` s, the score ``0.5 evidence - 0.5 ((d_off + delta) / sigma_a)^2``, a plate's
    fitted facing ``(beta + nu + turn) mod 360`` deg (room frame).
    """
    ev_min = figures[0]
    k_sig = figures[5]
    two = figures[6]
    ev = tab[_EV]
    o[_O_EV] = ev
    why = _rejection_code(tab, ev_min, figures[1])
    if why == 5:
        o[_O_F1] = row[_U]
        o[_O_F2] = tab[_GAP]
    elif why == 7:
        o[_O_F1] = tab[_N_NEAR]
    elif why == 9:
        o[_O_F1] = tab[_WALL_FIT]
        o[_O_F2] = tab[_C_WALL]
    else:
        o[_O_F1] = ev
    if why != 0:
        o[_O_WHY] = float(why)
        return
    is_pole = row[_POLE] > 0
    D = row[_D]
    n_sel = tab[_FIT_N]
    n_good = tab[_FIT_N + 1]
    n_near = tab[_FIT_N + 2]
    n_used = tab[_FIT_N + 3]
    n_rej = tab[_FIT_N + 4]
    need = figures[3] if is_pole else figures[2]
    if n_good < need:
        if n_near != 0.0:
            o[_O_WHY] = 10.0
            o[_O_F1] = n_near
        elif n_sel == 0.0:
            o[_O_WHY] = 11.0
            o[_O_F1] = ev
            o[_O_F2] = row[_U]
        else:
            o[_O_WHY] = 12.0
            o[_O_F1] = n_good
            o[_O_F2] = need
        return
    rng_mm = tab[_FIT]
    var_rng = tab[_FIT + 1]
    sig_ang = tab[_FIT + 2]
    psi = tab[_FIT + 3]
    if n_used <= 1:
        var_rng *= figures[4]
    if is_pole:
        sigma_mm = math.sqrt(var_rng)
        # The arc's curvature over 2-3 returns is weak.
        floor = rate / X2_SAMPLE_RATE_HZ / math.sqrt(24.0)
        sig_ang = floor if floor > sig_ang else sig_ang  # Python's max(sig_ang, floor)
    else:
        sig_ang = tab[_S_HAT]
        cos_a = row[_COSA]
        sin2 = 1.0 - cos_a * cos_a
        tan_a = math.sqrt(0.0 if sin2 < 0.0 else sin2) / cos_a
        s_lat = D * math.radians(sig_ang) * tan_a
        sigma_mm = math.sqrt(var_rng + s_lat * s_lat)
    if n_used < need or not math.isfinite(rng_mm):
        o[_O_WHY] = 13.0
    elif n_rej >= 2 and n_rej >= n_used:
        o[_O_WHY] = 14.0
        o[_O_F1] = n_used
        o[_O_F2] = n_rej
    elif abs(rng_mm - D) > row[_GATE] + k_sig * math.sqrt(var_rng):
        o[_O_WHY] = 15.0
        o[_O_F1] = rng_mm
        o[_O_F2] = D
    else:
        o[_O_RANGE] = rng_mm
        o[_O_ANGLE] = (h + tab[_D_HAT] - row[_BETA] - math.degrees(psi)) % 360.0
        o[_O_T] = tab[_FIT + 5] - math.degrees(psi) / rate
        o[_O_SIGMA] = sigma_mm
        o[_O_SIGA] = sig_ang
        dtot = d_off + tab[_D_HAT]
        o[_O_DELTA] = dtot
        o[_O_SCORE] = 0.5 * ev - 0.5 * math.pow(dtot / row[_SIGA], two)
        o[_O_N] = n_used
        o[_O_RMS] = tab[_FIT + 4]
        var_turn = tab[_FIT + 7]
        if not is_pole and var_turn > 0.0:
            # The face's normal, predicted at beta + nu, turned by the fit.
            o[_O_FACING] = (row[_BETA] + math.degrees(row[_NUR] + tab[_FIT + 6])) % 360.0
            o[_O_SIGF] = math.degrees(math.sqrt(var_turn))


@kernel
def _decide_targets(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    pred: F64,
    n_ret: npt.NDArray[np.intp],
    grids: F64,
    first: npt.NDArray[np.intp],
    table: F64,
    job_at: npt.NDArray[np.intp],
    job_fig: F64,
    figures: F64,
) -> F64:
    """Per reference considered, its verdict and observation: what the prediction says
    (not visible: codes 1-3, with the cosine of incidence or the range (mm) that says why),
    no returns in its window (4), else :func:`_decide_one` on its candidate's row of the
    score table. Arguments as :func:`_extract_batch` has them (``pred`` (N, _NPRED + 3),
    ``n_ret`` (N,), ``grids`` (J, 3), ``first`` (J,), ``table`` (scored, _N_TABLE),
    ``job_at`` (J, 8), ``job_fig`` (J, 6)); ``figures`` :func:`_decide_figures`. Returns
    (N, :data:`_N_OUT`): NaN where nothing was found, ``score`` -inf, ``n_samples`` 0."""
    N = pred.shape[0]
    out = np.full((N, _N_OUT), math.nan)
    for i in range(N):
        out[i, _O_WHY] = 0.0
        out[i, _O_N] = 0.0
        out[i, _O_SCORE] = -math.inf
    for j in range(job_at.shape[0]):
        c = first[j]
        for i in range(job_at[j, _AT_IDX0], job_at[j, _AT_IDX1]):
            verdict = pred[i, _NPRED]
            if verdict != 0.0:
                out[i, _O_WHY] = verdict
                out[i, _O_F1] = pred[i, _NPRED + 1]
                continue
            tab_row = c
            if c >= 0:
                c += 1
            if n_ret[i] == 0:
                out[i, _O_WHY] = 4.0
                continue
            _decide_one(
                pred[i, :_NPRED], table[tab_row], job_fig[j, _JF_H], job_fig[j, _JF_DOFF],
                grids[j, 0], figures, out[i],
            )  # fmt: skip
    return out


@kernel
def _extract_batch(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    t_cat: F64,
    a_cat: F64,
    d_cat: F64,
    ref_cat: F64,
    walls_cat: F64,
    idx_cat: npt.NDArray[np.intp],
    pri_cat: F64,
    job_at: npt.NDArray[np.intp],
    job_fig: F64,
    predict_figures: F64,
    score_figures: F64,
    decide_figures: F64,
) -> F64:
    """Stages 1-6 of a batch of jobs, one kernel call: :func:`_predict_window` per job,
    then :func:`_score_batch` over the candidates of every job that has returns in its
    windows, then :func:`_decide_targets` (Python stacking the jobs between kernel calls
    and deciding per target after them cost more than the kernels).

    The jobs' revolutions, maps and references are stacked: ``t_cat``, ``a_cat``,
    ``d_cat`` (M,) the revolutions (s, X2 angle deg clockwise, mm; 0 = no return), each once
    however many jobs share it; ``ref_cat`` (R, 9) their maps' :attr:`ReferenceMap.table`
    rows and ``walls_cat`` (E, 2, 2) mm their outline edges (room frame); ``idx_cat`` (N,)
    each job's references (indices into its own map) and ``pri_cat`` (N, 5) their priors
    (as :func:`_predict_refs` takes them). Job j's revolution is ``[job_at[j, _AT_REV0],
    job_at[j, _AT_REV1])``, likewise its map's rows (``_AT_REF*``), walls (``_AT_WALL*``)
    and references (``_AT_IDX*``); ``job_fig`` (J, 6) its binning heading ``h`` deg, search
    scale, chunk half-width deg (NaN: none), chunk offset deg, outline convex (1 / 0), its
    references share one prior (1 / 0). ``predict_figures``: :func:`_predict_figures`;
    ``score_figures``: :func:`_figures`; ``decide_figures``: :func:`_decide_figures`.

    A scored job's candidates are the rows of the score table from ``first[j]`` on, in
    their order in the prediction, with the parameter row ``[prediction row, grid step
    deg, cells each side, chunk offset deg, rate deg/s, scored-job index]`` (``_NPAR``
    columns), its returns' ``gid`` moved by ``first[j]``: exactly the batch the jobs scored
    alone in turn would give (every job keeps its own sums, see :func:`_layout`).

    Returns :func:`_decide_targets`' table (N, :data:`_N_OUT`), from the prediction table
    (N, _NPRED + 3) (:func:`_predict_refs`), the returns in each candidate's window (N,),
    each job's ``[rate deg/s, grid step deg, cells each side]`` (J, 3), ``first`` (J,)
    (-1: not scored) and the score table (candidates scored, _N_TABLE).
    """
    n_jobs = job_at.shape[0]
    N = idx_cat.shape[0]
    pred = np.zeros((N, _NPRED + 3))
    n_ret = np.zeros(N, np.intp)
    grids = np.zeros((n_jobs, 3))
    first = np.full(n_jobs, -1, np.intp)
    # The windowed returns of every job, at most (returns x references) each, kept until
    # the scored ones are stacked.
    bound = 0
    for j in range(n_jobs):
        bound += (job_at[j, _AT_REV1] - job_at[j, _AT_REV0]) * (
            job_at[j, _AT_IDX1] - job_at[j, _AT_IDX0]
        )
    gid_all = np.empty(bound, np.intp)
    xi_all = np.empty(bound)
    t_all = np.empty(bound)
    d_all = np.empty(bound)
    k_at = np.zeros(n_jobs + 1, np.intp)
    n_c = 0
    n_s = 0
    for j in range(n_jobs):
        r0 = job_at[j, _AT_REV0]
        r1 = job_at[j, _AT_REV1]
        i0 = job_at[j, _AT_IDX0]
        i1 = job_at[j, _AT_IDX1]
        out, gid, xi, t, d, counts, grid = _predict_window(
            t_cat[r0:r1], a_cat[r0:r1], d_cat[r0:r1],
            ref_cat[job_at[j, _AT_REF0] : job_at[j, _AT_REF1]], idx_cat[i0:i1],
            pri_cat[i0:i1], walls_cat[job_at[j, _AT_WALL0] : job_at[j, _AT_WALL1]],
            job_fig[j, _JF_CONVEX] > 0.0, job_fig[j, _JF_H], job_fig[j, _JF_SCALE],
            job_fig[j, _JF_CHUNK_U], predict_figures,
        )  # fmt: skip
        nc = 0
        for pos in range(i1 - i0):
            pred[i0 + pos, :] = out[pos, :]
            if out[pos, _NPRED] == 0.0:
                n_ret[i0 + pos] = counts[nc]
                nc += 1
        grids[j, :] = grid
        k0 = k_at[j]
        K = gid.shape[0]
        k_at[j + 1] = k0
        if nc > 0 and K > 0:  # else nothing to score (the counts say why)
            for q in range(K):
                gid_all[k0 + q] = gid[q] + n_c
                xi_all[k0 + q] = xi[q]
                t_all[k0 + q] = t[q]
                d_all[k0 + q] = d[q]
            k_at[j + 1] = k0 + K
            first[j] = n_c
            n_c += nc
            n_s += 1
    if n_s == 0:
        table = np.empty((0, _N_TABLE))
        return _decide_targets(pred, n_ret, grids, first, table, job_at, job_fig, decide_figures)
    Pm = np.empty((n_c, _JOB + 1))
    k_of = np.empty(n_s, np.intp)
    coupled = np.empty(n_s, np.bool_)
    s = 0
    for j in range(n_jobs):
        if first[j] < 0:
            continue
        c = first[j]
        for pos in range(job_at[j, _AT_IDX0], job_at[j, _AT_IDX1]):
            if pred[pos, _NPRED] == 0.0:
                Pm[c, :_NPRED] = pred[pos, :_NPRED]
                Pm[c, _STEP] = grids[j, 1]
                Pm[c, _HALF] = grids[j, 2]
                Pm[c, _DOFF] = job_fig[j, _JF_DOFF]
                Pm[c, _RATE] = grids[j, 0]
                Pm[c, _JOB] = float(s)
                c += 1
        k_of[s] = k_at[j + 1] - k_at[j]
        coupled[s] = job_fig[j, _JF_COUPLED] > 0.0
        s += 1
    K = k_at[n_jobs]
    table = _score_batch(
        gid_all[:K].copy(), xi_all[:K].copy(), t_all[:K].copy(), d_all[:K].copy(), Pm, k_of,
        coupled, score_figures,
    )  # fmt: skip
    return _decide_targets(pred, n_ret, grids, first, table, job_at, job_fig, decide_figures)


@warmup_case
def _warm_extract_batch() -> None:
    """A plate (no returns in its window) and a pole (its returns) through the whole
    search, alone and as two jobs sharing a revolution (the types :func:`_score` passes)."""
    a = np.arange(0.0, 360.0, 0.72)
    d = np.where((a > 265.0) & (a < 275.0), 970.0, 0.0)  # X2 angle 270 = bearing 90
    rmap = ReferenceMap(
        _f64c([[1000.0, 0.0], [0.0, 1000.0]]), _boolc([False, True]), _f64c([0.0, 30.0]),
        _f64c([160.0, 0.0]), _f64c([math.nan, math.nan]), _f64c(np.zeros((0, 2, 2))),
        _f64c(np.full((2, 3), math.nan)), True,
    )  # fmt: skip
    t = np.arange(a.shape[0]) / X2_SAMPLE_RATE_HZ
    job = _job(t, a, d, rmap, PosePrior(0.0, 0.0, 0.0, 10.0, 0.2))
    raws = _run_many([job, job._replace(only=[1])], DEFAULT_CONFIG)
    if raws[0].reason[0] is not RejectReason.TOO_FEW_SAMPLES or raws[1].used != raws[0].used[1:]:
        raise AssertionError("extraction warm-up: unexpected result")


class _Stacked(NamedTuple):
    """The arguments of :func:`_extract_batch` for a batch of jobs (see its docstring)."""

    t: F64
    a: F64
    d: F64
    ref_tab: F64
    walls: F64
    idx: npt.NDArray[np.intp]
    pri: F64
    job_at: npt.NDArray[np.intp]
    job_fig: F64


def _stack(preps: Sequence[_Prep]) -> _Stacked:
    """The jobs' revolutions, maps and references stacked, each revolution and map once
    however many jobs share it (a wide search's chunks share both)."""
    if len(preps) == 1:  # a tracking revolution: nothing shared to look up
        p = preps[0]
        job, rm, n = p.job, p.job.rmap, len(p.refs)
        at1 = (0, job.t.shape[0], 0, rm.n_refs, 0, rm.walls.shape[0], 0, n)
        fig1 = (p.h, job.search_scale, p.chunk_u, p.d_off, float(rm.convex), float(p.coupled))
        return _Stacked(
            _f64c(job.t), _f64c(job.a), _f64c(job.d), rm.table, _f64c(rm.walls),
            np.array(p.refs, dtype=np.intp), np.array(p.pri_rows, dtype=np.float64),
            np.array([at1], dtype=np.intp), np.array([fig1], dtype=np.float64),
        )  # fmt: skip
    revs: dict[tuple[int, int, int], tuple[int, int]] = {}
    maps: dict[int, tuple[int, int, int, int]] = {}
    rev_parts: list[_Job] = []
    map_parts: list[ReferenceMap] = []
    n_rev = n_ref = n_wall = n_idx = 0
    at: list[tuple[int, ...]] = []
    fig: list[tuple[float, ...]] = []
    idx: list[int] = []
    pri: list[tuple[float, float, float, float, float]] = []
    for p in preps:
        job = p.job
        key = (id(job.t), id(job.a), id(job.d))
        rv = revs.get(key)
        if rv is None:
            rv = revs[key] = (n_rev, n_rev + job.t.shape[0])
            n_rev = rv[1]
            rev_parts.append(job)
        rm = job.rmap
        mp = maps.get(id(rm))
        if mp is None:
            mp = maps[id(rm)] = (n_ref, n_ref + rm.n_refs, n_wall, n_wall + rm.walls.shape[0])
            n_ref, n_wall = mp[1], mp[3]
            map_parts.append(rm)
        refs = p.refs
        at.append((*rv, *mp, n_idx, n_idx + len(refs)))
        n_idx += len(refs)
        idx += refs
        pri += p.pri_rows
        fig.append((p.h, job.search_scale, p.chunk_u, p.d_off, float(rm.convex), float(p.coupled)))
    if len(rev_parts) == 1:
        j0 = rev_parts[0]
        t, a, d = _f64c(j0.t), _f64c(j0.a), _f64c(j0.d)
    else:
        t, a, d = (np.concatenate([getattr(j, f) for j in rev_parts]) for f in "tad")
    if len(map_parts) == 1:
        ref_tab, walls = map_parts[0].table, _f64c(map_parts[0].walls)
    else:
        ref_tab = np.concatenate([m.table for m in map_parts])
        walls = _f64c(np.concatenate([m.walls for m in map_parts]))
    return _Stacked(
        t, a, d, ref_tab, walls, np.array(idx, dtype=np.intp), np.array(pri, dtype=np.float64),
        np.array(at, dtype=np.intp), np.array(fig, dtype=np.float64),
    )  # fmt: skip


def _score(preps: Sequence[_Prep], cfg: ExtractionConfig) -> list[_Raw]:
    """Stages 1-6 over all ``preps`` at once (one kernel call, :func:`_extract_batch`):
    their raws."""
    s = _stack(preps)
    cols = (
        _extract_batch(
            s.t, s.a, s.d, s.ref_tab, s.walls, s.idx, s.pri, s.job_at, s.job_fig,
            _predict_figures(cfg), _figures(cfg), _decide_figures(cfg),
        )
        .T.tolist()
    )  # fmt: skip
    if len(preps) == 1:
        return [_raw_of(preps[0].refs, cols)]
    raws: list[_Raw] = []
    i0 = 0
    for p in preps:
        i1 = i0 + len(p.refs)
        raws.append(_raw_of(p.refs, [c[i0:i1] for c in cols]))
        i0 = i1
    return raws


def _raw_of(refs: list[int], cols: list[list[float]]) -> _Raw:
    """A job's raw from its columns of :func:`_decide_targets`' table (the reasons' words
    are written only for the references not used)."""
    why, f1, f2 = cols[_O_WHY], cols[_O_F1], cols[_O_F2]
    reason: list[RejectReason | None] = [None] * len(refs)
    detail = [""] * len(refs)
    for pos, code in enumerate(why):
        if code != 0.0:
            reason[pos], detail[pos] = _why(int(code), f1[pos], f2[pos])
    # A pole's facing is "none" as the one math.nan object: observations compare equal
    # only so (a tuple's == takes identical objects as equal, NaN != NaN otherwise).
    nan = math.nan
    return _Raw(
        refs, [code == 0.0 for code in why], reason, detail, cols[_O_EV], cols[_O_RANGE],
        cols[_O_ANGLE], cols[_O_T], cols[_O_SIGMA], cols[_O_SIGA],
        [int(n) for n in cols[_O_N]], cols[_O_RMS], cols[_O_SCORE], cols[_O_DELTA],
        [nan if math.isnan(f) else f for f in cols[_O_FACING]],
        [nan if math.isnan(f) else f for f in cols[_O_SIGF]],
    )  # fmt: skip


def _why(code: int, f1: float, f2: float) -> tuple[RejectReason, str]:
    """A verdict code of :func:`_decide_targets` and its figures as a reason and its words."""
    match code:
        case 1:
            inc = math.degrees(math.acos(max(-1.0, min(1.0, f1))))
            return RejectReason.NOT_VISIBLE, f"plate faces away (incidence {inc:.0f} deg)"
        case 2:
            return RejectReason.NOT_VISIBLE, (
                f"predicted range {f1:.0f} mm outside the sensor's range"
            )
        case 3:
            return RejectReason.NOT_VISIBLE, "an outline wall lies between the node and the target"
        case 4:
            return RejectReason.TOO_FEW_SAMPLES, "no returns in the search window"
        case 5:
            return RejectReason.AMBIGUOUS, (
                f"two candidate locations within the +-{f1:.2f} deg search (posterior gap {f2:.1f})"
            )
        case 6:
            return RejectReason.TOO_FEW_SAMPLES, (
                f"the returns where the target is predicted fit its wall better "
                f"(evidence {f1:.1f}): it is not there"
            )
        case 7:
            return RejectReason.OCCLUDED, (
                f"{int(f1)} return(s) where the target must be are nearer than it"
            )
        case 8:
            return RejectReason.TOO_FEW_SAMPLES, (
                f"not distinguishable from its wall (evidence {f1:.1f}) and the prior is "
                f"suspect (another target's scene does not match the map)"
            )
        case 9:
            return RejectReason.TOO_FEW_SAMPLES, (
                f"the scene around the target does not match the map ({f1:.0%} of the "
                f"background returns fit its wall, {f2:+.0f} mm off): the prior is off"
            )
        case 10:
            return RejectReason.OCCLUDED, (
                f"{int(f1)} return(s) on the target's bearing are nearer than it"
            )
        case 11:
            return RejectReason.AMBIGUOUS, (
                f"location too uncertain to select returns (evidence {f1:.1f}, search "
                f"+-{f2:.2f} deg)"
            )
        case 12:
            return RejectReason.TOO_FEW_SAMPLES, (
                f"{int(f1)} return(s) on the target, {int(f2)} needed"
            )
        case 13:
            return RejectReason.OUTLIER, "returns on the target are inconsistent with its surface"
        case 14:
            return RejectReason.AMBIGUOUS, (
                f"two surfaces inside the gate ({int(f1)} vs {int(f2)} returns)"
            )
        case _:
            return RejectReason.OUTLIER, f"range {f1:.0f} mm is outside the gate around {f2:.0f}"


_Combine = Callable[[Sequence[_Raw]], _Raw]


def _search_many(requests: Sequence[_Job], cfg: ExtractionConfig) -> list[_Raw]:
    """Each request (a job without ``chunk``) searched as :func:`_plan` splits it, all the
    passes of all requests scored in one :func:`_run_many` call."""
    plans = [_plan(r, cfg) for r in requests]
    raws = _run_many([j for jobs, _ in plans for j in jobs], cfg)
    out: list[_Raw] = []
    k = 0
    for jobs, combine in plans:
        out.append(combine(raws[k : k + len(jobs)]))
        k += len(jobs)
    return out


def _plan(req: _Job, cfg: ExtractionConfig) -> tuple[list[_Job], _Combine]:
    """The template passes ``req`` needs, and how their raws combine.

    The template's first-order model of a heading shift holds for a few degrees; a wider
    search (a poor prior, ``search_scale``) runs the template around several trial headings
    and keeps, per reference, the detection with the best evidence under the prior. With one
    prior per reference, the references whose windows fit one pass share it; the others are
    planned one by one.
    """
    t, a, d, rmap, prior, search_scale, only, _ = req
    if not isinstance(prior, PosePrior):
        refs = _refs(rmap, only)
        pri = _priors(prior, refs)
        narrow = _narrow(rmap, refs, pri, cfg, search_scale)
        if len(narrow) == len(refs):  # one pass for all (a tracking revolution)
            return [req], _first
        jobs: list[_Job] = []
        parts: list[tuple[int, int, _Combine]] = []
        if narrow:
            jobs.append(req._replace(only=narrow))
            parts.append((0, 1, _first))
        for i, p in zip(refs, pri, strict=True):
            if i not in narrow:
                sub, combine = _plan(req._replace(prior=p, only=[i]), cfg)
                parts.append((len(jobs), len(jobs) + len(sub), combine))
                jobs += sub

        def merged(raws: Sequence[_Raw]) -> _Raw:
            return _merge([combine(raws[lo:hi]) for lo, hi, combine in parts])

        return jobs, merged
    half = cfg.search_chunk_deg
    k = cfg.gate_sigmas
    sig_xy = prior.sigma_xy_mm * search_scale
    sig_h = prior.sigma_heading_deg * search_scale
    # The widest search over the references searched (the nearest has the widest angular
    # window). Only those of ``only``: a job for one far reference chunked as widely as the
    # site's nearest one cost (references x chunks) template passes a revolution, each over
    # every return (100 poles: 1400 passes per revolution, 25 s per 10 s capture).
    searched = _refs(rmap, only)
    rel = rmap.ref_xy - np.array([prior.x_mm, prior.y_mm])
    D = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1.0)
    U = k * np.hypot(sig_h, np.degrees(sig_xy / D))
    if not searched or float(U[searched].max()) <= half:
        return [req], _first
    # Trial headings over one turn at most: a prior that says nothing (a scan match that did
    # not determine the pose put sigma_xy at 1 km) asked for 38 000 passes and 6 GB; beyond
    # +-180 deg the trials repeat headings already tried, at a worse prior penalty.
    m = min(math.ceil(float(U[searched].max()) / half), math.ceil(180.0 / half))
    offsets = [j * half for j in range(-m, m + 1)]
    jobs = []
    for off in offsets:
        trial = PosePrior(prior.x_mm, prior.y_mm, prior.heading_deg + off, sig_xy, sig_h)
        jobs.append(_Job(t, a, d, rmap, trial, 1.0, only, (off, half)))
    width = np.degrees(2.0 * np.maximum(rmap.width_mm / 2.0, rmap.radius_mm) / D)

    def best_chunk(runs: Sequence[_Raw]) -> _Raw:
        return _best_chunk(runs, offsets, U, width, cfg)

    return jobs, best_chunk


def _first(raws: Sequence[_Raw]) -> _Raw:
    return raws[0]


def _best_chunk(
    runs: Sequence[_Raw], offsets: Sequence[float], U: F64, width: F64, cfg: ExtractionConfig
) -> _Raw:
    """Per reference, the detection of the chunk with the best score (wide searches)."""
    half = cfg.search_chunk_deg
    centre = runs[len(runs) // 2]
    out = _Raw._make(list(f) for f in centre)  # copies: the chunks' lists stay as they are
    for pos, i in enumerate(centre.refs):
        # Keep a detection only from the chunk whose central half holds it: near a chunk's
        # edge the target may be seen partly (part of it beyond the window).
        cands = [
            (r.score[pos], r.delta_deg[pos], j)
            for j, (r, off) in enumerate(zip(runs, offsets, strict=True))
            if r.used[pos]
            and abs(r.delta_deg[pos] - off) <= 0.75 * half
            and abs(r.delta_deg[pos]) <= U[i]
        ]
        if not cands:
            if centre.used[pos]:  # only a detection off the centre chunk's central half
                out.used[pos] = False
                out.reason[pos] = RejectReason.TOO_FEW_SAMPLES
                out.detail[pos] = "no complete view of the target"
            if out.reason[pos] is not RejectReason.NOT_VISIBLE:
                out.detail[pos] = f"{out.detail[pos]} (searched +-{U[i]:.1f} deg)"
            continue
        best = max(cands)
        rival = max((c for c in cands if abs(c[1] - best[1]) > width[i]), default=None)
        r = runs[best[2]]
        if rival is not None and best[0] - rival[0] < cfg.ambiguity_margin:
            out.used[pos] = False
            out.reason[pos] = RejectReason.AMBIGUOUS
            out.detail[pos] = (
                f"two candidate locations {best[1]:+.1f} and {rival[1]:+.1f} deg off the "
                f"prior (scores {best[0]:.1f}, {rival[0]:.1f})"
            )
            continue
        for field in _Raw._fields[1:]:
            getattr(out, field)[pos] = getattr(r, field)[pos]
    return out


def _refs(rmap: ReferenceMap, only: Iterable[int] | None) -> list[int]:
    if only is None:
        return list(range(rmap.n_refs))
    refs = sorted({int(i) for i in only})
    if refs and (refs[0] < 0 or refs[-1] >= rmap.n_refs):
        raise ValueError(f"reference indices out of range 0..{rmap.n_refs - 1}: {refs}")
    return refs


def _priors(prior: PosePrior | Mapping[int, PosePrior], refs: Sequence[int]) -> list[PosePrior]:
    """One prior per reference in ``refs`` (the same object when ``prior`` is one)."""
    if isinstance(prior, PosePrior):
        return [prior] * max(len(refs), 1)
    missing = [i for i in refs if i not in prior]
    if missing:
        raise ValueError(f"no prior given for reference(s) {missing}")
    if not refs:
        raise ValueError("per-reference priors need at least one reference")
    return [prior[i] for i in refs]


def _narrow(
    rmap: ReferenceMap,
    refs: Sequence[int],
    pri: Sequence[PosePrior],
    cfg: ExtractionConfig,
    search_scale: float,
) -> list[int]:
    """The references of ``refs`` (priors ``pri``) whose template search fits one pass: its
    half-width ``k sqrt(sigma_h^2 + (sigma_xy / D)^2)`` deg (``D`` mm the prior's range to
    the reference, at least 1) at most ``search_chunk_deg``."""
    rows = rmap.rows
    k = cfg.gate_sigmas
    half = cfg.search_chunk_deg
    out: list[int] = []
    for i, p in zip(refs, pri, strict=True):
        r = rows[i]
        d = max(math.hypot(r[0] - p.x_mm, r[1] - p.y_mm), 1.0)
        sig_xy = p.sigma_xy_mm * search_scale
        if k * math.hypot(p.sigma_heading_deg * search_scale, math.degrees(sig_xy / d)) <= half:
            out.append(i)
    return out


def _merge(parts: Sequence[_Raw]) -> _Raw:
    """Raws of disjoint reference sets -> one, in reference order."""
    if len(parts) == 1:
        return parts[0]
    order = sorted(((ref, k, pos) for k, r in enumerate(parts) for pos, ref in enumerate(r.refs)))
    return _Raw._make(
        [list(getattr(parts[k], f)[pos] for _, k, pos in order) for f in _Raw._fields]
    )


def _as_map(site: Site | ReferenceMap, ref_xy: npt.ArrayLike | None) -> ReferenceMap:
    if isinstance(site, ReferenceMap):
        return site if ref_xy is None else site.with_ref_xy(ref_xy)
    return ReferenceMap.from_site(site, ref_xy)


def _package(raw: _Raw) -> tuple[list[RangeObservation], list[ReferenceStatus]]:
    obs: list[RangeObservation] = []
    status: list[ReferenceStatus] = []
    for ref, used, reason, detail, _, rng, ang, t, sig, sig_a, n, rms, _, _, fac, sig_f in zip(
        *raw, strict=True
    ):
        if used:
            obs.append(
                RangeObservation(
                    ref_index=ref,
                    t_s=t,
                    range_mm=rng,
                    x2_angle_deg=ang,
                    sigma_mm=sig,
                    sigma_angle_deg=sig_a,
                    n_samples=n,
                    fit_rms_mm=rms,
                    facing_deg=fac,
                    sigma_facing_deg=sig_f,
                )
            )
            status.append(ReferenceStatus(ref, True))
        else:
            status.append(ReferenceStatus(ref, False, reason, detail))
    return obs, status


def extract(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    site: Site | ReferenceMap,
    prior: PosePrior | Mapping[int, PosePrior],
    *,
    ref_xy: npt.ArrayLike | None = None,
    config: ExtractionConfig = DEFAULT_CONFIG,
    search_scale: float = 1.0,
    only: Iterable[int] | None = None,
) -> tuple[list[RangeObservation], list[ReferenceStatus]]:
    """Range observations of the site's references in one revolution.

    ``t_s``, ``angle_deg``, ``distance_mm``: (m,) float, one revolution (or less) of X2
    samples: node-clock seconds, corrected X2 angle (clockwise, deg), distance (mm; 0 = no
    return), e.g. a ``Revolution``'s arrays. ``site``: the site, or its ``ReferenceMap``
    (build it once when calling per revolution). ``prior``: the pose expected at this
    revolution, or a mapping from reference index to the prior of that reference (a moving
    node's pose when the beam passes it; every considered reference needs one; references
    whose windows fit one template pass are searched together). ``ref_xy``: (n_refs, 2)
    calibrated reference coordinates replacing the
    survey. ``search_scale`` multiplies the prior's uncertainties (wider windows and
    gates). ``only``: indices of the references to consider (default all).

    Returns the observations of the references used (in index order) and one status per
    considered reference. See the module docstring for what the fields mean.
    """
    req = ExtractionRequest(
        t_s, angle_deg, distance_mm, site, prior, ref_xy=ref_xy, config=config,
        search_scale=search_scale, only=only,
    )  # fmt: skip
    return extract_many([req])[0]


@dataclass(frozen=True, eq=False)
class ExtractionRequest:
    """The arguments of one :func:`extract` call, for :func:`extract_many`."""

    t_s: npt.ArrayLike
    angle_deg: npt.ArrayLike
    distance_mm: npt.ArrayLike
    site: Site | ReferenceMap
    prior: PosePrior | Mapping[int, PosePrior]
    ref_xy: npt.ArrayLike | None = None
    config: ExtractionConfig = DEFAULT_CONFIG
    search_scale: float = 1.0
    only: Iterable[int] | None = None


def extract_many(
    requests: Sequence[ExtractionRequest],
) -> list[tuple[list[RangeObservation], list[ReferenceStatus]]]:
    """:func:`extract` of every request (the revolutions of many nodes, say), in order.

    The template's kernels run once over the candidates of all requests that share a
    config: its per-call cost, not the number of returns, dominates a revolution, so a
    gateway serving many nodes pays it once per batch. Each result is exactly the one
    :func:`extract` gives for that request alone (every job's sums are kept apart).
    """
    out: list[tuple[list[RangeObservation], list[ReferenceStatus]] | None] = [None] * len(requests)
    groups: list[tuple[ExtractionConfig, list[int]]] = []  # equal configs, in order
    for k, r in enumerate(requests):
        for cfg, ks in groups:
            if cfg is r.config or cfg == r.config:
                ks.append(k)
                break
        else:
            groups.append((r.config, [k]))
    for cfg, ks in groups:
        jobs = [
            _job(
                r.t_s,
                r.angle_deg,
                r.distance_mm,
                _as_map(r.site, r.ref_xy),
                r.prior,
                search_scale=r.search_scale,
                only=r.only,
            )
            for r in (requests[k] for k in ks)
        ]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            raws = _search_many(jobs, cfg)
        for k, raw in zip(ks, raws, strict=True):
            out[k] = _package(raw)
    return [o for o in out if o is not None]


RETRY_REASONS = frozenset(
    {
        RejectReason.TOO_FEW_SAMPLES,
        RejectReason.AMBIGUOUS,
        RejectReason.OCCLUDED,
        RejectReason.OUTLIER,
    }
)
"""Failures that a wider search can cure (a target outside the window, a wrong prior)."""


Extracted = tuple[list[RangeObservation], list[ReferenceStatus]]
"""What :func:`extract` returns: the observations and one status per reference considered."""

_T = TypeVar("_T")

ExtractionSteps = Generator[ExtractionRequest, Extracted, _T]
"""A computation that needs extractions: it yields each request and is sent its result
(run by :func:`serve`, which batches the requests of many such computations)."""


def serve(
    steps: Sequence[ExtractionSteps[_T]], errors: dict[int, Exception] | None = None
) -> list[_T | None]:
    """Run extraction-step generators to their ends; each round of their requests is served
    by one :func:`extract_many` call (so many nodes' searches share one template pass).

    Returns each generator's return value. Without ``errors`` an exception propagates; with
    it, a generator that raises is recorded under its index (its value None) and the others
    go on."""
    out: list[_T | None] = [None] * len(steps)
    pending: dict[int, ExtractionRequest] = {}

    def advance(k: int, answer: Extracted | None) -> None:
        try:
            pending[k] = next(steps[k]) if answer is None else steps[k].send(answer)
        except StopIteration as stop:
            out[k] = stop.value
        except Exception as exc:
            if errors is None:
                raise
            errors[k] = exc

    for k in range(len(steps)):
        advance(k, None)
    while pending:
        ks = list(pending)
        answers = extract_many([pending.pop(k) for k in ks])
        for k, ans in zip(ks, answers, strict=True):
            advance(k, ans)
    return out


def extract_widening(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    site: Site | ReferenceMap,
    prior: PosePrior,
    *,
    ref_xy: npt.ArrayLike | None = None,
    config: ExtractionConfig = DEFAULT_CONFIG,
    scales: Sequence[float] = (1.0, 3.0, 9.0),
) -> Extracted:
    """:func:`extract`, re-searching the references not found with wider windows.

    Each reference rejected for a reason in :data:`RETRY_REASONS` at ``scales[i]`` is tried
    again at ``scales[i + 1]`` (``search_scale``); ``not_visible`` ones are not retried. A
    reference found on a retry is reported used; one never found keeps the reason of the
    first pass, with the widest scale tried named in ``detail``.
    """
    steps = widening_steps(
        t_s, angle_deg, distance_mm, site, prior, ref_xy=ref_xy, config=config, scales=scales
    )
    got = serve([steps])[0]
    assert got is not None  # serve without ``errors`` raises instead
    return got


def widening_steps(
    t_s: npt.ArrayLike,
    angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    site: Site | ReferenceMap,
    prior: PosePrior,
    *,
    ref_xy: npt.ArrayLike | None = None,
    config: ExtractionConfig = DEFAULT_CONFIG,
    scales: Sequence[float] = (1.0, 3.0, 9.0),
) -> ExtractionSteps[Extracted]:
    """:func:`extract_widening` as extraction steps (one request per scale tried)."""
    if not scales:
        raise ValueError("scales must not be empty")
    rmap = _as_map(site, ref_xy)
    obs, status = yield ExtractionRequest(
        t_s, angle_deg, distance_mm, rmap, prior, config=config, search_scale=scales[0]
    )
    by_ref = {s.ref_index: s for s in status}
    found = {o.ref_index: o for o in obs}
    pending = [s.ref_index for s in status if not s.used and s.reason in RETRY_REASONS]
    for scale in scales[1:]:
        if not pending:
            break
        o2, s2 = yield ExtractionRequest(
            t_s, angle_deg, distance_mm, rmap, prior, config=config, search_scale=scale,
            only=pending,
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
    *,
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
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        raw = _run(t, a, distance_mm, rmap, prior, cfg=config)
    out = np.full(rmap.n_refs, np.nan)
    out[raw.refs] = raw.evidence
    return out
