"""The numpy and plain-Python versions of ``lidar_ips.core.extraction``'s kernels as 0.4.2
had them, kept as the oracles the compiled kernels are compared against
(tests/core/test_extraction.py): ``_template_pass`` and ``_template_search`` (stage 3 of
``_score``: the template pass, whole-array numpy with a gather of every candidate's prefix
sums, then the robust re-score and the posterior over the grid), ``_residuals`` and
``_grid_runs`` (the template's inputs), ``_window`` (stage 2: bin tables, numpy lookups and
a sort), ``_layout`` (the tables' layout), ``_scene_checks`` and ``_select`` (stages 4-5,
whole-array numpy), and ``_fit_targets`` (the per-target gate, seed and line / circle fits,
in plain Python over lists). Same arguments and results as the kernels (but
``naive_template_pass`` returns the core and background sums at every cell, (nc, G, 15)
each, where the kernel returns its prefix sums, read at a cell by ``_sums_at``); the
kernels' docstrings have the equations."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from lidar_ips.core.extraction import (  # the candidates' parameter columns
    _BETA,
    _BHI,
    _BLO,
    _C_WALL,
    _CHI,
    _CLO,
    _COSA,
    _CURV,
    _D,
    _D_HAT,
    _DCOSNU,
    _DMR,
    _DOFF,
    _EHI,
    _ELO,
    _EV,
    _FIT,
    _FIT_N,
    _GAP,
    _GATE,
    _GATEK,
    _HALF,
    _JOB,
    _LAMT,
    _LAMW,
    _MISM,
    _N_NEAR,
    _N_OUT,
    _N_TABLE,
    _NPRED,
    _NUR,
    _NUWR,
    _O_ANGLE,
    _O_DELTA,
    _O_EV,
    _O_F1,
    _O_F2,
    _O_FACING,
    _O_N,
    _O_RANGE,
    _O_RMS,
    _O_SCORE,
    _O_SIGA,
    _O_SIGF,
    _O_SIGMA,
    _O_T,
    _O_WHY,
    _OCCL,
    _POLE,
    _PW,
    _R,
    _RATE,
    _S_HAT,
    _SIGA,
    _SIGT,
    _STEP,
    _SUSPECT,
    _U,
    _WALL_FIT,
    _WIDTH,
    _WT,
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


def naive_residuals(
    xi: F64, d: F64, gid: INT, Pm: F64
) -> tuple[F64, F64, F64, F64, F64, BOOL, BOOL]:
    """``_residuals`` as 0.4.2's ``_score`` did it: whole-array numpy over a per-return copy
    of the candidates' rows."""
    Pk = Pm[gid]
    xr = xi * (math.pi / 180.0)
    a_t = xr - Pk[:, _NUR]
    rho_t = Pk[:, _DCOSNU] / np.cos(a_t)
    u_t = d - rho_t
    g_t = rho_t * np.tan(a_t)
    pole_k = Pk[:, _POLE] > 0
    u_t = np.where(pole_k, d - Pk[:, _DMR] - Pk[:, _CURV] * xr * xr, u_t)
    g_t = np.where(pole_k, 2.0 * Pk[:, _CURV] * xr, g_t)
    a_w = xr - Pk[:, _NUWR]
    rho_w = Pk[:, _PW] / np.cos(a_w)
    u_w = d - rho_w
    g_w = rho_w * np.tan(a_w)
    w = Pk[:, _WT]
    gk = Pk[:, _GATEK]
    Ur = Pk[:, _U] * (math.pi / 180.0)
    gt = np.abs(u_t) <= gk + np.abs(g_t) * Ur + Pk[:, _CURV] * Ur * Ur
    gw = np.abs(u_w) <= gk + np.abs(g_w) * Ur
    return u_t, g_t, np.where(gw, u_w, 0.0), np.where(gw, g_w, 0.0), w, gt, gw


def naive_grid_runs(
    key: F64, Pm: F64, delta: F64, cells: BOOL
) -> tuple[INT, F64, F64, F64, BOOL, F64]:
    """``_grid_runs`` as 0.4.2's ``_score`` did it (``np.searchsorted`` of every bound)."""
    nc = Pm.shape[0]
    dr = delta * (math.pi / 180.0)
    dr2 = dr * dr
    bounds = Pm[:, _CLO : _BHI + 1] + (np.arange(nc) * 1000.0)[:, None]  # (nc, 4)
    run_at = key.searchsorted(bounds[:, :, None] - delta[:, None, :])  # (nc, 4, G)
    run_at = run_at + Pm[:, _JOB].astype(np.intp)[:, None, None]
    mu_t = Pm[:, _CURV, None] * dr2
    beyond = (np.abs(delta) > Pm[:, _U, None] + 1e-9) | ~cells
    prior_pen = ((delta + Pm[:, _DOFF, None]) / Pm[:, _SIGA, None]) ** 2
    return run_at, dr, dr2, mu_t, beyond, prior_pen


