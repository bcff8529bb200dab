"""The tracker's maths as plain Python over lists: the oracle of the compiled kernels of
:mod:`lidar_ips.core.tracking` (the implementation of 0.4.2, before the kernels).

:class:`NaiveTracker` starts from a :meth:`Tracker.to_state` and is fed the same
measurements, in time order, past the tracker's admission checks (they stay in the
tracker); ``tests/core/test_tracking.py`` compares the two after every step. Each update
returns ``(status, innovation, nis, weight)`` as the tracker's :class:`UpdateResult`.
Covariances are the 10 unique entries of a symmetric 4x4 in the order
xx xy xu xv yy yu yv uu uv vv.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from lidar_ips.core.tracking import TrackerConfig, _transition_matrix

_N_MODELS = 4
_TWO_PI = 2.0 * math.pi
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_MU_FLOOR = 1e-300


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(a + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - math.pi


def predict_cv(  # noqa: PLR0917
    m: list[float], p: list[float], dt: float, q: float, cross: float = 1.0, v0_2: float = 1.0
) -> tuple[list[float], list[float]]:
    """CV prediction, ``Q = Qt (x) q (c I + (1 - c) u u')``."""
    x, y, u, v = m
    pxx, pxy, pxu, pxv, pyy, pyu, pyv, puu, puv, pvv = p
    dt2 = dt * dt
    if cross == 1.0:
        sxx = syy = q
        sxy = 0.0
    else:
        s2 = u * u + v * v
        c = 1.0 - s2 / (s2 + v0_2) * (1.0 - cross)
        k = q * (1.0 - c) / s2 if s2 > 0.0 else 0.0
        sxx = q * c + k * u * u
        syy = q * c + k * v * v
        sxy = k * u * v
    h2 = 0.5 * dt2
    h3 = dt2 * dt / 3.0
    return (
        [x + dt * u, y + dt * v, u, v],
        [
            pxx + dt * (2.0 * pxu) + dt2 * puu + sxx * h3,
            pxy + dt * (pxv + pyu) + dt2 * puv + sxy * h3,
            pxu + dt * puu + sxx * h2,
            pxv + dt * puv + sxy * h2,
            pyy + dt * (2.0 * pyv) + dt2 * pvv + syy * h3,
            pyu + dt * puv + sxy * h2,
            pyv + dt * pvv + syy * h2,
            puu + sxx * dt,
            puv + sxy * dt,
            pvv + syy * dt,
        ],
    )


def predict_stationary(
    m: list[float], p: list[float], dt: float, q_pos: float, v_var: float
) -> tuple[list[float], list[float]]:
    qd = q_pos * dt
    return (
        [m[0], m[1], 0.0, 0.0],
        [p[0] + qd, p[1], 0.0, 0.0, p[4] + qd, 0.0, 0.0, v_var, 0.0, v_var],
    )


def moment_match(
    w: Sequence[float], ms: list[list[float]], ps: list[list[float]]
) -> tuple[list[float], list[float]]:
    """``m = sum w_i m_i``, ``P = sum w_i (P_i + d_i d_i')``."""
    mean = [sum(wi * mi[k] for wi, mi in zip(w, ms, strict=True)) for k in range(4)]
    pairs = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))
    out = [0.0] * 10
    for wi, mi, pi in zip(w, ms, ps, strict=True):
        d = [mi[k] - mean[k] for k in range(4)]
        for n, (a, b) in enumerate(pairs):
            out[n] += wi * pi[n] + wi * d[a] * d[b]
    return mean, out


