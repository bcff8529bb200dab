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

The fit is one compiled kernel (:func:`_wall_fit`, plain loops over the returns, behind
:func:`wall_velocity`, which checks the inputs and packages the result). Its returns are
taken wall by wall, so each wall's rows of the design are contiguous: the normal equations
are each wall's moments of its returns' times and heading levers, and the dozen unknowns are
reduced to the four motion errors by the Schur complement of the walls' 2x2 blocks (solved,
with the inverse that is their covariance, by Gauss-Jordan elimination with partial
pivoting): the same solution as the full system, to rounding. The beam directions are
rotated from one return's to the next (a short Taylor series of the step), and the nearest
walls found in loops over the returns, wall by wall. The numpy version it replaced is the
test suite's oracle (``tests/core/_naive_wall_motion.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]

_ANCHOR = 16
"""The beam directions are rotated from the previous return's at most this many returns in
a row (:func:`_wall_fit`), then computed afresh."""
_MAX_STEP_RAD = 0.05
"""Beams further apart than this (2.9 degrees: a gap of returns) are computed afresh; below
it the rotation's Taylor series (to step^8 and step^9) err by less than 1e-19."""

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


# --------------------------------------------------------------------------- the kernel

# _wall_fit's parameter vector (built once per config by _params) and its output row.
_P_GATE, _P_SEARCH, _P_END, _P_CLEAR, _P_MIN_RET, _P_SIN_ANGLE, _P_IRLS = range(7)
_P_COV_SCALE, _P_PRIOR_LOOSE, _P_PRIOR_TIGHT, _P_RATE_SIGMAS, _P_MAX_HEADING_DEG = range(7, 12)
_P_SIGMA0_SQ, _P_NOISE_K = 12, 13
_N_PARAMS = 14
_O_T, _O_VX, _O_VY, _O_CXX, _O_CXY, _O_CYY, _O_HEAD_ERR, _O_HEAD, _O_HEAD_SD = range(9)
_O_N_RETURNS, _O_N_WALLS, _O_RMS = 9, 10, 11
_N_OUT = 12


@lru_cache(maxsize=32)
def _params(cfg: WallMotionConfig) -> F64:
    """``cfg`` as :func:`_wall_fit`'s parameter vector (the ``_P_*`` slots)."""
    p = np.empty(_N_PARAMS)
    p[_P_GATE] = cfg.gate_mm
    p[_P_SEARCH] = cfg.search_mm
    p[_P_END] = cfg.end_margin_mm
    p[_P_CLEAR] = cfg.target_clearance_mm
    p[_P_MIN_RET] = cfg.min_returns_per_wall
    p[_P_SIN_ANGLE] = math.sin(math.radians(cfg.min_wall_angle_deg))
    p[_P_IRLS] = cfg.irls_iterations
    p[_P_COV_SCALE] = cfg.cov_scale
    p[_P_PRIOR_LOOSE] = 1.0 / math.radians(cfg.turn_omega_sigma_deg_s) ** 2
    p[_P_PRIOR_TIGHT] = 1.0 / math.radians(cfg.omega_sigma_deg_s) ** 2
    p[_P_RATE_SIGMAS] = cfg.rate_test_sigmas
    p[_P_MAX_HEADING_DEG] = cfg.max_heading_error_deg
    p[_P_SIGMA0_SQ] = cfg.noise_sigma0_mm**2
    p[_P_NOISE_K] = cfg.noise_k_mm_per_m2
    p.flags.writeable = False  # shared by every call with this config
    return p


@kernel
def _upper_median(values: F64) -> float:
    """The upper median of ``values`` (n,), n >= 1: the element at n // 2 once sorted (what
    ``np.partition(v, n // 2)[n // 2]`` gives), by Hoare's selection on a copy (Hoare,
    "Algorithm 65: Find", CACM 4(7), 1961): O(n), and a tenth of the compilation time of
    numba's ``np.partition``."""
    a = values.copy()
    k = a.shape[0] // 2
    lo = 0
    hi = a.shape[0] - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return float(a[k])


