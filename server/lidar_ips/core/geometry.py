"""Plane geometry of the room: ray casting, distances to surfaces, room/sensor frames.

Frames and units (shared by the whole package, see ``lidar_ips.core.x2``):

* **Room frame**: millimetres, x to the right, y up; bearings in degrees (or radians where
  the name says ``_rad``) counter-clockwise from +x.
* **Sensor frame** of an X2: polar, ``x2_angle_deg`` growing *clockwise* seen from above,
  ``distance_mm`` from the rotation axis. A node's pose is ``(x_mm, y_mm, heading_deg)``
  where ``heading_deg`` is the room bearing of the X2's 0 degree mark, so a return at X2
  angle ``a`` lies at room bearing ``heading_deg - a``.

Surfaces are line segments ``(m, 2, 2)`` (``segments[j] = [[x0, y0], [x1, y1]]``) and
circles ``(k, 3)`` (``[cx, cy, r]``). Walls, plate faces and plate edges are segments;
poles are circles. Everything is vectorised over all rays and all surfaces at once; rays
are processed in chunks so memory stays bounded (``chunk`` rays x surfaces).

The simulator casts every X2 sample against the scene with :func:`cast_rays`; the
extraction stage can use the same functions to predict where a reference should appear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
I8 = npt.NDArray[np.int8]
BOOL = npt.NDArray[np.bool_]

HIT_NONE: Final = 0
HIT_SEGMENT: Final = 1
HIT_CIRCLE: Final = 2

DEFAULT_CHUNK = 8192
"""Rays per vectorised block: 8192 x 32 surfaces x 8 bytes = 2 MB per temporary array."""


# --------------------------------------------------------------------------- shapes


def as_segments(segments: npt.ArrayLike | None) -> F64:
    """``segments`` as a (m, 2, 2) float64 array (an empty (0, 2, 2) for None)."""
    if segments is None:
        return np.zeros((0, 2, 2), np.float64)
    s = np.asarray(segments, dtype=np.float64)
    if s.size == 0:
        return np.zeros((0, 2, 2), np.float64)
    if s.ndim == 2 and s.shape == (2, 2):
        s = s[None]
    if s.ndim != 3 or s.shape[1:] != (2, 2):
        raise ValueError(f"segments must have shape (m, 2, 2), got {s.shape}")
    return s


def as_circles(circles: npt.ArrayLike | None) -> F64:
    """``circles`` as a (k, 3) float64 array ``[cx, cy, r]`` (empty (0, 3) for None)."""
    if circles is None:
        return np.zeros((0, 3), np.float64)
    c = np.asarray(circles, dtype=np.float64)
    if c.size == 0:
        return np.zeros((0, 3), np.float64)
    if c.ndim == 1 and c.shape == (3,):
        c = c[None]
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"circles must have shape (k, 3), got {c.shape}")
    return c


def polygon_segments(vertices: npt.ArrayLike, closed: bool = True) -> F64:
    """Edges of a polyline ``vertices`` (v, 2) as segments (v, 2, 2) (v - 1 if not closed)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
    nxt = np.roll(v, -1, axis=0)
    seg = np.stack([v, nxt], axis=1)
    return seg if closed else seg[:-1]


def plate_segment(x_mm: float, y_mm: float, facing_deg: float, width_mm: float) -> F64:
    """The front face of a plate (2, 2): centred on ``(x, y)``, normal ``facing_deg``.

    The face runs along ``t = (-sin f, cos f)``, perpendicular to the facing direction;
    its endpoints are ``c +/- (w / 2) t``, in this order so that the segment's left normal
    (:func:`segment_normals`) is the facing direction.
    """
    f = np.radians(facing_deg)
    t = np.array([-np.sin(f), np.cos(f)])
    c = np.array([x_mm, y_mm], dtype=np.float64)
    return np.stack([c + 0.5 * width_mm * t, c - 0.5 * width_mm * t])


def segment_normals(segments: npt.ArrayLike) -> F64:
    """Unit left normals (m, 2) of segments: the direction 90 degrees CCW of p0 -> p1."""
    s = as_segments(segments)
    e = s[:, 1] - s[:, 0]
    n = np.stack([-e[:, 1], e[:, 0]], axis=1)
    length = np.hypot(n[:, 0], n[:, 1])
    return n / np.where(length > 0, length, 1.0)[:, None]


def unit_vectors(angles_rad: npt.ArrayLike) -> F64:
    """(n, 2) unit vectors of room bearings in radians."""
    a = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    return np.stack([np.cos(a), np.sin(a)], axis=1)


# --------------------------------------------------------------------------- ray casting


