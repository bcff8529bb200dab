"""Oracles of lidar_ips.core.site's polygon functions.

:func:`polygon_defects`: every edge pair tested, plain loops, obviously correct, O(n**2):
the sweep must agree with it on whether a polygon is simple, and the pair it names must be
one this finds. :func:`naive_distance_outside_polygon`: the whole-array numpy version of
0.4.2 that the compiled kernel ``site._distance_outside`` replaced.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

Point = tuple[float, float]


def _orient(a: Point, b: Point, c: Point) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_box(a: Point, b: Point, c: Point) -> bool:
    return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])


def _meet(a: Point, b: Point, c: Point, d: Point) -> bool:
    o1, o2, o3, o4 = _orient(a, b, c), _orient(a, b, d), _orient(c, d, a), _orient(c, d, b)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return True
    return (
        (o1 == 0 and _on_box(a, b, c))
        or (o2 == 0 and _on_box(a, b, d))
        or (o3 == 0 and _on_box(c, d, a))
        or (o4 == 0 and _on_box(c, d, b))
    )


def meeting_pairs(pts: Sequence[Point]) -> set[tuple[int, int]]:
    """Every pair (i < j) of non-adjacent edges that cross or touch."""
    n = len(pts)
    out: set[tuple[int, int]] = set()
    for i in range(n):
        for j in range(i + 1, n):
            if j - i in (1, n - 1):
                continue
            if _meet(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n]):
                out.add((i, j))
    return out


def overlapping_adjacent(pts: Sequence[Point]) -> bool:
    """Some edge turns straight back over the previous one."""
    n = len(pts)
    for i in range(n):
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
        dot = (a[0] - b[0]) * (c[0] - b[0]) + (a[1] - b[1]) * (c[1] - b[1])
        if _orient(a, b, c) == 0 and dot > 0:
            return True
    return False


def naive_distance_outside_polygon(points: npt.ArrayLike, vertices: npt.ArrayLike) -> F64:
    """(m,) float64 distance of each point outside a simple polygon; 0 inside or on it.

    ``points``: (m, 2) or (2,), ``vertices``: (n, 2) simple polygon (see
    :func:`polygon_defects`), same unit (mm in the room frame). Inside is decided by the
    even-odd rule (a horizontal ray crossing count, e.g. O'Rourke, *Computational Geometry
    in C*, 7.4); outside points get their Euclidean distance to the nearest edge, points
    on the boundary get 0 (within rounding), whatever the crossing test says about them.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
    # Blocks of points x edges bounded (a few temporaries of ~1M float64 each).
    chunk = max(1, (1 << 20) // max(v.shape[0], 1))
    if p.shape[0] > chunk:
        return np.concatenate(
            [
                naive_distance_outside_polygon(p[s : s + chunk], v)
                for s in range(0, p.shape[0], chunk)
            ]
        )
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
