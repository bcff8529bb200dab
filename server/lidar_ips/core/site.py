"""The site model: reference points, outline, nodes and calibration points (room frame).

Room frame: millimetres, x to the right, y up, bearings in degrees counter-clockwise from
+x. A ``plate`` reference is a flat target whose ``(x, y)`` is the centre of its front face
and whose face looks towards ``facing_deg``; a ``pole`` is a cylinder with axis at ``(x, y)``
and radius ``radius_mm``. A node's ``heading_deg`` is the room bearing of its X2's 0 degree
mark (see ``lidar_ips.core.x2``).

This module is pure (numpy and the standard library). Parsing and validating the JSON/YAML
site document happens in the shell (``lidar_ips.site_document``), which builds these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case

F64 = npt.NDArray[np.float64]

ReferenceKind = Literal["plate", "pole"]

DEFAULT_PLATE_WIDTH_MM = 160.0
"""Plate width when the document gives none: the paper's plates (and 2-3 beams at 5 m)."""


@dataclass(frozen=True)
class ReferencePoint:
    id: str
    x: float
    y: float
    kind: ReferenceKind = "plate"
    facing_deg: float | None = None
    width_mm: float | None = None
    radius_mm: float | None = None

    @property
    def xy(self) -> npt.NDArray[np.float64]:
        return np.array([self.x, self.y], dtype=np.float64)

    @property
    def plate_width_mm(self) -> float:
        return self.width_mm if self.width_mm is not None else DEFAULT_PLATE_WIDTH_MM


@dataclass(frozen=True)
class InitialPose:
    x: float
    y: float


@dataclass(frozen=True)
class NodeConfig:
    id: str
    heading_deg: float | None = None
    initial: InitialPose | None = None


@dataclass(frozen=True)
class CalibrationPoint:
    id: str
    x: float
    y: float

    @property
    def xy(self) -> npt.NDArray[np.float64]:
        return np.array([self.x, self.y], dtype=np.float64)


@dataclass(frozen=True)
class Site:
    name: str
    reference_points: tuple[ReferencePoint, ...]
    outline: tuple[tuple[float, float], ...] | None = None
    nodes: tuple[NodeConfig, ...] = field(default_factory=tuple)
    calibration_points: tuple[CalibrationPoint, ...] = field(default_factory=tuple)

    def ref_xy(self) -> npt.NDArray[np.float64]:
        """(n_refs, 2) float64 surveyed reference coordinates, room frame, mm."""
        return np.array([[r.x, r.y] for r in self.reference_points], dtype=np.float64).reshape(
            -1, 2
        )

    def ref_index(self, ref_id: str) -> int:
        for i, r in enumerate(self.reference_points):
            if r.id == ref_id:
                return i
        raise KeyError(f"site {self.name!r} has no reference point {ref_id!r}")

    def reference(self, ref_id: str) -> ReferencePoint:
        return self.reference_points[self.ref_index(ref_id)]

    def node(self, node_id: str) -> NodeConfig:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(f"site {self.name!r} has no node {node_id!r}")

    def calibration_point(self, point_id: str) -> CalibrationPoint:
        for p in self.calibration_points:
            if p.id == point_id:
                return p
        raise KeyError(f"site {self.name!r} has no calibration point {point_id!r}")

    def outline_array(self) -> npt.NDArray[np.float64] | None:
        """(n_vertices, 2) float64 outline polygon, or None."""
        if self.outline is None:
            return None
        return np.array(self.outline, dtype=np.float64)


# --------------------------------------------------------------------------- outline geometry

MAX_POLYGON_DEFECTS = 10
"""Defects listed by :func:`polygon_defects` before the rest are summarised in one line."""


Point = tuple[float, float]


def _orient(a: Point, b: Point, c: Point) -> float:
    """z of ``(b - a) x (c - a)``: > 0 when a -> b -> c turns counter-clockwise."""
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_box(a: Point, b: Point, c: Point) -> bool:
    """c lies in the bounding box of segment a-b (so on it, when collinear)."""
    return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])


def segments_meet(a: Point, b: Point, c: Point, d: Point) -> bool:
    """Segments a-b and c-d cross or touch (endpoints included)."""
    o1, o2, o3, o4 = _orient(a, b, c), _orient(a, b, d), _orient(c, d, a), _orient(c, d, b)
    # Signs, not products: products of large cross terms could overflow.
    if ((o1 > 0 and o2 < 0) or (o1 < 0 and o2 > 0)) and (
        (o3 > 0 and o4 < 0) or (o3 < 0 and o4 > 0)
    ):
        return True
    return (
        (o1 == 0 and _on_box(a, b, c))
        or (o2 == 0 and _on_box(a, b, d))
        or (o3 == 0 and _on_box(c, d, a))
        or (o4 == 0 and _on_box(c, d, b))
    )


