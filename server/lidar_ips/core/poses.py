"""The engine's output: one published pose per revolution (:class:`PoseRecord`).

Its own module so that the stages that read poses (the smoother, the outputs) need not import
the engine, which imports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from lidar_ips.core.observations import RangeObservation, ReferenceStatus
from lidar_ips.core.wall_motion import WallVelocity

F64 = npt.NDArray[np.float64]

Quality = Literal["ok", "degraded", "coasting", "acquiring", "reinit"]
"""``ok``: >= 3 references fused this revolution; ``degraded``: 1-2 (the track carries the
rest); ``coasting``: none (pure prediction); ``acquiring``: no fix yet (x, y NaN);
``reinit``: this revolution (re)started the track."""


@dataclass(frozen=True)
class PoseRecord:
    """One published pose. ``cov`` (2, 2) mm^2; ``sigma_mm`` the 1-sigma semi-major axis;
    ``refs_used`` reference ids fused this revolution; ``residual_rms_mm`` RMS of the range
    innovations (ours) or trilateration residuals (paper); ``statuses`` why other references
    were not used."""

    t_s: float
    x_mm: float
    y_mm: float
    heading_deg: float
    sigma_mm: float
    cov: F64
    refs_used: tuple[str, ...]
    residual_rms_mm: float
    quality: Quality
    revolution: int
    statuses: tuple[ReferenceStatus, ...] = ()
    observations: tuple[RangeObservation, ...] = ()
    """The raw (uncorrected) observations fused this revolution (calibration uses them)."""
    velocity: WallVelocity | None = None
    """The velocity measured from the walls and fused this revolution (the smoother fuses it
    too), or None."""
    smoothed: bool = False
    """True for a pose of the offline smoother (:meth:`PositioningEngine.smooth`), which used
    data after ``t_s`` too: not what a live engine could have published at ``t_s``."""

    @property
    def has_fix(self) -> bool:
        return math.isfinite(self.x_mm) and math.isfinite(self.y_mm)
