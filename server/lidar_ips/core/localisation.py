"""Initial localisation and heading from the scan alone (no prior pose).

Frames and units as everywhere (``lidar_ips.core.x2``): room frame mm, bearings CCW from
+x in degrees, X2 angles clockwise; a return at X2 angle ``a`` and distance ``d`` from a
node at ``(x, y)`` with heading ``h`` lies at ``(x, y) + d (cos(h - a), sin(h - a))``.

The map is the site's outline (walls) and its reference targets.

:func:`localise` (pose from about two seconds of revolutions, standing still or moving
slowly):

1. **Coarse search**, correlative scan matching (Olson, "Real-time correlative scan
   matching", ICRA 2009): a likelihood field over the room, ``C(p) = min(dist(p, walls),
   tau)^2 / tau^2``, scores a subsample of returns (~90) at every position of a 100 mm grid
   inside the outline and every heading of a 2 degree grid (or a few degrees around a
   known heading). Each return adds a shifted slice of the field to the score map, so one
   heading costs ~90 array additions (:func:`_grid_scores`, a kernel: ~12 ms for the paper
   room's 180 headings by 61 x 77 positions, 74 ms in numpy).
2. **Refinement** of the best distinct candidates by robust Gauss-Newton on point-to-wall
   distances (ICP with point-to-line residuals, Censi, "An ICP variant using a
   point-to-line metric", ICRA 2008), annealing the rejection distance 300 -> 60 mm.
3. **Disambiguation.** A rectangular room matches itself rotated by 180 degrees (a square:
   by 90). Walls cannot tell such poses apart; the reference targets can: each candidate is
   scored by the extraction template's evidence that the targets stand where that pose
   predicts (:func:`lidar_ips.core.extraction.reference_evidence`, summed over references
   and revolutions). The score of a candidate is ``-0.5 * wall_chi2 + 0.5 * evidence``
   (log-likelihood units). When the best two candidates differ by less than
   ``min_margin`` the pose is ambiguous and :class:`EstimationError` says so, rather than
   guessing.
4. **Covariance** from the Gauss-Newton normal matrix, inflated by the residual variance and
   by ``cov_inflation`` (returns along one wall share its unevenness: they are not
   independent), or the scatter of per-revolution poses if that is larger.

If the node moved between the first and the last revolution by more than
``motion_threshold_mm`` the result is the pose at the last revolution (refined on it alone)
and ``moving`` is set.

:func:`estimate_heading` (position known, e.g. a node's ``initial`` pose): each reference's
predicted bearing and range from that position; every return at about the predicted range
votes for the heading that would put it on the reference's bearing. Headings voted for by
most references are verified with the extraction evidence (and the walls, if there is an
outline) and refined.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.core.extraction import (
    ExtractionConfig,
    PosePrior,
    ReferenceMap,
    extract,
    reference_evidence,
)
from lidar_ips.core.site import Site, distance_outside_polygon
from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]


class Scan(Protocol):
    """One revolution: what :class:`lidar_ips.core.x2.Revolution` provides."""

    @property
    def t_s(self) -> F64: ...

    @property
    def angle_deg(self) -> F64: ...

    @property
    def distance_mm(self) -> F64: ...


@dataclass(frozen=True)
class LocalisationConfig:
    """Tunables of :func:`localise` and :func:`estimate_heading`.

    Coarse search: ``position_step_mm`` / ``heading_step_deg`` grid (``field_cell_mm`` is the
    likelihood field's resolution, a divisor of the position step), ``coarse_points`` returns
    scored, ``coarse_tau_mm`` the field's truncation (about the coarse grid's half-diagonal
    plus noise), ``wall_margin_mm`` keeps candidate positions this far inside the outline.
    ``known_heading_window_deg`` / ``known_heading_step_deg``: the search around a known
    heading (a mount or a start heading is rarely better than a few degrees).
    Refinement: ``refine_points`` returns, ``wall_sigma_mm`` the std of a return about its
    wall (sensor noise plus wall unevenness, the unit of ``wall_chi2``), ``fine_tau_mm`` the
    Decision: ``min_points`` valid returns needed, ``min_margin`` log-likelihood gap between
    the best and the runner-up candidate (a pose farther than ``distinct_mm`` or
    ``distinct_deg`` from the best), ``evidence_revolutions`` revolutions scored for
    reference evidence, ``motion_threshold_mm`` first-to-last displacement that counts as
    moving, ``cov_inflation`` factor on the Gauss-Newton covariance, ``max_sigma_xy_mm`` the
    position sigma beyond which the scan did not determine the pose (an error, not a pose).
    """

    position_step_mm: float = 100.0
    heading_step_deg: float = 2.0
    field_cell_mm: float = 50.0
    coarse_points: int = 90
    coarse_tau_mm: float = 150.0
    wall_margin_mm: float = 100.0
    known_heading_window_deg: float = 5.0
    known_heading_step_deg: float = 1.0
    refine_points: int = 600
    wall_sigma_mm: float = 15.0
    fine_tau_mm: float = 60.0
    n_candidates: int = 8
    search_revolutions: int = 3
    distinct_mm: float = 250.0
    distinct_deg: float = 5.0
    min_points: int = 60
    min_margin: float = 8.0
    evidence_revolutions: int = 6
    motion_threshold_mm: float = 40.0
    cov_inflation: float = 10.0
    max_sigma_xy_mm: float = 1000.0
    min_range_mm: float = 120.0
    max_range_mm: float = 8000.0

    def __post_init__(self) -> None:
        for name in (
            "position_step_mm", "heading_step_deg", "field_cell_mm", "coarse_tau_mm",
            "known_heading_step_deg", "wall_sigma_mm", "fine_tau_mm", "cov_inflation",
            "max_sigma_xy_mm",
        ):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"LocalisationConfig.{name} must be > 0")
        if self.coarse_points < 10 or self.refine_points < 10 or self.n_candidates < 1:
            raise ValueError("LocalisationConfig point/candidate counts are too small")


DEFAULT_LOCALISATION = LocalisationConfig()

EVIDENCE_CAP = 25.0
"""Per reference and revolution, the template evidence counted (chi-square units) is
clipped to +-this, so one reference cannot outweigh the walls."""


@dataclass(frozen=True)
class PoseCandidate:
    """A refined pose hypothesis. ``score = -0.5 wall_chi2 + 0.5 ref_evidence``."""

    x_mm: float
    y_mm: float
    heading_deg: float
    wall_chi2: float
    wall_rms_mm: float
    inlier_fraction: float
    ref_evidence: float
    refs_seen: int
    score: float


@dataclass(frozen=True)
class LocalisationResult:
    """The pose found from the scan alone.

    ``x_mm, y_mm, heading_deg``: the pose at ``t_s`` (the middle of the last revolution
    used). ``cov``: (3, 3) covariance of ``(x_mm, y_mm, heading_deg)`` (mm^2, mm deg,
    deg^2). ``score``/``runner_up_score``: log-likelihood scores of the best and second
    distinct candidate (``-inf`` when there was none), ``margin`` their difference.
    ``candidates``: all refined candidates, best first.
    """

    x_mm: float
    y_mm: float
    heading_deg: float
    t_s: float
    cov: F64
    score: float
    runner_up_score: float
    margin: float
    n_points: int
    n_revolutions: int
    moving: bool
    candidates: tuple[PoseCandidate, ...]

    @property
    def sigma_xy_mm(self) -> float:
        return math.sqrt(max(float(self.cov[0, 0] + self.cov[1, 1]) / 2.0, 0.0))

    @property
    def sigma_heading_deg(self) -> float:
        return math.sqrt(max(float(self.cov[2, 2]), 0.0))

    def prior(self, floor_xy_mm: float = 20.0, floor_heading_deg: float = 0.5) -> PosePrior:
        """A :class:`PosePrior` to start tracking from (sigmas floored)."""
        return PosePrior(
            self.x_mm,
            self.y_mm,
            self.heading_deg,
            max(self.sigma_xy_mm, floor_xy_mm),
            max(self.sigma_heading_deg, floor_heading_deg),
        )


@dataclass(frozen=True)
class HeadingEstimate:
    """Heading from a known position: ``heading_deg`` +- ``sigma_deg``; ``score`` and
    ``margin`` as for :class:`LocalisationResult`; ``refs_matched`` references that agree."""

    heading_deg: float
    sigma_deg: float
    score: float
    runner_up_score: float
    margin: float
    refs_matched: int


# --------------------------------------------------------------------------- geometry


def _walls(site: Site) -> F64:
    outline = site.outline_array()
    if outline is None or outline.shape[0] < 3:
        raise EstimationError(
            f"site {site.name!r} has no outline: localisation from the scan needs the walls"
        )
    return np.stack([outline, np.roll(outline, -1, axis=0)], axis=1)


_INDEX_REACH_MM = 300.0
"""Distances up to this are exact in a :class:`_WallIndex` (the widest truncation any user
of it applies: ``_refine``'s first 300 mm and the wall margin); farther ones are only known
to be farther."""
_INDEX_CELL_MM = 500.0


@dataclass(frozen=True, eq=False)
class _WallIndex:
    """The walls near each cell of a grid, to find a point's nearest wall among a few.

    ``table[c]``: indices of the walls within ``_INDEX_REACH_MM`` of cell ``c`` (their box
    grown by the reach overlaps the cell), padded with a sentinel wall 1e9 mm away. A wall
    within the reach of a point is in its cell's list, so the nearest wall is exact whenever
    it is that near, and anything farther reads at least as far: what ``_refine`` and the
    wall margin need. Cost per point: the walls near its cell, not all walls (a
    1000-vertex outline: ~40 instead of 1000). Built once per site (``_INDEX_CACHE``).
    """

    origin: tuple[float, float]
    shape: tuple[int, int]
    table: npt.NDArray[np.intp]
    a: F64  # (e + 1, 2) wall starts, the sentinel last
    e: F64  # (e + 1, 2) wall vectors
    ee: F64  # (e + 1,) squared lengths

    @staticmethod
    def build(walls: F64) -> _WallIndex:
        reach, cell = _INDEX_REACH_MM, _INDEX_CELL_MM
        lo = walls.reshape(-1, 2).min(axis=0) - reach
        hi = walls.reshape(-1, 2).max(axis=0) + reach
        nx = max(1, math.ceil((hi[0] - lo[0]) / cell))
        ny = max(1, math.ceil((hi[1] - lo[1]) / cell))
        cells: list[list[int]] = [[] for _ in range(nx * ny)]
        for k, ((x0, y0), (x1, y1)) in enumerate(walls.tolist()):
            i0 = max(0, math.floor((min(x0, x1) - reach - lo[0]) / cell))
            i1 = min(nx - 1, math.floor((max(x0, x1) + reach - lo[0]) / cell))
            j0 = max(0, math.floor((min(y0, y1) - reach - lo[1]) / cell))
            j1 = min(ny - 1, math.floor((max(y0, y1) + reach - lo[1]) / cell))
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    cells[i * ny + j].append(k)
        n_walls = walls.shape[0]
        width = max(1, *(len(c) for c in cells))
        table = np.full((nx * ny + 1, width), n_walls, dtype=np.intp)  # last row: outside
        for c, ks in enumerate(cells):
            table[c, : len(ks)] = ks
        a = np.vstack([walls[:, 0], [[1e9, 1e9]]])
        e = np.vstack([walls[:, 1] - walls[:, 0], [[1.0, 0.0]]])
        ee = np.maximum(np.einsum("ij,ij->i", e, e), 1e-12)
        return _WallIndex((float(lo[0]), float(lo[1])), (nx, ny), table, a, e, ee)

    def nearest(self, points: F64) -> tuple[F64, F64, npt.NDArray[np.intp]]:
        """Per point (m, 2): distance (m,), vector from its nearest wall point (m, 2), wall
        index (m,); exact within ``_INDEX_REACH_MM`` (:func:`_nearest_walls`)."""
        m = points.shape[0]
        dist, vec, wall = np.empty(m), np.empty((m, 2)), np.empty(m, np.intp)
        pts = np.ascontiguousarray(points, dtype=np.float64)
        _nearest_walls(pts, *self.origin, *self.shape, self.table, self.a, self.e, self.ee,
                       dist, vec, wall)  # fmt: skip
        return dist, vec, wall


@kernel
def _nearest_walls(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    points: F64,
    ox: float,
    oy: float,
    nx: int,
    ny: int,
    table: npt.NDArray[np.intp],
    a: F64,
    e: F64,
    ee: F64,
    dist: F64,
    vec: F64,
    wall: npt.NDArray[np.intp],
) -> None:
    """For each point ``p`` (m, 2), room frame, mm: the nearest of the walls listed in its
    cell of ``table`` (cells of ``_INDEX_CELL_MM`` from ``(ox, oy)``, ``nx`` by ``ny``; the
    last row for points outside). Wall ``k`` is the segment ``a_k + t e_k``, ``t`` in [0, 1]
    (``ee_k = |e_k|^2``); the closest point is at ``t = clip((p - a_k) . e_k / ee_k, 0, 1)``.
    Writes the distance ``dist`` (m,), the vector from that point to ``p`` ``vec`` (m, 2) and
    the wall's index ``wall`` (m,) (the first of equal distances)."""
    width = table.shape[1]
    for n in range(points.shape[0]):
        px = points[n, 0]
        py = points[n, 1]
        i = math.floor((px - ox) / _INDEX_CELL_MM)
        j = math.floor((py - oy) / _INDEX_CELL_MM)
        c = nx * ny
        if 0 <= i < nx and 0 <= j < ny:
            c = i * ny + j
        best = np.inf
        bx = by = 0.0
        bk = table[c, 0]
        for col in range(width):
            k = table[c, col]
            rx = px - a[k, 0]
            ry = py - a[k, 1]
            t = (rx * e[k, 0] + ry * e[k, 1]) / ee[k]
            t = min(max(t, 0.0), 1.0)
            dx = rx - t * e[k, 0]
            dy = ry - t * e[k, 1]
            d2 = dx * dx + dy * dy
            if d2 < best:
                best = d2
                bx = dx
                by = dy
                bk = k
        dist[n] = math.sqrt(best)
        vec[n, 0] = bx
        vec[n, 1] = by
        wall[n] = bk


_INDEX_CACHE: dict[bytes, _WallIndex] = {}


def _wall_index(walls: F64) -> _WallIndex:
    key = np.ascontiguousarray(walls, dtype=np.float64).tobytes()
    got = _INDEX_CACHE.get(key)
    if got is None:
        if len(_INDEX_CACHE) >= 8:
            del _INDEX_CACHE[next(iter(_INDEX_CACHE))]
        got = _INDEX_CACHE[key] = _WallIndex.build(walls)
    return got


def _sensor_points(angle_deg: F64, distance_mm: F64) -> F64:
    """(m, 2) returns in the sensor frame (x at the X2's 0 mark, y 90 degrees CCW)."""
    a = np.radians(angle_deg)
    return np.stack([distance_mm * np.cos(a), -distance_mm * np.sin(a)], axis=1)


def _room_points(q: F64, x: float, y: float, heading_deg: float) -> F64:
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    return np.stack([x + c * q[:, 0] - s * q[:, 1], y + s * q[:, 0] + c * q[:, 1]], axis=1)


def _valid(scan: Scan, cfg: LocalisationConfig) -> tuple[F64, F64]:
    a = np.asarray(scan.angle_deg, dtype=np.float64)
    d = np.asarray(scan.distance_mm, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(d) & (d >= cfg.min_range_mm) & (d <= cfg.max_range_mm)
    return a[ok], d[ok]


def _even_subsample(n: int, k: int) -> npt.NDArray[np.intp]:
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.intp))


