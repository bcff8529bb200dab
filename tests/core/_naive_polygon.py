"""The oracle for :func:`lidar_ips.core.site.polygon_defects`: every edge pair tested.

Plain loops, obviously correct, O(n**2): the sweep must agree with it on whether a polygon
is simple, and the pair it names must be one this finds.
"""

from __future__ import annotations

from collections.abc import Sequence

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
