"""Offline smoothing of a finished track: the causal engine's poses, improved by the future.

The engine is causal: the pose at ``t`` uses data up to ``t`` only, as a live map needs. An
offline analysis (a survey of a route, a replay after the fact) can also use what came
after. This module is the two-filter smoother (Fraser & Potter 1969; Bar-Shalom, Li,
Kirubarajan 2001, section 8.6): the forward filter is the engine's own track, the backward
filter is a fresh :class:`~lidar_ips.core.tracking.Tracker` fed the same fused ranges (and
wall velocities, negated) in reverse time order (every motion model of the tracker is
time-symmetric: run backwards, a constant velocity is a constant velocity), and at each
published time ``t_k``:

    P_s^-1 = P_f^-1 + P_b^-1,   x_s = P_s (P_f^-1 x_f + P_b^-1 x_b)

where ``(x_f, P_f)`` is the engine's estimate from the ranges up to ``t_k`` and ``(x_b,
P_b)`` the backward filter's from the ranges after ``t_k``: disjoint data, so nothing is
counted twice. The backward filter starts with no information (a loose prior around the
forward track's last pose). A lagging start of the forward track is met by the backward
filter's lead, so the motion lag of a causal filter cancels.

Frames and units: room frame, mm, seconds (node clock); positions only (the heading is the
forward track's). The range model's own uncertainty (``PoseRecord.cov`` carries it on top
of the tracker's, the same error in every revolution) does not average between the two
filters: it is taken out before the fusion and added back after.

Segments: the backward filter runs separately over each stretch of the track between
re-initialisations and gaps without a fix; a record without a fix stays as it is. When the
backward filter's own divergence guard trips, or its estimate and the forward one differ by
more than ``DISAGREEMENT_CHI2`` (they cannot both be right), it restarts from nothing at that
pose (the poses before it are then smoothed by the ranges between them and the restart).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.tracking import Tracker, TrackerConfig

F64 = npt.NDArray[np.float64]

logger = logging.getLogger(__name__)

LOOSE_PRIOR_SIGMA_MM = 1000.0
"""The backward filter's starting uncertainty: no information beyond the linearisation point."""
MAX_SEGMENT_GAP_S = 2.0
"""The backward filter is not run across a pause longer than this (s): the engine's own
``MAX_TRACK_GAP_S``, after which it re-acquires; predicting over a long pause (a record clock
that jumped by days) overflows the motion models' covariances."""
DISAGREEMENT_CHI2 = 50.0
"""Above this chi-square (2 dof, about 7 sigma) of the forward and backward estimates'
difference they are not fused, and the backward filter restarts at the forward pose."""


@dataclass(frozen=True)
class RangeModel:
    """How the engine turned each fused observation into a range update, so the backward
    filter fuses exactly the same: ``ref_xy`` (n_refs, 2) mm; ``correct(obs, xy)`` the
    corrected range (mm) near ``xy``; ``sigma(obs)`` its 1-sigma noise (mm); ``model_cov(xy)``
    the (2, 2) covariance of the range model's own error at ``xy`` (kept out of the fusion)."""

    ref_xy: F64
    correct: Callable[[RangeObservation, F64], float]
    sigma: Callable[[RangeObservation], float]
    model_cov: Callable[[F64], F64]


def _segments(records: Sequence[PoseRecord]) -> list[tuple[int, int]]:
    """Index ranges ``[a, b)`` of consecutive records with a fix, split at re-initialisations
    and at pauses longer than :data:`MAX_SEGMENT_GAP_S`."""
    out: list[tuple[int, int]] = []
    a: int | None = None
    for k, r in enumerate(records):
        pause = k > 0 and not (r.t_s - records[k - 1].t_s <= MAX_SEGMENT_GAP_S)
        if not r.has_fix or r.quality == "reinit" or pause:
            if a is not None:
                out.append((a, k))
            a = k if r.has_fix else None
        elif a is None:
            a = k
    if a is not None:
        out.append((a, len(records)))
    return out


def _fuse(xf: F64, pf: F64, xb: F64, pb: F64) -> tuple[F64, F64]:
    """Information-weighted combination of two independent Gaussian estimates."""
    inf_f = np.linalg.inv(pf)
    inf_b = np.linalg.inv(pb)
    ps = np.linalg.inv(inf_f + inf_b)
    ps = 0.5 * (ps + ps.T)
    return ps @ (inf_f @ xf + inf_b @ xb), ps