@kernel
def _huber_weights(z: F64, w0: F64, out: F64) -> None:
    """IRLS weights into ``out`` (m,): ``w0`` (m,, 1 / mm^2) times Huber's weight of the
    normalised residual ``z`` (m,) at 2 robust sigma (1.4826 times the median absolute z,
    at least 1), zero beyond 5 robust sigma (Huber, Robust Statistics, 1981, ch. 7)."""
    m = z.shape[0]
    az = np.empty(m)
    for i in range(m):
        az[i] = abs(z[i])
    scale = max(1.4826 * _upper_median(az), 1.0)
    for i in range(m):
        za = az[i] / scale
        if za <= 2.0:
            out[i] = w0[i]
        elif za <= 5.0:
            out[i] = w0[i] * (2.0 / max(za, 1e-12))
        else:
            out[i] = 0.0


@kernel
def _gauss_jordan(N: F64, b: F64, inverse: bool) -> tuple[bool, F64, F64]:
    """Solve ``N x = b`` for the square ``N`` (p, p) by Gauss-Jordan elimination with
    partial pivoting (Golub and Van Loan, Matrix Computations, 4th ed., 3.2 and 3.4), and
    ``N^-1`` when ``inverse`` (else a (0, 0) array). ``(False, ...)`` when a pivot is exactly
    zero (LAPACK's test for a singular matrix). ``N`` and ``b`` are not changed."""
    p = N.shape[0]
    q = p + (p if inverse else 0) + 1
    M = np.zeros((p, q))
    for i in range(p):
        for j in range(p):
            M[i, j] = N[i, j]
        if inverse:
            M[i, p + i] = 1.0
        M[i, q - 1] = b[i]
    for col in range(p):
        piv = col
        big = abs(M[col, col])
        for i in range(col + 1, p):
            if abs(M[i, col]) > big:
                big = abs(M[i, col])
                piv = i
        if big == 0.0:
            return False, np.empty(0), np.empty((0, 0))
        if piv != col:
            for j in range(q):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
        inv_d = 1.0 / M[col, col]
        for j in range(q):
            M[col, j] *= inv_d
        for i in range(p):
            if i != col:
                f = M[i, col]
                if f != 0.0:
                    for j in range(q):
                        M[i, j] -= f * M[col, j]
    x = M[:, q - 1].copy()
    inv = M[:, p : 2 * p].copy() if inverse else np.empty((0, 0))
    return True, x, inv