def naive_scene_checks(  # noqa: PLR0917 - the kernel's positional arguments
    off_j: F64,
    dr_j: F64,
    ev: F64,
    xi: F64,
    u_t: F64,
    gid: INT,
    Pm: F64,
    check_figures: F64,
) -> tuple[F64, F64, BOOL, BOOL, F64]:
    """``_scene_checks`` as 0.4.2's ``_score`` did it (whole-array numpy, bincounts)."""
    nc = Pm.shape[0]
    k_sig, min_wall_fit, evidence_min = (float(v) for v in check_figures)
    Pk = Pm[gid]
    wall_fit = off_j[:, 8] / (Pm[:, _WT] * np.maximum(off_j[:, 7], 1.0))
    c_wall = (off_j[:, 9] - dr_j * off_j[:, 12]) / (off_j[:, 8] + Pm[:, _LAMW])
    a11 = off_j[:, 8] + Pm[:, _LAMW]
    det_w = a11 * off_j[:, 13] - off_j[:, 12] ** 2
    ok_w = det_w > 1e-12 * a11 * np.maximum(off_j[:, 13], 1e-300)
    det_w = np.where(ok_w, det_w, 1.0)
    d_wall = np.where(ok_w, (a11 * off_j[:, 14] - off_j[:, 12] * off_j[:, 9]) / det_w, 0.0)
    sd_wall = np.where(ok_w, np.sqrt(np.maximum(a11 / det_w, 0.0)), np.inf)
    rotated = np.abs(d_wall) > Pm[:, _U] * (math.pi / 180.0) + k_sig * sd_wall
    mismatch = ~np.isnan(Pm[:, _PW]) & (off_j[:, 7] >= 3)
    mismatch &= (
        (wall_fit < min_wall_fit) | (np.abs(c_wall) * np.sqrt(Pm[:, _LAMW]) > k_sig) | rotated
    )
    sure = (xi >= Pk[:, _CLO] + Pk[:, _U]) & (xi <= Pk[:, _CHI] - Pk[:, _U])
    near_k = (
        (xi >= Pk[:, _CLO] - Pk[:, _U]) & (xi <= Pk[:, _CHI] + Pk[:, _U]) & (u_t < -Pk[:, _GATEK])
    )
    n_near = np.bincount(gid, weights=near_k, minlength=nc)
    occluded = (ev < evidence_min) & (
        n_near >= np.maximum(1.0, 0.5 * np.bincount(gid, weights=sure | near_k, minlength=nc))
    )
    mismatch &= ~occluded
    return (
        wall_fit,
        c_wall,
        mismatch,
        np.asarray(occluded, np.bool_),
        np.asarray(n_near, np.float64),
    )


def naive_select(  # noqa: PLR0917 - the kernel's positional arguments
    post: F64,
    on_j: F64,
    c_wall: F64,
    d_star: F64,
    detected: BOOL,
    suspect: BOOL,
    xi: F64,
    gid: INT,
    u_t: F64,
    g_t: F64,
    u_w: F64,
    g_w: F64,
    gw: BOOL,
    Pm: F64,
    select_probability: float,
) -> BOOL:
    """``_select`` as 0.4.2's ``_score`` did it (the posterior's CDF by ``cumsum``)."""
    nc, G = post.shape
    Pk = Pm[gid]
    F = np.zeros((nc, G + 1))
    post.cumsum(axis=1, out=F[:, 1:])
    inv_step_k = (1.0 / Pm[:, _STEP])[gid]
    half_k = Pm[:, _HALF][gid]
    hi_x = (Pk[:, _CHI] - xi) * inv_step_k + (half_k + 1 + 1e-9)
    lo_x = (Pk[:, _CLO] - xi) * inv_step_k + (half_k - 1e-9)
    j_hi = np.minimum(np.maximum(hi_x, 0.0), G).astype(np.intp)
    j_lo = np.minimum(np.maximum(np.ceil(lo_x), 0.0), G).astype(np.intp)
    sel = (F[gid, j_hi] - F[gid, j_lo]) >= select_probability
    if suspect.any():
        sel &= detected[gid] | ~suspect[gid]
    if detected.any():
        ds = d_star[gid] * (math.pi / 180.0)
        drs = d_star * (math.pi / 180.0)
        lam = Pm[:, _LAMT]
        c_best = (on_j[:, 1] - drs * on_j[:, 4] + lam * Pm[:, _CURV] * drs * drs) / (
            on_j[:, 0] + lam
        )
        z_t = np.abs(u_t - g_t * ds - c_best[gid])
        z_w = np.abs(u_w - g_w * ds - c_wall[gid])
        ds_deg = d_star[gid]
        sel |= (
            detected[gid]
            & (xi >= Pk[:, _BLO] - ds_deg)
            & (xi <= Pk[:, _BHI] - ds_deg)
            & (z_t <= 3.0 * Pk[:, _SIGT])
            & (~gw | (z_t < z_w))
        )
    return sel


def naive_window(  # noqa: PLR0917 - the kernel's positional arguments
    t_all: F64,
    a_all: F64,
    d_all: F64,
    h: float,
    beta: F64,
    pieces: INT,
    split: BOOL,
    rate: float,
) -> tuple[INT, F64, F64, F64, INT]:
    """``_window`` as 0.4.2's ``_prepare`` did it: bin tables (a layer per set of
    candidates whose bins do not overlap), whole-array numpy lookups and a stable argsort."""
    nc = beta.shape[0]
    n_bins = 720
    phi = (h - a_all) % 360.0
    bins = (phi * 2).astype(np.intp)
    tables: list[INT] = []
    spans: list[list[tuple[int, int]]] = []
    for c in range(nc):
        p = pieces[c].tolist()
        mine = [(p[0], p[1])] + ([(p[2], p[3])] if p[3] > p[2] else [])
        free = (
            k
            for k, occupied in enumerate(spans)
            if all(q1 <= p0 or q0 >= p1 for p0, p1 in mine for q0, q1 in occupied)
        )
        layer = next(free, len(tables))
        if layer == len(tables):
            tables.append(np.full(n_bins + 1, -1, dtype=np.intp))
            spans.append([])
        for p0, p1 in mine:
            tables[layer][p0:p1] = c
        spans[layer].extend(mine)
    for table in tables:
        table[n_bins] = table[0]
    ok = d_all > 0
    parts = [(np.flatnonzero((tb[bins] >= 0) & ok), tb) for tb in tables]
    idx = np.concatenate([p for p, _ in parts])
    gid = np.concatenate([tb[bins[p]] for p, tb in parts])
    xi = phi[idx] - beta[gid]
    xi = (xi + 180.0) % 360.0 - 180.0
    key = gid * 1000.0 + xi
    order = key.argsort(kind="stable")
    idx, gid, xi = idx[order], gid[order], xi[order]
    t = t_all[idx]
    keep = np.ones(idx.shape[0], dtype=np.bool_)
    tc0 = t + xi / rate
    for c in np.flatnonzero(split).tolist():
        mine_k = np.flatnonzero(gid == c)
        if mine_k.size:
            ref_t = tc0[mine_k[np.argmin(np.abs(xi[mine_k]))]]
            keep[mine_k] = np.abs(tc0[mine_k] - ref_t) < 0.25 * 360.0 / rate
    idx, gid, xi, t = idx[keep], gid[keep], xi[keep], t[keep]
    return gid, xi, t, d_all[idx], np.bincount(gid, minlength=nc)