@dataclass(frozen=True)
class RayHits:
    """Nearest hit of each ray (n,).

    ``distance`` mm from the origin along the ray (``inf`` where nothing is hit);
    ``kind`` ``HIT_NONE`` / ``HIT_SEGMENT`` / ``HIT_CIRCLE``; ``index`` into the segments or
    the circles (-1 for no hit); ``incidence_rad`` angle between the ray and the surface
    normal at the hit, in [0, pi/2] (NaN for no hit); ``point`` (n, 2) room-frame hit point
    (NaN for no hit).
    """

    distance: F64
    kind: I8
    index: I64
    incidence_rad: F64
    point: F64

    @property
    def hit(self) -> BOOL:
        return np.asarray(self.kind != HIT_NONE, dtype=bool)

    @property
    def n(self) -> int:
        return int(self.distance.size)


def _cross(ax: F64, ay: F64, bx: F64, by: F64) -> F64:
    return ax * by - ay * bx


def _cast_segments(
    ox: F64, oy: F64, ux: F64, uy: F64, seg: F64, *, min_distance: float
) -> tuple[F64, I64, F64]:
    """Nearest segment per ray: (t (n,), index (n,), |cos incidence| (n,)).

    Ray ``o + t u`` meets segment ``p + s e`` where, with ``w = p - o`` and ``x`` the 2-D
    cross product, ``t = (w x e) / (u x e)`` and ``s = (w x u) / (u x e)``; a hit needs
    ``t > min_distance`` and ``0 <= s <= 1``. ``|cos inc| = |u x e| / |e|``.
    """
    px = seg[None, :, 0, 0]
    py = seg[None, :, 0, 1]
    ex = seg[None, :, 1, 0] - px
    ey = seg[None, :, 1, 1] - py
    wx = px - ox[:, None]
    wy = py - oy[:, None]
    uxc = ux[:, None]
    uyc = uy[:, None]
    denom = _cross(uxc, uyc, ex, ey)
    # Near-parallel rays give huge t and s; they fail the range checks below.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = _cross(wx, wy, ex, ey) / denom
        s = _cross(wx, wy, uxc, uyc) / denom
    ok = (denom != 0) & (t > min_distance) & (s >= 0.0) & (s <= 1.0)
    t = np.where(ok, t, np.inf)
    idx = np.argmin(t, axis=1)
    rows = np.arange(t.shape[0])
    best = t[rows, idx]
    e_len = np.hypot(ex[0, idx], ey[0, idx])
    cos_inc = np.abs(denom[rows, idx]) / np.where(e_len > 0, e_len, 1.0)
    return best, idx.astype(np.int64), np.minimum(cos_inc, 1.0)


def _cast_circles(
    ox: F64, oy: F64, ux: F64, uy: F64, circ: F64, *, min_distance: float
) -> tuple[F64, I64, F64]:
    """Nearest circle per ray: (t (n,), index (n,), |cos incidence| (n,)).

    ``|o + t u - c|^2 = r^2`` with ``m = o - c``, ``b = u . m``: ``t = -b -/+ sqrt(b^2 -
    (m . m - r^2))``; the smaller root beyond ``min_distance`` (the larger one when the
    origin is inside the circle). Normal at the hit ``(o + t u - c) / r``.
    """
    mx = ox[:, None] - circ[None, :, 0]
    my = oy[:, None] - circ[None, :, 1]
    r = circ[None, :, 2]
    b = ux[:, None] * mx + uy[:, None] * my
    cc = mx * mx + my * my - r * r
    disc = b * b - cc
    root = np.sqrt(np.maximum(disc, 0.0))
    t1 = -b - root
    t2 = -b + root
    t = np.where(t1 > min_distance, t1, np.where(t2 > min_distance, t2, np.inf))
    t = np.where(disc >= 0, t, np.inf)
    idx = np.argmin(t, axis=1)
    rows = np.arange(t.shape[0])
    best = t[rows, idx]
    finite = np.isfinite(best)
    tb = np.where(finite, best, 0.0)
    # u . n = (u . m + t) / r at the hit, since n = (m + t u) / r and |u| = 1
    rr = circ[idx, 2]
    cos_inc = np.abs((b[rows, idx] + tb) / np.where(rr > 0, rr, 1.0))
    return best, idx.astype(np.int64), np.minimum(cos_inc, 1.0)