@kernel
def _wall_fit(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    t_s: F64,
    angle_deg: F64,
    distance_mm: F64,
    t0: float,
    x0: float,
    y0: float,
    vx0: float,
    vy0: float,
    heading_deg: float,
    omega_deg_s: float,
    walls: F64,
    target_xy: F64,
    target_half_mm: F64,
    position_sigma_mm: float,
    params: F64,
) -> tuple[bool, F64]:
    """The wall-motion fit of one revolution (the module docstring's model and steps).

    Inputs: the revolution's returns ``t_s`` (n,) s, ``angle_deg`` (n,) X2 angle, clockwise,
    ``distance_mm`` (n,) (0: no return); the prediction at ``t0`` (s): position ``x0, y0``
    mm, velocity ``vx0, vy0`` mm/s, heading ``heading_deg`` and rate ``omega_deg_s`` (room
    frame, CCW); ``walls`` (e, 2, 2) outline segments, mm; ``target_xy`` (r, 2) mm and
    ``target_half_mm`` (r,) the targets' centres and half-widths; ``position_sigma_mm``
    widens the gate; ``params`` (:func:`_params`).

    Each return at ``q_i = p(t_i) + d_i u(phi_i)``, ``phi_i = psi0 + omega (t_i - t0) -
    a_i``, is given to the nearest wall line ``n_k . x = c_k`` within the wall's extent;
    with ``e_i = n_k . q_i - c_k`` the weighted least squares of

        e_i = b_k + beta_k (n_k . u_i) + (t_i - t0) n_k . dv + g_i dpsi
              + g_i (t_i - t0) domega,          g_i = d_i n_k . (-sin phi_i, cos phi_i)

    (weights ``1 / sigma(d)^2``, Huber IRLS) gives ``dv`` mm/s, ``dpsi`` rad and ``domega``
    rad/s (prediction - truth). Returns ``(ok, out)``, ``out`` (12,) the ``_O_*`` slots:
    time s, velocity mm/s, its covariance mm^2/s^2, heading error deg, the walls' heading deg
    (not wrapped) and its sigma deg, returns and walls used, residual rms mm; ``ok`` False
    when the walls do not determine the velocity (``out`` then NaN).
    """
    out = np.full(_N_OUT, np.nan)
    min_ret = int(params[_P_MIN_RET])
    ne = walls.shape[0]
    n_all = t_s.shape[0]
    # The walls' lines: unit direction (tx, ty), normal (nx, ny) = (-ty, tx), n . x = c.
    tx = np.empty(ne)
    ty = np.empty(ne)
    nx = np.empty(ne)
    ny = np.empty(ne)
    cw = np.empty(ne)
    length = np.empty(ne)
    for j in range(ne):
        sx = walls[j, 1, 0] - walls[j, 0, 0]
        sy = walls[j, 1, 1] - walls[j, 0, 1]
        length[j] = math.hypot(sx, sy)
        tx[j] = sx / length[j]
        ty[j] = sy / length[j]
        nx[j] = -ty[j]
        ny[j] = tx[j]
        cw[j] = nx[j] * walls[j, 0, 0] + ny[j] * walls[j, 0, 1]
    m = 0
    for i in range(n_all):
        if distance_mm[i] > 0:
            m += 1
    if m < 2 * min_ret:
        return False, out
    # Each return at the prediction: time from t0, beam direction, point q.
    t = np.empty(m)
    d = np.empty(m)
    dt = np.empty(m)
    ux = np.empty(m)
    uy = np.empty(m)
    k_of = np.zeros(m, np.int64)
    e_k = np.empty(m)
    keep = np.zeros(m, np.bool_)
    qx = np.empty(m)
    qy = np.empty(m)
    ntg = target_xy.shape[0]
    clear_sq = np.empty(ntg)
    for r in range(ntg):
        reach = target_half_mm[r] + params[_P_CLEAR]
        clear_sq[r] = reach * reach if reach >= 0.0 else -1.0
    i = 0
    phi_prev = 0.0
    cp = 1.0
    sp = 0.0
    since = _ANCHOR  # the first return's cos and sin are called
    for src in range(n_all):
        if not distance_mm[src] > 0:
            continue
        t[i] = t_s[src]
        d[i] = distance_mm[src]
        dt[i] = t[i] - t0
        phi = math.radians(heading_deg + omega_deg_s * dt[i] - angle_deg[src])
        # u(phi) = R(phi - phi_prev) u(phi_prev): the beams are a fraction of a degree apart,
        # so the step's cos and sin are short Taylor series (error < 1e-19 below
        # _MAX_STEP_RAD), and cos and sin are called afresh every _ANCHOR returns (the
        # rotations' rounding, a few 1e-16 each, does not accumulate beyond that) and
        # across a larger step (a gap, the wrap at 360 degrees).
        step = phi - phi_prev
        if since < _ANCHOR and abs(step) < _MAX_STEP_RAD:
            s2 = step * step
            cs = 1.0 - s2 * (0.5 - s2 * (1.0 / 24.0 - s2 * (1.0 / 720.0 - s2 / 40320.0)))
            sn = step * (
                1.0 - s2 * (1.0 / 6.0 - s2 * (1.0 / 120.0 - s2 * (1.0 / 5040.0 - s2 / 362880.0)))
            )
            cx = cp * cs - sp * sn
            sp = sp * cs + cp * sn
            cp = cx
            since += 1
        else:
            cp = math.cos(phi)
            sp = math.sin(phi)
            since = 0
        phi_prev = phi
        ux[i] = cp
        uy[i] = sp
        qx[i] = x0 + vx0 * dt[i] + d[i] * ux[i]
        qy[i] = y0 + vy0 * dt[i] + d[i] * uy[i]
        i += 1
    # The nearest wall of each point, wall by wall (loops over the returns, which the
    # compiler vectorises): a wall counts only within its extent less the end margins.
    best = np.full(m, np.inf)
    for j in range(ne):
        ax = walls[j, 0, 0]
        ay = walls[j, 0, 1]
        lo = params[_P_END]
        hi = length[j] - params[_P_END]
        txj = tx[j]
        tyj = ty[j]
        nxj = nx[j]
        nyj = ny[j]
        cj = cw[j]
        for i in range(m):
            s = (qx[i] - ax) * txj + (qy[i] - ay) * tyj
            ae = abs(qx[i] * nxj + qy[i] * nyj - cj)
            take = (s > lo) & (s < hi) & (ae < best[i])
            best[i] = ae if take else best[i]
            k_of[i] = j if take else k_of[i]
    search = params[_P_SEARCH]
    for i in range(m):
        kb = k_of[i]
        e_k[i] = qx[i] * nx[kb] + qy[i] * ny[kb] - cw[kb]
        keep[i] = best[i] < search
    for r in range(ntg):
        gx0 = target_xy[r, 0]
        gy0 = target_xy[r, 1]
        cr = clear_sq[r]
        for i in range(m):
            # |q - target| > half-width + clearance, squared (clear_sq: -1 when negative)
            gx = qx[i] - gx0
            gy = qy[i] - gy0
            keep[i] = keep[i] & (gx * gx + gy * gy > cr)
    # Each wall's returns are gated around their median distance from its line, not around
    # the line: a prediction off by decimetres (a track left behind by a start) moves a
    # wall's returns by its error along the normal, which the wall's free offset absorbs.
    # The returns are bucketed by wall once: order[start[j] : start[j + 1]] are wall j's.
    count = np.zeros(ne, np.int64)
    for i in range(m):
        if keep[i]:
            count[k_of[i]] += 1
    start = np.zeros(ne + 1, np.int64)
    for j in range(ne):
        start[j + 1] = start[j] + count[j]
    order = np.empty(start[ne], np.int64)
    fill = start[:ne].copy()
    for i in range(m):
        if keep[i]:
            order[fill[k_of[i]]] = i
            fill[k_of[i]] += 1
    centre = np.zeros(ne)
    vals = np.empty(start[ne])
    for j in range(ne):
        if count[j] >= min_ret:
            for q in range(start[j], start[j + 1]):
                vals[q] = e_k[order[q]]
            centre[j] = _upper_median(vals[start[j] : start[j + 1]])
    gate = params[_P_GATE] + 3.0 * max(position_sigma_mm, 0.0)
    count[:] = 0
    for i in range(m):
        if keep[i] and abs(e_k[i] - centre[k_of[i]]) < gate:
            count[k_of[i]] += 1
        else:
            keep[i] = False
    # Two walls at a useful angle, or one velocity component is not observed.
    wall_col = np.full(ne, -1, np.int64)
    nw = 0
    for j in range(ne):
        if count[j] >= min_ret:
            wall_col[j] = nw
            nw += 1
    if nw < 2:
        return False, out
    cross = 0.0
    for a in range(ne):
        for b in range(ne):
            if wall_col[a] >= 0 and wall_col[b] >= 0:
                cross = max(cross, abs(nx[a] * ny[b] - ny[a] * nx[b]))
    if cross < params[_P_SIN_ANGLE]:
        return False, out
    # The selected returns, wall by wall (rows row0[c] : row0[c + 1] are wall column c's,
    # whose normal is (wnx[c], wny[c])): observation y = e, time from t0, the heading's lever
    # g, the range bias's lever n . u, and the weight 1 / sigma(d)^2 of the extraction's
    # noise law. Their motion columns are X = (dt nx, dt ny, g, g dt).
    row0 = np.zeros(nw + 1, np.int64)
    wnx = np.empty(nw)
    wny = np.empty(nw)
    for j in range(ne):
        c = wall_col[j]
        if c >= 0:
            row0[c + 1] = row0[c] + count[j]
            wnx[c] = nx[j]
            wny[c] = ny[j]
    n = row0[nw]
    y = np.empty(n)
    dtr = np.empty(n)
    g = np.empty(n)
    cinc = np.empty(n)
    sig = np.empty(n)
    w0 = np.empty(n)
    ts = np.empty(n)
    for j in range(ne):
        c = wall_col[j]
        if c < 0:
            continue
        r = row0[c]
        for q in range(start[j], start[j + 1]):
            i = order[q]
            if not keep[i]:
                continue
            y[r] = e_k[i]
            dtr[r] = dt[i]
            g[r] = d[i] * (ny[j] * ux[i] - nx[j] * uy[i])  # n . (-sin, cos) * d
            cinc[r] = nx[j] * ux[i] + ny[j] * uy[i]
            dm = d[i] * 1e-3
            kd = params[_P_NOISE_K] * dm * dm
            sig[r] = math.sqrt(params[_P_SIGMA0_SQ] + kd * kd)
            w0[r] = 1.0 / (sig[r] * sig[r])
            ts[r] = t[i]
            r += 1
    # A wall seen at one incidence only (n . u constant under the weights) cannot separate
    # its range bias from its offset: it gets no bias column (its bias is taken as 0).
    has_bias = np.zeros(nw, np.bool_)
    nb = 0
    for c in range(nw):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for r in range(row0[c], row0[c + 1]):
            wc = w0[r] * cinc[r]
            s0 += w0[r]
            s1 += wc
            s2 += wc * cinc[r]
        if s0 * s2 - s1 * s1 > 1e-9 * s0 * s2:
            has_bias[c] = True
            nb += 1
    npar = nw + nb + 4
    # Starting weights: each return against its own wall's median distance (clutter in
    # front of a wall sits off it by its depth), so a cabinet does not pull the first fit.
    z = np.empty(n)
    for c in range(nw):
        med = _upper_median(y[row0[c] : row0[c + 1]])
        for r in range(row0[c], row0[c + 1]):
            z[r] = (y[r] - med) / sig[r]
    w = np.empty(n)
    _huber_weights(z, w0, w)
    iters = int(params[_P_IRLS])
    # Priors (information, 1 / unit^2): a vanishing one on each wall's offset and bias
    # (_WEAK_PRIOR, in _normal_equations), none on the velocity and heading errors, the
    # rate's loose at first.
    rate_prior = params[_P_PRIOR_LOOSE]
    S = np.empty((4, 4))
    rhs = np.empty(4)
    blocks = np.empty((nw, _B_SIZE))
    theta = np.empty((nw, 2))
    sol = np.zeros(4)
    cov = np.zeros((4, 4))
    res = np.empty(n)
    for it in range(iters):
        if not _normal_equations(row0, has_bias, wnx, wny, dtr, g, cinc, y, w, S, rhs, blocks):
            return False, out
        ok, sol, cov = _motion_solve(S, rhs, rate_prior, blocks, has_bias, theta)
        if not ok:
            return False, out
        if it < iters - 1:
            _residuals(row0, has_bias, wnx, wny, dtr, g, cinc, y, theta, sol, w, 1.0, res)
            for r in range(n):
                z[r] = res[r] / sig[r]
            _huber_weights(z, w0, w)
    n_used = 0
    for r in range(n):
        if w[r] > 0:
            n_used += 1
    if n_used <= npar:
        return False, out
    dof = float(n_used - npar)
    vf = _residuals(row0, has_bias, wnx, wny, dtr, g, cinc, y, theta, sol, w, dof, res)
    sd_rate = math.sqrt(max(cov[3, 3] * vf, 0.0))
    if abs(math.degrees(sol[2])) > params[_P_MAX_HEADING_DEG]:
        return False, out  # too far for the linearised heading (and the walls' assignment)
    if abs(sol[3]) <= params[_P_RATE_SIGMAS] * sd_rate:
        # The prediction's rate is right within the walls' resolution: its tight prior
        # (otherwise, a turn starting or stopping, the rate from the walls is kept).
        ok, sol, cov = _motion_solve(S, rhs, params[_P_PRIOR_TIGHT], blocks, has_bias, theta)
        if not ok:
            return False, out
        vf = _residuals(row0, has_bias, wnx, wny, dtr, g, cinc, y, theta, sol, w, dof, res)
    s = vf * params[_P_COV_SCALE]
    cxx = cov[0, 0] * s
    cxy = cov[0, 1] * s
    cyy = cov[1, 1] * s
    var_psi = cov[2, 2] * s
    if not (math.isfinite(cxx) and math.isfinite(cxy) and math.isfinite(cyy)):
        return False, out
    if cxx * cyy - cxy * cxy <= 0.0:
        return False, out
    sw = 0.0
    swt = 0.0
    ss = 0.0
    n_seen = 0
    for c in range(nw):
        seen = False
        for r in range(row0[c], row0[c + 1]):
            sw += w[r]
            swt += w[r] * ts[r]
            if w[r] > 0:
                ss += res[r] * res[r]
                seen = True
        n_seen += 1 if seen else 0
    t_c = swt / sw
    dt_c = t_c - t0
    dpsi = sol[2]
    domega = sol[3]
    out[_O_T] = t_c
    out[_O_VX] = vx0 - sol[0]
    out[_O_VY] = vy0 - sol[1]
    out[_O_CXX] = cxx
    out[_O_CXY] = cxy
    out[_O_CYY] = cyy
    out[_O_HEAD_ERR] = math.degrees(dpsi)
    out[_O_HEAD] = heading_deg + omega_deg_s * dt_c - math.degrees(dpsi + domega * dt_c)
    out[_O_HEAD_SD] = math.degrees(math.sqrt(max(var_psi, 0.0)))
    out[_O_N_RETURNS] = n_used
    out[_O_N_WALLS] = n_seen
    out[_O_RMS] = math.sqrt(ss / n_used)
    return True, out