@dataclass(frozen=True, eq=False)
class _Field:
    """Truncated squared wall distance on a grid: ``cost[i, j]`` at ``origin + cell (i, j)``.

    :meth:`parts` splits it by the residues of ``(i, j)`` modulo a step, so that a strided
    slice of ``cost`` is a contiguous block of one part (what :func:`_grid_scores` reads).
    """

    cost: npt.NDArray[np.float32]
    origin: tuple[float, float]
    cell: float
    _parts: dict[int, npt.NDArray[np.float32]] = field(default_factory=dict)

    def parts(self, step: int) -> npt.NDArray[np.float32]:
        """``(step^2 + 1, ceil(nx / step), ceil(ny / step))``: ``parts[p step + r, u, v] =
        cost[p + step u, r + step v]`` (1.0, the off-field cost, where that is beyond
        ``cost``), and a last part of 1.0 everywhere (for the returns that fall off the
        field); computed once per step."""
        got = self._parts.get(step)
        if got is None:
            nx, ny = self.cost.shape
            got = np.ones((step * step + 1, -(-nx // step), -(-ny // step)), dtype=np.float32)
            for p in range(step):
                for r in range(step):
                    sub = self.cost[p::step, r::step]
                    got[p * step + r, : sub.shape[0], : sub.shape[1]] = sub
            self._parts[step] = got
        return got


_FIELD_CACHE: dict[tuple[bytes, float, float], tuple[float, _Field]] = {}
_FIELD_CACHE_SIZE = 8
"""Likelihood fields kept per (walls, cell, truncation): one per site in practice. The field
is the scan match's costliest part (all of it, before: 2.4 of the 3.1 s of a localisation
with a 200-vertex outline) and depends on the site alone, so it is built once per site."""


def _likelihood_field(walls: F64, pad: float, cell: float, tau: float) -> _Field:
    """The truncated squared wall distance on a grid covering the walls plus ``pad`` mm.

    Cached per site (``_FIELD_CACHE``); a cached field with at least ``pad`` is reused. Built
    piece by piece (:func:`_wall_cost`): a wall affects only the cells within ``tau`` of
    it, so each wall (cut into pieces at most ``2 tau`` long) updates the cells of its box
    grown by ``tau``; the cost is linear in the outline's length and vertices, not (cells x
    walls).
    """
    key = (np.ascontiguousarray(walls, dtype=np.float64).tobytes(), float(cell), float(tau))
    hit = _FIELD_CACHE.get(key)
    if hit is not None and hit[0] >= pad:
        return hit[1]
    pad = 1000.0 * math.ceil(pad / 1000.0)  # later scans reaching a little further reuse it
    lo = walls.reshape(-1, 2).min(axis=0) - pad
    hi = walls.reshape(-1, 2).max(axis=0) + pad
    nx = math.ceil((hi[0] - lo[0]) / cell) + 1
    ny = math.ceil((hi[1] - lo[1]) / cell) + 1
    pieces = [
        max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / (2.0 * tau)))
        for (x0, y0), (x1, y1) in walls.tolist()
    ]
    cost = np.empty((nx, ny), dtype=np.float32)
    wc = np.ascontiguousarray(walls, dtype=np.float64).reshape(-1, 4)
    _wall_cost(wc, np.array(pieces, dtype=np.intp), float(lo[0]), float(lo[1]), cell, tau,
               cost)  # fmt: skip
    field = _Field(cost, (float(lo[0]), float(lo[1])), cell)
    if len(_FIELD_CACHE) >= _FIELD_CACHE_SIZE:
        del _FIELD_CACHE[next(iter(_FIELD_CACHE))]
    _FIELD_CACHE[key] = (pad, field)
    return field


@kernel
def _wall_cost(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    walls: F64,
    pieces: npt.NDArray[np.intp],
    lox: float,
    loy: float,
    cell: float,
    tau: float,
    cost: npt.NDArray[np.float32],
) -> None:
    """The likelihood field: ``min(d^2 / tau^2, 1)``, ``d`` the distance from each grid
    point to the nearest wall.

    ``walls`` (e, 4): ``x0, y0, x1, y1`` (mm, room frame); wall ``w`` is cut into
    ``pieces[w]`` equal pieces, each of which updates only the grid points of its box grown
    by ``tau`` (the rest are farther than ``tau``). Grid point ``(i, j)`` is at ``(lox + cell
    i, loy + cell j)``; its distance to the piece ``a + t e`` is at ``t = clip((g - a) . e /
    |e|^2, 0, 1)``. Writes ``cost`` (nx, ny), float32 (rounded from the float64 distance).
    """
    nx, ny = cost.shape
    d2 = np.empty((nx, ny))
    for i in range(nx):
        for j in range(ny):
            d2[i, j] = tau * tau
    for w in range(walls.shape[0]):
        x0, y0, x1, y1 = walls[w, 0], walls[w, 1], walls[w, 2], walls[w, 3]
        n = pieces[w]
        for k in range(n):
            ax, ay = x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n
            bx, by = x0 + (x1 - x0) * (k + 1) / n, y0 + (y1 - y0) * (k + 1) / n
            i0 = max(0, math.floor((min(ax, bx) - tau - lox) / cell))
            i1 = min(nx, math.ceil((max(ax, bx) + tau - lox) / cell) + 1)
            j0 = max(0, math.floor((min(ay, by) - tau - loy) / cell))
            j1 = min(ny, math.ceil((max(ay, by) + tau - loy) / cell) + 1)
            ex, ey = bx - ax, by - ay
            ee = max(ex * ex + ey * ey, 1e-12)
            for i in range(i0, i1):
                gx = lox + cell * i
                for j in range(j0, j1):
                    gy = loy + cell * j
                    t = min(max(((gx - ax) * ex + (gy - ay) * ey) / ee, 0.0), 1.0)
                    dx = gx - ax - t * ex
                    dy = gy - ay - t * ey
                    d = dx * dx + dy * dy
                    d2[i, j] = min(d2[i, j], d)
    tt = tau * tau
    for i in range(nx):
        for j in range(ny):
            cost[i, j] = min(d2[i, j] / tt, 1.0)


# --------------------------------------------------------------------------- coarse search


def _coarse(
    q: F64,
    headings: F64,
    walls: F64,
    cfg: LocalisationConfig,
) -> list[tuple[float, float, float, float]]:
    """Best distinct (cost, x, y, heading) of the grid search, lowest mean cost first."""
    step_cells = max(1, round(cfg.position_step_mm / cfg.field_cell_mm))
    cell = cfg.position_step_mm / step_cells
    reach = float(np.max(np.hypot(q[:, 0], q[:, 1]))) + 2 * cell
    field = _likelihood_field(walls, reach, cell, cfg.coarse_tau_mm)
    nx, ny = field.cost.shape
    ox, oy = field.origin
    vlo = walls.reshape(-1, 2).min(axis=0)
    vhi = walls.reshape(-1, 2).max(axis=0)
    i0 = math.floor((vlo[0] - ox) / cell)
    i1 = math.ceil((vhi[0] - ox) / cell) + 1
    j0 = math.floor((vlo[1] - oy) / cell)
    j1 = math.ceil((vhi[1] - oy) / cell) + 1
    pi = np.arange(i0, i1, step_cells)
    pj = np.arange(j0, j1, step_cells)
    px, py = ox + cell * pi, oy + cell * pj
    grid = np.stack(np.meshgrid(px, py, indexing="ij"), axis=-1).reshape(-1, 2)
    inside = distance_outside_polygon(grid, walls[:, 0]) == 0
    inside &= _wall_index(walls).nearest(grid)[0] >= cfg.wall_margin_mm
    if not np.any(inside):
        raise EstimationError("no candidate position inside the outline")
    inside_m = inside.reshape(pi.size, pj.size)
    scores = np.empty((headings.size, pi.size, pj.size), dtype=np.float32)
    # cos and sin as Python computes them (the grid's rounding must not move by an ulp)
    cs = np.array(
        [[math.cos(math.radians(h)), math.sin(math.radians(h))] for h in headings.tolist()]
    )
    qc = np.ascontiguousarray(q, dtype=np.float64)
    _grid_scores(qc, cs.reshape(-1, 2), field.parts(step_cells), cell, i0, j0, step_cells, nx, ny,
                 scores)  # fmt: skip
    scores[:, ~inside_m] = np.inf
    flat = scores.ravel()
    k = min(flat.size, 4000)
    best = np.argpartition(flat, k - 1)[:k]
    best = best[np.argsort(flat[best])]
    h_idx, i_idx, j_idx = np.unravel_index(best, scores.shape)
    out: list[tuple[float, float, float, float]] = []
    for h_i, i_i, j_i, f_i in zip(
        h_idx.tolist(), i_idx.tolist(), j_idx.tolist(), best.tolist(), strict=True
    ):
        cost = float(flat[f_i])
        if not math.isfinite(cost):
            break
        x, y, hdg = float(px[i_i]), float(py[j_i]), float(headings[h_i])
        if all(
            math.hypot(x - o[1], y - o[2]) > 300.0 or abs(_wrap180(hdg - o[3])) > 10.0 for o in out
        ):
            out.append((cost, x, y, hdg))
            if len(out) >= cfg.n_candidates:
                break
    return out


@kernel
def _grid_scores(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    q: F64,
    cs: F64,
    parts: npt.NDArray[np.float32],
    cell: float,
    i0: int,
    j0: int,
    step: int,
    nx: int,
    ny: int,
    scores: npt.NDArray[np.float32],
) -> None:
    """The correlative scan match's score map (Olson, ICRA 2009): the mean likelihood-field
    cost of the returns at every pose of the grid.

    ``q`` (m, 2): returns in the sensor frame (mm); ``cs`` (h, 2): cos and sin of each heading
    of the grid; ``parts``: the field ``C`` (``nx`` by ``ny`` cells of ``cell`` mm) split by
    :meth:`_Field.parts` for ``step``. Grid position ``(i, j)`` is field cell ``(i0 + step i,
    j0 + step j)``. Return ``n`` at heading ``k`` falls ``(a, b) = rint(R_k q_n / cell)`` cells
    from the node, so it adds the strided slice ``C[i0 + a + step i, j0 + b + step j]`` to
    the map (a contiguous block of one part), or 1.0 (the maximal cost; the last part)
    everywhere when that slice leaves the field. Writes ``scores[k, i, j]`` (h, ni, nj),
    float32: the sum over the returns in their order, divided by ``m`` (the float32
    arithmetic of the numpy sum it replaced, to the bit). A row of the map takes four returns
    per pass over it (a quarter of the loads and stores of the map itself).
    """
    n_h, ni, nj = scores.shape
    m = q.shape[0]
    n_pts = np.float32(m)
    ones = parts.shape[0] - 1
    i_span = step * (ni - 1) + 1
    j_span = step * (nj - 1) + 1
    plane = np.empty(m, np.intp)
    u = np.empty(m, np.intp)
    v = np.empty(m, np.intp)
    for hk in range(n_h):
        c = cs[hk, 0]
        s = cs[hk, 1]
        for n in range(m):  # each return's block of the field
            ia = i0 + int(np.rint((c * q[n, 0] - s * q[n, 1]) / cell))
            jb = j0 + int(np.rint((s * q[n, 0] + c * q[n, 1]) / cell))
            if ia >= 0 and ia + i_span <= nx and jb >= 0 and jb + j_span <= ny:
                plane[n] = (ia % step) * step + jb % step
                u[n] = ia // step
                v[n] = jb // step
            else:  # the return falls off the field: maximal cost
                plane[n] = ones
                u[n] = 0
                v[n] = 0
        acc = scores[hk]
        for i in range(ni):  # a row of the map stays in cache over all the returns
            out = acc[i]
            for j in range(nj):
                out[j] = 0.0
            n = 0
            while n + 4 <= m:  # four returns per pass, added in their order
                r0 = parts[plane[n], u[n] + i, v[n] : v[n] + nj]
                r1 = parts[plane[n + 1], u[n + 1] + i, v[n + 1] : v[n + 1] + nj]
                r2 = parts[plane[n + 2], u[n + 2] + i, v[n + 2] : v[n + 2] + nj]
                r3 = parts[plane[n + 3], u[n + 3] + i, v[n + 3] : v[n + 3] + nj]
                for j in range(nj):
                    out[j] = out[j] + r0[j] + r1[j] + r2[j] + r3[j]
                n += 4
            while n < m:
                r0 = parts[plane[n], u[n] + i, v[n] : v[n] + nj]
                for j in range(nj):
                    out[j] += r0[j]
                n += 1
            for j in range(nj):
                out[j] = out[j] / n_pts


def _wrap180(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------- refinement


@dataclass(frozen=True)
class _Refined:
    x: float
    y: float
    heading_deg: float
    chi2: float
    rms: float
    inliers: float
    cov: F64


_REFINE_TAUS_MM = (300.0, 200.0, 120.0)
"""The first rejection distances of :func:`_refine`'s annealing (then ``fine_tau_mm``)."""
_REFINE_ITERATIONS = 14


def _refine(
    q: F64,
    walls: F64,
    x: float,
    y: float,
    heading_deg: float,
    *,
    cfg: LocalisationConfig,
    fixed_xy: bool = False,
) -> _Refined:
    """Robust point-to-wall Gauss-Newton over (x, y, heading) (or heading only):
    :func:`_refine_pose`, then the fit's chi-square, rms and covariance."""
    index = _wall_index(walls)
    sw = cfg.wall_sigma_mm
    taus = np.array([*_REFINE_TAUS_MM, *(cfg.fine_tau_mm,) * 3])
    pose = np.array([x, y, math.radians(heading_deg)])
    H = np.empty((3, 3))
    r = np.empty(q.shape[0])
    w = np.empty(q.shape[0])
    qc = np.ascontiguousarray(q, dtype=np.float64)
    _refine_pose(qc, pose, taus, sw, fixed_xy, *index.origin, *index.shape, index.table,
                 index.a, index.e, index.ee, H, r, w)  # fmt: skip
    x, y, th = (float(v) for v in pose)
    used = w > 0
    n_used = max(int(np.count_nonzero(used)), 1)
    chi2 = float(np.sum(np.minimum(r / sw, cfg.fine_tau_mm / sw) ** 2))
    rms = float(np.sqrt(np.sum(w * r * r) / max(float(np.sum(w)), 1e-9)))
    s2 = max(1.0, rms * rms / (sw * sw))
    cov = np.linalg.inv(H / (sw * sw)) * s2 * cfg.cov_inflation
    if fixed_xy:
        cov[:2, :] = 0.0
        cov[:, :2] = 0.0
        cov[2, 2] = s2 * cfg.cov_inflation * sw * sw / H[2, 2]
    # Heading covariance in degrees.
    to_deg = np.diag([1.0, 1.0, 180.0 / math.pi])
    cov = to_deg @ cov @ to_deg
    return _Refined(x, y, math.degrees(th) % 360.0, chi2, rms, n_used / q.shape[0], cov)


@kernel
def _refine_pose(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    q: F64,
    pose: F64,
    taus: F64,
    sw: float,
    fixed_xy: bool,
    ox: float,
    oy: float,
    nx: int,
    ny: int,
    table: npt.NDArray[np.intp],
    a: F64,
    e: F64,
    ee: F64,
    H: F64,
    r: F64,
    w: F64,
) -> None:
    """Gauss-Newton on point-to-wall distances (Censi, ICRA 2008), in place on ``pose``.

    ``q`` (m, 2): returns in the sensor frame (mm); ``pose`` (3,): x, y (mm, room frame) and
    heading (rad), updated. Each iteration rotates the returns by the heading, finds each
    one's nearest wall (:func:`_nearest_walls`: distance ``r_i``, gradient ``g_i`` along the
    vector from the wall, the wall's normal on the wall itself), and solves ``H dx = -J' W r``
    with ``J_i = (g_x, g_y, -ry g_x + rx g_y)``, Huber weights ``w_i = min(1, 1.5 sw / r_i)``
    and 0 beyond the iteration's ``tau`` (``taus``, then its last; returns at targets and
    clutter), ``H = J' W J + diag(1e-9, 1e-9, 1e-3)`` (a 3x3 solve by elimination with
    partial pivoting). ``fixed_xy``: the heading only, ``dth = -grad_3 / H_33``. Stops after
    :data:`_REFINE_ITERATIONS`, or once past the annealing when the step is below 0.05 mm and
    1e-6 rad. Leaves the last iteration's ``H`` (3, 3), distances ``r`` and weights ``w``.
    """
    m = q.shape[0]
    n_taus = taus.size
    dist = np.empty(m)
    vec = np.empty((m, 2))
    wall = np.empty(m, np.intp)
    pts = np.empty((m, 2))
    rx = np.empty(m)
    ry = np.empty(m)
    M = np.empty((3, 4))
    for it in range(_REFINE_ITERATIONS):
        tau = taus[min(it, n_taus - 1)]
        c = math.cos(pose[2])
        s = math.sin(pose[2])
        for i in range(m):
            rx[i] = c * q[i, 0] - s * q[i, 1]
            ry[i] = s * q[i, 0] + c * q[i, 1]
            pts[i, 0] = pose[0] + rx[i]
            pts[i, 1] = pose[1] + ry[i]
        _nearest_walls(pts, ox, oy, nx, ny, table, a, e, ee, dist, vec, wall)
        for u in range(3):
            for v in range(3):
                H[u, v] = 0.0
        g1 = g2 = g3 = 0.0
        for i in range(m):
            ri = dist[i]
            r[i] = ri
            if ri > 1e-9:
                gx = vec[i, 0] / max(ri, 1e-12)
                gy = vec[i, 1] / max(ri, 1e-12)
            else:  # on the wall: its normal, towards the point's side
                k = wall[i]
                ln = math.sqrt(ee[k])
                gx = -e[k, 1] / ln
                gy = e[k, 0] / ln
                if gx * vec[i, 0] + gy * vec[i, 1] + 1e-300 < 0.0:
                    gx = -gx
                    gy = -gy
            wi = 0.0 if ri > tau else min(1.0, 1.5 * sw / max(ri, 1e-9))
            w[i] = wi
            j3 = -ry[i] * gx + rx[i] * gy
            H[0, 0] += wi * gx * gx
            H[0, 1] += wi * gx * gy
            H[0, 2] += wi * gx * j3
            H[1, 1] += wi * gy * gy
            H[1, 2] += wi * gy * j3
            H[2, 2] += wi * j3 * j3
            g1 += wi * gx * ri
            g2 += wi * gy * ri
            g3 += wi * j3 * ri
        H[1, 0] = H[0, 1]
        H[2, 0] = H[0, 2]
        H[2, 1] = H[1, 2]
        H[0, 0] += 1e-9
        H[1, 1] += 1e-9
        H[2, 2] += 1e-3
        if fixed_xy:
            s0 = s1 = 0.0
            s2 = -g3 / H[2, 2]
        else:
            for u in range(3):
                for v in range(3):
                    M[u, v] = H[u, v]
            M[0, 3] = -g1
            M[1, 3] = -g2
            M[2, 3] = -g3
            for col in range(3):  # elimination with partial pivoting
                piv = col
                for u in range(col + 1, 3):
                    if abs(M[u, col]) > abs(M[piv, col]):
                        piv = u
                if piv != col:
                    for v in range(4):
                        M[col, v], M[piv, v] = M[piv, v], M[col, v]
                for u in range(col + 1, 3):
                    f = M[u, col] / M[col, col]
                    for v in range(col, 4):
                        M[u, v] -= f * M[col, v]
            s2 = M[2, 3] / M[2, 2]
            s1 = (M[1, 3] - M[1, 2] * s2) / M[1, 1]
            s0 = (M[0, 3] - M[0, 1] * s1 - M[0, 2] * s2) / M[0, 0]
        pose[0] += s0
        pose[1] += s1
        pose[2] += s2
        if it >= n_taus and abs(s0) < 0.05 and abs(s1) < 0.05 and abs(s2) < 1e-6:
            break


def _evidence(
    scans: Sequence[tuple[F64, F64]],
    rmap: ReferenceMap,
    x: float,
    y: float,
    heading_deg: float,
    *,
    xcfg: ExtractionConfig,
) -> tuple[float, int]:
    """Summed template evidence of the references at this pose and how many stood out."""
    if rmap.n_refs == 0:
        return 0.0, 0
    prior = PosePrior(x, y, heading_deg, 30.0, 1.0)
    total = np.zeros(rmap.n_refs)
    for a, d in scans:
        ev = reference_evidence(a, d, rmap, prior, config=xcfg)
        # Saturate: a reference counts as "there" or "not there", it must not outvote walls.
        total += np.clip(np.nan_to_num(ev, nan=0.0), -EVIDENCE_CAP, EVIDENCE_CAP)
    seen = int(np.count_nonzero(total >= xcfg.evidence_min * len(scans) / 2))
    return float(np.sum(total)), seen


# --------------------------------------------------------------------------- public API


def localise(
    scans: Sequence[Scan],
    site: Site,
    heading_deg: float | None = None,
    *,
    config: LocalisationConfig = DEFAULT_LOCALISATION,
    extraction_config: ExtractionConfig | None = None,
) -> LocalisationResult:
    """The node's pose from a few revolutions alone (no prior pose).

    ``scans``: consecutive revolutions (oldest first), e.g. ``Revolution`` objects, about
    two seconds' worth. ``heading_deg``: the node's heading when known (a fixed mount, the
    heading it starts at); then only position is searched, within
    ``known_heading_window_deg`` of it. Raises :class:`EstimationError` naming why when the
    data cannot determine the pose: no outline, too few returns, or an ambiguity (a
    symmetric room whose references do not tell the candidates apart).
    """
    cfg = config
    xcfg = extraction_config or ExtractionConfig()
    walls = _walls(site)
    if not scans:
        raise EstimationError("no revolutions to localise from")
    per_rev = [_valid(s, cfg) for s in scans]
    n_pts = sum(a.size for a, _ in per_rev)
    if n_pts < cfg.min_points:
        raise EstimationError(
            f"too few returns to localise: {n_pts} valid, {cfg.min_points} needed"
        )
    rmap = ReferenceMap.from_site(site)
    # Candidates from the last few revolutions only (a slowly moving node blurs the rest).
    recent = per_rev[-cfg.search_revolutions :]
    a_rec = np.concatenate([a for a, _ in recent])
    q_rec = _sensor_points(a_rec, np.concatenate([d for _, d in recent]))
    order = np.argsort(a_rec, kind="stable")
    q_coarse = q_rec[order[_even_subsample(order.size, cfg.coarse_points)]]
    q_fine = q_rec[order[_even_subsample(order.size, cfg.refine_points)]]
    a_all = np.concatenate([a for a, _ in per_rev])
    q_all = _sensor_points(a_all, np.concatenate([d for _, d in per_rev]))
    q_all = q_all[np.argsort(a_all, kind="stable")]

    if heading_deg is None:
        headings = np.arange(0.0, 360.0, cfg.heading_step_deg)
    else:
        hw = cfg.known_heading_window_deg
        n = math.floor(hw / cfg.known_heading_step_deg)
        headings = (heading_deg + cfg.known_heading_step_deg * np.arange(-n, n + 1)) % 360.0
    coarse = _coarse(q_coarse, headings, walls, cfg)
    ev_scans = per_rev[-cfg.evidence_revolutions :]
    cands: list[tuple[PoseCandidate, _Refined]] = []
    for _, x0, y0, h0 in coarse:
        ref = _refine(q_fine, walls, x0, y0, h0, cfg=cfg)
        if heading_deg is not None and abs(_wrap180(ref.heading_deg - heading_deg)) > 2 * (
            cfg.known_heading_window_deg
        ):
            continue
        # Duplicates converge to the same pose: keep the first (best coarse) one.
        if any(
            math.hypot(ref.x - c.x_mm, ref.y - c.y_mm) < 50.0
            and abs(_wrap180(ref.heading_deg - c.heading_deg)) < 3.0
            for c, _ in cands
        ):
            continue
        ev, seen = _evidence(ev_scans, rmap, ref.x, ref.y, ref.heading_deg, xcfg=xcfg)
        score = -0.5 * ref.chi2 + 0.5 * ev
        cand = PoseCandidate(
            ref.x, ref.y, ref.heading_deg, ref.chi2, ref.rms, ref.inliers, ev, seen, score
        )
        cands.append((cand, ref))
    if not cands:
        raise EstimationError("no pose candidate survived refinement")
    cands.sort(key=lambda cr: -cr[0].score)
    best = cands[0][0]
    # The runner-up is the best *distinct* pose (near-duplicates are the same mode).
    rivals = [
        c
        for c, _ in cands[1:]
        if math.hypot(c.x_mm - best.x_mm, c.y_mm - best.y_mm) > cfg.distinct_mm
        or abs(_wrap180(c.heading_deg - best.heading_deg)) > cfg.distinct_deg
    ]
    runner = rivals[0].score if rivals else -math.inf
    margin = best.score - runner
    if best.inlier_fraction < 0.3:
        raise EstimationError(
            f"the scan does not match the outline (only {best.inlier_fraction:.0%} of the "
            f"returns lie on a wall at the best pose)"
        )
    if margin < cfg.min_margin:
        second = rivals[0]
        raise EstimationError(
            f"ambiguous pose: ({best.x_mm:.0f}, {best.y_mm:.0f}, {best.heading_deg:.1f} deg) "
            f"and ({second.x_mm:.0f}, {second.y_mm:.0f}, {second.heading_deg:.1f} deg) score "
            f"{best.score:.1f} vs {second.score:.1f} (margin {margin:.1f} < {cfg.min_margin}); "
            f"the references do not tell them apart"
        )

    # Static or moving: refine the first and the last revolution alone from the best pose.
    n_rev = len(per_rev)
    moving = False
    q_final = q_all[_even_subsample(q_all.shape[0], 2 * cfg.refine_points)]
    final = _refine(q_final, walls, best.x_mm, best.y_mm, best.heading_deg, cfg=cfg)
    t_mid = float(np.median(np.asarray(scans[-1].t_s, dtype=np.float64)))
    if n_rev >= 2:
        singles = []
        for a, d in (per_rev[0], per_rev[-1]):
            q = _sensor_points(a, d)
            q = q[_even_subsample(q.shape[0], cfg.refine_points)]
            if q.shape[0] >= cfg.min_points // 2:
                singles.append(_refine(q, walls, final.x, final.y, final.heading_deg, cfg=cfg))
        if len(singles) == 2:
            shift = math.hypot(singles[1].x - singles[0].x, singles[1].y - singles[0].y)
            if shift > cfg.motion_threshold_mm:
                moving = True
                final = singles[1]
        if not moving and n_rev >= 3:
            # Scatter of per-revolution poses: the covariance of their mean.
            poses = []
            for a, d in per_rev:
                q = _sensor_points(a, d)
                q = q[_even_subsample(q.shape[0], cfg.refine_points // 2)]
                if q.shape[0] >= cfg.min_points // 2:
                    rr = _refine(q, walls, final.x, final.y, final.heading_deg, cfg=cfg)
                    poses.append([rr.x, rr.y, _wrap180(rr.heading_deg - final.heading_deg)])
            if len(poses) >= 3:
                scatter = np.cov(np.array(poses).T) / len(poses)
                if np.trace(scatter) > np.trace(final.cov):
                    final = _Refined(
                        final.x, final.y, final.heading_deg, final.chi2, final.rms,
                        final.inliers, scatter,
                    )  # fmt: skip
    result = LocalisationResult(
        x_mm=final.x,
        y_mm=final.y,
        heading_deg=final.heading_deg,
        t_s=t_mid,
        cov=final.cov,
        score=best.score,
        runner_up_score=runner,
        margin=margin,
        n_points=n_pts,
        n_revolutions=n_rev,
        moving=moving,
        candidates=tuple(c for c, _ in cands),
    )
    # Walls that leave a direction free (a walker's revolutions read as a turn, so the scatter
    # of its per-revolution poses became the covariance) gave a sigma of 1 km: the engine's
    # searches around such a "pose" cost a hundred template passes each and found nothing.
    if not result.sigma_xy_mm <= cfg.max_sigma_xy_mm:
        raise EstimationError(
            f"the scan does not determine the pose: position sigma {result.sigma_xy_mm:.0f} mm "
            f"at ({final.x:.0f}, {final.y:.0f}) (more than {cfg.max_sigma_xy_mm:.0f} mm)"
        )
    return result


def estimate_heading(
    scans: Sequence[Scan],
    site: Site,
    x_mm: float,
    y_mm: float,
    *,
    config: LocalisationConfig = DEFAULT_LOCALISATION,
    extraction_config: ExtractionConfig | None = None,
) -> HeadingEstimate:
    """The heading of a node standing at a known ``(x_mm, y_mm)``, from the references.

    For each reference, returns within the range gate of its predicted surface range vote
    for the heading that puts them on its predicted bearing (0.5 degree bins, widened by the
    target's angular extent). Headings that most references agree on are verified by the
    extraction evidence (plus the walls when the site has an outline), refined from the
    extracted reference bearings (and the walls), and compared. Raises
    :class:`EstimationError` when no heading is supported by two references (or one, if
    the site has only one), or when two headings score alike.
    """
    cfg = config
    xcfg = extraction_config or ExtractionConfig()
    if not scans:
        raise EstimationError("no revolutions to estimate the heading from")
    rmap = ReferenceMap.from_site(site)
    if rmap.n_refs == 0:
        raise EstimationError(f"site {site.name!r} has no reference points to take bearings on")
    per_rev = [_valid(s, cfg) for s in scans]
    a_all = np.concatenate([a for a, _ in per_rev])
    d_all = np.concatenate([d for _, d in per_rev])
    if a_all.size < cfg.min_points:
        raise EstimationError(f"too few returns: {a_all.size} valid, {cfg.min_points} needed")
    rel = rmap.ref_xy - np.array([x_mm, y_mm])
    D = np.hypot(rel[:, 0], rel[:, 1])
    beta = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    surface = D - rmap.radius_mm
    half = np.where(
        rmap.is_pole,
        np.degrees(np.arcsin(np.clip(rmap.radius_mm / np.maximum(D, 1.0), 0.0, 1.0))),
        np.degrees(rmap.width_mm / 2.0 / np.maximum(D, 1.0)),
    )
    sigma = np.sqrt(xcfg.noise_sigma0_mm**2 + (xcfg.noise_k_mm_per_m2 * (surface / 1e3) ** 2) ** 2)
    gate = xcfg.gate_sigmas * (math.hypot(30.0, xcfg.bias_sigma_mm) + sigma)
    in_range = (surface >= cfg.min_range_mm) & (surface <= cfg.max_range_mm)
    n_bins = 720
    votes = np.zeros((rmap.n_refs, n_bins), dtype=np.bool_)
    for i in np.flatnonzero(in_range).tolist():
        match = np.abs(d_all - surface[i]) <= gate[i]
        if not np.any(match):
            continue
        b = np.floor(np.mod(a_all[match] + beta[i], 360.0) * 2).astype(np.intp) % n_bins
        v = np.zeros(n_bins, dtype=np.bool_)
        v[b] = True
        # A return anywhere on the target's face, not only at its centre: widen.
        widen = math.ceil(half[i] * 2) + 1
        wide = np.zeros(n_bins, dtype=np.bool_)
        for k in range(-widen, widen + 1):
            wide |= np.roll(v, k)
        votes[i] = wide
    score = votes.sum(axis=0)
    n_vis = int(np.count_nonzero(in_range))
    need = min(2, max(n_vis, 1))
    top = int(score.max()) if score.size else 0
    if top < need:
        raise EstimationError(
            f"no heading is supported by {need} references (best: {top} of {n_vis} in range)"
        )
    # Candidate headings: centres of the runs of bins with the top (or next) score.
    cand_h: list[float] = []
    for level in sorted({top, max(top - 1, need)}, reverse=True):
        good = score >= level
        if good.all():
            continue
        start = int(np.flatnonzero(~good)[0])
        rolled = np.roll(good, -start)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], rolled.astype(np.int8), [0]])))
        for s, e in zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True):
            centre = ((start + (s + e - 1) / 2.0) % n_bins) / 2.0 + 0.25
            if all(abs(_wrap180(centre - c)) > 3.0 for c in cand_h):
                cand_h.append(centre)
    walls = None
    outline = site.outline_array()
    if outline is not None and outline.shape[0] >= 3:
        walls = np.stack([outline, np.roll(outline, -1, axis=0)], axis=1)
    q_all = _sensor_points(a_all, d_all)
    q_fine = q_all[_even_subsample(q_all.shape[0], cfg.refine_points)]
    ev_scans = per_rev[-cfg.evidence_revolutions :]
    scored: list[tuple[float, float, float, int]] = []  # score, heading, sigma, refs
    for h0 in cand_h[: 3 * cfg.n_candidates]:
        h, sig_h, n_match = _heading_from_refs(scans, rmap, x_mm, y_mm, h0, xcfg=xcfg)
        wall_term = 0.0
        if walls is not None:
            ref = _refine(q_fine, walls, x_mm, y_mm, h, cfg=cfg, fixed_xy=True)
            h = ref.heading_deg if n_match == 0 else h
            sig_h = math.sqrt(ref.cov[2, 2]) if n_match == 0 else sig_h
            wall_term = -0.5 * ref.chi2
        ev, seen = _evidence(ev_scans, rmap, x_mm, y_mm, h, xcfg=xcfg)
        scored.append((wall_term + 0.5 * ev, h, sig_h, max(seen, n_match)))
    if not scored:
        raise EstimationError("no heading candidate")
    scored.sort(key=lambda s: -s[0])
    best = scored[0]
    runner = next((s[0] for s in scored[1:] if abs(_wrap180(s[1] - best[1])) > 5.0), -math.inf)
    margin = best[0] - runner
    if margin < cfg.min_margin:
        raise EstimationError(
            f"ambiguous heading: {best[1]:.1f} deg scores {best[0]:.1f}, another heading "
            f"{runner:.1f} (margin {margin:.1f} < {cfg.min_margin})"
        )
    return HeadingEstimate(best[1], best[2], best[0], runner, margin, best[3])