def naive_layout(gid: INT, Pm: F64, k_of: INT) -> tuple[INT, F64, BOOL, INT, INT, INT, INT, INT]:
    """``_layout`` as 0.4.2's ``_score`` did it (bincount, cumsum, a grid per job)."""
    nc = Pm.shape[0]
    K = gid.shape[0]
    jc = Pm[:, _JOB].astype(np.intp)
    counts = np.bincount(gid, minlength=nc)
    ends = np.cumsum(counts)
    halves = Pm[:, _HALF].astype(np.intp)
    G = 2 * int(halves.max()) + 1
    delta = np.empty((nc, G))
    cells = np.zeros((nc, G), dtype=np.bool_)
    for c in range(nc):
        step, half = float(Pm[c, _STEP]), int(halves[c])
        g = 2 * half + 1
        delta[c, :g] = step * np.arange(-half, half + 1, dtype=np.float64)
        delta[c, g:] = step * half
        cells[c, :g] = True
    row_k = np.arange(1, K + 1) + jc[gid]
    starts = np.concatenate([[0], np.cumsum(k_of)])[:-1]
    block_lo = starts + np.arange(k_of.shape[0])
    return counts, delta, cells, row_k, block_lo, block_lo + k_of + 1, ends - counts + jc, ends + jc


def naive_fit_targets(  # noqa: PLR0917 - the kernel's positional arguments
    sel: BOOL,
    gid: INT,
    xi: F64,
    t: F64,
    d: F64,
    Pm: F64,
    d_hat: F64,
    s_hat: F64,
    fit_figures: F64,
) -> tuple[F64, INT]:
    """``_fit_targets`` as 0.4.2's ``_score`` did it: the selected returns as numpy arrays,
    then per target in plain Python (lists of tuples) the gate, the seed and the fit."""
    nc = Pm.shape[0]
    k_sig, noise_k, noise_c = (float(v) for v in fit_figures[:3])
    sig_m2, rej_k, hub_k = (float(v) for v in fit_figures[5:8])
    n_it = int(fit_figures[8])
    si = np.flatnonzero(sel)
    sg = gid[si].tolist()
    xr = xi * (math.pi / 180.0)
    Xs = xr[si] + d_hat[gid[si]] * (math.pi / 180.0)  # beam angle from the corrected centre
    sd = d[si]
    sd_m = sd * 1e-3
    s_sig = np.sqrt((noise_k * sd_m * sd_m) ** 2 + noise_c)
    sd_l, sig_l = sd.tolist(), s_sig.tolist()
    gk_l = (Pm[gid[si], _GATE] + k_sig * s_sig).tolist()
    X_l, xi_l, t_l = Xs.tolist(), xi[si].tolist(), t[si].tolist()
    d_hat_l, s_hat_l = d_hat.tolist(), s_hat.tolist()
    members: list[list[int]] = [[] for _ in range(nc)]
    for j, g in enumerate(sg):
        members[g].append(j)
    fits = np.full((nc, 8), np.nan)
    counts = np.zeros((nc, 5), dtype=np.intp)
    for c in range(nc):
        row = Pm[c].tolist()
        rate = row[_RATE]
        beam_floor = rate / float(fit_figures[9]) / math.sqrt(24.0)
        is_pole = row[_POLE] > 0
        D, R = row[_D], row[_R]
        nu = row[_NUR]
        cnu, snu = math.cos(nu), math.sin(nu)
        good: list[tuple[float, float, float, float, float]] = []  # e, sigma, d, X, t_c
        n_near_c = 0
        for j in members[c]:
            X = X_l[j]
            if is_pole:
                sX = D * math.sin(X)
                rho = D * math.cos(X) - math.sqrt(max(R * R - sX * sX, 0.0))
            else:
                rho = row[_DCOSNU] / math.cos(X - nu)
            e = sd_l[j] - rho
            if e < -gk_l[j]:
                n_near_c += 1
            elif e <= gk_l[j]:
                good.append((e, sig_l[j], sd_l[j], X, t_l[j] + (xi_l[j] + d_hat_l[c]) / rate))
        counts[c, :3] = (len(members[c]), len(good), n_near_c)
        need = fit_figures[4] if is_pole else fit_figures[3]
        if len(good) < need:
            continue
        es = [g[0] for g in good]
        s_min = min(g[1] for g in good)
        if max(es) - min(es) <= 3.0 * s_min:
            wts = [1.0] * len(good)
        else:
            best_j, best_s = 0, -1.0
            for j, (e, s_, _, X, _) in enumerate(good):
                score = sum(1.0 for e2 in es if abs(e - e2) <= 3.0 * s_) - abs(X) * 1e-3
                if score > best_s:
                    best_j, best_s = j, score
            e0, s0_ = good[best_j][0], good[best_j][1]
            wts = [1.0 if abs(e - e0) <= 3.0 * max(s_, s0_) else 0.0 for e, s_, *_ in good]
        if is_pole:
            e0 = sum(e * w for e, w in zip(es, wts, strict=True)) / sum(wts)
            sig_psi = math.radians(max(2.0 * s_hat_l[c], 4.0 * beam_floor))
            fit = _fit_pole(
                good, wts, D0=D + e0, R=R, sig_psi=sig_psi, rej=rej_k, hub=hub_k, iters=n_it
            )
        else:
            fit = _fit_plate(
                good, wts, D=D, cnu=cnu, snu=snu, cos_a=row[_COSA], sig_m2=sig_m2,
                rej=rej_k, hub=hub_k, iters=n_it,
            )  # fmt: skip
        rng_mm, var_rng, sig_ang, psi, rms, n_used, n_rej, tc, turn, var_turn = fit
        if is_pole:
            var_turn = -1.0  # not a face: not measured
        fits[c] = (rng_mm, var_rng, sig_ang, psi, rms, tc, turn, var_turn)
        counts[c, 3:] = (n_used, n_rej)
    return fits, counts


