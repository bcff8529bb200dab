"""Installer procedures over decoded captures: the data a calibration is computed from.

Shared by ``lidar-ips calibrate`` and the accuracy benchmark so both run the same path. A
capture is given as an iterable of decoded :class:`~lidar_ips.core.x2.PacketBatch` es; the
uncalibrated engine tracks the node through it and the raw observations it fused are kept.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np

from lidar_ips.core.calibration import (
    Calibration,
    PointCapture,
    WalkCapture,
    WalkEpoch,
    calibrate,
)
from lidar_ips.core.engine import ENGINE_EXTRACTION, EngineConfig, PositioningEngine
from lidar_ips.core.extraction import PosePrior, ReferenceMap, extract_widening
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import PacketBatch, Revolution, RevolutionAssembler
from lidar_ips.errors import CalibrationError

logger = logging.getLogger(__name__)

Progress = Callable[[int], object]


def track_capture(
    site: Site,
    batches: Iterable[PacketBatch],
    *,
    node_id: str | None,
    initial_xy: tuple[float, float] | None,
    heading_deg: float | None,
    progress: Progress | None = None,
    calibration: Calibration | None = None,
) -> list[PoseRecord]:
    """Poses of the engine over one capture: uncalibrated (no EC, no RPUM), or with
    ``calibration`` applied (EC, still no RPUM: calibration data must not feed back into
    the references it estimates)."""
    engine = PositioningEngine(
        site,
        node_id,
        calibration,
        EngineConfig(use_ec=calibration is not None, use_rpum=False),
        initial_xy=initial_xy,
        heading_deg=heading_deg,
    )
    records: list[PoseRecord] = []
    for batch in batches:
        got = engine.feed(batch)
        records += got
        if progress is not None:
            progress(len(got))
    records += engine.finish()
    return records


PIN_SIGMA_XY_MM = 30.0
"""Search uncertainty of each reference seen from a calibration mark: the reference's survey
error per coordinate (accuracy.md section 1, N(0, 30) mm); the mark itself is known to 3 mm."""
PIN_HEADING_SIGMA_DEG = (3.0, 0.5)
"""Heading uncertainty of the search: before any bearing was measured at the point, and once
three were (their median then holds the heading to the survey's bearing error, ~0.4 deg)."""
PIN_SCALES = (1.0, 2.0)
"""Search-scale retries of a reference not found (3 sigma of the survey error, then 6)."""
CONSENSUS_SIGMAS = 4.0
"""At a mark every revolution sees the same ranges: one further than this many robust sigma
from its reference's median is a different surface (the wall behind a plate, an occlusion)."""


def _wrap180(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


def _revolutions(batches: Iterable[PacketBatch], progress: Progress | None) -> Iterable[Revolution]:
    asm = RevolutionAssembler()
    for batch in batches:
        revs = asm.push(batch)
        yield from revs
        if progress is not None:
            progress(len(revs))
    yield from asm.finish()


def pinned_observations(
    site: Site,
    batches: Iterable[PacketBatch],
    xy: tuple[float, float],
    heading_deg: float,
    *,
    progress: Progress | None = None,
) -> list[RangeObservation]:
    """Range observations of a node standing on a known mark ``xy`` (room frame, mm).

    Every revolution is searched around the mark itself, never around a position estimate:
    the references' survey errors (30 mm per coordinate, the largest error source the
    calibration exists to remove) would otherwise pull a fix 40-140 mm off the mark, and the
    windows following it pick the wall behind a plate instead of the plate (measured on
    installation 128 of the accuracy benchmark: C read 70-200 mm long at three of the four
    marks). Each reference's window allows for its survey error (``PIN_SIGMA_XY_MM``); the
    heading starts at ``heading_deg`` and follows the median of the bearings measured so far
    (``h = beta_i + a_i``: room bearing of the surveyed reference from the mark plus its X2
    angle), since the node does not move."""
    rmap = ReferenceMap.from_site(site)
    refs = site.ref_xy()
    heads: list[float] = []
    out: list[RangeObservation] = []
    h = heading_deg
    for rev in _revolutions(batches, progress):
        if rev.t_s.size == 0:
            continue
        sig_h = PIN_HEADING_SIGMA_DEG[0] if len(heads) < 3 else PIN_HEADING_SIGMA_DEG[1]
        prior = PosePrior(xy[0], xy[1], h, PIN_SIGMA_XY_MM, sig_h)
        obs, _ = extract_widening(
            rev.t_s, rev.angle_deg, rev.distance_mm, rmap, prior,
            config=ENGINE_EXTRACTION, scales=PIN_SCALES,
        )  # fmt: skip
        for o in obs:
            dx, dy = refs[o.ref_index] - np.asarray(xy)
            beta = math.degrees(math.atan2(dy, dx))
            heads.append(_wrap180(beta + o.x2_angle_deg - h))
        out += obs
        if heads:
            # kept as offsets from the current h, so the median is wrap-safe
            med = float(np.median(heads))
            h = _wrap180(h + med)
            heads = [_wrap180(x - med) for x in heads]
    return out


def consensus(obs: Iterable[RangeObservation]) -> tuple[list[RangeObservation], int]:
    """Observations of a static capture that agree with their reference's median range
    (within ``CONSENSUS_SIGMAS`` robust sigma, the sigma at least each observation's own);
    returns them and how many were dropped."""
    by_ref: dict[int, list[RangeObservation]] = {}
    for o in obs:
        by_ref.setdefault(o.ref_index, []).append(o)
    kept: list[RangeObservation] = []
    dropped = 0
    for group in by_ref.values():
        r = np.array([o.range_mm for o in group])
        med = float(np.median(r))
        spread = 1.4826 * float(np.median(np.abs(r - med)))
        for o in group:
            if abs(o.range_mm - med) <= CONSENSUS_SIGMAS * max(spread, o.sigma_mm):
                kept.append(o)
            else:
                dropped += 1
    kept.sort(key=lambda o: o.t_s)
    return kept, dropped


def point_capture(
    site: Site,
    point_id: str,
    captures: Iterable[tuple[str, Iterable[PacketBatch]]],
    *,
    node_id: str | None,
    heading_deg: float | None,
    progress: Progress | None = None,
) -> PointCapture:
    """Observations while standing on calibration point ``point_id`` (one or more captures,
    each ``(source name, batches)``), searched around the mark (:func:`pinned_observations`)
    and screened by :func:`consensus`. With ``heading_deg`` None the heading is the
    uncalibrated engine's estimate over the capture."""
    try:
        cp = site.calibration_point(point_id)
    except KeyError as exc:
        known = ", ".join(p.id for p in site.calibration_points) or "none"
        raise CalibrationError(
            f"point {point_id!r} is not a calibration point of site {site.name!r} (known: {known})"
        ) from exc
    obs: list[RangeObservation] = []
    sources = []
    for name, source in captures:
        batches = list(source)
        # The capture's own position, from the scan and the engine's windows (the mark is
        # only where acquisition starts looking): it must be the claimed point's.
        records = track_capture(
            site, batches, node_id=node_id, initial_xy=(cp.x, cp.y), heading_deg=heading_deg
        )
        fixed = [r for r in records if r.has_fix]
        if heading_deg is None and not fixed:
            raise CalibrationError(
                f"point {point_id}: {name}: no fix in the capture, so the node's heading is "
                "unknown (give the node's heading_deg in the site document)"
            )
        heading = (
            heading_deg
            if heading_deg is not None
            else float(np.median([r.heading_deg for r in fixed]))
        )
        if fixed:
            # Checked first: pinned around the wrong mark, a mislabelled capture finds little.
            xy = (
                float(np.median([r.x_mm for r in fixed])),
                float(np.median([r.y_mm for r in fixed])),
            )
            check_capture_position(site, point_id, name, xy)
        got = pinned_observations(site, batches, (cp.x, cp.y), heading, progress=progress)
        if not got:
            raise CalibrationError(
                f"point {point_id}: {name}: no reference observed from the point in this "
                "capture (is it a capture of this site, taken on the point?)"
            )
        if not fixed:
            # No track (a hard start): the static fix of the pinned ranges, averaged.
            n = len(site.reference_points)
            mean = np.full(n, np.nan)
            for i in {o.ref_index for o in got}:
                mean[i] = float(np.median([o.range_mm for o in got if o.ref_index == i]))
            fix = Calibration.uncalibrated(site).locate_static(mean, np.array([cp.x, cp.y]))
            if not np.all(np.isfinite(fix)):
                raise CalibrationError(
                    f"point {point_id}: {name}: no fix in the capture and fewer than 3 "
                    "references seen from the point, so it cannot be checked against the point"
                )
            check_capture_position(site, point_id, name, (float(fix[0]), float(fix[1])))
        obs += got
        sources.append(name)
    kept, dropped = consensus(obs)
    if dropped:
        logger.info(
            "point %s: %d of %d observations disagree with their reference's median range "
            "and were not used",
            point_id, dropped, len(obs),
        )  # fmt: skip
    return PointCapture(point_id, cp.x, cp.y, tuple(kept), sources=tuple(sources))


POINT_CHECK_TOLERANCE_MM = 250.0
"""How far (mm) a calibration capture's position from the scan may lie from its claimed
point. The uncalibrated engine's fixes carry the survey's error (30 mm per coordinate per
reference: about 30-100 mm at a mark in the accuracy benchmark's installations), while
calibration points stand a metre or more apart; a capture further than this was taken
elsewhere (a mislabelled file moved a reference by 180 mm before this check)."""


def check_capture_position(site: Site, point_id: str, source: str, xy: tuple[float, float]) -> None:
    """Raise :class:`CalibrationError` naming the point when a capture's position from the
    scan ``xy`` (room frame, mm: the median of its fixes) is more than
    :data:`POINT_CHECK_TOLERANCE_MM` from the point."""
    cp = site.calibration_point(point_id)
    x, y = xy
    off = math.hypot(x - cp.x, y - cp.y)
    if off <= POINT_CHECK_TOLERANCE_MM:
        return
    nearest = min(site.calibration_points, key=lambda p: math.hypot(x - p.x, y - p.y))
    hint = ""
    if nearest.id != point_id and math.hypot(x - nearest.x, y - nearest.y) <= (
        POINT_CHECK_TOLERANCE_MM
    ):
        hint = f"; it looks like a capture of point {nearest.id}"
    raise CalibrationError(
        f"point {point_id}: {source}: the scan puts the node at ({x:.0f}, {y:.0f}) mm, "
        f"{off:.0f} mm from the point ({cp.x:g}, {cp.y:g}) (tolerance "
        f"{POINT_CHECK_TOLERANCE_MM:g} mm){hint}"
    )


def walk_capture(
    site: Site,
    name: str,
    batches: Iterable[PacketBatch],
    *,
    node_id: str | None,
    initial_xy: tuple[float, float] | None,
    heading_deg: float | None,
    progress: Progress | None = None,
    calibration: Calibration | None = None,
) -> WalkCapture:
    """Revolutions of a walk with no ground truth, with the engine's poses as start values.

    Tracked with ``calibration`` (normally :func:`points_calibration`, from the static points
    alone) when given: the uncalibrated engine's track carries the survey errors, and its
    windows then pick wrong surfaces exactly where the walk should teach the calibration
    most (measured: 36 of 82 revolutions of a benchmark walk unusable uncalibrated)."""
    records = track_capture(
        site,
        batches,
        node_id=node_id,
        initial_xy=initial_xy,
        heading_deg=heading_deg,
        progress=progress,
        calibration=calibration,
    )
    epochs = tuple(
        WalkEpoch(r.observations, (r.x_mm, r.y_mm)) for r in records if r.has_fix and r.observations
    )
    return WalkCapture(epochs, source=name)


def points_calibration(site: Site, points: Sequence[PointCapture]) -> Calibration | None:
    """The joint calibration from the static points alone, to track the walks with (None
    when the points cannot determine one: the walks are then tracked uncalibrated and the
    final calibration reports what is missing)."""
    try:
        return calibrate(site, points, method="joint")
    except CalibrationError as exc:
        logger.info("points alone give no calibration (%s): walks tracked uncalibrated", exc)
        return None