def _heading_from_refs(
    scans: Sequence[Scan],
    rmap: ReferenceMap,
    x: float,
    y: float,
    h0: float,
    *,
    xcfg: ExtractionConfig,
) -> tuple[float, float, int]:
    """Heading from the extracted reference bearings near ``h0``: (deg, sigma deg, n refs).

    Each used observation gives ``heading = x2_angle + beta`` (the X2 angle of the target
    plus its predicted room bearing); their inverse-variance circular mean over references
    and revolutions, iterated twice with a tighter prior.
    """
    h, sig = h0, 1.5
    n_refs = 0
    for sig_prior in (1.5, 0.5):
        prior = PosePrior(x, y, h, 10.0, sig_prior)
        num = np.zeros(2)
        wsum = 0.0
        refs: set[int] = set()
        for s in scans:
            obs, _ = extract(s.t_s, s.angle_deg, s.distance_mm, rmap, prior, config=xcfg)
            for o in obs:
                r = rmap.ref_xy[o.ref_index]
                b = math.degrees(math.atan2(r[1] - y, r[0] - x))
                hh = math.radians(o.x2_angle_deg + b)
                w = 1.0 / max(o.sigma_angle_deg, 0.02) ** 2
                num += w * np.array([math.cos(hh), math.sin(hh)])
                wsum += w
                refs.add(o.ref_index)
        if wsum == 0:
            return h0, 1.5, 0
        h = math.degrees(math.atan2(num[1], num[0])) % 360.0
        sig = math.sqrt(1.0 / wsum)
        n_refs = len(refs)
    return h, sig, n_refs