def cast_rays(
    origins: npt.ArrayLike,
    directions_rad: npt.ArrayLike,
    segments: npt.ArrayLike | None = None,
    circles: npt.ArrayLike | None = None,
    *,
    min_distance: float = 1e-6,
    chunk: int = DEFAULT_CHUNK,
) -> RayHits:
    """Cast rays against segments and circles and keep the nearest hit of each ray.

    ``origins``: (n, 2) room frame, mm (a single (2,) origin is broadcast);
    ``directions_rad``: (n,) room bearings in radians (CCW from +x);
    ``segments``: (m, 2, 2); ``circles``: (k, 3) ``[cx, cy, r]``.
    Hits closer than ``min_distance`` mm are ignored (a ray does not hit the surface it
    starts on). Cost is O(n (m + k)) vectorised; ``chunk`` rays are processed at a time.
    """
    d = np.asarray(directions_rad, dtype=np.float64).reshape(-1)
    n = int(d.size)
    o = np.asarray(origins, dtype=np.float64)
    o = np.broadcast_to(o.reshape(-1, 2), (n, 2)) if o.size == 2 else o.reshape(-1, 2)
    if o.shape[0] != n:
        raise ValueError(f"{o.shape[0]} origins for {n} directions")
    seg = as_segments(segments)
    circ = as_circles(circles)

    distance = np.full(n, np.inf)
    kind = np.zeros(n, np.int8)
    index = np.full(n, -1, np.int64)
    cos_inc = np.full(n, np.nan)
    ux_all = np.cos(d)
    uy_all = np.sin(d)
    for a in range(0, n, max(1, chunk)):
        b = min(n, a + max(1, chunk))
        ox, oy = o[a:b, 0], o[a:b, 1]
        ux, uy = ux_all[a:b], uy_all[a:b]
        best = np.full(b - a, np.inf)
        if seg.shape[0]:
            ts, js, cs = _cast_segments(ox, oy, ux, uy, seg, min_distance=min_distance)
            better = ts < best
            best = np.where(better, ts, best)
            kind[a:b] = np.where(better, HIT_SEGMENT, kind[a:b])
            index[a:b] = np.where(better, js, index[a:b])
            cos_inc[a:b] = np.where(better, cs, cos_inc[a:b])
        if circ.shape[0]:
            tc, jc, cc = _cast_circles(ox, oy, ux, uy, circ, min_distance=min_distance)
            better = tc < best
            best = np.where(better, tc, best)
            kind[a:b] = np.where(better, HIT_CIRCLE, kind[a:b])
            index[a:b] = np.where(better, jc, index[a:b])
            cos_inc[a:b] = np.where(better, cc, cos_inc[a:b])
        distance[a:b] = best
    hit = kind != HIT_NONE
    incidence = np.where(hit, np.arccos(np.where(hit, cos_inc, 1.0)), np.nan)
    point = np.full((n, 2), np.nan)
    point[hit, 0] = o[hit, 0] + distance[hit] * ux_all[hit]
    point[hit, 1] = o[hit, 1] + distance[hit] * uy_all[hit]
    return RayHits(distance, kind, index, incidence, point)


# --------------------------------------------------------------------------- distances


def point_segment_distance(points: npt.ArrayLike, segments: npt.ArrayLike) -> F64:
    """Euclidean distance (n, m) mm from each point (n, 2) to each segment (m, 2, 2).

    Projection parameter ``s = clip(((q - p) . e) / (e . e), 0, 1)``, distance
    ``|p + s e - q|`` (zero-length segments degrade to the distance to their point).
    """
    q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    s = as_segments(segments)
    p = s[None, :, 0]
    e = s[None, :, 1] - s[None, :, 0]
    ee = np.sum(e * e, axis=2)
    rel = q[:, None, :] - p
    with np.errstate(divide="ignore", invalid="ignore"):
        par = np.where(ee > 0, np.sum(rel * e, axis=2) / ee, 0.0)
    par = np.clip(par, 0.0, 1.0)
    diff = rel - par[..., None] * e
    return np.asarray(np.hypot(diff[..., 0], diff[..., 1]), dtype=np.float64)


def point_circle_distance(points: npt.ArrayLike, circles: npt.ArrayLike) -> F64:
    """Distance (n, k) mm from each point (n, 2) to each circle's *boundary* (k, 3)."""
    q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    c = as_circles(circles)
    centre = np.hypot(q[:, None, 0] - c[None, :, 0], q[:, None, 1] - c[None, :, 1])
    return np.asarray(np.abs(centre - c[None, :, 2]), dtype=np.float64)


def distance_to_surfaces(
    points: npt.ArrayLike, segments: npt.ArrayLike | None, circles: npt.ArrayLike | None
) -> F64:
    """(n,) distance mm from each point to the nearest segment or circle boundary."""
    q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    best = np.full(q.shape[0], np.inf)
    seg = as_segments(segments)
    circ = as_circles(circles)
    if seg.shape[0]:
        best = np.minimum(best, point_segment_distance(q, seg).min(axis=1))
    if circ.shape[0]:
        best = np.minimum(best, point_circle_distance(q, circ).min(axis=1))
    return best