_Fit = tuple[float, float, float, float, float, int, int, float, float, float]
"""Range, range variance, sigma_angle (deg; poles), psi (rad), rms, n used, n rejected, t; the
face's turn from its returns alone (rad, CCW; plates) and its variance (-1: not measured)."""


def _irls_weights(z: list[float], wts: list[float], rej: float, hub: float) -> list[float]:
    return [
        0.0 if w == 0.0 or abs(zz) > rej else min(1.0, hub / max(abs(zz), 1e-12))
        for zz, w in zip(z, wts, strict=True)
    ]


def _fit_plate(
    good: list[tuple[float, float, float, float, float]],
    wts: list[float],
    *,
    D: float,
    cnu: float,
    snu: float,
    cos_a: float,
    sig_m2: float,
    rej: float,
    hub: float,
    iters: int,
) -> _Fit:
    """Face line ``o = c + m tau`` in the plate frame, slope prior ``m ~ N(0, sig_m2)``.

    Plate frame: origin at the predicted face centre (D, 0) of the corrected sensor frame,
    ``o`` along the face normal (cos nu, sin nu), ``tau`` along the face. Weighted LS
    (IRLS: Huber weights, hard rejection), then the line of sight (1, 0) meets the line at
    ``D + c / (cos nu + m sin nu)``.
    """
    o_l: list[float] = []
    tau_l: list[float] = []
    so_l: list[float] = []
    for _, s, dd, X, _ in good:
        px = dd * math.cos(X) - D
        py = dd * math.sin(X)
        o_l.append(px * cnu + py * snu)
        tau_l.append(py * cnu - px * snu)
        so_l.append(s * cos_a if s * cos_a > 1e-3 else 1e-3)
    c = m = 0.0
    h11 = h12 = h22 = 0.0
    det = math.inf
    z: list[float] = []
    for it in range(iters):
        h11 = h12 = h22 = b1 = b2 = 0.0
        for o, tau, so, w in zip(o_l, tau_l, so_l, wts, strict=True):
            if w:
                ww = w / (so * so)
                h11 += ww
                h12 += ww * tau
                h22 += ww * tau * tau
                b1 += ww * o
                b2 += ww * tau * o
        h22 += 1.0 / sig_m2
        det = h11 * h22 - h12 * h12
        if det <= 0:
            return (math.nan, math.inf, math.nan, 0.0, math.nan, 0, len(good), math.nan, 0.0, -1.0)
        c = (h22 * b1 - h12 * b2) / det
        m = (h11 * b2 - h12 * b1) / det
        z = [(o - c - m * tau) / so for o, tau, so in zip(o_l, tau_l, so_l, strict=True)]
        if it == iters - 1 or not any(w and abs(zz) > rej for zz, w in zip(z, wts, strict=True)):
            break
        wts = _irls_weights(z, wts, rej, hub)
    den = cnu + m * snu
    rng = D + c / den
    # The slope from the returns alone (the prior's information removed): the face turned by
    # -atan(m) from the predicted one (tau runs along the normal turned +90 deg), its
    # variance the slope's (h11 / det of the data-only normal matrix) through d atan.
    h22d = h22 - 1.0 / sig_m2
    det_d = h11 * h22d - h12 * h12
    turn, var_turn = 0.0, -1.0
    if det_d > 1e-12 * h11 * h22d:
        m_d = (h11 * b2 - h12 * b1) / det_d
        g = 1.0 / (1.0 + m_d * m_d)
        turn, var_turn = -math.atan(m_d), h11 / det_d * g * g
    return _fit_stats(
        good, wts, z, so_l, rng=rng, var=h22 / det / (den * den), sig_ang=math.nan, psi=0.0,
        to_range=1.0 / cos_a, turn=turn, var_turn=var_turn,
    )  # fmt: skip


def _fit_pole(
    good: list[tuple[float, float, float, float, float]],
    wts: list[float],
    *,
    D0: float,
    R: float,
    sig_psi: float,
    rej: float,
    hub: float,
    iters: int,
) -> _Fit:
    """Circle of radius R, centre (Dc, psi) in polar form of the corrected sensor frame.

    Gauss-Newton on ``rho = Dc cos th - sqrt(R^2 - Dc^2 sin^2 th)``, ``th = X - psi``, with
    the template's posterior ``psi ~ N(0, sig_psi^2)`` as prior; IRLS weights as for plates.
    """
    Dc, psi = D0, 0.0
    sig_psi = max(sig_psi, 1e-6)
    lam = 1.0 / (sig_psi * sig_psi)
    h11 = h12 = h22 = 0.0
    det = math.inf
    r_l: list[float] = []
    s_l = [s for _, s, *_ in good]
    for it in range(iters + 1):
        h11 = h12 = h22 = g1 = g2 = 0.0
        r_l = []
        for (_, s, dd, X, _), w in zip(good, wts, strict=True):
            th = X - psi
            sth, cth = math.sin(th), math.cos(th)
            q = math.sqrt(max(R * R - (Dc * sth) ** 2, (0.1 * R) ** 2))
            r = dd - (Dc * cth - q)
            r_l.append(r)
            if w:
                jd = cth + Dc * sth * sth / q  # d rho / d Dc
                jp = Dc * sth - Dc * Dc * sth * cth / q  # d rho / d psi
                ww = w / (s * s)
                h11 += ww * jd * jd
                h12 += ww * jd * jp
                h22 += ww * jp * jp
                g1 += ww * jd * r
                g2 += ww * jp * r
        h22 += lam
        g2 -= lam * psi
        det = h11 * h22 - h12 * h12
        if det <= 0:
            return (math.nan, math.inf, math.nan, 0.0, math.nan, 0, len(good), math.nan, 0.0, -1.0)
        d1 = (h22 * g1 - h12 * g2) / det
        d2 = (h11 * g2 - h12 * g1) / det
        Dc += d1
        psi += d2
        z = [r / s for r, s in zip(r_l, s_l, strict=True)]
        if it < iters and any(w and abs(zz) > rej for zz, w in zip(z, wts, strict=True)):
            wts = _irls_weights(z, wts, rej, hub)
        elif abs(d1) < 0.05:
            break
    return _fit_stats(
        good, wts, z, s_l, rng=Dc, var=h22 / det, sig_ang=math.degrees(math.sqrt(h11 / det)),
        psi=psi, to_range=1.0,
    )  # fmt: skip