# --------------------------------------------------------------------------- turning

ROTATION_BIN_DEG = 0.5
"""Bin width of the range profiles :func:`rotation_rate` matches (deg)."""


def _range_profile(scan: Scan) -> F64:
    """(720,) mean range per 0.5-degree bin of X2 angle, NaN where the bin has no return."""
    d = np.asarray(scan.distance_mm, dtype=np.float64)
    a = np.asarray(scan.angle_deg, dtype=np.float64)
    ok = d > 0
    n_bins = round(360.0 / ROTATION_BIN_DEG)
    b = (np.mod(a[ok], 360.0) / ROTATION_BIN_DEG).astype(np.intp) % n_bins
    s = np.bincount(b, d[ok], minlength=n_bins)
    c = np.bincount(b, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def rotation_rate(
    previous: Scan,
    current: Scan,
    *,
    max_step_deg: float = 70.0,
    tolerance_mm: float = 50.0,
    min_agreement: float = 0.6,
) -> float | None:
    """The node's rate of turn (deg/s, counter-clockwise positive) between two consecutive
    revolutions of a node turning on the spot, or None when their range profiles do not
    match under any rotation up to ``max_step_deg`` (a moving node, clutter, too few returns).

    A node that turns by ``D`` between the revolutions sees every room feature ``D`` further
    on in X2 angle (``a = heading - bearing``, X2 angles clockwise), so ``current(a) ~
    previous(a - D)``: the shift with the most bins agreeing within ``tolerance_mm`` is
    ``D`` (refined by a parabola through its neighbours), and the rate follows from ``D`` and
    the time between the revolutions' middles. Frames: X2 angles (deg), node-clock seconds. A
    still node reads about 0.
    """
    p = _range_profile(previous)
    q = _range_profile(current)
    n = p.shape[0]
    k_max = int(max_step_deg / ROTATION_BIN_DEG)
    shifts = np.arange(-k_max, k_max + 1)
    idx = (np.arange(n)[None, :] - shifts[:, None]) % n  # previous(a - D), one row per shift
    pp = p[idx]
    both = np.isfinite(pp) & np.isfinite(q)[None, :]
    agree = both & (np.abs(pp - q[None, :]) <= tolerance_mm)
    n_both = both.sum(axis=1)
    frac = np.where(n_both > 0, agree.sum(axis=1) / np.maximum(n_both, 1), 0.0)
    j = int(np.argmax(frac))
    if frac[j] < min_agreement or n_both[j] < n // 4:
        return None
    step = float(shifts[j])
    if 0 < j < shifts.size - 1:  # parabola through the peak and its neighbours
        y0, y1, y2 = float(frac[j - 1]), float(frac[j]), float(frac[j + 1])
        den = y0 - 2.0 * y1 + y2
        if den < 0.0:
            step += max(-0.5, min(0.5, 0.5 * (y0 - y2) / den))
    t_prev = 0.5 * (float(previous.t_s[0]) + float(previous.t_s[-1]))
    t_cur = 0.5 * (float(current.t_s[0]) + float(current.t_s[-1]))
    if not t_cur > t_prev:
        return None
    # The beam sweeps clockwise at rho = 360 / T while the node turns at omega, so a feature
    # comes round every 360 / (rho - omega) s, D = 360 omega / (rho - omega) further on:
    # omega = D rho / (360 + D) (D / T alone reads 4 % high at 90 deg/s, 10 % at 200).
    d_deg = step * ROTATION_BIN_DEG
    return d_deg * 360.0 / ((t_cur - t_prev) * (360.0 + d_deg))


@warmup_case
def _warm_refine() -> None:
    """A 4 m square room seen from near its centre: the refinement (both kinds) and the wall
    index's nearest-wall query run, so both kernels are compiled."""
    corners = np.array([[0.0, 0.0], [4000.0, 0.0], [4000.0, 4000.0], [0.0, 4000.0]])
    walls = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
    phi = np.linspace(0.0, 2.0 * math.pi, 90, endpoint=False)
    d = np.minimum(2000.0 / np.maximum(np.abs(np.cos(phi)), 1e-9),
                   2000.0 / np.maximum(np.abs(np.sin(phi)), 1e-9))  # fmt: skip
    q = np.stack([d * np.cos(phi), d * np.sin(phi)], axis=1)
    cfg = LocalisationConfig()
    _refine(q, walls, 2030.0, 1980.0, 1.0, cfg=cfg)
    _refine(q, walls, 2000.0, 2000.0, 1.0, cfg=cfg, fixed_xy=True)
    _wall_index(walls).nearest(q + 2000.0)  # the coarse search's margin query, from Python


@warmup_case
def _warm_coarse() -> None:
    """The coarse search over a 4 m square room at four headings: the score-map kernel runs."""
    corners = np.array([[0.0, 0.0], [4000.0, 0.0], [4000.0, 4000.0], [0.0, 4000.0]])
    walls = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
    phi = np.linspace(0.0, 2.0 * math.pi, 90, endpoint=False)
    q = np.stack([1500.0 * np.cos(phi), 1500.0 * np.sin(phi)], axis=1)
    _coarse(q, np.array([0.0, 90.0, 180.0, 270.0]), walls, LocalisationConfig())
