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
