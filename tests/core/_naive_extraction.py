"""The numpy versions of ``lidar_ips.core.extraction._template_pass`` and
``_template_search`` of 0.4.2 (stage 3 of ``_score``: the template pass, whole-array numpy
with a gather of every candidate's prefix sums, then the robust re-score and the posterior
over the grid), kept as the oracles the compiled kernels are compared against
(tests/core/test_extraction.py). Same arguments and results as the kernels; their
docstrings have the equations."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from lidar_ips.core.extraction import (  # the candidates' parameter columns
    _BHI,
    _BLO,
    _CHI,
    _CLO,
    _CURV,
    _LAMT,
    _LAMW,
    _RATE,
    _SIGA,
    _SIGT,
    _STEP,
    _WIDTH,
)

F64 = npt.NDArray[np.float64]
BOOL = npt.NDArray[np.bool_]
INT = npt.NDArray[np.intp]


def naive_template_pass(  # noqa: PLR0917 - the kernel's positional arguments
    w: F64,
    gt: BOOL,
    gw: BOOL,
    u_t: F64,
    g_t: F64,
    u_w: F64,
    g_w: F64,
    row_k: INT,
    block_lo: INT,
    block_hi: INT,
    run_at: INT,
    tot_lo: INT,
    tot_hi: INT,
    dr: F64,
    dr2: F64,
    lam_t: F64,
    lam_w: F64,
    mu_t: F64,
    nowall: BOOL,
    figures: F64,
) -> tuple[F64, F64, F64, F64]:
    T2, band_penalty, background_cost = (float(x) for x in figures[:3])
    K = w.shape[0]
    B = np.empty((K, 15))
    wt = w * gt
    B[:, 0] = wt
    np.multiply(wt, u_t, out=B[:, 1])
    np.multiply(B[:, 1], u_t, out=B[:, 2])
    B[:, 3] = ~gt
    np.multiply(wt, g_t, out=B[:, 4])
    np.multiply(B[:, 4], g_t, out=B[:, 5])
    np.multiply(B[:, 4], u_t, out=B[:, 6])
    B[:, 7] = 1.0
    np.multiply(w, gw, out=B[:, 8])
    np.multiply(B[:, 8], u_w, out=B[:, 9])
    np.multiply(B[:, 9], u_w, out=B[:, 10])
    B[:, 11] = ~gw
    np.multiply(B[:, 8], g_w, out=B[:, 12])
    np.multiply(B[:, 12], g_w, out=B[:, 13])
    np.multiply(B[:, 12], u_w, out=B[:, 14])
    M = np.zeros((K + block_lo.shape[0], 15))
    M[row_k] = B
    for lo, hi in zip(block_lo.tolist(), block_hi.tolist(), strict=True):
        np.cumsum(M[lo:hi], axis=0, out=M[lo:hi])
    Mi = M[run_at]  # (nc, 4, G, 15)
    on = Mi[:, 1] - Mi[:, 0]
    inner = Mi[:, 3] - Mi[:, 2]
    tot = M[tot_hi] - M[tot_lo]
    off = tot[:, None, :] - inner
    lam_tc, lam_wc = lam_t[:, None], lam_w[:, None]
    sv = on[..., 1] - dr * on[..., 4] + lam_tc * mu_t
    svv = on[..., 2] - 2.0 * dr * on[..., 6] + dr2 * on[..., 5] + lam_tc * mu_t * mu_t
    chi_on = svv - sv * sv / (on[..., 0] + lam_tc) + T2 * on[..., 3]
    sv = off[..., 9] - dr * off[..., 12]
    svv = off[..., 10] - 2.0 * dr * off[..., 14] + dr2 * off[..., 13]
    chi_off = svv - sv * sv / (off[..., 8] + lam_wc) + T2 * off[..., 11]
    a11 = tot[:, 8] + lam_w
    a12, a22 = tot[:, 12], tot[:, 13]
    b1, b2 = tot[:, 9], tot[:, 14]
    det = a11 * a22 - a12 * a12
    good = det > 1e-9 * a11 * a22
    det = np.where(good, det, 1.0)
    quad = np.where(
        good, (a22 * b1 * b1 - 2.0 * a12 * b1 * b2 + a11 * b2 * b2) / det, b1 * b1 / a11
    )
    chi_null = tot[:, 10] - quad + T2 * tot[:, 11]
    if nowall.any():
        chi_off = np.where(nowall[:, None], background_cost * off[..., 7], chi_off)
        chi_null = np.where(nowall, background_cost * tot[:, 7], chi_null)
    L = chi_on + chi_off + band_penalty * (inner[..., 7] - on[..., 7])
    return L, chi_null, on, off


def naive_template_search(  # noqa: PLR0917 - the kernel's positional arguments
    w: F64,
    gt: BOOL,
    gw: BOOL,
    u_t: F64,
    g_t: F64,
    u_w: F64,
    g_w: F64,
    row_k: INT,
    block_lo: INT,
    block_hi: INT,
    run_at: INT,
    tot_lo: INT,
    tot_hi: INT,
    dr: F64,
    dr2: F64,
    lam_t: F64,
    lam_w: F64,
    mu_t: F64,
    nowall: BOOL,
    figures: F64,
    xi: F64,
    gid: INT,
    Pm: F64,
    delta: F64,
    beyond: BOOL,
    prior_pen: F64,
    search_figures: F64,
) -> tuple[BOOL, BOOL, F64, F64, INT, F64, F64, F64, F64, F64, F64, F64]:
    """``extraction._template_search`` as 0.4.2's ``_score`` wrote it (numpy over the
    candidates and the grid)."""
    nc = delta.shape[0]
    rows_i = np.arange(nc)
    Pk = Pm[gid]
    trunc, rate_hz = float(search_figures[0]), float(search_figures[1])
    step_c, rate_c = Pm[:, _STEP], Pm[:, _RATE]

    def template(gt: BOOL, gw: BOOL) -> tuple[F64, F64, F64, F64]:
        return naive_template_pass(
            w, gt, gw, u_t, g_t, u_w, g_w, row_k, block_lo, block_hi, run_at, tot_lo,
            tot_hi, dr, dr2, lam_t, lam_w, mu_t, nowall, figures,
        )  # fmt: skip

    L, chi_null, on, off = template(gt, gw)
    logp = np.where(beyond, -np.inf, -0.5 * (L + prior_pen))
    jstar = logp.argmax(axis=1)
    drs = dr[rows_i, jstar]
    ds = delta[rows_i, jstar][gid]
    on_j = on[rows_i, jstar]
    off_j = off[rows_i, jstar]
    c_t = (on_j[:, 1] - drs * on_j[:, 4] + Pm[:, _LAMT] * Pm[:, _CURV] * drs * drs) / (
        on_j[:, 0] + Pm[:, _LAMT]
    )
    c_w = (off_j[:, 9] - drs * off_j[:, 12]) / (off_j[:, 8] + Pm[:, _LAMW])
    in_core = (xi >= Pk[:, _CLO] - ds) & (xi < Pk[:, _CHI] - ds)
    in_band = ~in_core & (xi >= Pk[:, _BLO] - ds) & (xi < Pk[:, _BHI] - ds)
    drk = drs[gid]
    lim = trunc * Pk[:, _SIGT]
    bad_t = in_core & gt & (np.abs(u_t - g_t * drk - c_t[gid]) > lim)
    bad_w = ~in_core & ~in_band & gw & (np.abs(u_w - g_w * drk - c_w[gid]) > lim)
    bad = bad_t | bad_w
    if bad.any():
        gt = gt & ~bad
        gw = gw & ~bad
        L, chi_null, on, off = template(gt, gw)
    logp = np.where(beyond, -np.inf, -0.5 * (L + prior_pen))
    jstar = logp.argmax(axis=1)
    lbest = logp[rows_i, jstar]
    ev = chi_null - L[rows_i, jstar]
    post = np.exp(logp - lbest[:, None])
    post /= post.cumsum(axis=1)[:, -1:]
    d_hat = (post * delta).cumsum(axis=1)[:, -1]
    m2 = (post * (delta * delta)).cumsum(axis=1)[:, -1]
    s_hat = np.sqrt(np.maximum(m2 - d_hat * d_hat, (step_c * step_c) / 12.0))
    beam_floor_c = rate_c / rate_hz / math.sqrt(24.0)
    s_hat = np.minimum(np.maximum(s_hat, beam_floor_c), Pm[:, _SIGA])
    d_star = delta[rows_i, jstar]
    far = np.abs(delta - d_star[:, None]) > Pm[:, _WIDTH, None]
    second = np.where(far, logp, -np.inf).max(axis=1)
    on_b, off_b = on[rows_i, jstar], off[rows_i, jstar]
    return gt, gw, on_b, off_b, jstar, ev, lbest, post, d_hat, s_hat, d_star, second
