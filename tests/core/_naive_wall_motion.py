"""The numpy implementation of ``lidar_ips.core.wall_motion.wall_velocity`` of 0.4.2, kept as
the oracle the compiled kernel is compared against (tests/core/test_wall_motion.py): the
same model (the package module's docstring), written with whole-array numpy operations and
LAPACK's solve and inverse; obviously the equations, not fast.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from lidar_ips.core.wall_motion import _WEAK_PRIOR, WallMotionConfig, WallVelocity

F64 = npt.NDArray[np.float64]


def _design(col: npt.NDArray[np.intp], nw: int, c: F64, X: F64, w: F64) -> F64:
    """The design matrix ``[onehot | onehot * c | X]`` of ``y = b[wall] + beta[wall] c +
    X x``: each wall's offset ``b`` and range bias ``beta`` (a range bias moves a return off
    its wall's line by ``beta n . u``; ``c`` (m,) is each return's ``n . u``), then the
    velocity, heading and rate errors (``X`` (m, 4)). Solving the joint system gives exactly
    what eliminating the walls' columns first would (Frisch-Waugh-Lovell), in a few numpy
    calls whatever the number of walls. A wall seen at one incidence only (``c`` constant
    under the weights ``w``) cannot separate its bias from its offset: it gets no bias
    column (its bias is taken as 0)."""
    m = col.shape[0]
    s0 = np.bincount(col, w, minlength=nw)
    wc = w * c
    s1 = np.bincount(col, wc, minlength=nw)
    s2 = np.bincount(col, wc * c, minlength=nw)
    biased = s0 * s2 - s1 * s1 > 1e-9 * s0 * s2
    nb = int(biased.sum())
    A = np.zeros((m, nw + nb + 4))
    rows = np.arange(m)
    A[rows, col] = 1.0
    if nb == nw:
        A[rows, nw + col] = c
    elif nb:
        bcol = np.cumsum(biased) - 1  # bias column of each biased wall
        mine = biased[col]
        A[rows[mine], nw + bcol[col[mine]]] = c[mine]
    A[:, nw + nb :] = X
    return A


def _group_medians(values: F64, group: npt.NDArray[np.intp], groups: npt.ArrayLike, n: int) -> F64:
    """(n,) the (upper) median of ``values`` over each group listed in ``groups`` (0 for the
    others), by partition (np.median's own overhead is 10x)."""
    out = np.zeros(n)
    for j in np.asarray(groups, dtype=np.intp).tolist():
        mine = values[group == j]
        out[j] = float(np.partition(mine, mine.size // 2)[mine.size // 2])
    return out


def _huber(z: F64, w0: F64) -> F64:
    """IRLS weights: Huber at 2 robust sigma (the median absolute z, at least 1), zero
    beyond 5."""
    az = np.abs(z)
    half = az.size // 2  # the median by partition (np.median's own overhead is 10x)
    za = az / max(1.4826 * float(np.partition(az, half)[half]), 1.0)
    return w0 * np.where(za <= 2.0, 1.0, np.where(za <= 5.0, 2.0 / np.maximum(za, 1e-12), 0.0))


def naive_wall_velocity(
    t_s: F64,
    angle_deg: F64,
    distance_mm: F64,
    *,
    t0: float,
    xy0: F64,
    v0: F64,
    heading_deg: float,
    omega_deg_s: float,
    walls: F64,
    target_xy: F64,
    target_half_mm: F64,
    position_sigma_mm: float = 0.0,
    config: WallMotionConfig | None = None,
) -> WallVelocity | None:
    """Fit one revolution's wall returns (see the module docstring); None when the walls
    seen cannot determine the velocity. ``walls`` (e, 2, 2) segments; ``target_xy`` (n, 2)
    and ``target_half_mm`` (n,) the targets' centres and half-widths (radii);
    ``position_sigma_mm`` the prediction's position uncertainty, which widens the gate by
    3 sigma (a track 100 mm off must still find its walls' returns)."""
    cfg = config if config is not None else WallMotionConfig()
    if walls.shape[0] < 2 or abs(omega_deg_s) > cfg.max_rate_deg_s:
        return None
    ok = distance_mm > 0
    t, a, d = t_s[ok], angle_deg[ok], distance_mm[ok]
    if t.size < 2 * cfg.min_returns_per_wall:
        return None
    dt = t - t0
    phi = np.radians(heading_deg + omega_deg_s * dt - a)
    ux, uy = np.cos(phi), np.sin(phi)
    px = xy0[0] + v0[0] * dt + d * ux
    py = xy0[1] + v0[1] * dt + d * uy
    p0 = walls[:, 0]
    seg = walls[:, 1] - p0
    length = np.hypot(seg[:, 0], seg[:, 1])
    tx, ty = seg[:, 0] / length, seg[:, 1] / length
    nx, ny = -ty, tx
    c = nx * p0[:, 0] + ny * p0[:, 1]
    e = px[:, None] * nx + py[:, None] * ny - c  # (n, e) signed distance to each line
    s = (px[:, None] - p0[:, 0]) * tx + (py[:, None] - p0[:, 1]) * ty
    inside = (s > cfg.end_margin_mm) & (s < length - cfg.end_margin_mm)
    ae = np.where(inside, np.abs(e), np.inf)
    k_of = np.argmin(ae, axis=1)  # the nearest wall line of each return
    rows = np.arange(t.size)
    e_k = e[rows, k_of]
    keep = ae[rows, k_of] < cfg.search_mm  # (inf off every wall's extent)
    if target_xy.shape[0]:
        gap = np.hypot(px[:, None] - target_xy[:, 0], py[:, None] - target_xy[:, 1])
        keep &= np.all(gap > target_half_mm + cfg.target_clearance_mm, axis=1)
    # Each wall's returns are gated around their median distance from its line, not around
    # the line: a prediction off by decimetres (a track left behind by a start) moves a
    # wall's returns by its error along the normal, which the wall's free offset absorbs, so
    # the walls still measure the velocity that brings the track back.
    wide = np.flatnonzero(keep)
    kw = k_of[wide]
    counted = np.bincount(kw, minlength=walls.shape[0]) >= cfg.min_returns_per_wall
    centre = _group_medians(e_k[wide], kw, np.flatnonzero(counted), walls.shape[0])
    keep &= np.abs(e_k - centre[k_of]) < cfg.gate_mm + 3.0 * max(position_sigma_mm, 0.0)
    idx = np.flatnonzero(keep)
    k = k_of[idx]
    enough = np.bincount(k, minlength=walls.shape[0]) >= cfg.min_returns_per_wall
    seen = np.flatnonzero(enough)
    # Two walls at a useful angle, or one velocity component is not observed.
    if seen.size < 2:
        return None
    sx, sy = nx[seen], ny[seen]
    cross = np.abs(sx[:, None] * sy[None, :] - sy[:, None] * sx[None, :])
    if float(cross.max()) < math.sin(math.radians(cfg.min_wall_angle_deg)):
        return None
    sel = enough[k]
    idx, k = idx[sel], k[sel]
    col = np.searchsorted(seen, k)  # wall column of each return
    nw = seen.size
    dti = dt[idx]
    nkx, nky = nx[k], ny[k]
    uxi, uyi = ux[idx], uy[idx]
    g = d[idx] * (nky * uxi - nkx * uyi)  # n . (-sin, cos) * d
    y = e[idx, k]
    X = np.empty((y.shape[0], 4))
    np.multiply(dti, nkx, out=X[:, 0])
    np.multiply(dti, nky, out=X[:, 1])
    X[:, 2] = g
    np.multiply(g, dti, out=X[:, 3])
    cinc = nkx * uxi + nky * uyi  # n . u: the range bias's lever
    dm = d[idx] * 1e-3
    sig = np.sqrt(cfg.noise_sigma0_mm**2 + (cfg.noise_k_mm_per_m2 * dm * dm) ** 2)
    w0 = 1.0 / (sig * sig)
    # Robust weights from fits with a loose rate prior (a turn must not look like clutter),
    # then the rate test: is the prediction's rate off (a turn starting or stopping)? Only
    # then is the rate taken from the walls; otherwise its tight prior keeps the velocity
    # precise (the rate and the velocity are strongly correlated in one sweep).
    # Unknowns: the walls' offsets and biases, the velocity, heading and rate errors. Priors
    # (information, 1 / unit^2): a vanishing one on each wall's offset and bias (only keeps
    # a wall whose returns all lost their weight from making the system singular), none on
    # the velocity and heading errors, and the rate's, loose or tight.
    A = _design(col, nw, cinc, X, w0)
    npar = A.shape[1]
    prior = np.full(npar, _WEAK_PRIOR)
    prior[-4:] = 0.0
    i_rate = npar - 1
    prior[i_rate] = 1.0 / math.radians(cfg.turn_omega_sigma_deg_s) ** 2
    tight = 1.0 / math.radians(cfg.omega_sigma_deg_s) ** 2
    # Starting weights: each return against its own wall's median distance (the prediction's
    # errors move a wall's returns by tens of mm at most across one sweep, clutter in front
    # of it by its depth), so the first fit is not pulled by a cabinet against a wall.
    med = _group_medians(y, col, range(nw), nw)
    w = _huber((y - med[col]) / sig, w0)
    diag = np.arange(npar)
    for it in range(cfg.irls_iterations):
        Aw = A * w[:, None]
        N = Aw.T @ A  # N = A' W A
        b = Aw.T @ y
        N[diag, diag] += prior
        try:
            if it < cfg.irls_iterations - 1:
                sol = np.linalg.solve(N, b)
                w = _huber((y - A @ sol) / sig, w0)
            else:
                cov_all = np.linalg.inv(N)
                sol = cov_all @ b
        except np.linalg.LinAlgError:
            return None
    used = w > 0
    n_used = int(used.sum())
    if n_used <= npar:
        return None

    def variance_factor(res: F64) -> float:
        return max(float(w @ (res * res)) / float(n_used - npar), 1.0)

    r = y - A @ sol
    vf = variance_factor(r)
    sd_rate = math.sqrt(max(float(cov_all[i_rate, i_rate]) * vf, 0.0))
    x = sol[-4:]
    if abs(math.degrees(float(x[2]))) > cfg.max_heading_error_deg:
        return None  # too far for the linearised heading (and the walls' assignment)
    if abs(float(x[3])) <= cfg.rate_test_sigmas * sd_rate:
        # The prediction's rate is right within the walls' resolution: its tight prior
        # (otherwise, a turn starting or stopping, the rate from the walls is kept).
        N[i_rate, i_rate] += tight - prior[i_rate]
        try:
            cov_all = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        sol = cov_all @ b
        x = sol[-4:]
        r = y - A @ sol
        vf = variance_factor(r)
    s = vf * cfg.cov_scale
    cxx, cxy, cyy = (float(v) * s for v in (cov_all[-4, -4], cov_all[-4, -3], cov_all[-3, -3]))
    var_psi = float(cov_all[-2, -2]) * s
    if not (math.isfinite(cxx) and math.isfinite(cxy) and math.isfinite(cyy)):
        return None
    if cxx * cyy - cxy * cxy <= 0.0:
        return None
    cov = np.array([[cxx, cxy], [cxy, cyy]])
    res = r[used]
    t_c = float(w @ t[idx]) / float(w.sum())
    dt_c = t_c - t0
    heading_c = heading_deg + omega_deg_s * dt_c - math.degrees(float(x[2] + x[3] * dt_c))
    return WallVelocity(
        t_s=t_c,
        velocity_mm_s=np.array([v0[0] - x[0], v0[1] - x[1]]),
        cov=cov,
        heading_error_deg=math.degrees(float(x[2])),
        heading_deg=heading_c % 360.0,
        heading_sigma_deg=math.degrees(math.sqrt(max(var_psi, 0.0))),
        n_returns=n_used,
        n_walls=int(np.count_nonzero(np.bincount(col[used], minlength=nw))),
        rms_mm=math.sqrt(float(res @ res) / res.size),
    )
