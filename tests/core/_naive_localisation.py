"""0.4.2's numpy nearest-wall query, point-to-wall Gauss-Newton and coarse score map: the
oracles of the localisation kernels (tests/core/test_localisation.py)."""

from __future__ import annotations

import math

import numpy as np

from lidar_ips.core.localisation import _INDEX_CELL_MM, _WallIndex

F = np.ndarray


def naive_nearest(index: _WallIndex, points: F) -> tuple[F, F, F]:
    nx, ny = index.shape
    i = np.floor((points[:, 0] - index.origin[0]) / _INDEX_CELL_MM)
    j = np.floor((points[:, 1] - index.origin[1]) / _INDEX_CELL_MM)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    c = np.where(inside, i * ny + j, nx * ny).astype(np.intp)
    cand = index.table[c]
    rel = points[:, None, :] - index.a[cand]
    ec = index.e[cand]
    t = np.clip(np.einsum("mkj,mkj->mk", rel, ec) / index.ee[cand], 0.0, 1.0)
    diff = rel - t[..., None] * ec
    d2 = np.einsum("mkj,mkj->mk", diff, diff)
    k = np.argmin(d2, axis=1)
    rows = np.arange(points.shape[0])
    return np.sqrt(d2[rows, k]), diff[rows, k], cand[rows, k]


def naive_refine(  # noqa: PLR0917 - the kernel's arguments
    index: _WallIndex, q: F, x: float, y: float, th: float, taus: list[float], sw: float
) -> tuple[float, float, float, F]:
    """(x, y, heading rad, H) after the Gauss-Newton iterations."""
    e, ee = index.e, index.ee
    H = np.eye(3)
    for it in range(14):
        tau = taus[min(it, len(taus) - 1)]
        c, s = math.cos(th), math.sin(th)
        rx = c * q[:, 0] - s * q[:, 1]
        ry = s * q[:, 0] + c * q[:, 1]
        r, vec, j = naive_nearest(index, np.stack([x + rx, y + ry], axis=1))
        ej = e[j]
        nrm = np.stack([-ej[:, 1], ej[:, 0]], axis=1) / np.sqrt(ee[j])[:, None]
        nrm *= np.sign(np.einsum("ij,ij->i", nrm, vec) + 1e-300)[:, None]
        g = np.where((r > 1e-9)[:, None], vec / np.maximum(r, 1e-12)[:, None], nrm)
        J = np.stack([g[:, 0], g[:, 1], (-ry * g[:, 0] + rx * g[:, 1])], axis=1)
        w = np.where(r > tau, 0.0, np.minimum(1.0, 1.5 * sw / np.maximum(r, 1e-9)))
        Jw = J * w[:, None]
        H = Jw.T @ J + np.diag([1e-9, 1e-9, 1e-3])
        step = -np.linalg.solve(H, Jw.T @ r)
        x, y, th = x + float(step[0]), y + float(step[1]), th + float(step[2])
        if it >= len(taus) and abs(step[0]) < 0.05 and abs(step[1]) < 0.05 and abs(step[2]) < 1e-6:
            break
    return x, y, th, H


def naive_scores(  # noqa: PLR0917 - the kernel's arguments
    q: F, headings: F, C: F, cell: float, i0: int, j0: int, step: int, ni: int, nj: int
) -> F:
    """0.4.2's score map of the coarse search: (h, ni, nj) float32, one strided slice of the
    field ``C`` added per return (1.0 where the slice leaves the field), then / m."""
    nx, ny = C.shape
    scores = np.empty((headings.size, ni, nj), dtype=np.float32)
    i_stop = i0 + step * (ni - 1) + 1
    j_stop = j0 + step * (nj - 1) + 1
    for hk, hdg in enumerate(headings.tolist()):
        c, s = math.cos(math.radians(hdg)), math.sin(math.radians(hdg))
        dx = np.rint((c * q[:, 0] - s * q[:, 1]) / cell).astype(np.intp).tolist()
        dy = np.rint((s * q[:, 0] + c * q[:, 1]) / cell).astype(np.intp).tolist()
        acc = np.zeros((ni, nj), dtype=np.float32)
        for a, b in zip(dx, dy, strict=True):
            if i0 + a >= 0 and i_stop + a <= nx and j0 + b >= 0 and j_stop + b <= ny:
                acc += C[i0 + a : i_stop + a : step, j0 + b : j_stop + b : step]
            else:
                acc += 1.0
        scores[hk] = acc / q.shape[0]
    return scores


def naive_field(walls: F, pad: float, cell: float, tau: float) -> F:
    """0.4.2's likelihood field: ``min(d^2 / tau^2, 1)`` (float32) on the grid covering the
    walls plus ``pad`` (rounded up to whole metres), one numpy block per wall piece."""
    pad = 1000.0 * math.ceil(pad / 1000.0)
    lo = walls.reshape(-1, 2).min(axis=0) - pad
    hi = walls.reshape(-1, 2).max(axis=0) + pad
    nx = math.ceil((hi[0] - lo[0]) / cell) + 1
    ny = math.ceil((hi[1] - lo[1]) / cell) + 1
    d2 = np.full((nx, ny), tau * tau)
    for (x0, y0), (x1, y1) in walls.tolist():
        n_pieces = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / (2.0 * tau)))
        for k in range(n_pieces):
            ax, ay = x0 + (x1 - x0) * k / n_pieces, y0 + (y1 - y0) * k / n_pieces
            bx, by = x0 + (x1 - x0) * (k + 1) / n_pieces, y0 + (y1 - y0) * (k + 1) / n_pieces
            i0 = max(0, math.floor((min(ax, bx) - tau - lo[0]) / cell))
            i1 = min(nx, math.ceil((max(ax, bx) + tau - lo[0]) / cell) + 1)
            j0 = max(0, math.floor((min(ay, by) - tau - lo[1]) / cell))
            j1 = min(ny, math.ceil((max(ay, by) + tau - lo[1]) / cell) + 1)
            gx = (lo[0] + cell * np.arange(i0, i1))[:, None]
            gy = (lo[1] + cell * np.arange(j0, j1))[None, :]
            ex, ey = bx - ax, by - ay
            ee = max(ex * ex + ey * ey, 1e-12)
            t = np.clip(((gx - ax) * ex + (gy - ay) * ey) / ee, 0.0, 1.0)
            dx, dy = gx - ax - t * ex, gy - ay - t * ey
            np.minimum(d2[i0:i1, j0:j1], dx * dx + dy * dy, out=d2[i0:i1, j0:j1])
    return np.minimum(d2 / (tau * tau), 1.0).astype(np.float32)
