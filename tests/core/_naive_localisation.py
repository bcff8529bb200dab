"""0.4.2's numpy nearest-wall query and point-to-wall Gauss-Newton: the oracles of the
localisation kernels (tests/core/test_localisation.py)."""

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