def _fit_stats(
    good: list[tuple[float, float, float, float, float]],
    wts: list[float],
    z: list[float],
    scale: list[float],
    *,
    rng: float,
    var: float,
    sig_ang: float,
    psi: float,
    to_range: float,
    turn: float = 0.0,
    var_turn: float = -1.0,
) -> _Fit:
    """Inflate the variances by chi2/dof when the residuals exceed the noise law."""
    neff = sum(wts)
    n_used = sum(1 for w in wts if w > 0)
    chi2 = sum(w * zz * zz for w, zz in zip(wts, z, strict=True))
    dof = neff - 2.0
    if dof > 0.5:
        var *= max(1.0, chi2 / dof)
        var_turn *= max(1.0, chi2 / dof)
    rms = to_range * math.sqrt(
        sum(w * (zz * s) ** 2 for w, zz, s in zip(wts, z, scale, strict=True)) / max(neff, 1e-12)
    )
    tc = sum(g[4] for g, w in zip(good, wts, strict=True) if w > 0) / max(n_used, 1)
    return (rng, var, sig_ang, psi, rms, n_used, len(good) - n_used, tc, turn, var_turn)


Stage = Callable[..., Any]
NAIVE_STAGES: dict[str, Stage] = {}  # filled below: the oracles by kernel name


def naive_score_batch(  # noqa: PLR0917 - the kernel's positional arguments
    gid: INT,
    xi: F64,
    t: F64,
    d: F64,
    Pm: F64,
    k_of: INT,
    coupled: BOOL,
    figures: F64,
    *,
    stages: dict[str, Stage] | None = None,
    calls: dict[str, list[tuple[Any, ...]]] | None = None,
) -> F64:
    """``_score_batch``: the stage kernels in turn, as 0.4.2's ``_score`` ran them, each
    from ``stages`` (by kernel name; default the oracles above, :data:`NAIVE_STAGES`); the
    arguments of each stage's call are appended to ``calls[name]`` when given."""
    use = NAIVE_STAGES if stages is None else stages

    def run(name: str, *args: Any) -> Any:
        if calls is not None:
            calls.setdefault(name, []).append(
                tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
            )
        return use[name](*args)

    counts, delta, cells, row_k, block_lo, block_hi, tot_lo, tot_hi = run("_layout", gid, Pm, k_of)
    u_t, g_t, u_w, g_w, w, gt, gw = run("_residuals", xi, d, gid, Pm)
    key = gid * 1000.0 + xi
    run_at, dr, dr2, mu_t, beyond, prior_pen = run("_grid_runs", key, Pm, delta, cells)
    nowall = np.isnan(Pm[:, _PW])
    tfig = figures[0:4].copy()
    tfig[3] = 1.0 if nowall.any() else 0.0
    _, gw, on_j, off_j, jstar, ev, lbest, post, d_hat, s_hat, d_star, second = run(
        "_template_search", w, gt, gw, u_t, g_t, u_w, g_w, row_k, block_lo, block_hi, run_at,
        tot_lo, tot_hi, dr, dr2, np.ascontiguousarray(Pm[:, _LAMT]),
        np.ascontiguousarray(Pm[:, _LAMW]), mu_t, nowall, tfig, xi, gid, Pm, delta, beyond,
        prior_pen, figures[4:6].copy(),
    )  # fmt: skip
    dr_j = dr[np.arange(dr.shape[0]), jstar]
    wall_fit, c_wall, mismatch, occluded, n_near = run(
        "_scene_checks", off_j, dr_j, ev, xi, u_t, gid, Pm, figures[6:9].copy()
    )
    job = Pm[:, _JOB].astype(np.intp)
    suspect_job = np.array([bool(mismatch[job == j].any()) for j in range(k_of.shape[0])])
    suspect = (coupled & suspect_job)[job]
    sel = run(
        "_select", post, on_j, c_wall, d_star, ev >= figures[8], suspect, xi, gid, u_t, g_t,
        u_w, g_w, gw, Pm, float(figures[19]),
    )  # fmt: skip
    fits, fit_counts = run(
        "_fit_targets", sel, gid, xi, t, d, Pm, d_hat, s_hat, figures[9:19].copy()
    )
    flags = np.column_stack([occluded, n_near, mismatch, wall_fit, c_wall, suspect])
    return np.column_stack(
        [counts, ev, lbest - second, flags.astype(np.float64), d_hat, s_hat, fits, fit_counts]
    ).astype(np.float64)


NAIVE_STAGES.update(
    _layout=naive_layout,
    _residuals=naive_residuals,
    _grid_runs=naive_grid_runs,
    _template_search=naive_template_search,
    _scene_checks=naive_scene_checks,
    _select=naive_select,
    _fit_targets=naive_fit_targets,
)