# A wall's block of the normal equations, reduced (_normal_equations): the inverse of its
# 2x2 (offset, bias) block D^-1 (upper triangle), its coupling C (2, 4) to the motion errors,
# and its right-hand side (2,). A wall without a bias column has D^-1 = (1 / D00, 0, 0).
_B_D00, _B_D01, _B_D11, _B_C, _B_RHS = 0, 1, 2, 3, 11
_B_SIZE = 13


@kernel
def _normal_equations(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    row0: npt.NDArray[np.int64],
    has_bias: npt.NDArray[np.bool_],
    wnx: F64,
    wny: F64,
    dt: F64,
    g: F64,
    cinc: F64,
    y: F64,
    w: F64,
    S: F64,
    rhs: F64,
    blocks: F64,
) -> bool:
    """The wall fit's normal equations ``N = A' W A + diag(prior)``, ``b = A' W y``, reduced
    to the four motion errors by the Schur complement of the walls' blocks (Golub and Van
    Loan, Matrix Computations, 4th ed., 3.2.11): ``S = M - sum_k C_k' D_k^-1 C_k`` into
    ``S`` (4, 4) and ``rhs = b_m - sum_k C_k' D_k^-1 b_k`` (4,), each wall's ``D_k^-1``,
    ``C_k`` and ``b_k`` into ``blocks[k]`` (the ``_B_*`` slots), for :func:`_motion_solve`.

    The design ``A``: each return ``r`` (weight ``w[r]``, 1 / mm^2) of wall column ``c``
    (rows ``row0[c] : row0[c + 1]``, normal ``(wnx[c], wny[c])``) has a 1 in its wall's
    offset column, ``cinc[r]`` (n . u) in its wall's bias column when ``has_bias[c]``, and
    ``X = (dt nx, dt ny, g, g dt)`` (s, mm/rad, mm s/rad) in the motion columns (velocity,
    heading and rate errors); the prior is ``_WEAK_PRIOR`` on each offset and bias (none on
    the motion: :func:`_motion_solve` adds the rate's). The motion block ``M`` sums every
    return; a wall's block only its own, so nothing else is visited. False when a wall's
    ``D`` is singular."""
    m00 = m01 = m02 = m03 = m11 = m12 = m13 = m22 = m23 = m33 = 0.0
    b0 = b1 = b2 = b3 = 0.0
    for c in range(row0.shape[0] - 1):
        nxc = wnx[c]
        nyc = wny[c]
        # Each wall's moments of (dt, g) (s, mm/rad): its returns' motion columns are
        # X = (dt nx, dt ny, g, g dt) with the wall's normal constant.
        sw = swc = swcc = sy = scy = 0.0
        s_t = s_g = s_gt = 0.0  # sum w (dt, g, g dt): the offset's coupling
        c_t = c_g = c_gt = 0.0  # the same times n . u: the bias's coupling
        s_tt = s_tg = s_ttg = s_gg = s_ggt = s_ggtt = s_ty = s_gy = s_gty = 0.0
        for r in range(row0[c], row0[c + 1]):
            wr = w[r]
            if wr == 0.0:
                continue
            yr = y[r]
            tr = dt[r]
            gr = g[r]
            wt = wr * tr
            wg = wr * gr
            wgt = wg * tr
            sw += wr
            sy += wr * yr
            s_t += wt
            s_g += wg
            s_gt += wgt
            s_tt += wt * tr
            s_tg += wt * gr
            s_ttg += wgt * tr
            s_gg += wg * gr
            s_ggt += wgt * gr
            s_ggtt += wgt * gr * tr
            s_ty += wt * yr
            s_gy += wg * yr
            s_gty += wgt * yr
            cr = cinc[r]
            wc = wr * cr
            swc += wc
            swcc += wc * cr
            scy += wc * yr
            c_t += wc * tr
            c_g += wc * gr
            c_gt += wc * gr * tr
        m00 += nxc * nxc * s_tt
        m01 += nxc * nyc * s_tt
        m02 += nxc * s_tg
        m03 += nxc * s_ttg
        m11 += nyc * nyc * s_tt
        m12 += nyc * s_tg
        m13 += nyc * s_ttg
        m22 += s_gg
        m23 += s_ggt
        m33 += s_ggtt
        b0 += nxc * s_ty
        b1 += nyc * s_ty
        b2 += s_gy
        b3 += s_gty
        e0 = nxc * c_t
        e1 = nyc * c_t
        e2 = c_g
        e3 = c_gt
        blk = blocks[c]
        blk[_B_C + 0] = nxc * s_t
        blk[_B_C + 1] = nyc * s_t
        blk[_B_C + 2] = s_g
        blk[_B_C + 3] = s_gt
        blk[_B_RHS] = sy
        d00 = sw + _WEAK_PRIOR
        if has_bias[c]:
            d11 = swcc + _WEAK_PRIOR
            det = d00 * d11 - swc * swc
            if det == 0.0:
                return False
            blk[_B_D00] = d11 / det
            blk[_B_D01] = -swc / det
            blk[_B_D11] = d00 / det
            blk[_B_C + 4] = e0
            blk[_B_C + 5] = e1
            blk[_B_C + 6] = e2
            blk[_B_C + 7] = e3
            blk[_B_RHS + 1] = scy
        else:
            blk[_B_D00] = 1.0 / d00
            blk[_B_D01] = 0.0
            blk[_B_D11] = 0.0
            for a in range(4):
                blk[_B_C + 4 + a] = 0.0
            blk[_B_RHS + 1] = 0.0
    S[0, 0] = m00
    S[0, 1] = m01
    S[0, 2] = m02
    S[0, 3] = m03
    S[1, 1] = m11
    S[1, 2] = m12
    S[1, 3] = m13
    S[2, 2] = m22
    S[2, 3] = m23
    S[3, 3] = m33
    rhs[0] = b0
    rhs[1] = b1
    rhs[2] = b2
    rhs[3] = b3
    for c in range(row0.shape[0] - 1):
        blk = blocks[c]
        q00 = blk[_B_D00]
        q01 = blk[_B_D01]
        q11 = blk[_B_D11]
        # (D^-1 C)[:, a] for each motion column a: S -= C' (D^-1 C), rhs -= (D^-1 C)' b_k
        for a in range(4):
            ca = blk[_B_C + a]
            ea = blk[_B_C + 4 + a]
            fa = q00 * ca + q01 * ea
            ha = q01 * ca + q11 * ea
            rhs[a] -= fa * blk[_B_RHS] + ha * blk[_B_RHS + 1]
            for k in range(a, 4):
                S[a, k] -= fa * blk[_B_C + k] + ha * blk[_B_C + 4 + k]
    for a in range(4):
        for k in range(a + 1, 4):
            S[k, a] = S[a, k]
    return True


