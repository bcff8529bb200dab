"""De-skew: a revolution as a still node would have seen it.

An X2 revolution takes about 0.17 s; a node walking at 1.4 m/s moves 23 cm in it and one
turning at 90 deg/s turns 15 degrees, so the returns of one revolution are not one scan of
one pose. The acquisition de-skews a turning node's revolutions to one heading before it
matches them against the map, and a moving node's revolution to one position before it
verifies a fix on it (the tracker itself predicts each return's pose instead).

Frames and units: room frame mm, X2 angles clockwise in degrees (``lidar_ips.core.x2``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import kernel, warmup_case
from lidar_ips.core.geometry import mod360_deg, room_to_sensor, sensor_to_room
from lidar_ips.core.x2 import Revolution

F64 = npt.NDArray[np.float64]


def deskewed(
    rev: Revolution,
    t0: float,
    *,
    omega_deg_s: float = 0.0,
    heading_deg: float = 0.0,
    velocity_mm_s: F64 | None = None,
) -> Revolution:
    """``rev`` as a still node at its pose of ``t0`` would have seen it. Turning at
    ``omega_deg_s``: X2 angles ``a - omega (t - t0)`` (room bearing ``heading(t) - a`` with
    ``heading(t) = heading(t0) + omega (t - t0)``). Moving at ``velocity_mm_s`` (room frame)
    with ``heading_deg`` at ``t0``: return ``i`` lies at ``p(t0) + v (t_i - t0) + d_i
    u(phi_i)`` (``phi_i`` its room bearing), so it is re-expressed as the range and X2 angle
    of ``r_i = v (t_i - t0) + d_i u(phi_i)``. Angles deg in [0, 360); no-returns (distance 0)
    stay so."""
    a = mod360_deg(rev.angle_deg - omega_deg_s * (rev.t_s - t0))
    if velocity_mm_s is None:
        return replace(rev, angle_deg=a)
    ok = rev.distance_mm > 0
    dt = rev.t_s - t0
    seen = sensor_to_room(
        a, rev.distance_mm, velocity_mm_s[0] * dt, velocity_mm_s[1] * dt, heading_deg
    )
    a_new, d_new = room_to_sensor(seen, 0.0, 0.0, heading_deg)
    return replace(rev, angle_deg=np.where(ok, a_new, a), distance_mm=np.where(ok, d_new, 0.0))


@kernel
def beam_pass_times(angle_deg: F64, t_s: F64, distance_mm: F64, predicted_deg: F64) -> F64:
    """For each X2 angle ``predicted_deg`` (k,), the time (s) of the return whose angle is
    nearest to it on the circle (``|((a - p + 180) mod 360) - 180|``, the first of equal
    ones): the instant the beam passes a reference. Returns only (``distance_mm`` > 0: a
    ring-start packet's zero sample is no measurement, its angle must not steer the
    prediction); every sample when the revolution has none. ``angle_deg``, ``t_s``,
    ``distance_mm``: the revolution's samples (n,)."""
    n = angle_deg.size
    any_return = False
    for i in range(n):
        if distance_mm[i] > 0:
            any_return = True
            break
    out = np.empty(predicted_deg.size)
    for k in range(predicted_deg.size):
        best = np.inf
        t_best = t_s[0] if n else np.nan
        for i in range(n):
            if any_return and not distance_mm[i] > 0:
                continue
            d = abs((angle_deg[i] - predicted_deg[k] + 180.0) % 360.0 - 180.0)
            if d < best:
                best = d
                t_best = t_s[i]
        out[k] = t_best
    return out


@warmup_case
def _warm() -> None:
    a = np.linspace(0.0, 359.0, 8)
    beam_pass_times(a, np.linspace(0.0, 0.16, 8), np.array([0.0, *([1000.0] * 7)]), a[:3])