# --------------------------------------------------------------------------- frames


def mod360_deg(angle_deg: npt.ArrayLike) -> F64:
    """Angles in [0, 360) degrees. ``np.mod`` alone rounds a tiny negative angle (-1e-14)
    up to exactly 360.0."""
    a = np.mod(np.asarray(angle_deg, dtype=np.float64), 360.0)
    return np.asarray(np.where(a >= 360.0, 0.0, a), dtype=np.float64)


def wrap_deg(angle_deg: npt.ArrayLike) -> F64:
    """Angles wrapped into [-180, 180) degrees."""
    a = np.asarray(angle_deg, dtype=np.float64)
    return np.asarray(np.mod(a + 180.0, 360.0) - 180.0, dtype=np.float64)


def bearing_deg(from_xy: npt.ArrayLike, to_xy: npt.ArrayLike) -> F64:
    """Room bearing (deg, CCW from +x, in [0, 360)) from points to points; broadcasts (..., 2)."""
    a = np.asarray(from_xy, dtype=np.float64)
    b = np.asarray(to_xy, dtype=np.float64)
    d = b - a
    return np.asarray(np.mod(np.degrees(np.arctan2(d[..., 1], d[..., 0])), 360.0))


def sensor_to_room(
    x2_angle_deg: npt.ArrayLike,
    distance_mm: npt.ArrayLike,
    x_mm: npt.ArrayLike,
    y_mm: npt.ArrayLike,
    heading_deg: npt.ArrayLike,
) -> F64:
    """Room points (n, 2) of X2 returns; pose arrays broadcast against the samples.

    Room bearing ``b = heading - a`` (X2 angles are clockwise), point
    ``(x + d cos b, y + d sin b)``.
    """
    a = np.asarray(x2_angle_deg, dtype=np.float64)
    d = np.asarray(distance_mm, dtype=np.float64)
    b = np.radians(np.asarray(heading_deg, dtype=np.float64) - a)
    px = np.asarray(x_mm, dtype=np.float64) + d * np.cos(b)
    py = np.asarray(y_mm, dtype=np.float64) + d * np.sin(b)
    return np.stack(np.broadcast_arrays(px, py), axis=-1).reshape(-1, 2)


def room_to_sensor(
    points: npt.ArrayLike,
    x_mm: npt.ArrayLike,
    y_mm: npt.ArrayLike,
    heading_deg: npt.ArrayLike,
) -> tuple[F64, F64]:
    """Inverse of :func:`sensor_to_room`: ``(x2_angle_deg in [0, 360), distance_mm)``."""
    q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    dx = q[:, 0] - np.asarray(x_mm, dtype=np.float64)
    dy = q[:, 1] - np.asarray(y_mm, dtype=np.float64)
    b = np.degrees(np.arctan2(dy, dx))
    a = mod360_deg(np.asarray(heading_deg, dtype=np.float64) - b)
    return a, np.asarray(np.hypot(dx, dy), dtype=np.float64)


def sym2_eigenvalues(a: float, b: float, c: float) -> tuple[float, float]:
    """Eigenvalues ``(smaller, larger)`` of the symmetric 2x2 ``[[a, b], [b, c]]``, in closed
    form: ``tr / 2 -+ sqrt(((a - c) / 2)^2 + b^2)``."""
    half_tr = 0.5 * (a + c)
    rad = math.hypot(0.5 * (a - c), b)
    return half_tr - rad, half_tr + rad


def semi_major_mm(cov: F64) -> float:
    """1-sigma semi-major axis (mm) of a (2, 2) covariance (mm^2): the square root of its
    larger eigenvalue (:func:`sym2_eigenvalues`), 0 for a degenerate one."""
    big = sym2_eigenvalues(float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1]))[1]
    return math.sqrt(max(big, 0.0))


def heading_from_bearings(
    ref_xy: F64, xy: F64, ref_index: list[int], x2_angle_deg: list[float], fallback: float
) -> float:
    """Heading (deg, in [0, 360)) from the X2 angles ``a_i`` at which references
    ``ref_index`` (rows of ``ref_xy``, room frame mm) were seen from ``xy``: each gives
    ``psi_i = a_i + beta_i`` (``beta_i`` the room bearing of the reference), averaged on the
    circle; ``fallback`` when there is none."""
    if not ref_index:
        return fallback
    vals = []
    for i, a in zip(ref_index, x2_angle_deg, strict=True):
        d = ref_xy[i] - xy
        vals.append(math.radians(a) + math.atan2(d[1], d[0]))
    return math.degrees(math.atan2(np.mean(np.sin(vals)), np.mean(np.cos(vals)))) % 360.0