@kernel
def _motion_solve(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    S: F64,
    rhs: F64,
    rate_prior: float,
    blocks: F64,
    has_bias: npt.NDArray[np.bool_],
    theta: F64,
) -> tuple[bool, F64, F64]:
    """Solve the reduced normal equations of :func:`_normal_equations` with the prior
    ``rate_prior`` (1 / (rad/s)^2) on the rate error: the motion errors ``x`` (4,) (velocity
    mm/s, heading rad, rate rad/s; prediction - truth) and their block of ``N^-1`` (4, 4)
    (the inverse of the Schur complement is that block), and each wall's offset and bias
    ``theta[c] = D_c^-1 (b_c - C_c x)`` (mm, mm; the bias 0 without a bias column).
    ``(ok, x, cov)``, ``ok`` False when the system is singular."""
    Sp = S.copy()
    Sp[3, 3] += rate_prior
    ok, x, inv = _gauss_jordan(Sp, rhs, True)
    if not ok:
        return False, x, inv
    for c in range(theta.shape[0]):
        blk = blocks[c]
        r0 = blk[_B_RHS]
        r1 = blk[_B_RHS + 1]
        for a in range(4):
            r0 -= blk[_B_C + a] * x[a]
            r1 -= blk[_B_C + 4 + a] * x[a]
        theta[c, 0] = blk[_B_D00] * r0 + blk[_B_D01] * r1
        theta[c, 1] = blk[_B_D01] * r0 + blk[_B_D11] * r1 if has_bias[c] else 0.0
    return True, x, inv


