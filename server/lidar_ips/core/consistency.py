"""The tracking revolution's consistency checks: which one range, or one bearing, not to fuse.

A revolution's observations are checked against each other and the track's prediction before
the tracker fuses them: one wrong surface (a person's leg, a door frame picked for a plate)
gives a range or bearing the others and the prior cannot explain. Both checks are
leave-one-out least squares over a 2-parameter correction with a Gaussian prior (Kay 1993,
ch. 8): for each observation, the fix from the prior and the others predicts it, and ``z_i``
is its normalised residual. The engine drops the worst when ``z`` exceeds its threshold.

The engine calls :func:`range_outlier` and :func:`bearing_outlier` once per tracking
revolution; they linearise at the tracker's prediction and hand plain arrays to two kernels
(:func:`range_scores`, :func:`bearing_scores`): a revolution has 3-6 observations, where
numpy's per-call cost dominated (the two checks took about 230 us a revolution as numpy; the
kernels a few us).

Frames and units: room frame, mm, s; X2 angles and headings in radians inside the kernels.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.tracking import MODEL_NAMES, Tracker

F64 = npt.NDArray[np.float64]

WALKING = MODEL_NAMES.index("walking")
"""The tracker model whose prediction is the range check's prior (measured best: the
mixture and the manoeuvring model were worse, docs/accuracy.md)."""


def range_outlier(
    tracker: Tracker,
    obs: Sequence[RangeObservation],
    ref_xy: F64,
    correct: Callable[[RangeObservation, F64], float] | None,
    *,
    map_var: float,
    prior_scale: float,
    z_max: float,
) -> int | None:
    """Index in ``obs`` of the one range to drop, or None (all consistent).

    Linearised at the walking model's prediction (its covariance scaled by ``prior_scale``^2)
    at the mean observation time, each range de-skewed by the predicted velocity; leave-one-out
    scores :func:`range_scores`, the worst dropped above ``z_max``. With three ranges and the
    prior there are three redundant equations, so one wrong surface is singled out even when
    the prior is loose. ``ref_xy`` (n_refs, 2) mm; ``correct`` the calibrated range model
    (observation, de-skewed position -> range to the reference point, mm), None: the measured
    range; ``map_var`` the map's variance (mm^2).
    """
    n = len(obs)
    if n < 3:
        return None
    t0 = max(sum(o.t_s for o in obs) / n, tracker.time_s)
    # The walking model: the stationary one dominates the mixture until a start is seen.
    m4, p4 = tracker.predict_model(t0, WALKING)
    x0, y0, vx, vy = m4.tolist()
    (v11, v12), (_, v22) = p4[2:, 2:].tolist()
    (p11, p12), (_, p22) = p4[:2, :2].tolist()
    refs = ref_xy.tolist()
    # One array of the observations' columns (each row contiguous, as the kernel takes it).
    cols = np.array(
        [
            [o.t_s for o in obs],
            [refs[o.ref_index][0] for o in obs],
            [refs[o.ref_index][1] for o in obs],
            [o.sigma_mm for o in obs],
        ]
    )
    dt = cols[0] - t0
    px = x0 + dt * vx  # the same IEEE operations, element by element, as scalars
    py = y0 + dt * vy
    if correct is None:
        rng = np.array([o.range_mm for o in obs])
    else:
        rng = np.array([correct(o, np.array([px[k], py[k]])) for k, o in enumerate(obs)])
    k2 = prior_scale**2
    z = range_scores(
        dt, px - cols[1], py - cols[2], rng, cols[3], map_var, v11, v12, v22,
        p11 * k2, p12 * k2, p22 * k2,
    )  # fmt: skip
    if z.size == 0:
        return None
    worst = int(np.argmax(z))
    return worst if z[worst] > z_max else None


def bearing_outlier(
    tracker: Tracker,
    obs: Sequence[RangeObservation],
    ref_xy: F64,
    *,
    sigma_max_deg: float,
    sigma_scale: float,
    z_max: float,
) -> int | None:
    """Index in ``obs`` of the one bearing not to fuse, or None (all consistent).

    Each bearing precise enough (``sigma_angle_deg <= sigma_max_deg``) measures the heading
    at its time; the revolution's bearings share one error of the heading and of its rate,
    with the tracker's covariance of them as the prior; leave-one-out scores
    :func:`bearing_scores` (each bearing's sigma times ``sigma_scale``), the worst not fused
    above ``z_max``. A single bearing off by a degree (a plate of two returns picked beside
    its edge under a prior lagging in a start) otherwise went into the heading filter's
    turning model as a turn: traced on harness seed 144, the heading then swung by 2 deg and
    the track lost a reference for two revolutions, 124 mm off. A real turn moves every
    bearing alike."""
    cand = [k for k, o in enumerate(obs) if o.sigma_angle_deg <= sigma_max_deg]
    if len(cand) < 2:
        return None
    t0 = max(sum(obs[k].t_s for k in cand) / len(cand), tracker.time_s)
    hm = tracker.heading_moments(t0)
    if hm is None:
        return None
    psi0, omega, ppp, ppw, pww = hm
    e = tracker.predict(t0)
    ex, ey = e.xy.tolist()
    evx, evy = e.velocity_mm_s.tolist()
    (c11, c12), (_, c22) = e.cov.tolist()
    refs = ref_xy.tolist()
    sel = [obs[k] for k in cand]
    cols = np.array(
        [
            [o.t_s for o in sel],
            [refs[o.ref_index][0] for o in sel],
            [refs[o.ref_index][1] for o in sel],
            [o.x2_angle_deg for o in sel],
            [o.sigma_angle_deg * sigma_scale for o in sel],
        ]
    )
    dt = cols[0] - t0
    z = bearing_scores(
        dt, cols[1] - ex - evx * dt, cols[2] - ey - evy * dt, np.radians(cols[3]),
        np.radians(cols[4]), c11, c12, c22, psi0, omega, ppp, ppw, pww,
    )  # fmt: skip
    if z.size == 0:
        return None
    worst = int(np.argmax(z))
    return cand[worst] if z[worst] > z_max else None


@kernel
def range_scores(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    dt: F64,
    dx: F64,
    dy: F64,
    range_mm: F64,
    sigma_mm: F64,
    map_var: float,
    v11: float,
    v12: float,
    v22: float,
    p11: float,
    p12: float,
    p22: float,
) -> F64:
    """Leave-one-out scores ``z_i`` of a revolution's ranges (empty when degenerate).

    Linearised at the walking model's prediction ``x0`` at the mean observation time ``t0``,
    each range de-skewed by the predicted velocity ``v``: ``dt`` (n,) s from ``t0``; ``dx,
    dy`` (n,) from its reference to ``x0 + v dt_i`` (mm); ``range_mm`` (n,) the corrected
    range, ``sigma_mm`` its extraction noise; ``map_var`` the map's variance (the survey's
    error when uncalibrated, mm^2); ``v11, v12, v22`` the velocity covariance ``V``
    ((mm/s)^2), ``p11, p12, p22`` the (scaled) prior covariance ``P0`` of the position
    (mm^2). With ``h_i = max(|d_i|, 1)``, ``H_i = d_i / h_i``, ``nu_i = r_i - h_i``, noise
    ``R_i = sigma_i^2 + map + dt_i^2 H_i V H_i'``: ``A_i = P0^-1 + sum_{j != i} H_j' H_j /
    R_j``, ``dx_i = A_i^-1 sum_{j != i} H_j' nu_j / R_j``, ``z_i = |nu_i - H_i dx_i| /
    sqrt(R_i + H_i A_i^-1 H_i')``: the chi-square drop from removing range ``i``.
    """
    n = dt.size
    qdet = p11 * p22 - p12 * p12
    if not qdet > 0.0:
        return np.empty(0)
    a11 = p22 / qdet
    a12 = -p12 / qdet
    a22 = p11 / qdet
    b1 = 0.0
    b2 = 0.0
    hx = np.empty(n)
    hy = np.empty(n)
    nu = np.empty(n)
    r_var = np.empty(n)
    for i in range(n):
        h = max(math.hypot(dx[i], dy[i]), 1.0)
        ux = dx[i] / h
        uy = dy[i] / h
        hx[i] = ux
        hy[i] = uy
        nu[i] = range_mm[i] - h
        hvh = ux * (v11 * ux + v12 * uy) + uy * (v12 * ux + v22 * uy)
        r_var[i] = sigma_mm[i] * sigma_mm[i] + map_var + dt[i] * dt[i] * hvh
        wx = ux / r_var[i]
        wy = uy / r_var[i]
        a11 += ux * wx
        a12 += ux * wy
        a22 += uy * wy
        b1 += wx * nu[i]
        b2 += wy * nu[i]
    z = np.empty(n)
    for i in range(n):
        ux = hx[i]
        uy = hy[i]
        wx = ux / r_var[i]
        wy = uy / r_var[i]
        c11 = a11 - ux * wx
        c12 = a12 - ux * wy
        c22 = a22 - uy * wy
        det = c11 * c22 - c12 * c12
        if not det > 0.0:
            return np.empty(0)
        e1 = b1 - wx * nu[i]
        e2 = b2 - wy * nu[i]
        ddx = (c22 * e1 - c12 * e2) / det
        ddy = (c11 * e2 - c12 * e1) / det
        res = nu[i] - (ux * ddx + uy * ddy)
        var = r_var[i] + (c22 * ux * ux - 2.0 * c12 * ux * uy + c11 * uy * uy) / det
        z[i] = abs(res) / math.sqrt(var)
    return z


@kernel
def bearing_scores(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    dt: F64,
    dx: F64,
    dy: F64,
    angle_rad: F64,
    sigma_rad: F64,
    cxx: float,
    cxy: float,
    cyy: float,
    psi0: float,
    omega: float,
    ppp: float,
    ppw: float,
    pww: float,
) -> F64:
    """Leave-one-out scores ``z_i`` of a revolution's bearings (empty when degenerate).

    ``dx, dy`` (n,): from the predicted position at each bearing's time ``t0 + dt_i`` (s) to
    its reference (mm); ``angle_rad`` the X2 angle measured; ``sigma_rad`` its 1-sigma (scaled
    by the caller); ``cxx, cxy, cyy`` the predicted position's covariance (mm^2, its consider
    noise ``g_i P g_i'``); ``psi0, omega`` the predicted heading at ``t0`` (rad) and its rate
    (rad/s), ``ppp, ppw, pww`` their covariance. Innovation ``nu_i = a_i + beta_i - psi0 -
    omega dt_i`` (``beta_i = atan2(dy, dx)``), wrapped to (-pi, pi]; ``h_i = (1, dt_i)``;
    ``A_i = P^-1 + sum_{j != i} h_j' h_j / s_j``, ``z_i = |nu_i - h_i x_i| / sqrt(s_i + h_i
    A_i^-1 h_i')``.
    """
    n = dt.size
    det = ppp * pww - ppw * ppw
    if not det > 0.0:
        return np.empty(0)
    i11 = pww / det
    i12 = -ppw / det
    i22 = ppp / det
    b1 = 0.0
    b2 = 0.0
    nus = np.empty(n)
    ws = np.empty(n)
    for k in range(n):
        d2 = max(dx[k] * dx[k] + dy[k] * dy[k], 1.0)
        gx = dy[k] / d2
        gy = -dx[k] / d2
        s = sigma_rad[k]
        w = 1.0 / (s * s + gx * gx * cxx + 2.0 * gx * gy * cxy + gy * gy * cyy)
        raw = angle_rad[k] + math.atan2(dy[k], dx[k]) - psi0 - omega * dt[k]
        nu = raw - math.tau * round(raw / math.tau)  # math.remainder(raw, tau)
        nus[k] = nu
        ws[k] = w
        i11 += w
        i12 += w * dt[k]
        i22 += w * dt[k] * dt[k]
        b1 += w * nu
        b2 += w * dt[k] * nu
    z = np.empty(n)
    for j in range(n):
        nu = nus[j]
        w = ws[j]
        t = dt[j]
        a11 = i11 - w
        a12 = i12 - w * t
        a22 = i22 - w * t * t
        da = a11 * a22 - a12 * a12
        if not da > 0.0:
            return np.empty(0)
        c1 = b1 - w * nu
        c2 = b2 - w * t * nu
        x1 = (a22 * c1 - a12 * c2) / da
        x2 = (a11 * c2 - a12 * c1) / da
        var = 1.0 / w + (a22 - 2.0 * a12 * t + a11 * t * t) / da
        z[j] = abs(nu - x1 - t * x2) / math.sqrt(var)
    return z


@warmup_case
def _warm() -> None:
    """Three observations around (2000, 2000) mm: every kernel of the module runs."""
    dt = np.array([-0.05, 0.0, 0.05])
    dx = np.array([2000.0, -1500.0, 100.0])
    dy = np.array([100.0, 1800.0, -2000.0])
    ranges = np.hypot(dx, dy) + np.array([1.0, -2.0, 0.5])
    range_scores(dt, dx, dy, ranges, np.full(3, 2.0), 900.0, 100.0, 0.0, 100.0, 400.0, 10.0, 400.0)
    bearing_scores(
        dt, dx, dy, np.array([0.1, 2.0, 4.0]), np.full(3, 0.003), 400.0, 10.0, 400.0,
        0.2, 0.0, 1e-4, 0.0, 1e-3,
    )  # fmt: skip