class _MeetError(Exception):
    """Internal: the sweep found edges ``i`` and ``j`` meeting."""

    def __init__(self, i: int, j: int) -> None:
        super().__init__(i, j)
        self.pair = (min(i, j), max(i, j))


def _first_meeting(pts: Sequence[Point]) -> tuple[int, int] | None:
    """Two non-adjacent edges of the closed polygon ``pts`` that cross or touch, or None.

    Shamos and Hoey's sweep (1976; de Berg et al., *Computational Geometry*, 2.1): edges
    enter the sweep-line status at their lexicographically smaller endpoint and leave at the
    other, and only edges that become neighbours in the status are tested, so the first
    meeting is found in O(n log n) comparisons (the status is a Python list: its inserts
    are memmoves, negligible at :data:`lidar_ips.core.limits.MAX_OUTLINE_VERTICES`). At an
    event point, entries come before exits, so edges that only touch there are neighbours
    once. Assumes no zero-length edge and no adjacent edges overlapping (checked first).
    """
    n = len(pts)
    lo: list[Point] = []
    hi: list[Point] = []
    events: list[tuple[Point, int, int]] = []
    for k in range(n):
        a, b = pts[k], pts[(k + 1) % n]
        if b < a:
            a, b = b, a
        lo.append(a)
        hi.append(b)
        events.append((a, 0, k))
        events.append((b, 1, k))
    events.sort()

    def adjacent(i: int, j: int) -> bool:
        return abs(i - j) in (1, n - 1)

    def check(i: int, j: int) -> None:
        if not adjacent(i, j) and segments_meet(lo[i], hi[i], lo[j], hi[j]):
            raise _MeetError(i, j)

    def below(s: int, k: int) -> bool:
        """Edge s (in the status) passes below the left endpoint of k (entering)."""
        o = _orient(lo[s], hi[s], lo[k])
        if o != 0:
            return o > 0
        # lo[k] lies on s (s spans the sweep position): a meeting unless they share it.
        if not adjacent(s, k):
            raise _MeetError(s, k)
        return _orient(lo[s], hi[s], hi[k]) >= 0

    status: list[int] = []
    try:
        for _, kind, k in events:
            if kind == 0:
                first, last = 0, len(status)
                while first < last:
                    mid = (first + last) // 2
                    if below(status[mid], k):
                        first = mid + 1
                    else:
                        last = mid
                status.insert(first, k)
                if first > 0:
                    check(status[first - 1], k)
                if first + 1 < len(status):
                    check(k, status[first + 1])
            else:
                at = status.index(k)
                if 0 < at < len(status) - 1:
                    check(status[at - 1], status[at + 1])
                del status[at]
    except _MeetError as hit:
        return hit.pair
    return None


