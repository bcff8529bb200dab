"""The paper's pipeline as published, after its first fix (``--method paper``).

Per revolution: the targets are searched around the previous fix moved on by the last
fix-to-fix step (the paper has no motion model; the step is only for *finding* them), their
ranges go through the paper's EC, EMA, linear trilateration and RPUM
(:class:`lidar_ips.core.rpum.PaperRPUM`), and the fix is published with the Cramer-Rao
covariance of its ranges and the heading from the targets' bearings. The first fix comes
from the engine's acquisition, as for ours (the paper starts from a known pose).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from lidar_ips.core.extraction import (
    ExtractionConfig,
    ExtractionRequest,
    ExtractionSteps,
    PosePrior,
    ReferenceMap,
    widening_steps,
)
from lidar_ips.core.geometry import semi_major_mm
from lidar_ips.core.observations import ReferenceStatus, heading_from_observations
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.rpum import PaperRPUM
from lidar_ips.core.trilateration import crlb_cov, range_sigma_mm
from lidar_ips.core.x2 import Revolution

F64 = npt.NDArray[np.float64]

SEARCH_SIGMA_XY_MM = 60.0
"""The targets' search window around the guess (1 sigma, mm): a walk's change of pace."""
MAX_STEP_MM = 500.0
"""A fix-to-fix step beyond this (a re-found track, not a walk) is not carried on."""


class PaperStep(NamedTuple):
    """One revolution of the paper's pipeline: the published ``record`` (None: no fix, with
    the references' ``statuses``), the fix and heading to carry on."""

    record: PoseRecord | None
    statuses: tuple[ReferenceStatus, ...]
    fix: F64
    heading_deg: float


class PaperPipeline:
    """The paper's per-revolution pipeline over one node's revolutions (module docstring).

    ``ids``: the references' ids (the site's order); ``bearing_sigma_max_deg``: bearings
    less precise than this do not enter the heading."""

    def __init__(
        self,
        rpum: PaperRPUM,
        ids: tuple[str, ...],
        extraction: ExtractionConfig,
        *,
        update_references: bool,
        bearing_sigma_max_deg: float,
    ) -> None:
        self.rpum = rpum
        self.ids = ids
        self.extraction = extraction
        self.update_references = update_references
        self.bearing_sigma_max_deg = bearing_sigma_max_deg
        self._step = np.zeros(2)

    def ref_xy(self) -> F64:
        """The references' coordinates now (RPUM moves them)."""
        return self.rpum.ref_xy()

    def revolution(
        self, rev: Revolution, rmap: ReferenceMap, last_fix: F64, heading_deg: float
    ) -> ExtractionSteps[PaperStep]:
        """Search, EC + EMA + linear fix + RPUM, publish (module docstring)."""
        t_end = float(rev.t_s[-1])
        guess = last_fix + self._step
        prior = PosePrior(float(guess[0]), float(guess[1]), heading_deg, SEARCH_SIGMA_XY_MM, 1.0)
        obs, statuses = yield ExtractionRequest(
            rev.t_s, rev.angle_deg, rev.distance_mm, rmap, prior, config=self.extraction
        )
        if len(obs) < 3:
            obs, statuses = yield from widening_steps(
                rev.t_s, rev.angle_deg, rev.distance_mm, rmap, prior,
                config=self.extraction, scales=(1.0, 3.0),
            )  # fmt: skip
        ranges = np.full(len(self.ids), np.nan)
        for o in obs:
            ranges[o.ref_index] = o.range_mm
        xy, info = self.rpum.step(ranges, t_end)
        if not info.ok or not np.all(np.isfinite(xy)):
            return PaperStep(None, tuple(statuses), last_fix, heading_deg)
        new_fix = np.asarray(xy, np.float64).copy()
        step = new_fix - last_fix
        self._step = step if float(np.hypot(*step)) < MAX_STEP_MM else np.zeros(2)
        used = [o for o in obs if o.ref_index in info.used]
        ref = self.rpum.ref_xy()
        idx = [o.ref_index for o in used]
        sig = range_sigma_mm(np.hypot(*(ref[idx] - xy[None, :]).T))
        cov = crlb_cov(ref[idx], xy, sig)
        heading = heading_from_observations(
            ref, xy, used, self.bearing_sigma_max_deg, prior.heading_deg
        )
        res = info.residuals_mm[np.isfinite(info.residuals_mm)]
        rms = float(np.sqrt(np.mean(res**2))) if res.size else math.nan
        record = PoseRecord(
            t_s=t_end,
            x_mm=float(xy[0]),
            y_mm=float(xy[1]),
            heading_deg=heading,
            sigma_mm=semi_major_mm(cov),
            cov=cov,
            refs_used=tuple(self.ids[i] for i in idx),
            residual_rms_mm=rms,
            quality="ok" if len(used) >= 3 else "degraded",
            revolution=rev.index,
            statuses=tuple(statuses),
            observations=tuple(used),
        )
        return PaperStep(record, tuple(statuses), new_fix, heading)
