"""Wall motion: the node's velocity from how its range to the walls changes during a sweep.

At 1.4 m/s a node moves 23 cm during one revolution of the X2, and every return carries its
own sample time. The references give one range each per revolution, so a tracker sees the
velocity only through successive fixes: at the start of a walk its velocity lags the truth by
hundreds of mm/s for a revolution or more (accuracy.md section 3; docs/accuracy.md). The
outline walls give hundreds of returns per revolution, each at its own time: how their
distance from the node changes across the sweep measures the velocity directly, as lidar
odometry does when it de-skews a scan (Zhang and Singh, LOAM, RSS 2014).

Model (room frame, mm, s, angles CCW). The prediction puts the sensor at ``p(t) = p0 +
v0 (t - t0)`` with heading ``psi(t) = psi0 + omega (t - t0)``; return ``i`` (range ``d_i``,
X2 angle ``a_i`` clockwise, time ``t_i``) then lies at ``q_i = p(t_i) + d_i u(phi_i)``,
``phi_i = psi(t_i) - a_i``. Its signed distance from wall ``k``'s line ``n_k . x = c_k`` is,
to first order in the prediction's errors (position ``dp``, velocity ``dv``, heading
``dpsi``, rate ``domega``; truth = prediction - error)::

    e_i = b_k + beta_k (n_k . u_i) + (t_i - t0) n_k . dv + g_i dpsi + g_i (t_i - t0) domega,
    g_i = d_i n_k . u_perp(phi_i),   u_perp = (-sin phi, cos phi)

with ``b_k = n_k . dp + (the wall's survey offset)`` and ``beta_k`` the wall's range bias (a
surface's constant range error moves its returns along the beams, so off the line by
``beta cos(incidence)``, which changes across an asymmetric sweep as a velocity would) free
per wall, so neither the position, nor the outline's survey error, nor a surface's bias
enters: only the *change* of the wall distance over the sweep is used. They are solved
jointly with the motion errors, which gives what eliminating them per wall would
(Frisch-Waugh-Lovell): at most a dozen unknowns. The heading-rate error
must be solved too, with a prior (``omega_sigma_deg_s``): it tilts the walls across the
sweep as a velocity error does. A node that turns faster than ``max_rate_deg_s`` gets no
measurement (see the config). The fit is weighted by the range noise law of the
extraction and robust: it starts from each return's distance to its own wall's median (a
cabinet against a wall is clutter from the start), then reweights (IRLS, Huber at 2
robust sigma, returns beyond 5 rejected: clutter, people, doorways). The velocity ``v0 -
dv`` and the walls' heading are reported with their variances (the normal equations'
inverse, times the residuals' variance factor and ``cov_scale``). Returns near a target
(within its half-width plus ``target_clearance_mm``) and near the walls' ends are not used;
two walls at least ``min_wall_angle_deg`` apart must be seen, or nothing is reported.

Pure numpy and the standard library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]

_WEAK_PRIOR = 1e-12
"""Information (1 / mm^2) of the prior on each wall's offset and range bias (sigma 1 km): a
guard against a singular system, not information."""


@dataclass(frozen=True)
class WallMotionConfig:
    """Settings of :func:`wall_velocity` (units in the names)."""

    gate_mm: float = 80.0
    """A return is a wall's when it lies this close to the median distance of that wall's
    returns from its line at the prediction (plus 3 sigma of the prediction's position)."""
    search_mm: float = 500.0
    """Returns up to this far from a wall's line at the prediction give that median."""
    end_margin_mm: float = 150.0
    """Returns this close to a wall's ends (corners, door frames) are not used."""
    target_clearance_mm: float = 150.0
    """Returns within a target's half-width (radius) plus this are not used."""
    min_returns_per_wall: int = 10
    min_wall_angle_deg: float = 30.0
    irls_iterations: int = 3
    cov_scale: float = 1.5
    """Variance inflation of the reported covariance (a walker's speed swings +-7 % within
    a revolution, which one velocity per sweep cannot follow). Measured against the
    simulator's truth on walks of four installations (uncalibrated engine): the velocity is
    unbiased within 30 mm/s, its errors 25-100 mm/s rms per revolution depending on the
    direction and the walls seen, and their chi-square 1.1-1.6 for 2 degrees of freedom with
    this scale: conservative."""
    omega_sigma_deg_s: float = 2.0
    """Prior sigma of the prediction's heading-rate error, which the fit estimates too: a
    rate error of 1 deg/s turns the scan by 0.17 deg over a revolution, which moves the
    returns of a wall 3 m away by 9 mm across the sweep, as a velocity error of ~50 mm/s
    would (measured against the simulator's truth: the tracker's rate wanders by 1-2 deg/s
    rms walking straight, and taking it as exact put the velocities 100-200 mm/s off)."""
    turn_omega_sigma_deg_s: float = 60.0
    rate_test_sigmas: float = 3.0
    max_rate_deg_s: float = 15.0
    max_heading_error_deg: float = 1.0
    """The fit is first made with a loose rate prior (``turn_omega_sigma_deg_s``); when the
    rate error it finds is within ``rate_test_sigmas`` of zero, the velocity is refitted
    with the tight prior (``omega_sigma_deg_s``), else the walls' rate is kept (about a
    quarter of the benchmark's walking revolutions, measured while building this, before the
    walls' heading was fused). Turns are left to the ranges and bearings: nothing is reported
    when the predicted rate is beyond ``max_rate_deg_s`` or the heading error found beyond
    ``max_heading_error_deg``. A turn's heading errors of degrees put the walls' returns
    100 mm and more off their lines at 5 m, beyond the linearised model (measured on turns
    on the spot at 120-180 deg/s: velocities 0.5-8 m/s off, the position 100-160 mm)."""
    fuse_heading: bool = True
    """Fuse the walls' heading as well (:meth:`~lidar_ips.core.tracking.Tracker.update_heading`):
    it keeps the tracker's heading rate honest, on which the next revolution's tight rate
    prior is centred."""
    noise_sigma0_mm: float = 2.0
    noise_k_mm_per_m2: float = 0.5

    def __post_init__(self) -> None:
        positive = (
            "gate_mm", "search_mm", "cov_scale", "noise_sigma0_mm", "omega_sigma_deg_s",
            "turn_omega_sigma_deg_s", "rate_test_sigmas", "max_rate_deg_s",
            "max_heading_error_deg",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise EstimationError(f"WallMotionConfig.{name} must be > 0")
        if self.end_margin_mm < 0.0 or self.target_clearance_mm < 0.0:
            raise EstimationError("WallMotionConfig margins must be >= 0")
        if self.min_returns_per_wall < 3 or self.irls_iterations < 1:
            raise EstimationError(
                "WallMotionConfig: min_returns_per_wall >= 3 and irls_iterations >= 1 needed"
            )
        if not 0.0 < self.min_wall_angle_deg <= 90.0:
            raise EstimationError("WallMotionConfig.min_wall_angle_deg must be in (0, 90]")


@dataclass(frozen=True)
class WallVelocity:
    """The velocity measured from the walls in one revolution.

    ``t_s``: the weighted mean time of the returns used; ``velocity_mm_s`` (2,) and ``cov``
    (2, 2) mm^2/s^2; ``heading_error_deg`` the prediction's heading error at ``t0`` the fit
    absorbed (prediction - truth); ``heading_deg`` the walls' heading at ``t_s`` (room frame,
    deg, [0, 360)) and ``heading_sigma_deg`` its 1-sigma; ``n_returns`` / ``n_walls`` used;
    ``rms_mm`` of their residuals.
    """

    t_s: float
    velocity_mm_s: F64
    cov: F64
    heading_error_deg: float
    heading_deg: float
    heading_sigma_deg: float
    n_returns: int
    n_walls: int
    rms_mm: float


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


def wall_velocity(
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