class NaiveTracker:
    """The filter of :class:`lidar_ips.core.tracking.Tracker` on lists."""

    def __init__(self, state: dict[str, Any]) -> None:
        cfg = TrackerConfig.from_dict(state["config"])
        self.q = (
            cfg.stationary_q_mm2_s,
            cfg.near_static_q_mm2_s3,
            cfg.walking_q_mm2_s3,
            cfg.manoeuvre_q_mm2_s3,
        )
        self.cross = (1.0, 1.0, cfg.walking_cross_q_ratio, cfg.manoeuvre_cross_q_ratio)
        self.v0_2 = cfg.anisotropy_speed_mm_s**2
        self.v_var = cfg.stationary_velocity_sigma_mm_s**2
        self.rates = tuple(tuple(float(v) for v in row) for row in cfg.mode_switch_rates_hz)
        self.cfg = cfg
        self.t = float(state["t"])
        self.t_mix = float(state["t_mix"])
        self.m = [list(map(float, m)) for m in state["models"]]
        self.p = [list(map(float, p)) for p in state["covariances"]]
        self.mu = [float(v) for v in state["mode_probabilities"]]
        self.t_head = float(state["heading"]["t"])
        self.h = [list(map(float, h)) for h in state["heading"]["models"]]
        self.hmu = [float(v) for v in state["heading"]["mode_probabilities"]]

    # ------------------------------------------------------------------ translation

    def _predict_all(
        self, ms: list[list[float]], ps: list[list[float]], dt: float
    ) -> tuple[list[list[float]], list[list[float]]]:
        out_m, out_p = [], []
        for j in range(_N_MODELS):
            if j == 0:
                mj, pj = predict_stationary(ms[j], ps[j], dt, self.q[0], self.v_var)
            else:
                mj, pj = predict_cv(ms[j], ps[j], dt, self.q[j], self.cross[j], self.v0_2)
            out_m.append(mj)
            out_p.append(pj)
        return out_m, out_p

    def advance(self, t: float) -> None:
        """Mix (``c_j = sum_i Pi_ij mu_i``, ``w_ij = Pi_ij mu_i / c_j``) if a cycle has
        elapsed, then predict every model to ``t``."""
        mixed = False
        if t - self.t_mix >= self.cfg.mix_interval_s:
            pi = np.asarray(_transition_matrix(self.rates, round((t - self.t_mix) * 1000.0)))
            c = [sum(pi[i, j] * self.mu[i] for i in range(_N_MODELS)) for j in range(_N_MODELS)]
            mixed_states = [
                moment_match(
                    [pi[i, j] * self.mu[i] / c[j] for i in range(_N_MODELS)], self.m, self.p
                )
                for j in range(_N_MODELS)
            ]
            self.m = [s[0] for s in mixed_states]
            self.p = [s[1] for s in mixed_states]
            self.mu = [cj / sum(c) for cj in c]
            self.t_mix = t
            mixed = True
        dt = t - self.t
        if dt <= 0.0 and not mixed:
            return
        self.m, self.p = self._predict_all(self.m, self.p, max(dt, 0.0))
        self.t = max(self.t, t)

    def _reweight(
        self, dist: list[float], lik: list[float], gate: float, floor: float
    ) -> tuple[str, list[float], float] | None:
        """Gate, Huber factors and the mode posterior (None: rejected)."""
        if min(dist) > gate:
            return None
        k = self.cfg.huber_k
        best = max(range(_N_MODELS), key=self.mu.__getitem__)
        status, weight = "accepted", 1.0
        new_mu = []
        factors = []
        for j in range(_N_MODELS):
            new_mu.append(self.mu[j] * ((1.0 - self.cfg.outlier_probability) * lik[j] + floor))
            factors.append(dist[j] / k if dist[j] > k else 1.0)
            if dist[j] > k and j == best:
                status, weight = "inflated", k / dist[j]
        self.mu = [max(v / sum(new_mu), _MU_FLOOR) for v in new_mu]
        return status, factors, weight

    def update_range(
        self, t: float, rx: float, ry: float, r: float, sig: float
    ) -> tuple[str, float, float, float]:
        """Scalar EKF per model: ``S = H P H' + R``, Huber ``S' = S |z| / k``."""
        self.advance(t)
        rr = sig * sig
        pre = []
        for mj, pj in zip(self.m, self.p, strict=True):
            dx, dy = mj[0] - rx, mj[1] - ry
            h = math.hypot(dx, dy)
            hx, hy = (0.0, 0.0) if h < 1e-6 else (dx / h, dy / h)
            a = [pj[0] * hx + pj[1] * hy, pj[1] * hx + pj[4] * hy]
            a += [pj[2] * hx + pj[5] * hy, pj[3] * hx + pj[6] * hy]
            s = a[0] * hx + a[1] * hy + rr
            pre.append((a, s, r - h, abs(r - h) / math.sqrt(s), h))
        h_mix = sum(self.mu[j] * pre[j][4] for j in range(_N_MODELS))
        h2_mix = sum(self.mu[j] * (pre[j][1] + pre[j][4] ** 2) for j in range(_N_MODELS))
        innov = r - h_mix
        nis = innov * innov / max(h2_mix - h_mix * h_mix, 1e-300)
        dist = [x[3] for x in pre]
        lik = [math.exp(-0.5 * x[3] ** 2) / (_SQRT_2PI * math.sqrt(x[1])) for x in pre]
        floor = self.cfg.outlier_probability / self.cfg.outlier_span_mm
        done = self._reweight(dist, lik, self.cfg.gate_sigma, floor)
        if done is None:
            return "rejected_gate", innov, nis, 0.0
        status, factors, weight = done
        pairs = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))
        for j in range(_N_MODELS):
            a, s, nu, _, _ = pre[j]
            s *= factors[j]
            self.m[j] = [self.m[j][i] + a[i] * nu / s for i in range(4)]
            self.p[j] = [self.p[j][n] - a[x] * a[y] / s for n, (x, y) in enumerate(pairs)]
        return status, innov, nis, weight

    def update_velocity(
        self, t: float, z: Sequence[float], r: np.ndarray
    ) -> tuple[str, float, float, float]:
        """Linear update of every model's velocity, ``H = [0 I]``, Huber on the
        Mahalanobis distance."""
        self.advance(t)
        rm = 0.5 * (r + r.T)
        pre = []
        for mj, pj in zip(self.m, self.p, strict=True):
            s = np.array([[pj[7], pj[8]], [pj[8], pj[9]]]) + rm
            nu = np.array([z[0] - mj[2], z[1] - mj[3]])
            pre.append((s, nu, float(nu @ np.linalg.solve(s, nu))))
        d2 = [x[2] for x in pre]
        dist = [math.sqrt(max(v, 0.0)) for v in d2]
        lik = [math.exp(-0.5 * x[2]) / (_TWO_PI * math.sqrt(np.linalg.det(x[0]))) for x in pre]
        cfg = self.cfg
        gate = math.sqrt(-2.0 * math.log(math.erfc(cfg.gate_sigma / math.sqrt(2.0))))
        done = self._reweight(dist, lik, gate, cfg.outlier_probability / cfg.outlier_span_mm_s**2)
        if done is None:
            return "rejected_gate", min(dist), min(d2), 0.0
        status, factors, weight = done
        for j in range(_N_MODELS):
            s, nu, _ = pre[j]
            pm = _cov4(self.p[j])
            c = pm[:, 2:]  # P H'
            k = c @ np.linalg.inv(s * factors[j])
            self.m[j] = list(np.asarray(self.m[j]) + k @ nu)
            self.p[j] = list((pm - k @ c.T)[np.triu_indices(4)])
        return status, min(dist), min(d2), weight

    def predict_model(self, t: float, j: int) -> tuple[list[float], list[float]]:
        """Model ``j`` predicted to ``t`` (>= the filter time)."""
        if t <= self.t:
            return self.m[j], self.p[j]
        ms, ps = self._predict_all(self.m, self.p, t - self.t)
        return ms[j], ps[j]

    def predict(self, t: float) -> tuple[list[float], list[float]]:
        """The combined mean and covariance at ``t`` (>= the filter time)."""
        ms, ps = self.m, self.p
        if t > self.t:
            ms, ps = self._predict_all(ms, ps, t - self.t)
        return moment_match(self.mu, ms, ps)

    # ------------------------------------------------------------------ heading

    def _heading_pi(self, dt: float) -> tuple[float, float, float, float]:
        a, b = self.cfg.heading_switch_rates_hz
        e = math.exp(-(a + b) * dt) if dt > 0.0 else 1.0
        return (
            (b + a * e) / (a + b),
            a * (1 - e) / (a + b),
            b * (1 - e) / (a + b),
            (a + b * e) / (a + b),
        )

    @staticmethod
    def _predict_heading_model(h: list[float], dt: float, q: float) -> list[float]:
        psi, om, pp, pw, ww = h
        if dt <= 0.0:
            return list(h)
        return [
            wrap(psi + dt * om),
            om,
            pp + 2.0 * dt * pw + dt * dt * ww + q * dt**3 / 3.0,
            pw + dt * ww + q * dt * dt / 2.0,
            ww + q * dt,
        ]

    @staticmethod
    def _mix_heading(w0: float, w1: float, hs: Sequence[list[float]]) -> list[float]:
        h0, h1 = hs
        d = wrap(h1[0] - h0[0])
        om = w0 * h0[1] + w1 * h1[1]
        a0, b0, a1, b1 = -w1 * d, h0[1] - om, d - w1 * d, h1[1] - om
        return [
            wrap(h0[0] + w1 * d),
            om,
            w0 * (h0[2] + a0 * a0) + w1 * (h1[2] + a1 * a1),
            w0 * (h0[3] + a0 * b0) + w1 * (h1[3] + a1 * b1),
            w0 * (h0[4] + b0 * b0) + w1 * (h1[4] + b1 * b1),
        ]

    def predict_heading(self, t: float) -> list[float]:
        dt = t - self.t_head
        p00, _, p10, _ = self._heading_pi(dt)
        c0 = self.hmu[0] * p00 + self.hmu[1] * p10
        qs = (self.cfg.omega_q_steady_rad2_s3, self.cfg.omega_q_rad2_s3)
        preds = [self._predict_heading_model(self.h[j], dt, qs[j]) for j in range(2)]
        return self._mix_heading(c0, 1.0 - c0, preds)

    def update_bearing(
        self, t: float, rx: float, ry: float, a_deg: float, sig_deg: float
    ) -> tuple[str, float, float, float]:
        """``a = psi - atan2(ry - y, rx - x)``, the position a consider parameter."""
        self.advance(t)
        (x, y, _, _), c = moment_match(self.mu, self.m, self.p)
        dx, dy = rx - x, ry - y
        d2 = dx * dx + dy * dy
        g = np.array([dy / d2, -dx / d2])
        pxy = np.array([[c[0], c[1]], [c[1], c[4]]])
        rr = math.radians(sig_deg) ** 2 + float(g @ pxy @ g)
        return self.fuse_heading(t, wrap(math.radians(a_deg) + math.atan2(dy, dx)), rr)

    def fuse_heading(self, t: float, psi_meas: float, rr: float) -> tuple[str, float, float, float]:
        """Two-model IMM on the heading: mix, predict, update, reweight."""
        t_eff = max(t, self.t_head)
        dt = t_eff - self.t_head
        p00, p01, p10, p11 = self._heading_pi(dt)
        mu0, mu1 = self.hmu
        c0 = mu0 * p00 + mu1 * p10
        c1 = mu0 * p01 + mu1 * p11
        mixed = (
            self._mix_heading(mu0 * p00 / c0, mu1 * p10 / c0, self.h),
            self._mix_heading(mu0 * p01 / c1, mu1 * p11 / c1, self.h),
        )
        qs = (self.cfg.omega_q_steady_rad2_s3, self.cfg.omega_q_rad2_s3)
        preds = [self._predict_heading_model(mixed[j], dt, qs[j]) for j in range(2)]
        self.t_head = t_eff
        nus = [wrap(psi_meas - h[0]) for h in preds]
        ss = [h[2] + rr for h in preds]
        azs = [abs(nu) / math.sqrt(sj) for nu, sj in zip(nus, ss, strict=True)]
        nu_mix = wrap(psi_meas - self._mix_heading(c0, c1, preds)[0])
        d1 = wrap(preds[1][0] - preds[0][0])
        nis = nu_mix * nu_mix / (c0 * ss[0] + c1 * ss[1] + c0 * c1 * d1 * d1)
        if min(azs) > self.cfg.gate_sigma:
            self.h, self.hmu = preds, [c0, c1]
            return "rejected_gate", math.degrees(nu_mix), nis, 0.0
        k = self.cfg.huber_k
        lik, weights, new = [], [], []
        for j in range(2):
            psi, om, pp, pw, ww = preds[j]
            sj = ss[j] * (azs[j] / k if azs[j] > k else 1.0)
            lik.append(math.exp(-0.5 * azs[j] ** 2) / (_SQRT_2PI * math.sqrt(ss[j])))
            weights.append(k / azs[j] if azs[j] > k else 1.0)
            k0, k1 = pp / sj, pw / sj
            new.append(
                [
                    wrap(psi + k0 * nus[j]),
                    om + k1 * nus[j],
                    pp - pp * k0,
                    pw - pp * k1,
                    ww - pw * k1,
                ]
            )
        w0, w1 = c0 * lik[0], c1 * lik[1]
        self.hmu = [max(w0 / (w0 + w1), _MU_FLOOR), max(w1 / (w0 + w1), _MU_FLOOR)]
        self.h = new
        weight = weights[0] if self.hmu[0] >= self.hmu[1] else weights[1]
        return ("inflated" if weight < 1.0 else "accepted"), math.degrees(nu_mix), nis, weight


def _cov4(c: Sequence[float]) -> np.ndarray:
    xx, xy, xu, xv, yy, yu, yv, uu, uv, vv = c
    return np.array([[xx, xy, xu, xv], [xy, yy, yu, yv], [xu, yu, uu, uv], [xv, yv, uv, vv]])
