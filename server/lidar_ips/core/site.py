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

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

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


def _cross(o: F64, p: F64, q: F64) -> F64:
    """z of ``(p - o) x (q - o)`` row-wise: > 0 when o -> p -> q turns counter-clockwise."""
    return (p[:, 0] - o[:, 0]) * (q[:, 1] - o[:, 1]) - (p[:, 1] - o[:, 1]) * (q[:, 0] - o[:, 0])


def _within_box(p: F64, q: F64, r: F64) -> npt.NDArray[np.bool_]:
    """Row-wise: r lies in the bounding box of segment p-q (so on it, when collinear)."""
    lo = np.minimum(p, q)
    hi = np.maximum(p, q)
    inside: npt.NDArray[np.bool_] = np.all((r >= lo) & (r <= hi), axis=1)
    return inside


def polygon_defects(vertices: npt.ArrayLike) -> list[str]:
    """Why a closed polygon is not simple; ``[]`` when it is.

    ``vertices``: (n, 2) float, any unit and either orientation; the polygon is closed
    implicitly (do not repeat the first vertex) and edge ``i`` runs from vertex ``i`` to
    vertex ``(i + 1) mod n``. Reported, in this order of precedence:

    * fewer than 3 vertices or non-finite coordinates;
    * zero-length edges (consecutive equal vertices; when there are any, only these are
      reported, since they make the edge numbering of any crossing ambiguous);
    * non-adjacent edges that cross or touch, and adjacent edges that overlap (the outline
      doubles back on itself), as ``"edges i and j intersect"`` / ``"... overlap"``.

    Orientation tests are exact for integer coordinates below 2**25 in magnitude (33 km in
    mm: any surveyed room); non-integer input is tested in float64 as given. All
    n (n - 1) / 2 edge pairs are tested at once (O(n**2) memory, fine for outlines of a few
    hundred vertices).
    At most :data:`MAX_POLYGON_DEFECTS` are listed, then one line counts the rest.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        return [f"vertices must have shape (n, 2), got {v.shape}"]
    n = v.shape[0]
    if n < 3:
        return [f"needs at least 3 vertices, got {n}"]
    if not np.all(np.isfinite(v)):
        return ["vertices must be finite"]
    a = v
    b = np.roll(v, -1, axis=0)
    defects: list[str] = []
    zero = np.all(a == b, axis=1)
    if np.any(zero):
        defects = [
            f"edge {i} has zero length (vertices {i} and {(i + 1) % n} coincide)"
            for i in np.flatnonzero(zero).tolist()
        ]
        return _cap(defects)
    i, j = np.triu_indices(n, k=1)
    ai, bi, aj, bj = a[i], b[i], a[j], b[j]
    d1 = _cross(ai, bi, aj)
    d2 = _cross(ai, bi, bj)
    d3 = _cross(aj, bj, ai)
    d4 = _cross(aj, bj, bi)
    # Signs, not products: products of large cross terms could overflow.
    s1, s2, s3, s4 = np.sign(d1), np.sign(d2), np.sign(d3), np.sign(d4)
    crossing = (s1 * s2 < 0) & (s3 * s4 < 0)
    touching = (
        ((d1 == 0) & _within_box(ai, bi, aj))
        | ((d2 == 0) & _within_box(ai, bi, bj))
        | ((d3 == 0) & _within_box(aj, bj, ai))
        | ((d4 == 0) & _within_box(aj, bj, bi))
    )
    next_edge = j == i + 1  # share vertex j = end of edge i = start of edge j
    closing = (i == 0) & (j == n - 1) & ~next_edge  # share vertex 0 (n > 2)
    adjacent = next_edge | closing
    # Adjacent edges always touch at their shared vertex; they are a defect only when
    # collinear and pointing back over each other (positive dot product about the vertex).
    back_next = (d2 == 0) & (np.einsum("ij,ij->i", ai - bi, bj - bi) > 0)
    back_closing = (d4 == 0) & (np.einsum("ij,ij->i", bi - ai, aj - ai) > 0)
    overlap = (next_edge & back_next) | (closing & back_closing)
    bad = (~adjacent & (crossing | touching)) | overlap
    for k in np.flatnonzero(bad).tolist():
        verb = "overlap" if overlap[k] else "intersect"
        defects.append(f"edges {int(i[k])} and {int(j[k])} {verb}")
    return _cap(defects)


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
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(vertices, dtype=np.float64)
    a = v[None, :, :]
    b = np.roll(v, -1, axis=0)[None, :, :]
    px = p[:, 0:1]
    py = p[:, 1:2]
    ay, by = a[..., 1], b[..., 1]
    straddles = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        # x of the edge where it crosses the horizontal line through the point
        x_cross = a[..., 0] + (py - ay) * (b[..., 0] - a[..., 0]) / (by - ay)
    crossings = np.count_nonzero(straddles & (px < x_cross), axis=1)
    inside = (crossings % 2) == 1
    # Distance to segment a-b: project onto the edge, clamp to [0, 1] (edges have length > 0
    # in a simple polygon; the guard keeps degenerate input finite).
    d = b - a
    dd = np.einsum("...k,...k->...", d, d)
    rel = p[:, None, :] - a
    t = np.clip(np.einsum("...k,...k->...", rel, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    nearest = a + t[..., None] * d
    dist = np.sqrt(np.min(np.sum((p[:, None, :] - nearest) ** 2, axis=2), axis=1))
    return np.where(inside, 0.0, dist)
