"""De-skew: a revolution re-expressed as a still node at one instant would have seen it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lidar_ips.core.deskew import beam_pass_times, deskewed
from lidar_ips.core.x2 import Revolution


@given(
    st.floats(-2000.0, 2000.0),
    st.floats(-2000.0, 2000.0),
    st.floats(0.0, 360.0),
    st.lists(
        st.tuples(st.floats(0.0, 360.0), st.floats(0.0, 12000.0), st.floats(0.0, 0.17)),
        min_size=1,
        max_size=40,
    ),
)
def test_deskewing_by_velocity_keeps_every_return_where_it_was(
    vx: float, vy: float, heading: float, returns: list[tuple[float, float, float]]
) -> None:
    """A return seen at time t from p(t) = p(t0) + v (t - t0) lies where the de-skewed
    return, seen from p(t0), puts it (closed form, room frame); no-returns stay no-returns."""
    a = np.array([r[0] for r in returns])
    d = np.array([r[1] if r[1] > 50.0 else 0.0 for r in returns])
    t = np.array([r[2] for r in returns])
    rev = Revolution(0, True, 0.0, t, a, d, 6.0, 6.0)
    t0 = 0.085
    v = np.array([vx, vy])
    out = deskewed(rev, t0, heading_deg=heading, velocity_mm_s=v)
    ok = d > 0
    assert np.all(out.distance_mm[~ok] == 0.0)
    assert np.all((out.angle_deg >= 0.0) & (out.angle_deg < 360.0))
    phi = np.radians(heading - a[ok])
    seen = v * (t[ok, None] - t0) + d[ok, None] * np.column_stack([np.cos(phi), np.sin(phi)])
    phi2 = np.radians(heading - out.angle_deg[ok])
    again = out.distance_mm[ok, None] * np.column_stack([np.cos(phi2), np.sin(phi2)])
    np.testing.assert_allclose(again, seen, atol=1e-6)
    np.testing.assert_array_equal(out.t_s, t)  # the beams' times stay


@pytest.mark.kernel
@given(st.integers(0, 2**32 - 1), st.integers(1, 600), st.booleans())
def test_beam_pass_times_are_the_nearest_return_s(seed: int, n: int, none_valid: bool) -> None:
    """The kernel against the numpy it replaced (the engine's prediction of when the beam
    passes each reference): returns only, or every sample when there is none."""
    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0.0, 360.0, n))
    t = np.linspace(0.0, 0.166, n)
    d = np.where(rng.random(n) < 0.2, 0.0, 1000.0) * (0.0 if none_valid else 1.0)
    pred = rng.uniform(-10.0, 370.0, 4)
    ret = d > 0
    ang, ts = (a[ret], t[ret]) if np.any(ret) else (a, t)
    want = ts[np.argmin(np.abs((ang[None, :] - pred[:, None] + 180.0) % 360.0 - 180.0), axis=1)]
    np.testing.assert_array_equal(beam_pass_times(a, t, d, pred), want)
