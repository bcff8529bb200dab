"""Observations passed between pipeline stages (extraction -> calibration/trilateration/tracking).

Room frame, mm, seconds on the node clock. Pure data; no behaviour beyond conversions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from lidar_ips.core.geometry import heading_from_bearings

F64 = npt.NDArray[np.float64]


class RejectReason(StrEnum):
    """Why a reference was not used in a revolution (reported per pose)."""

    NOT_VISIBLE = "not_visible"  # outside the sensor's range or behind the target's face
    OCCLUDED = "occluded"  # something nearer in the predicted bearing window
    TOO_FEW_SAMPLES = "too_few_samples"  # fewer returns on the target than a fit needs
    AMBIGUOUS = "ambiguous"  # more than one candidate surface in the window
    OUTLIER = "outlier"  # rejected by gating / the robust estimator


@dataclass(frozen=True)
class RangeObservation:
    """One measured range (and bearing) to one reference point.

    ``ref_index``: index into ``Site.reference_points``. ``t_s``: acquisition time of the
    sample at the target's centre (node clock). ``range_mm``: distance from the X2's
    rotation axis to the reference point (the plate's face centre, the pole's axis) as
    measured from the fitted surface. ``bearing_deg``: measured X2 angle of the
    target centre in degrees (clockwise, sensor frame), so heading can be tracked.
    ``sigma_mm``: 1-sigma range uncertainty of this observation. ``n_samples``: returns used.
    ``facing_deg`` / ``sigma_facing_deg``: plates only, the room direction the fitted face
    looks (deg, CCW from +x) from its returns alone, without the extraction's prior on the
    surveyed facing, and its 1-sigma; NaN for poles and for a plate seen with one return.
    """

    ref_index: int
    t_s: float
    range_mm: float
    x2_angle_deg: float
    sigma_mm: float
    sigma_angle_deg: float
    n_samples: int
    fit_rms_mm: float
    facing_deg: float = math.nan
    sigma_facing_deg: float = math.nan


@dataclass(frozen=True)
class ReferenceStatus:
    """What happened to one reference in one revolution."""

    ref_index: int
    used: bool
    reason: RejectReason | None = None
    detail: str = ""


def heading_from_observations(
    ref_xy: npt.NDArray[np.float64],
    xy: npt.NDArray[np.float64],
    obs: Sequence[RangeObservation],
    max_sigma_deg: float,
    fallback: float,
) -> float:
    """Heading (deg) from the X2 angles of the observations whose bearing is precise enough
    (``sigma_angle_deg <= max_sigma_deg``), seen from ``xy``:
    :func:`lidar_ips.core.geometry.heading_from_bearings` (``fallback`` when none is)."""
    good = [o for o in obs if o.sigma_angle_deg <= max_sigma_deg]
    return heading_from_bearings(
        ref_xy, xy, [o.ref_index for o in good], [o.x2_angle_deg for o in good], fallback
    )