@kernel
def _residuals(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    row0: npt.NDArray[np.int64],
    has_bias: npt.NDArray[np.bool_],
    wnx: F64,
    wny: F64,
    dt: F64,
    g: F64,
    cinc: F64,
    y: F64,
    theta: F64,
    sol: F64,
    w: F64,
    dof: float,
    res: F64,
) -> float:
    """Residuals ``res = y - A (theta, sol)`` (n,) mm of the wall fit's design (see
    :func:`_normal_equations`), and the variance factor ``max(sum w res^2 / dof, 1)`` (a
    fit better than the noise law does not shrink the covariance)."""
    chi2 = 0.0
    for c in range(row0.shape[0] - 1):
        off = theta[c, 0]
        beta = theta[c, 1] if has_bias[c] else 0.0
        vn = wnx[c] * sol[0] + wny[c] * sol[1]  # n . dv
        for r in range(row0[c], row0[c + 1]):
            fit = off + beta * cinc[r] + dt[r] * vn + g[r] * (sol[2] + dt[r] * sol[3])
            res[r] = y[r] - fit
            chi2 += w[r] * res[r] * res[r]
    return max(chi2 / dof, 1.0)


def _f64(x: npt.ArrayLike) -> F64:
    return np.ascontiguousarray(x, dtype=np.float64)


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
    seen cannot determine the velocity. ``t_s``, ``angle_deg``, ``distance_mm`` (n,) the
    revolution's returns (s, X2 degrees clockwise, mm; 0 mm: no return); the prediction at
    ``t0`` s: ``xy0`` (2,) mm, ``v0`` (2,) mm/s, ``heading_deg`` and ``omega_deg_s`` (room
    frame, CCW); ``walls`` (e, 2, 2) segments, mm; ``target_xy`` (n, 2) and
    ``target_half_mm`` (n,) the targets' centres and half-widths (radii), mm;
    ``position_sigma_mm`` the prediction's position uncertainty, which widens the gate by
    3 sigma (a track 100 mm off must still find its walls' returns)."""
    cfg = config if config is not None else WallMotionConfig()
    if walls.shape[0] < 2 or abs(omega_deg_s) > cfg.max_rate_deg_s:
        return None
    ok, out = _wall_fit(
        _f64(t_s), _f64(angle_deg), _f64(distance_mm), float(t0), float(xy0[0]),
        float(xy0[1]), float(v0[0]), float(v0[1]), float(heading_deg), float(omega_deg_s),
        _f64(walls).reshape(-1, 2, 2), _f64(target_xy).reshape(-1, 2), _f64(target_half_mm),
        float(position_sigma_mm), _params(cfg),
    )  # fmt: skip
    if not ok:
        return None
    o = out.tolist()  # Python floats, one call
    cxx, cxy, cyy = o[_O_CXX], o[_O_CXY], o[_O_CYY]
    return WallVelocity(
        t_s=o[_O_T],
        velocity_mm_s=out[_O_VX : _O_VY + 1].copy(),
        cov=np.array([[cxx, cxy], [cxy, cyy]]),
        heading_error_deg=o[_O_HEAD_ERR],
        heading_deg=o[_O_HEAD] % 360.0,
        heading_sigma_deg=o[_O_HEAD_SD],
        n_returns=int(o[_O_N_RETURNS]),
        n_walls=int(o[_O_N_WALLS]),
        rms_mm=o[_O_RMS],
    )


@warmup_case
def _warm_wall_velocity() -> None:
    """A square room's sweep from its centre, standing: every kernel of the module runs."""
    n = 720
    angle = np.linspace(0.0, 360.0, n, endpoint=False)
    phi = np.radians(-angle)
    # distance from (2000, 2000) to the walls of a 4 m square along each beam
    with np.errstate(divide="ignore"):
        dx = np.where(np.cos(phi) != 0, 2000.0 / np.abs(np.cos(phi)), np.inf)
        dy = np.where(np.sin(phi) != 0, 2000.0 / np.abs(np.sin(phi)), np.inf)
    d = np.round(np.minimum(dx, dy) * 4.0) / 4.0 + np.sin(np.arange(n) * 1.7) * 2.0
    corners = np.array([[0.0, 0.0], [4000.0, 0.0], [4000.0, 4000.0], [0.0, 4000.0]])
    walls = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
    got = wall_velocity(
        np.linspace(0.0, 1.0 / 6.0, n), angle, d, t0=1.0 / 12.0, xy0=np.array([2000.0, 2000.0]),
        v0=np.zeros(2), heading_deg=0.0, omega_deg_s=0.0, walls=walls,
        target_xy=np.array([[1000.0, 0.0]]), target_half_mm=np.array([80.0]),
    )  # fmt: skip
    if got is None:
        raise AssertionError("wall_velocity warm-up: no fit of a square room's sweep")