def polygon_defects(vertices: npt.ArrayLike) -> list[str]:
    """Why a closed polygon is not simple; ``[]`` when it is.

    ``vertices``: (n, 2) float, any unit and either orientation; the polygon is closed
    implicitly (do not repeat the first vertex) and edge ``i`` runs from vertex ``i`` to
    vertex ``(i + 1) mod n``. Reported, in this order of precedence (only the first kind
    found is listed):

    * fewer than 3 vertices or non-finite coordinates;
    * zero-length edges (consecutive equal vertices);
    * adjacent edges that overlap (the outline doubles back on itself at a vertex), as
      ``"edges i and j overlap"``;
    * non-adjacent edges that cross or touch, as ``"edges i and j intersect"``: the first
      pair the sweep meets (:func:`_first_meeting`), not every pair.

    Cost O(n log n) time and O(n) memory (before: all n (n - 1) / 2 pairs at once, 2.4 GB
    for 5000 vertices). Orientation tests are exact for integer coordinates below 2**25 in
    magnitude (33 km in mm: any surveyed room); non-integer input is tested in float64 as
    given. At most :data:`MAX_POLYGON_DEFECTS` are listed, then one line counts the rest.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        return [f"vertices must have shape (n, 2), got {v.shape}"]
    n = v.shape[0]
    if n < 3:
        return [f"needs at least 3 vertices, got {n}"]
    if not np.all(np.isfinite(v)):
        return ["vertices must be finite"]
    pts: list[Point] = [(float(x), float(y)) for x, y in v.tolist()]
    zero = [i for i in range(n) if pts[i] == pts[(i + 1) % n]]
    if zero:
        return _cap(
            [f"edge {i} has zero length (vertices {i} and {(i + 1) % n} coincide)" for i in zero]
        )
    overlaps: list[tuple[int, int]] = []
    for i in range(n):
        # Vertex i ends edge i - 1 and starts edge i: they overlap when collinear and the
        # second turns back over the first (positive dot product about the vertex).
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
        back = (a[0] - b[0]) * (c[0] - b[0]) + (a[1] - b[1]) * (c[1] - b[1]) > 0
        if _orient(a, b, c) == 0 and back:
            overlaps.append(tuple(sorted(((i - 1) % n, i))))  # type: ignore[arg-type]
    if overlaps:
        return _cap([f"edges {i} and {j} overlap" for i, j in sorted(overlaps)])
    meet = _first_meeting(pts)
    return [] if meet is None else [f"edges {meet[0]} and {meet[1]} intersect"]


def _cap(defects: list[str]) -> list[str]:
    if len(defects) <= MAX_POLYGON_DEFECTS:
        return defects
    rest = len(defects) - MAX_POLYGON_DEFECTS
    return [*defects[:MAX_POLYGON_DEFECTS], f"... and {rest} more"]


def polygon_is_simple(vertices: npt.ArrayLike) -> tuple[bool, str]:
    """``(True, "")`` for a simple polygon, else ``(False, reasons joined by "; ")``.

    See :func:`polygon_defects` for the vertex convention and what is reported.
    """
    defects = polygon_defects(vertices)
    return (not defects, "; ".join(defects))


def distance_outside_polygon(points: npt.ArrayLike, vertices: npt.ArrayLike) -> F64:
    """(m,) float64 distance of each point outside a simple polygon; 0 inside or on it.

    ``points``: (m, 2) or (2,), ``vertices``: (n, 2) simple polygon (see
    :func:`polygon_defects`), same unit (mm in the room frame). Inside is decided by the
    even-odd rule (a horizontal ray crossing count, e.g. O'Rourke, *Computational Geometry
    in C*, 7.4); outside points get their Euclidean distance to the nearest edge, points
    on the boundary get 0 (within rounding), whatever the crossing test says about them.
    """
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    v = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 2)
    out = np.empty(p.shape[0])
    _distance_outside(p, v, out)
    return out


@kernel
def _distance_outside(p: F64, v: F64, out: F64) -> None:
    """:func:`distance_outside_polygon` of the points ``p`` (m, 2) for the polygon ``v``
    (n, 2) into ``out`` (m,), same unit: 0 when the point is inside by the even-odd rule
    (edges a-b that straddle the point's horizontal line and cross it to the right,
    ``x = a_x + (p_y - a_y) (b_x - a_x) / (b_y - a_y)``), else ``min over edges |p - (a +
    t (b - a))|`` with ``t = clip((p - a) . (b - a) / |b - a|^2, 0, 1)`` (a degenerate edge,
    ``|b - a| = 0``, divides by 1 instead)."""
    n = v.shape[0]
    for i in range(p.shape[0]):
        px = p[i, 0]
        py = p[i, 1]
        crossings = 0
        best = np.inf
        for k in range(n):
            ax = v[k, 0]
            ay = v[k, 1]
            bx = v[(k + 1) % n, 0]
            by = v[(k + 1) % n, 1]
            if (ay > py) != (by > py) and px < ax + (py - ay) * (bx - ax) / (by - ay):
                crossings += 1
            dx = bx - ax
            dy = by - ay
            dd = dx * dx + dy * dy
            t = ((px - ax) * dx + (py - ay) * dy) / (dd if dd > 0 else 1.0)
            t = min(max(t, 0.0), 1.0)
            ex = px - (ax + t * dx)
            ey = py - (ay + t * dy)
            best = min(best, ex * ex + ey * ey)
        out[i] = 0.0 if crossings % 2 == 1 else math.sqrt(best)


@warmup_case
def _warm_distance_outside() -> None:
    """A point inside and one outside a square (the types the engine passes)."""
    square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    got = distance_outside_polygon([[0.5, 0.5], [2.0, 0.5]], square)
    if got.tolist() != [0.0, 1.0]:
        raise AssertionError(f"distance_outside_polygon warm-up: {got}")


def point_set_width(points: Sequence[Point]) -> float:
    """The width (same unit as ``points``) of a point set: the least distance between two
    parallel lines enclosing it; 0 for collinear points (all within 0 of one line).

    The minimum is attained with one of the lines through an edge of the convex hull
    (Toussaint 1983, rotating calipers), so it is the least over the hull's edges of the
    farthest hull point from the edge's line: O(m log m + h**2) for m points, h on the hull
    (bounded here by the number of references).
    """
    pts = sorted(set(points))
    if len(pts) < 3:
        return 0.0
    # Andrew's monotone chain.
    lower: list[Point] = []
    upper: list[Point] = []
    for p in pts:
        while len(lower) >= 2 and _orient(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and _orient(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    if len(hull) < 3:
        return 0.0
    best = math.inf
    for k in range(len(hull)):
        a, b = hull[k], hull[(k + 1) % len(hull)]
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        far = max(abs(_orient(a, b, c)) for c in hull) / length
        best = min(best, far)
    return best