def _wrap180f(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


def _pole_extent(D: float, R: float, margin_mm: float) -> tuple[float, ...]:
    half = math.degrees(math.asin(min(R / D, 1.0)))
    return -half, half, 180.0, -1.0, 1.0, math.degrees(margin_mm / D), (D * D / R - D) / 2.0


def _plate_extent(  # noqa: PLR0917 - the prediction's scalars
    dx: float, dy: float, D: float, beta: float, facing: float, hw: float, margin_mm: float
) -> tuple[float, ...]:
    if math.isnan(facing):
        facing = beta + 180.0
    nu = _wrap180f(facing - beta)
    cos_nu = math.cos(math.radians(nu))
    cos_a = -cos_nu
    fr = math.radians(facing)
    tx, ty = -math.sin(fr) * hw, math.cos(fr) * hw
    x1 = _wrap180f(math.degrees(math.atan2(dy + ty, dx + tx)) - beta)
    x2 = _wrap180f(math.degrees(math.atan2(dy - ty, dx - tx)) - beta)
    m = math.degrees(margin_mm * cos_a / D)
    return min(x1, x2), max(x1, x2), nu, cos_nu, cos_a, m, 0.0


def _blocked(walls: F64, rx: float, ry: float, sx: float, sy: float, tol: float) -> bool:  # noqa: PLR0917
    P = walls[:, 0, :]
    E = walls[:, 1, :] - P
    dx, dy = rx - sx, ry - sy
    D = math.hypot(dx, dy)
    ux, uy = dx / D, dy / D
    wx, wy = P[:, 0] - sx, P[:, 1] - sy
    den = ux * E[:, 1] - uy * E[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (wx * E[:, 1] - wy * E[:, 0]) / den
        mu = (wx * uy - wy * ux) / den
    hit = (np.abs(den) > 1e-12) & (mu >= 0) & (mu <= 1) & (lam > 0) & (lam < D - tol)
    return bool(np.any(hit))


def naive_predict(  # noqa: PLR0917 - the kernel's positional arguments
    ref_tab: F64,
    idx: INT,
    pri_tab: F64,
    walls: F64,
    convex: bool,
    h: float,
    a_first: float,
    search_scale: float,
    chunk_u: float,
    figures: F64,
) -> F64:
    """``_predict_refs``: 0.4.2's ``_predict`` per reference in plain Python (``math.hypot``
    and ``**``), its rows and verdicts packed as the kernel packs them."""
    k_sig, cos_max, margin, max_range, min_range, tol, s0, nk, surf, bias, _, _, ctx_deg = (
        float(v) for v in figures[:13]
    )
    out = np.zeros((idx.shape[0], _NPRED + 3))
    for pos, i in enumerate(idx.tolist()):
        sx, sy, hp, sxy0, sh0 = (float(v) for v in pri_tab[pos])
        sig_xy = sxy0 * search_scale
        sig_h = sh0 * search_scale
        gate = k_sig * math.hypot(sig_xy, bias)
        lam_t = 1.0 / (sig_xy**2 + float(figures[10]))  # bias_sigma^2, outline_sigma^2
        lam_w = 1.0 / (sig_xy**2 + float(figures[11]))
        h_shift = hp - h
        rx, ry, is_pole, R, hw, f, wnx, wny, wc = (float(v) for v in ref_tab[i])
        dx, dy = rx - sx, ry - sy
        D = max(math.hypot(dx, dy), 1e-6)
        beta = math.degrees(math.atan2(dy, dx))
        if is_pole:
            e_lo, e_hi, nu, cos_nu, cos_a, m, curv = _pole_extent(D, R, margin)
        else:
            e_lo, e_hi, nu, cos_nu, cos_a, m, curv = _plate_extent(dx, dy, D, beta, f, hw, margin)
            if cos_a < cos_max:
                out[pos, 26:28] = (1.0, cos_a)
                continue
        surface = D - R
        if surface > max_range or surface < min_range:
            out[pos, 26:28] = (2.0, surface)
            continue
        if not convex and _blocked(walls, rx, ry, sx, sy, tol):
            out[pos, 26] = 3.0
            continue
        c_lo, c_hi = e_lo + m, e_hi - m
        if c_lo > c_hi:
            c_lo = c_hi = (e_lo + e_hi) / 2.0
        sig_a = max(math.hypot(sig_h, math.degrees(sig_xy / D)), 1e-6)
        U = k_sig * sig_a if math.isnan(chunk_u) else chunk_u
        p_w, nu_w = math.nan, 0.0
        if not math.isnan(wnx):
            pw = wc - wnx * sx - wny * sy
            if pw > 0:
                p_w = pw
                nu_w = _wrap180f(math.degrees(math.atan2(wny, wnx)) - beta)
        s_t = math.hypot(s0, nk * (D * 1e-3) ** 2)
        s_t = math.hypot(s_t, surf)
        beta -= h_shift
        out[pos, :26] = [
            D, beta, c_lo, c_hi, e_lo - m, e_hi + m, U, sig_a, gate, math.radians(nu),
            D * cos_nu, float(is_pole), D - R, curv, p_w, math.radians(nu_w), cos_a, R, e_lo,
            e_hi, e_hi - e_lo, s_t, 1.0 / (s_t * s_t), gate + k_sig * s_t, lam_t, lam_w,
        ]  # fmt: skip
        ctx = U + ctx_deg
        out[pos, 28] = float(e_lo - ctx < _wrap180f(h - a_first - beta) < e_hi + ctx)
    return out


NOMINAL_RATE_DEG_S = 6.0 * 360.0
_BIN_PER_DEG = 2
_N_BINS = 360 * _BIN_PER_DEG


def _rotation_rate(t_all: F64, a_all: F64) -> float:
    span_t = float(t_all[-1] - t_all[0])
    if t_all.size > 100 and span_t > 0:
        r_meas = ((float(a_all[-1]) - float(a_all[0])) % 360.0) / span_t
        if 0.3 * NOMINAL_RATE_DEG_S < r_meas < 3.0 * NOMINAL_RATE_DEG_S:
            return r_meas
    return NOMINAL_RATE_DEG_S


def _bin_pieces(row: list[float], context_deg: float) -> tuple[int, int, int, int]:
    ctx = row[_U] + context_deg
    b0 = math.floor((row[_BETA] + row[_ELO] - ctx) * _BIN_PER_DEG)
    b1 = math.floor((row[_BETA] + row[_EHI] + ctx) * _BIN_PER_DEG) + 1
    if b1 - b0 >= _N_BINS:
        return 0, _N_BINS, 0, 0
    b0 %= _N_BINS
    b1 = b0 + (b1 - b0 if b1 > b0 else b1 - b0 + _N_BINS)
    return (b0, b1, 0, 0) if b1 <= _N_BINS else (b0, _N_BINS, 0, b1 - _N_BINS)


def _grid(u_max: float, step: float, max_grid: int) -> tuple[float, int]:
    n_half = 0 if u_max < step / 2 else math.ceil(u_max / step)
    if 2 * n_half + 1 > max_grid:
        n_half = (max_grid - 1) // 2
        step = u_max / n_half
    return step, n_half


def naive_predict_window(  # noqa: PLR0917 - the kernel's positional arguments
    t_all: F64,
    a_all: F64,
    d_all: F64,
    ref_tab: F64,
    idx: INT,
    pri_tab: F64,
    walls: F64,
    convex: bool,
    h: float,
    search_scale: float,
    chunk_u: float,
    figures: F64,
    *,
    stages: dict[str, Stage] | None = None,
    calls: dict[str, list[tuple[Any, ...]]] | None = None,
) -> tuple[F64, INT, F64, F64, F64, INT, F64]:
    """``_predict_window``: 0.4.2's ``_prepare`` after its checks, the prediction and the
    windows from ``stages`` (``_predict_refs``, ``_window``; default :func:`naive_predict`,
    :func:`naive_window`), their arguments appended to ``calls[name]`` when given."""
    use: dict[str, Stage] = {"_predict_refs": naive_predict, "_window": naive_window}
    use.update(stages or {})

    def run(name: str, *args: Any) -> Any:
        if calls is not None:
            calls.setdefault(name, []).append(
                tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
            )
        return use[name](*args)

    out = run(
        "_predict_refs", ref_tab, idx, pri_tab, walls, convex, h, float(a_all[0]),
        search_scale, chunk_u, figures,
    )  # fmt: skip
    rows = out[out[:, _NPRED] == 0.0]
    rate = _rotation_rate(t_all, a_all)
    if rows.shape[0] == 0:
        empty = np.empty(0)
        return out, np.empty(0, np.intp), empty, empty, empty, np.zeros(0, np.intp), (
            np.array([rate, figures[14], 0.0])
        )  # fmt: skip
    pieces = np.array([_bin_pieces(r, float(figures[12])) for r in rows.tolist()], np.intp)
    gid, xi, t, d, counts = run(
        "_window", t_all, a_all, d_all, h, np.ascontiguousarray(rows[:, _BETA]), pieces,
        rows[:, _NPRED + 2] > 0.0, rate,
    )  # fmt: skip
    step, n_half = _grid(float(rows[:, _U].max()), float(figures[14]), int(figures[15]))
    return out, gid, xi, t, d, counts, np.array([rate, step, float(n_half)])


def naive_extract_batch(  # noqa: PLR0917 - the kernel's positional arguments
    t_cat: F64,
    a_cat: F64,
    d_cat: F64,
    ref_cat: F64,
    walls_cat: F64,
    idx_cat: INT,
    pri_cat: F64,
    job_at: INT,
    job_fig: F64,
    predict_figures: F64,
    score_figures: F64,
    decide_figures: F64,
    *,
    stages: dict[str, Stage] | None = None,
    calls: dict[str, list[tuple[Any, ...]]] | None = None,
) -> F64:
    """``_extract_batch``: the jobs prepared one by one, then the ones with returns in
    their windows stacked with numpy and scored together, as the Python of ``_prepare``,
    ``_batch`` and ``_score`` did it before the kernel, then the verdicts; ``_predict_window``,
    ``_score_batch`` and ``_decide_targets`` from ``stages`` (default
    :func:`naive_predict_window`, :func:`naive_score_batch`, :func:`naive_decide_targets`),
    their arguments appended to ``calls[name]`` when given."""
    use: dict[str, Stage] = {
        "_predict_window": naive_predict_window,
        "_score_batch": naive_score_batch,
        "_decide_targets": naive_decide_targets,
    }
    use.update(stages or {})

    def run(name: str, *args: Any) -> Any:
        if calls is not None:
            calls.setdefault(name, []).append(
                tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
            )
        return use[name](*args)

    n_jobs = job_at.shape[0]
    pred = np.zeros((idx_cat.shape[0], _NPRED + 3))
    n_ret = np.zeros(idx_cat.shape[0], np.intp)
    grids = np.zeros((n_jobs, 3))
    first = np.full(n_jobs, -1, np.intp)
    rows: list[list[float]] = []
    parts: list[tuple[INT, F64, F64, F64]] = []
    coupled: list[bool] = []
    for j, (r0, r1, f0, f1, w0, w1, i0, i1) in enumerate(job_at.tolist()):
        h, scale, chunk_u, d_off, convex, coupled_j = job_fig[j].tolist()
        out, gid, xi, t, d, counts, grid = run(
            "_predict_window", t_cat[r0:r1], a_cat[r0:r1], d_cat[r0:r1], ref_cat[f0:f1],
            idx_cat[i0:i1], pri_cat[i0:i1], walls_cat[w0:w1], convex > 0.0, h, scale,
            chunk_u, predict_figures,
        )  # fmt: skip
        pred[i0:i1] = out
        grids[j] = grid
        cand = np.flatnonzero(out[:, _NPRED] == 0.0)
        n_ret[i0 + cand] = counts
        if cand.shape[0] == 0 or gid.shape[0] == 0:
            continue
        rate, step, n_half = grid.tolist()
        first[j] = len(rows)
        rows += [
            [*r, step, float(int(n_half)), d_off, rate, float(len(parts))]
            for r in out[cand, :_NPRED].tolist()
        ]
        parts.append((gid + first[j], xi, t, d))
        coupled.append(coupled_j > 0.0)
    if not parts:
        table = np.empty((0, _N_TABLE))
        return run(  # type: ignore[no-any-return]
            "_decide_targets", pred, n_ret, grids, first, table, job_at, job_fig, decide_figures
        )
    table = run(
        "_score_batch", np.concatenate([p[0] for p in parts]),
        *(np.concatenate([p[q] for p in parts]) for q in (1, 2, 3)),
        np.array(rows, dtype=np.float64), np.array([p[0].shape[0] for p in parts], np.intp),
        np.array(coupled, dtype=np.bool_), score_figures,
    )  # fmt: skip
    return run(  # type: ignore[no-any-return]
        "_decide_targets", pred, n_ret, grids, first, table, job_at, job_fig, decide_figures
    )


def naive_decide_targets(  # noqa: PLR0917 - the kernel's positional arguments
    pred: F64,
    n_ret: INT,
    grids: F64,
    first: INT,
    table: F64,
    job_at: INT,
    job_fig: F64,
    figures: F64,
) -> F64:
    """``_decide_targets``: 0.4.2's ``_verdicts``, ``_rejection`` and ``_decide`` in plain
    Python over the tables as lists, their reasons as the kernel's codes and figures."""
    ev_min, ambiguity, need_plate, need_pole, inflation2, k_sig = figures.tolist()[:6]
    out = np.full((pred.shape[0], _N_OUT), math.nan)
    out[:, _O_WHY] = 0.0
    out[:, _O_N] = 0.0
    out[:, _O_SCORE] = -math.inf
    P, T = pred.tolist(), table.tolist()
    for j, (*_, i0, i1) in enumerate(job_at.tolist()):
        h, _, _, d_off, _, _ = job_fig[j].tolist()
        rate = float(grids[j, 0])
        beam_floor = rate / 3000.0 / math.sqrt(24.0)
        cand = [i for i in range(i0, i1) if P[i][_NPRED] == 0.0]
        for i in range(i0, i1):
            if P[i][_NPRED] != 0.0:
                out[i, _O_WHY], out[i, _O_F1] = P[i][_NPRED], P[i][_NPRED + 1]
        for c, i in enumerate(cand):
            if n_ret[i] == 0:
                out[i, _O_WHY] = 4.0
                continue
            tab, row, o = T[int(first[j]) + c], P[i], out[i]
            o[_O_EV] = ev = tab[_EV]
            U = row[_U]
            if ev >= ev_min and tab[_GAP] < ambiguity:
                o[[_O_WHY, _O_F1, _O_F2]] = 5.0, U, tab[_GAP]
                continue
            if ev <= -ev_min:
                o[[_O_WHY, _O_F1]] = 6.0, ev
                continue
            if tab[_OCCL]:
                o[[_O_WHY, _O_F1]] = 7.0, tab[_N_NEAR]
                continue
            if tab[_SUSPECT] and not tab[_MISM] and ev < ev_min:
                o[[_O_WHY, _O_F1]] = 8.0, ev
                continue
            if tab[_MISM]:
                o[[_O_WHY, _O_F1, _O_F2]] = 9.0, tab[_WALL_FIT], tab[_C_WALL]
                continue
            is_pole = row[_POLE] > 0
            D = row[_D]
            n_sel, n_good, n_near_c, n_used, n_rej = map(int, tab[_FIT_N : _FIT_N + 5])
            need = int(need_pole if is_pole else need_plate)
            o[_O_F1] = ev
            if n_good < need:
                if n_near_c:
                    o[[_O_WHY, _O_F1]] = 10.0, n_near_c
                elif not n_sel:
                    o[[_O_WHY, _O_F1, _O_F2]] = 11.0, ev, U
                else:
                    o[[_O_WHY, _O_F1, _O_F2]] = 12.0, n_good, need
                continue
            rng_mm, var_rng, sig_ang, psi, rms, tc, turn, var_turn = tab[_FIT : _FIT + 8]
            if n_used <= 1:
                var_rng *= inflation2
            if is_pole:
                sigma_mm = math.sqrt(var_rng)
                sig_ang = max(sig_ang, beam_floor)
            else:
                sig_ang = tab[_S_HAT]
                cos_a = row[_COSA]
                tan_a = math.sqrt(max(1.0 - cos_a * cos_a, 0.0)) / cos_a
                s_lat = D * math.radians(sig_ang) * tan_a
                sigma_mm = math.sqrt(var_rng + s_lat * s_lat)
            if n_used < need or not math.isfinite(rng_mm):
                o[_O_WHY] = 13.0
            elif n_rej >= 2 and n_rej >= n_used:
                o[[_O_WHY, _O_F1, _O_F2]] = 14.0, n_used, n_rej
            elif abs(rng_mm - D) > row[_GATE] + k_sig * math.sqrt(var_rng):
                o[[_O_WHY, _O_F1, _O_F2]] = 15.0, rng_mm, D
            else:
                o[_O_RANGE] = rng_mm
                o[_O_ANGLE] = (h + tab[_D_HAT] - row[_BETA] - math.degrees(psi)) % 360.0
                o[_O_T] = tc - math.degrees(psi) / rate
                o[_O_SIGMA] = sigma_mm
                o[_O_SIGA] = sig_ang
                dtot = d_off + tab[_D_HAT]
                o[_O_DELTA] = dtot
                o[_O_SCORE] = 0.5 * ev - 0.5 * (dtot / row[_SIGA]) ** 2
                o[_O_N] = n_used
                o[_O_RMS] = rms
                if not is_pole and var_turn > 0.0:
                    o[_O_FACING] = (row[_BETA] + math.degrees(row[_NUR] + turn)) % 360.0
                    o[_O_SIGF] = math.degrees(math.sqrt(var_turn))
    return out
