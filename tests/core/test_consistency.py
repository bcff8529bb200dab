"""The consistency checks' kernels against the numpy code they replaced (an oracle here)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.consistency import bearing_scores, range_scores

pytestmark = pytest.mark.kernel
F = np.ndarray


def _range_oracle(  # noqa: PLR0917 - the kernel's arguments, as arrays
    dt: F, d: F, rng: F, sig: F, map_var: float, vc: F, p0: F
) -> F:
    """0.4.2's ``PositioningEngine._inconsistent`` after its prediction (numpy)."""
    h = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1.0)
    H = d / h[:, None]
    nu = rng - h
    R = sig**2 + map_var + dt**2 * np.einsum("ni,ij,nj->n", H, vc, H)
    info_all = np.linalg.inv(p0) + H.T @ (H / R[:, None])
    b_all = (H / R[:, None]).T @ nu
    z = np.zeros(len(dt))
    for i in range(len(dt)):
        a = info_all - np.outer(H[i], H[i]) / R[i]
        b = b_all - H[i] * nu[i] / R[i]
        dx = np.linalg.solve(a, b)
        var = R[i] + H[i] @ np.linalg.solve(a, H[i])
        z[i] = abs(nu[i] - H[i] @ dx) / math.sqrt(var)
    return z


def _bearing_oracle(  # noqa: PLR0917 - the kernel's arguments, as arrays
    dt: F, d: F, angle: F, sigma: F, cov: F, psi0: float, omega: float, p: F
) -> F:
    """0.4.2's ``PositioningEngine._inconsistent_bearing`` after its prediction."""
    d2 = np.maximum(np.sum(d * d, axis=1), 1.0)
    g = np.stack([d[:, 1] / d2, -d[:, 0] / d2], axis=1)
    s = sigma**2 + np.einsum("ni,ij,nj->n", g, cov, g)
    nu = np.array(
        [
            math.remainder(a + math.atan2(y, x) - psi0 - omega * t, math.tau)
            for a, (x, y), t in zip(angle, d, dt, strict=True)
        ]
    )
    hh = np.stack([np.ones_like(dt), dt], axis=1)
    info = np.linalg.inv(p) + hh.T @ (hh / s[:, None])
    b = (hh / s[:, None]).T @ nu
    z = np.zeros(len(dt))
    for j in range(len(dt)):
        a = info - np.outer(hh[j], hh[j]) / s[j]
        x = np.linalg.solve(a, b - hh[j] * nu[j] / s[j])
        var = s[j] + hh[j] @ np.linalg.solve(a, hh[j])
        z[j] = abs(nu[j] - hh[j] @ x) / math.sqrt(var)
    return z


def _spd(rng: np.random.Generator, scale: float) -> F:
    a = rng.normal(0.0, 1.0, (2, 2))
    return (a @ a.T + 0.5 * np.eye(2)) * scale


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(3, 7))
def test_range_scores_match_the_numpy_oracle(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    dt = rng.uniform(-0.08, 0.08, n)
    d = rng.uniform(-5000.0, 5000.0, (n, 2))
    r = np.hypot(d[:, 0], d[:, 1]) + rng.normal(0.0, 30.0, n)
    sig = rng.uniform(1.0, 10.0, n)
    vc, p0 = _spd(rng, 1e4), _spd(rng, 400.0)
    want = _range_oracle(dt, d, r, sig, 900.0, vc, p0)
    got = range_scores(
        dt, d[:, 0].copy(), d[:, 1].copy(), r, sig, 900.0,
        vc[0, 0], vc[0, 1], vc[1, 1], p0[0, 0], p0[0, 1], p0[1, 1],
    )  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 7))
def test_bearing_scores_match_the_numpy_oracle(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    dt = rng.uniform(-0.08, 0.08, n)
    d = rng.uniform(-5000.0, 5000.0, (n, 2))
    angle = rng.uniform(0.0, math.tau, n)
    sigma = rng.uniform(0.001, 0.02, n)
    cov, p = _spd(rng, 400.0), _spd(rng, 1e-4)
    psi0, omega = float(rng.uniform(-3.0, 3.0)), float(rng.normal(0.0, 0.5))
    want = _bearing_oracle(dt, d, angle, sigma, cov, psi0, omega, p)
    got = bearing_scores(
        dt, d[:, 0].copy(), d[:, 1].copy(), angle, sigma, cov[0, 0], cov[0, 1], cov[1, 1],
        psi0, omega, p[0, 0], p[0, 1], p[1, 1],
    )  # fmt: skip
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_one_wrong_range_has_the_largest_score() -> None:
    """Four ranges from (2000, 2000), one 120 mm long (a surface in front of the plate)."""
    refs = np.array([[0.0, 0.0], [6000.0, 0.0], [6000.0, 5000.0], [0.0, 5000.0]])
    d = np.array([2000.0, 2000.0]) - refs
    r = np.hypot(d[:, 0], d[:, 1]) + np.array([1.0, -2.0, 120.0, 0.5])
    z = range_scores(
        np.zeros(4), d[:, 0].copy(), d[:, 1].copy(), r, np.full(4, 2.0), 0.0,
        0.0, 0.0, 0.0, 2500.0, 0.0, 2500.0,
    )  # fmt: skip
    assert int(np.argmax(z)) == 2  # the others' fixes carry the wrong range too: also high
    keep = [0, 1, 3]
    rest = range_scores(
        np.zeros(3), d[keep, 0].copy(), d[keep, 1].copy(), r[keep], np.full(3, 2.0), 0.0,
        0.0, 0.0, 0.0, 2500.0, 0.0, 2500.0,
    )  # fmt: skip
    assert float(np.max(rest)) < 3.0  # without it, the revolution is consistent


def test_degenerate_priors_give_no_scores() -> None:
    one = np.ones(3)
    assert range_scores(one, one, one, one, one, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).size == 0
    args = (one, one, one, one, one, 1.0, 0.0, 1.0, 0.0, 0.0)
    assert bearing_scores(*args, 1.0, 1.0, 1.0).size == 0  # singular heading prior
