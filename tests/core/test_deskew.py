"""De-skew: a revolution re-expressed as a still node at one instant would have seen it."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from lidar_ips.core.deskew import deskewed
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