def smooth_track(
    records: Sequence[PoseRecord], model: RangeModel, config: TrackerConfig | None = None
) -> list[tuple[PoseRecord, F64, F64]]:
    """Per record: ``(record, x_s (2,), cov_s (2, 2))``, the smoothed position and its
    covariance (the range model's covariance included, like ``PoseRecord.cov``). Records
    without a fix are returned with their own (NaN) position and covariance."""
    out: list[tuple[PoseRecord, F64, F64]] = [
        (r, np.array([r.x_mm, r.y_mm]), np.asarray(r.cov, np.float64)) for r in records
    ]
    for a, b in _segments(records):
        try:
            smoothed = _smooth_segment(records[a:b], model, config)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            # The smoother cannot fail on a track the engine published: a segment whose
            # numbers do not hold up (a covariance not positive, an overflow) keeps the
            # engine's own poses, which are valid causal estimates.
            logger.warning("smoothing: records %d..%d kept unsmoothed (%s)", a, b - 1, exc)
            continue
        for k, item in smoothed.items():
            if np.all(np.isfinite(item[1])) and np.all(np.isfinite(item[2])):
                out[a + k] = item
    return out


def _smooth_segment(
    seg: Sequence[PoseRecord], model: RangeModel, config: TrackerConfig | None
) -> dict[int, tuple[PoseRecord, F64, F64]]:
    """The smoothed records of one segment, by index in it (the others are not smoothed)."""
    out: dict[int, tuple[PoseRecord, F64, F64]] = {}
    last = seg[-1]
    tr = Tracker(config)
    xy_last = np.array([last.x_mm, last.y_mm])
    tr.initialise(-last.t_s, xy_last, np.eye(2) * LOOSE_PRIOR_SIGMA_MM**2)
    fused = 0
    for k in range(len(seg) - 1, -1, -1):
        rec = seg[k]
        xf = np.array([rec.x_mm, rec.y_mm])
        m_cov = model.model_cov(xf)
        if fused:
            est = tr.predict(max(-rec.t_s, tr.time_s))
            pf = np.asarray(rec.cov, np.float64) - m_cov
            xb, pb = np.asarray(est.xy, np.float64), np.asarray(est.cov, np.float64)
            d = xf - xb
            if float(d @ np.linalg.solve(pf + pb, d)) > DISAGREEMENT_CHI2:
                # The two filters do not describe the same track (the backward one
                # followed data the forward one did not, or held on through a jump
                # that its measured velocities deny): start it again here.
                tr.initialise(-rec.t_s, xf, np.eye(2) * LOOSE_PRIOR_SIGMA_MM**2)
                fused = 0
            else:
                xs, ps = _fuse(xf, pf, xb, pb)
                out[k] = (rec, xs, ps + m_cov)
        # This revolution's ranges (and wall velocity), latest first: the backward
        # filter's time is -t, so its velocity is -v.
        wv = rec.velocity
        for o in sorted(rec.observations, key=lambda o: o.t_s, reverse=True):
            if wv is not None and wv.t_s > o.t_s:
                tr.update_velocity(-wv.t_s, -wv.velocity_mm_s, wv.cov)
                wv = None
            rng = model.correct(o, xf)
            res = tr.update_range(-o.t_s, model.ref_xy[o.ref_index], rng, model.sigma(o))
            fused += res.accepted
        if wv is not None:
            tr.update_velocity(-wv.t_s, -wv.velocity_mm_s, wv.cov)
        if tr.needs_reinit:
            # The backward filter lost the ranges (its own divergence guard): start it
            # again from nothing at this pose, as at the segment's end.
            tr.initialise(-rec.t_s, xf, np.eye(2) * LOOSE_PRIOR_SIGMA_MM**2)
            fused = 0
    return out


def smoothed_records(
    records: Sequence[PoseRecord], model: RangeModel, config: TrackerConfig | None = None
) -> list[PoseRecord]:
    """:func:`smooth_track` written back into the records (``x_mm``, ``y_mm``, ``cov``,
    ``sigma_mm`` the covariance's semi-major axis; everything else as it was), every record
    with ``smoothed`` True (those without a fix too: they are part of a smoothed track)."""
    out: list[PoseRecord] = []
    for rec, xs, ps in smooth_track(records, model, config):
        if not rec.has_fix:
            out.append(replace(rec, smoothed=True))  # no fix: nothing to smooth, same label
            continue
        lmax = float(np.linalg.eigvalsh(ps)[-1])
        out.append(
            replace(
                rec,
                x_mm=float(xs[0]),
                y_mm=float(xs[1]),
                cov=ps,
                sigma_mm=math.sqrt(max(lmax, 0.0)),
                smoothed=True,
            )
        )
    return out
