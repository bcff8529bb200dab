"""One node's positioning engine: packets in, poses out (pure; the gateway runs it live).

The engine is causal: every pose it returns is the estimate at ``t_s`` (node clock) from the
data acquired up to ``t_s``; it emits at least one pose per revolution, at the time of the
revolution's last sample (the earliest moment the revolution is complete).

Pipelines (``EngineConfig.method``):

``ours`` (default)
    extraction of every reference at the pose predicted *for the instant the beam passes it*
    (at 1.4 m/s the node moves 233 mm per revolution, so one pose per revolution would steer
    the line of sight wrongly) -> calibrated range model (joint EC: coordinates, biases, scale,
    smooth residual field) -> the IMM tracker fed each range and bearing at its own sample
    time -> the output predicted to the publication time. RPUM (ours) keeps the reference
    coordinates and biases as slowly varying parameters, updated only where the redundancy
    observes them; it needs a joint calibration (its posterior is the prior).

``paper``
    as published: per revolution, the range to each reference -> EMA -> EC offsets of the
    nearest region -> linear trilateration -> position calibration -> RPUM reference
    correction (paper sections 2.3, 3.1, 3.2); the fix is published at the end of the
    revolution. Extraction is ours for both (the paper does not say how it picked its
    beams), with the pose prior taken from the previous fix.

States: **acquiring** (no track: :mod:`lidar_ips.core.acquisition` looks for a verified fix,
turning in place, around the last estimate, from the scan matched against the map over about
two seconds of revolutions, or around the node's ``initial`` pose), **tracking** (the
pipeline above, one revolution at a time) and back to acquiring when the track diverges,
stays weak, is contradicted by verified fixes of its degraded revolutions, or the data
pauses (re-acquiring, around the last estimate).

State: :meth:`PositioningEngine.to_state` / :meth:`from_state` carry everything needed to
continue on another process (JSON-safe), including the packets of the revolution in flight.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from lidar_ips.core.acquisition import Acquisition, Found, MapView
from lidar_ips.core.calibration import Calibration
from lidar_ips.core.consistency import bearing_outlier, range_outlier
from lidar_ips.core.deskew import beam_pass_times
from lidar_ips.core.extraction import (
    DEFAULT_CONFIG as DEFAULT_EXTRACTION,
)
from lidar_ips.core.extraction import (
    RETRY_REASONS,
    ExtractionConfig,
    ExtractionRequest,
    ExtractionSteps,
    PosePrior,
    ReferenceMap,
    serve,
)
from lidar_ips.core.geometry import semi_major_mm
from lidar_ips.core.limits import MIN_REFERENCE_POINTS
from lidar_ips.core.observations import (
    RangeObservation,
    ReferenceStatus,
    RejectReason,
)
from lidar_ips.core.paper import PaperPipeline
from lidar_ips.core.poses import PoseRecord, Quality
from lidar_ips.core.rpum import OnlineReferenceUpdater, PaperRPUM
from lidar_ips.core.site import Site, distance_outside_polygon
from lidar_ips.core.smoothing import RangeModel, smoothed_records
from lidar_ips.core.tracking import Tracker, TrackerConfig
from lidar_ips.core.trilateration import range_information_inverse
from lidar_ips.core.wall_motion import WallMotionConfig, WallVelocity, wall_velocity
from lidar_ips.core.x2 import (
    RATED_MAX_MM,
    DecodeStats,
    PacketBatch,
    Revolution,
    RevolutionAssembler,
)
from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]

Method = Literal["ours", "paper"]
STATE_VERSION = 1

SITE_MARGIN_MM = 500.0
"""How far outside the site's outline a published pose may lie (mm): the outline is traced
from the walls to a few centimetres and the X2's centre can sit close to a wall, so 0.5 m is
well clear of any real pose and far inside any solution gone wrong (a flipped bit gave one
890 km away). Beyond it the fix is rejected (:meth:`PositioningEngine._published`)."""
EVENTS_KEPT = 1000
"""The newest engine events kept (``PositioningEngine.events``: what it decided and why, for a
log); a consumer drains them (the gateway logs them per job), an offline run reads them at
the end; the cap bounds a live engine's memory when nothing drains it."""

MAX_TRACK_GAP_S = 2.0
"""Longest pause of the data (s, node clock) the track is predicted across: at walking
speed 2 s is 3 m, far beyond what the extraction windows absorb; after a longer pause the
engine re-acquires around its last pose."""

ENGINE_EXTRACTION = replace(DEFAULT_EXTRACTION, search_chunk_deg=3.0)
"""The engine's extraction settings: template passes 3 degrees wide instead of 2. Tracking
windows are capped well inside one pass, so only the rarer wide searches (acquisition,
re-search after misses) run several passes; 3 degrees halves them (measured: engine cost
~9 -> ~4 ms per revolution) at a small loss of sensitivity in those wide searches."""


@dataclass(frozen=True)
class EngineConfig:
    """What the engine runs. ``use_ec``: apply the calibration (paper: region offsets and
    position calibration; ours: the joint range model); ``use_rpum``: the paper's RPUM (EMA
    and reference correction) or our online reference updater."""

    method: Method = "ours"
    use_ec: bool = True
    use_rpum: bool = True
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    extraction: ExtractionConfig = ENGINE_EXTRACTION
    acquire_sigma_xy_mm: float = 300.0
    """Search uncertainty around a node's ``initial`` pose (it marks where a cart starts)."""
    acquire_sigma_heading_deg: float = 5.0
    motion_margin_mm: float = 10.0
    """Added to the tracker's sigma in the extraction windows: a walker's gait between the
    prediction and the beam's instant."""
    window_sigma_xy_cap_mm: float = 25.0
    window_sigma_heading_cap_deg: float = 0.5
    bearing_sigma_scale: float = 1.5
    """Bearings are fused with their extraction sigma times this: the extraction's floor
    (a beam spacing / sqrt(24)) is optimistic for plates of two or three returns (the tests
    allow 2x), and over-confident bearings let a standing node's heading wobble by +-0.4 deg
    until a window slips off a plate (measured: static held-out after 4 s 4.9 -> 3.5 mm on 4
    installations, one lost track gone; walking 20.9 -> 24.1 mm mean on the walks of 8,
    about the weight of one lost walk: docs/accuracy.md)."""
    bearing_sigma_max_deg: float = 1.0
    """Bearings with a larger sigma were not measured (plate edges unresolved); not fused."""
    bearing_range_nis_max: float = 9.0
    """A bearing is not fused when its own range's normalised innovation exceeds this (3
    sigma): the bearing turns the heading with the track's position held, and a range that
    far off says the position (a start the track lags) or the target's fit is off. Traced
    on harness seed 134: one such bearing, 2.8 deg off, turned the heading by 1.3 deg and
    its rate to -27 deg/s in a start, and the track lost a reference for three revolutions."""
    bearing_consistency_z: float = 3.0
    """A revolution's bearing whose leave-one-out residual against the revolution's other
    bearings and the track's heading exceeds this many sigma is not fused
    (:meth:`PositioningEngine._inconsistent_bearing`)."""
    localisation_seconds: float = 2.0
    """Data gathered before localising from the scan when the heading is unknown."""
    localisation_revolutions: int = 12
    localisation_interval_s: float = 1.0
    acquire_turn_deg_s: float = 20.0
    """A node found turning faster than this while acquiring (its rate read from two
    consecutive revolutions' range profiles, ``localisation.rotation_rate``) is localised
    from revolutions de-skewed to one heading, without the heading it started at: the scan
    match assumes a still scan, and at 50 deg/s and more it found no pose at all (the scan
    turns 8 deg per revolution and 100 deg in the two seconds it gathers)."""
    acquire_moving_mm_s: float = 150.0
    """A node whose walls say it moves faster than this (and beyond 3 sigma) while it is
    acquired has its revolution de-skewed by that velocity before its fix is verified, and
    its track starts at that velocity (:meth:`PositioningEngine._verified_fix`). Below it a
    revolution's travel (25 mm at 150 mm/s) is within the verification's tolerances."""
    acquire_skew_mm: float = 120.0
    """How far a walker's one-revolution fix may lie from its pose at the revolution's
    middle (half a revolution at 1.4 m/s): the walls' gate is widened by it."""
    acquire_agreement_mm: float = 100.0
    acquire_residual_mm: float = 80.0
    """A first fix is accepted when its refit from a tight prior lands within
    ``acquire_agreement_mm`` and no range misses by more than ``acquire_residual_mm`` (a
    moving start skews one revolution's ranges by up to ~100 mm, a wrong surface by more)."""
    consistency_z: float = 2.5
    """A revolution's range whose leave-one-out residual (against the track's prediction and
    the revolution's other ranges, :meth:`PositioningEngine._inconsistent`) exceeds this
    many sigma is not fused: a wrong surface picked beside a target (the wall behind a
    plate, +60..150 mm) under a prior that is off during a start."""
    consistency_prior_scale: float = 2.0
    """The track's position sigma is multiplied by this in that test (it lags in a start)."""
    survey_sigma_mm: float = 30.0
    """Survey error of uncalibrated reference points, added to that test's range noise."""
    widen_max_mm: float = 400.0
    """Acquisition searches widen the prior's position sigma up to this (mm)."""
    widen_max_heading_deg: float = 10.0
    """Acquisition widens a search only while its heading window stays this narrow: the
    template search runs one pass per 3 degrees, so a 45 degree window costs 30 passes."""
    check_weak_revolutions: bool = True
    check_sigma_xy_mm: float = 60.0
    check_disagreement_mm: float = 150.0
    """After a revolution with fewer than three references fused, a verified fix of that
    revolution is searched around the track (prior sigma at least ``check_sigma_xy_mm``); the
    track restarts there when they disagree by more than ``check_disagreement_mm`` (a
    one-revolution fix of a walking node is skewed by up to ~120 mm, so less is no evidence).
    Measured on the walks of 8 installations: mean 24.1 -> 20.2 mm, worst fix 1233 -> 341 mm
    (docs/accuracy.md)."""
    check_confirmations: int = 2
    """The track restarts only when this many revolutions in a row disagree with it: one
    revolution's verified fix can hold a bad range (a 1 % mixed pixel 200 mm long passes the
    acquisition's residual test with three ranges, whose leave-one-out leverage hides a
    third of it), and restarting there put a track 240 mm off (benchmark installation 110)."""
    reacquire_after_weak_revolutions: int = 6
    """Re-acquire (verified fix, scan matching) after this many revolutions in a row with
    fewer than three references fused: one second at 6 Hz."""
    paper_alpha: float = 0.5
    """The paper's EMA weight of the newest range (accuracy.md section 5(c))."""
    wall_motion: WallMotionConfig | None = field(default_factory=WallMotionConfig)
    """Fuse each tracking revolution's velocity measured from the outline walls
    (:mod:`lidar_ips.core.wall_motion`); None: ranges and bearings only."""

    def __post_init__(self) -> None:
        if self.method not in ("ours", "paper"):
            raise EstimationError(
                f"EngineConfig.method must be 'ours' or 'paper', got {self.method!r}"
            )
        positive = (
            "acquire_sigma_xy_mm", "acquire_sigma_heading_deg", "window_sigma_xy_cap_mm",
            "window_sigma_heading_cap_deg", "bearing_sigma_scale", "bearing_sigma_max_deg",
            "bearing_range_nis_max", "bearing_consistency_z", "localisation_seconds",
            "localisation_interval_s",
            "acquire_agreement_mm", "acquire_residual_mm", "consistency_z",
            "consistency_prior_scale", "survey_sigma_mm", "widen_max_mm",
            "widen_max_heading_deg", "check_sigma_xy_mm", "check_disagreement_mm",
            "acquire_turn_deg_s", "acquire_moving_mm_s", "acquire_skew_mm",
        )  # fmt: skip
        for name in positive:
            v = getattr(self, name)
            if not v > 0:  # NaN fails too
                raise EstimationError(f"EngineConfig.{name} must be > 0, got {v}")
        if not self.motion_margin_mm >= 0:
            raise EstimationError(
                f"EngineConfig.motion_margin_mm must be >= 0, got {self.motion_margin_mm}"
            )
        if not 0.0 < self.paper_alpha <= 1.0:
            raise EstimationError(
                f"EngineConfig.paper_alpha must be in (0, 1], got {self.paper_alpha}"
            )
        for name in ("localisation_revolutions", "check_confirmations",
                     "reacquire_after_weak_revolutions"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise EstimationError(f"EngineConfig.{name} must be an integer >= 1, got {v!r}")


def _nan_cov() -> F64:
    return np.full((2, 2), np.nan)


class PositioningEngine:
    """One node: feed :class:`PacketBatch` es (or revolutions) in time order, get poses."""

    def __init__(
        self,
        site: Site,
        node_id: str | None = None,
        calibration: Calibration | None = None,
        config: EngineConfig | None = None,
        *,
        initial_xy: tuple[float, float] | None = None,
        heading_deg: float | None = None,
    ) -> None:
        self.site = site
        self.config = config if config is not None else EngineConfig()
        if len(site.reference_points) < MIN_REFERENCE_POINTS:
            # The one rule of the site document (core/limits.py): a track starts only from
            # a fix of that many references seen in one revolution.
            raise EstimationError(
                f"site {site.name!r} needs at least {MIN_REFERENCE_POINTS} reference points "
                f"to position, has {len(site.reference_points)}"
            )
        node = None
        if node_id is not None:
            try:
                node = site.node(node_id)
            except KeyError as exc:
                raise EstimationError(str(exc)) from exc
        self.node_id = node_id
        if initial_xy is None and node is not None and node.initial is not None:
            initial_xy = (node.initial.x, node.initial.y)
        if heading_deg is None and node is not None:
            heading_deg = node.heading_deg
        cal = calibration if calibration is not None else Calibration.uncalibrated(site)
        if cal.n_refs != len(site.reference_points):
            raise EstimationError(
                f"calibration has {cal.n_refs} references, site {site.name!r} has "
                f"{len(site.reference_points)}"
            )
        self.calibration = cal
        self._ids = tuple(r.id for r in site.reference_points)
        if cal.method == "none" and self.config.use_ec:
            # Nothing to apply. Run as uncalibrated, as use_ec=False says: the survey's
            # error (survey_sigma_mm) weighs every range and the consistency checks. Applying
            # the identity "calibration" instead weighed the ranges by their extraction noise
            # alone: on a walk of the paper's room the checks then dropped a good range in 110
            # of 361 revolutions (38 % degraded instead of 6 %, two re-acquisitions). That is
            # what `locate` without --calibration, and a gateway's node without a calibration
            # in force, ran.
            self.config = replace(self.config, use_ec=False)
        cfg = self.config
        if cfg.method == "paper" and cfg.use_ec and cal.method == "joint":
            raise EstimationError(
                "--method paper needs a paper calibration (lidar-ips calibrate --method paper)"
            )
        self._updater: OnlineReferenceUpdater | None = None
        if cfg.method == "ours" and cfg.use_rpum and cfg.use_ec and cal.covariance is not None:
            self._updater = OnlineReferenceUpdater.from_calibration(cal)
        self._paper: PaperPipeline | None = None
        if cfg.method == "paper":
            rpum = PaperRPUM(
                site.ref_xy(),
                cal.paper_ec if cfg.use_ec else None,
                alpha=cfg.paper_alpha if cfg.use_rpum else 1.0,
                update_references=cfg.use_rpum,
                position_calibration=cfg.use_ec,
            )
            self._paper = PaperPipeline(
                rpum, self._ids, cfg.extraction, update_references=cfg.use_rpum,
                bearing_sigma_max_deg=cfg.bearing_sigma_max_deg,
            )  # fmt: skip
        # Ours with EC searches the plates with their calibrated facings (the paper's
        # method and an uncalibrated engine with the surveyed ones).
        facing = cal.facing_deg() if cfg.method == "ours" and cfg.use_ec else None
        self._rmap = ReferenceMap.from_site(site, self._ref_xy(), facing)
        self._assembler = RevolutionAssembler()
        self._tracker = Tracker(cfg.tracker)
        self._tracking = False
        self._last_fix: F64 | None = None
        self._last_heading: float | None = heading_deg
        self._misses = [0] * len(site.reference_points)
        self._weak_revs = 0
        self._check_strikes = 0
        self.events: deque[str] = deque(maxlen=EVENTS_KEPT)
        self._acq = Acquisition(
            site, cfg, self.events, initial_xy=initial_xy, initial_heading=heading_deg
        )
        self.revolutions = 0
        self.rejected_poses = 0
        """Fixes the publication gate turned into failed fixes (:meth:`_published`)."""
        self._outline = site.outline_array()
        ref = site.ref_xy()
        grow = RATED_MAX_MM
        self._ref_box = (ref.min(axis=0) - grow, ref.max(axis=0) + grow)

    # ------------------------------------------------------------------ model

    def _ref_xy(self) -> F64:
        """(n_refs, 2) reference coordinates the ranges are trilaterated against."""
        if self._updater is not None:
            return self._updater.current_ref_xy()
        if self.config.method == "paper":
            return self._paper.ref_xy() if self._paper is not None else self.site.ref_xy()
        if self.config.use_ec:
            return self.calibration.ref_xy()
        return self.site.ref_xy()

    def _correct(self, obs: RangeObservation, xy: F64) -> float:
        """Measured range -> range to the reference point under the calibrated model (ours)."""
        if not self.config.use_ec:
            return obs.range_mm
        if self._updater is None:
            return self.calibration.correct_range(obs.ref_index, obs.range_mm, xy)
        b = float(self._updater.current_bias()[obs.ref_index])
        off = 0.0
        if self.calibration.residual_field is not None:
            off = self.calibration.residual_field.offset(obs.ref_index, xy)
        return (obs.range_mm - b - off) / (1.0 + self.calibration.scale)

    def range_model(self) -> RangeModel:
        """How this engine turns a fused observation into a range update, now (its current
        reference map and calibration): for the offline smoother."""
        return RangeModel(
            ref_xy=self._ref_xy().copy(),
            correct=self._correct,
            sigma=self._fusion_sigma,
            model_cov=self._model_cov,
        )

    def _fusion_sigma(self, obs: RangeObservation) -> float:
        """The 1-sigma noise a range is fused with (mm).

        Uncalibrated, the survey error (~30 mm) dominates every range; weighting by the
        extraction noise alone makes the track jump between the references' inconsistent
        pulls. It is systematic, so it also enters the published covariance (_record), not
        only the weights."""
        if self.config.use_ec:
            return obs.sigma_mm
        return math.hypot(obs.sigma_mm, self.config.survey_sigma_mm)

    @property
    def revolution_stats(self) -> DecodeStats:
        """The engine's revolution counters (``short_revolutions``: ring starts ignored as
        too soon, ``split_revolutions``: revolutions cut at the maximum length)."""
        return self._assembler.stats

    @property
    def tracking(self) -> bool:
        """True while the track runs; False while acquiring (no verified fix yet, or after a
        divergence)."""
        return self._tracking

    def smooth(self, records: Sequence[PoseRecord]) -> list[PoseRecord]:
        """The offline two-filter smoother (``lidar_ips.core.smoothing``) over ``records``
        this engine published (method ``ours``): each pose from the data before *and after*
        it. Not causal: for analysis after the fact, never for a live map."""
        if self.config.method != "ours":
            raise EstimationError("smoothing needs method 'ours' (the paper's has no track)")
        out = smoothed_records(records, self.range_model(), self.config.tracker)
        # The publication gate holds for smoothed poses too: one it would reject keeps the
        # engine's own (gated) pose.
        return [
            sm if self.rejection(sm) is None else replace(rec, smoothed=True)
            for rec, sm in zip(records, out, strict=True)
        ]

    # ------------------------------------------------------------------ input

    def feed(self, batch: PacketBatch) -> list[PoseRecord]:
        """Decoded packets in stream order -> the poses of the revolutions they complete."""
        return self._positioned(self._assembler.push(batch))

    def break_stream(self) -> list[PoseRecord]:
        """The node's stream ended and a new one follows (a reboot, a new connection's
        stream): the revolution in flight closes here instead of joining the next stream's
        samples; the engine goes on (a pause longer than :data:`MAX_TRACK_GAP_S` then
        re-acquires)."""
        return self._positioned(self._assembler.break_stream())

    def finish(self) -> list[PoseRecord]:
        """Flush the revolution in flight (end of a capture)."""
        return self._positioned(self._assembler.finish())

    def _positioned(self, revs: list[Revolution]) -> list[PoseRecord]:
        return [rec for rec in map(self.process_revolution, revs) if rec is not None]

    def process_revolution(self, rev: Revolution) -> PoseRecord | None:
        """One revolution -> its pose (None for an empty revolution)."""
        return serve([self._steps(rev)])[0]

    def _steps(self, rev: Revolution) -> ExtractionSteps[PoseRecord | None]:
        """:meth:`process_revolution` as a generator that yields each of its extraction
        requests (a tracking revolution's search and wider retries, the revolution check's
        and acquisition's verified fixes) and is sent their results, so that
        :func:`process_revolutions` can batch them across engines."""
        if not rev.t_s.shape == rev.angle_deg.shape == rev.distance_mm.shape == (rev.t_s.size,):
            # Before any kernel reads them (a kernel does not check its bounds).
            raise EstimationError(
                f"revolution {rev.index}: t_s, angle_deg and distance_mm must be 1-d of equal "
                f"length, got {rev.t_s.shape}, {rev.angle_deg.shape}, {rev.distance_mm.shape}"
            )
        if rev.t_s.size == 0:
            return None
        self.revolutions += 1
        if self.config.method == "paper":
            rec = yield from self._paper_revolution(rev)
            return self._published(rev, rec)
        if self._tracking and float(rev.t_s[0]) - self._tracker.time_s > MAX_TRACK_GAP_S:
            # No motion model predicts across a pause of the stream (a cable unplugged, a
            # confirmed jump of the record clock): search again around the last pose.
            gap = float(rev.t_s[0]) - self._tracker.time_s
            self.events.append(f"revolution {rev.index}: {gap:.1f} s without data, re-acquiring")
            self._drop_track(self._reacquire_prior())
        if not self._tracking:
            rec = yield from self._acquire(rev)
        else:
            rec = yield from self._track(rev)
        return self._published(rev, rec)

    def _reacquire_prior(self) -> PosePrior | None:
        """The search prior around the last published pose (None before any)."""
        if self._last_fix is None:
            return None
        cfg = self.config
        return PosePrior(
            float(self._last_fix[0]),
            float(self._last_fix[1]),
            self._last_heading if self._last_heading is not None else 0.0,
            cfg.acquire_sigma_xy_mm,
            cfg.acquire_sigma_heading_deg * 3.0,
        )

    def _drop_track(self, prior: PosePrior | None) -> None:
        self._tracking = False
        self._weak_revs = 0
        self._acq.reacquire = prior

    def _published(self, rev: Revolution, rec: PoseRecord) -> PoseRecord:
        """The gate every pose passes before it is published (:meth:`rejection`): a failed
        fix becomes an ``acquiring`` record (no position), the event names the reason,
        ``rejected_poses`` counts it, and the engine searches afresh from the site."""
        why = self.rejection(rec)
        if why is None:
            return rec
        self.rejected_poses += 1
        self.events.append(f"revolution {rev.index}: fix rejected: {why}; re-acquiring")
        self._last_fix = None  # nothing of the rejected solution is kept
        self._drop_track(None)
        t_s = rec.t_s if math.isfinite(rec.t_s) else float(rev.t_s[-1])
        return self._no_fix(rev, t_s, rec.statuses)

    def rejection(self, rec: PoseRecord) -> str | None:
        """Why ``rec`` must not be published (None when it may): a fix with a non-finite
        field (t_s, x_mm, y_mm, heading_deg, sigma_mm, cov), or one farther outside the site
        than :data:`SITE_MARGIN_MM` (:meth:`outside_site_mm`). Records without a fix pass."""
        if not rec.has_fix:
            return None
        fields = {
            "t_s": rec.t_s,
            "x_mm": rec.x_mm,
            "y_mm": rec.y_mm,
            "heading_deg": rec.heading_deg,
            "sigma_mm": rec.sigma_mm,
        }
        bad = [name for name, v in fields.items() if not math.isfinite(v)]
        if not np.all(np.isfinite(rec.cov)):
            bad.append("cov")
        if bad:
            return f"non-finite {', '.join(bad)}"
        out = self.outside_site_mm(rec.x_mm, rec.y_mm)
        if out > SITE_MARGIN_MM:
            return (
                f"({rec.x_mm:.0f}, {rec.y_mm:.0f}) mm is {out:.0f} mm outside the site "
                f"(margin {SITE_MARGIN_MM:.0f} mm)"
            )
        return None

    def outside_site_mm(self, x_mm: float, y_mm: float) -> float:
        """Distance (mm) of a room point outside the site: outside its outline, or without
        an outline outside the box of its references grown by the X2's rated range (a node
        farther than that from every reference cannot have measured them); 0 inside."""
        if self._outline is not None:
            return float(distance_outside_polygon((x_mm, y_mm), self._outline)[0])
        lo, hi = self._ref_box
        dx = max(lo[0] - x_mm, 0.0, x_mm - hi[0])
        dy = max(lo[1] - y_mm, 0.0, y_mm - hi[1])
        return math.hypot(dx, dy)

    # ------------------------------------------------------------------ ours

    def _acquire(self, rev: Revolution) -> ExtractionSteps[PoseRecord]:
        got = yield from self._acq.revolution(rev, self._view(), self._last_heading)
        if got is None:
            return self._no_fix(rev, float(rev.t_s[-1]), self._acq.last_statuses)
        found, omega = got
        return self._start_track(rev, found, omega_deg_s=omega)

    def _view(self) -> MapView:
        """The map as the acquisition stage searches it now (RPUM moves it)."""
        return MapView(self._rmap, self._ref_xy(), self._correct, self._walls_fit)

    def _start_track(
        self, rev: Revolution, found: Found, *, omega_deg_s: float = 0.0
    ) -> PoseRecord:
        """(Re)start the tracker at a verified one-revolution fix; its ``reinit`` pose.
        ``omega_deg_s`` the heading rate (a node acquired while turning)."""
        fix, obs, t_fix = found.fix, found.obs, found.t_s
        if found.motion is None:
            # A one-revolution fix of a node that may be moving carries up to half a
            # revolution of motion (117 mm at 1.4 m/s) on top of its noise (tracking
            # docstring).
            cov = fix.cov + np.eye(2) * 60.0**2
            v = vcov = None
            modes = None
        else:
            # De-skewed by the walls' velocity: what is left is that velocity's error over
            # the quarter revolution between a target's beam and the revolution's middle.
            m = found.motion
            cov = fix.cov + m.cov * (0.25 / 6.0) ** 2 + np.eye(2) * self.config.motion_margin_mm**2
            v, vcov = m.velocity_mm_s, m.cov
            # The stationary model explains the measured velocity only as an error of it:
            # its prior probability times that velocity's likelihood under v = 0 (relative to
            # the moving models, which start at it). Left uniform, a quarter of the mixture
            # stood still and the first poses lagged a walker by 30 mm.
            mu = list(self.config.tracker.initial_mode_probabilities)
            chi2 = float(v @ np.linalg.solve(vcov, v))
            mu[0] *= max(math.exp(-0.5 * chi2), 1e-6)
            modes = [p / sum(mu) for p in mu]
        self._tracker.initialise(
            t_fix, fix.xy, cov, found.heading_deg, 2.0,
            velocity_mm_s=v, velocity_cov=vcov, omega_deg_s=omega_deg_s, mode_probabilities=modes,
        )  # fmt: skip
        self._tracking = True
        self._acq.reset()
        self._weak_revs = 0
        self._check_strikes = 0
        self._last_fix = fix.xy.copy()
        self._last_heading = found.heading_deg
        est = self._tracker.predict(max(float(rev.t_s[-1]), t_fix))
        return self._record(
            rev, est, obs, found.statuses, quality="reinit", residuals=fix.residuals_mm
        )

    def _track(self, rev: Revolution) -> ExtractionSteps[PoseRecord]:
        """One tracking revolution, stage by stage: search every reference at the pose
        predicted for its beam's instant, drop what the revolution's other observations
        contradict, fuse the rest in time order with the walls' velocity, then judge the
        track (diverged, weak, contradicted by a verified fix), update the references
        (RPUM) and publish the prediction at the revolution's end."""
        ref = self._ref_xy()
        priors = self._search_priors(rev, ref)
        obs, statuses = yield from self._search(rev, priors)
        obs, statuses, skip_bearing = self._consistent(obs, statuses, ref)
        fused = self._fuse(rev, obs, statuses, priors, ref=ref, skip_bearing=skip_bearing)
        verdict = yield from self._verdict(rev, fused.used)
        if verdict is not None:
            return verdict
        self._update_references(fused.used)
        tr = self._tracker
        est = tr.predict(max(float(rev.t_s[-1]), tr.time_s))
        self._last_fix = est.xy.copy()
        self._last_heading = est.heading_deg
        n = len(fused.used)
        quality: Quality = "ok" if n >= 3 else ("degraded" if n else "coasting")
        return self._record(
            rev, est, fused.used, fused.statuses, quality=quality,
            residuals=np.array(fused.innovations), velocity=fused.walls,
        )  # fmt: skip

    def _search_priors(self, rev: Revolution, ref: F64) -> list[PosePrior]:
        """Each reference's search prior: the track's pose predicted for the instant the
        beam passes it (at 1.4 m/s the node moves 233 mm in a revolution), its windows
        capped."""
        cfg = self.config
        tr = self._tracker
        est0 = tr.predict(max(float(rev.t_s[0]), tr.time_s))
        heading0 = est0.heading_deg if est0.heading_deg is not None else (self._last_heading or 0.0)
        d = ref - est0.xy[None, :]
        bearing = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
        a_pred = np.mod(heading0 - bearing, 360.0)
        # The instant the beam passes each reference, from the returns only.
        t_pass = beam_pass_times(rev.angle_deg, rev.t_s, rev.distance_mm, a_pred)
        # The predictions at every reference's instant in one call (a predict each cost more).
        pred = tr.predict_many(np.maximum(t_pass, tr.time_s))
        xy_p, sigma_p = pred.xy.tolist(), pred.sigma_mm.tolist()
        heading_p, heading_sigma_p = pred.heading_deg.tolist(), pred.heading_sigma_deg.tolist()
        priors: list[PosePrior] = []
        for i in range(len(self._ids)):
            h = heading_p[i] if pred.heading_known else heading0
            sig_h = heading_sigma_p[i] if pred.heading_known else 5.0
            # The windows follow the tracker, capped: the template absorbs a heading error
            # inside the window, and a target missed after a fast turn or an abrupt start is
            # searched again wider (_search) instead of every search being wide.
            priors.append(
                PosePrior(
                    xy_p[i][0],
                    xy_p[i][1],
                    h,
                    min(sigma_p[i], cfg.window_sigma_xy_cap_mm) + cfg.motion_margin_mm,
                    min(sig_h, cfg.window_sigma_heading_cap_deg),
                )
            )
        return priors

    def _search(
        self, rev: Revolution, priors: list[PosePrior]
    ) -> ExtractionSteps[tuple[list[RangeObservation], list[ReferenceStatus]]]:
        """The extraction stage: one search for all references (each at its own prior: the
        per-call cost of the template dominates a tracking revolution), then wider searches
        where they pay; the observations in time order and every reference's status."""
        cfg = self.config
        obs, statuses = yield ExtractionRequest(
            rev.t_s, rev.angle_deg, rev.distance_mm, self._rmap, dict(enumerate(priors)),
            config=cfg.extraction,
        )  # fmt: skip
        # Widen the search only where it pays: a reference missed twice in a row, or a
        # revolution left with fewer than two (a fast turn, an abrupt start). A single miss
        # is common (a 160 mm plate at 4.5 m is two or three beams) and the track carries it.
        found = {o.ref_index for o in obs}
        for i in range(len(self._ids)):
            self._misses[i] = 0 if i in found else self._misses[i] + 1
        retry = [
            s.ref_index
            for s in statuses
            if not s.used
            and s.reason in RETRY_REASONS
            and (self._misses[s.ref_index] >= 2 or len(found) < 2)
        ]
        for scale in (3.0, 9.0):
            if not retry:
                break
            o_r, s_r = yield ExtractionRequest(
                rev.t_s, rev.angle_deg, rev.distance_mm, self._rmap,
                {i: priors[i] for i in retry}, config=cfg.extraction, search_scale=scale,
                only=retry,
            )  # fmt: skip
            for o in o_r:
                obs.append(o)
                self._misses[o.ref_index] = 0
                statuses = _with_status(
                    statuses, ReferenceStatus(o.ref_index, True, None, f"search x{scale:g}")
                )
            retry = [s.ref_index for s in s_r if not s.used and s.reason in RETRY_REASONS]
        obs.sort(key=lambda o: o.t_s)
        return obs, statuses

    def _consistent(
        self, obs: list[RangeObservation], statuses: list[ReferenceStatus], ref: F64
    ) -> tuple[list[RangeObservation], list[ReferenceStatus], int | None]:
        """The consistency stage: the observations without the one range the others and
        the track contradict (its status says so), and the index in them of the one
        bearing not to fuse (None: all consistent)."""
        cfg = self.config
        tr = self._tracker
        # Without the calibration the surveyed points are off by ~30 mm: ranges disagree by
        # that much with every revolution, which is the map, not a wrong surface.
        bad = range_outlier(
            tr, obs, ref, self._correct if cfg.use_ec else None,
            map_var=0.0 if cfg.use_ec else cfg.survey_sigma_mm**2,
            prior_scale=cfg.consistency_prior_scale, z_max=cfg.consistency_z,
        )  # fmt: skip
        if bad is not None:
            why = "inconsistent with the revolution's others"
            statuses = _with_status(statuses, _outlier(obs[bad].ref_index, why))
            obs = obs[:bad] + obs[bad + 1 :]
        skip_bearing = bearing_outlier(
            tr, obs, ref, sigma_max_deg=cfg.bearing_sigma_max_deg,
            sigma_scale=cfg.bearing_sigma_scale, z_max=cfg.bearing_consistency_z,
        )  # fmt: skip
        return obs, statuses, skip_bearing

    def _fuse(
        self,
        rev: Revolution,
        obs: list[RangeObservation],
        statuses: list[ReferenceStatus],
        priors: list[PosePrior],
        *,
        ref: F64,
        skip_bearing: int | None,
    ) -> _Fused:
        """The tracking stage: each range (and its bearing) at its own sample time, and the
        walls' velocity of the revolution at its time among them."""
        cfg = self.config
        tr = self._tracker
        innovations: list[float] = []
        used: list[RangeObservation] = []
        wv = self._wall_velocity(rev, ref)
        wv_fused: WallVelocity | None = None
        for k, o in enumerate(obs):
            if wv is not None and o.t_s > wv.t_s:
                wv_fused = self._fuse_walls(wv)
                wv = None
            # The range model is linearised at the pose predicted for the beam's instant
            # (the prior of this reference's search; the residual field varies over metres).
            p_o = priors[o.ref_index]
            rng = self._correct(o, np.array([p_o.x_mm, p_o.y_mm]))
            # The range, then its bearing when the range was accepted and consistent with it.
            with_bearing = o.sigma_angle_deg <= cfg.bearing_sigma_max_deg and k != skip_bearing
            res, _ = tr.update_range_bearing(
                o.t_s, ref[o.ref_index], rng, self._fusion_sigma(o),
                o.x2_angle_deg if with_bearing else None,
                o.sigma_angle_deg * cfg.bearing_sigma_scale,
                max_range_nis=cfg.bearing_range_nis_max,
            )  # fmt: skip
            if res.accepted:
                used.append(o)
                innovations.append(res.innovation)
            else:
                statuses = _with_status(statuses, _outlier(o.ref_index, res.status.value))
        if wv is not None:
            wv_fused = self._fuse_walls(wv)
        return _Fused(used, innovations, statuses, wv_fused)

    def _verdict(
        self, rev: Revolution, used: list[RangeObservation]
    ) -> ExtractionSteps[PoseRecord | None]:
        """The track's judgement after a revolution: None to go on; else the pose of the
        revolution that re-acquired (the track diverged or stayed weak) or restarted at a
        verified fix that contradicts it (:meth:`_check_track`)."""
        cfg = self.config
        tr = self._tracker
        # Divergence: the tracker's own guard (consecutive gated ranges), or too many
        # revolutions in a row without three references fused, which is how a track that has
        # latched onto wrong surfaces looks from outside (it still "finds" one or two).
        self._weak_revs = 0 if len(used) >= 3 else self._weak_revs + 1
        lost = self._weak_revs >= cfg.reacquire_after_weak_revolutions
        if tr.needs_reinit or lost:
            why = "track diverged" if tr.needs_reinit else f"{self._weak_revs} weak revolutions"
            self.events.append(f"revolution {rev.index}: {why}, re-acquiring")
            est = tr.predict(max(float(rev.t_s[-1]), tr.time_s))
            self._last_fix = est.xy.copy()
            self._last_heading = est.heading_deg
            self._drop_track(self._reacquire_prior())
            return (yield from self._acquire(rev))
        if len(used) < 3 and cfg.check_weak_revolutions:
            return (yield from self._check_track(rev))
        self._check_strikes = 0
        return None

    def _update_references(self, used: list[RangeObservation]) -> None:
        """RPUM (ours): a revolution of three or more fused ranges updates the references'
        coordinates and biases where their redundancy observes them."""
        if self._updater is None or len(used) < 3:
            return
        tr = self._tracker
        # Linearise at the filter time (the last fused range), de-skewed by the velocity.
        e_mid = tr.predict(tr.time_s)
        self._updater.observe(
            e_mid.xy,
            None,
            [o.ref_index for o in used],
            np.array([o.range_mm for o in used]),
            np.array([o.sigma_mm for o in used]),
            np.array([o.t_s for o in used]),
            epoch_t_s=e_mid.t_s,
            velocity_mm_s=e_mid.velocity_mm_s,
        )
        new_ref = self._updater.current_ref_xy()
        if float(np.max(np.abs(new_ref - self._rmap.ref_xy))) > 0.5:
            self._rmap = self._rmap.with_ref_xy(new_ref)

    def _fuse_walls(self, wv: WallVelocity) -> WallVelocity | None:
        """Fuse the walls' velocity (and heading); the measurement when its velocity was
        accepted, else None."""
        tr = self._tracker
        if not tr.update_velocity(wv.t_s, wv.velocity_mm_s, wv.cov).accepted:
            return None
        wcfg = self.config.wall_motion
        if wcfg is not None and wcfg.fuse_heading:
            tr.update_heading(wv.t_s, wv.heading_deg, wv.heading_sigma_deg)
        return wv

    def _wall_velocity(self, rev: Revolution, ref: F64) -> WallVelocity | None:
        """This revolution's velocity from the walls, around the track's prediction at the
        revolution's middle (None: disabled, no outline, or not determined); ``ref`` the
        reference coordinates (the targets' returns are left out)."""
        if rev.t_s.size == 0:
            return None
        tr = self._tracker
        t_mid = max(0.5 * float(rev.t_s[0] + rev.t_s[-1]), tr.time_s)
        e = tr.predict(t_mid)
        if e.heading_deg is None:
            return None
        return self._walls_fit(
            rev, ref, t0=t_mid, xy0=e.xy, v0=e.velocity_mm_s, heading_deg=e.heading_deg,
            omega_deg_s=e.omega_deg_s or 0.0, sigma_mm=e.sigma_mm,
        )  # fmt: skip

    def _walls_fit(
        self,
        rev: Revolution,
        ref: F64,
        *,
        t0: float,
        xy0: F64,
        v0: F64,
        heading_deg: float,
        omega_deg_s: float,
        sigma_mm: float,
    ) -> WallVelocity | None:
        """:func:`wall_velocity` of ``rev`` around the prediction ``(xy0, v0, heading_deg,
        omega_deg_s)`` at ``t0`` with position sigma ``sigma_mm``, the targets at ``ref``
        (None: disabled, no outline, or not determined)."""
        wcfg = self.config.wall_motion
        rmap = self._rmap
        if wcfg is None or rmap.walls.shape[0] < 2:
            return None
        half = np.where(rmap.is_pole, rmap.radius_mm, 0.5 * rmap.width_mm)
        return wall_velocity(
            rev.t_s, rev.angle_deg, rev.distance_mm, t0=t0, xy0=xy0, v0=v0,
            heading_deg=heading_deg, omega_deg_s=omega_deg_s, walls=rmap.walls,
            target_xy=ref, target_half_mm=half, position_sigma_mm=sigma_mm,
            config=wcfg,
        )  # fmt: skip

    def _check_track(self, rev: Revolution) -> ExtractionSteps[PoseRecord | None]:
        """After a revolution with fewer than three references fused: an independent fix of
        this revolution (verified, as in acquisition) around the track's estimate; when it
        disagrees with the track beyond ``check_disagreement_mm`` (and 3 sigma) in
        ``check_confirmations`` revolutions in a row, the track has latched onto wrong
        surfaces and restarts at the fix. Catches a divergence in one
        revolution instead of ``reacquire_after_weak_revolutions``."""
        cfg = self.config
        tr = self._tracker
        est = tr.predict(max(float(rev.t_s[-1]), tr.time_s))
        heading = est.heading_deg if est.heading_deg is not None else 0.0
        prior = PosePrior(
            float(est.xy[0]),
            float(est.xy[1]),
            heading,
            max(est.sigma_mm, cfg.check_sigma_xy_mm),
            cfg.acquire_sigma_heading_deg,
        )
        got = yield from self._acq.verified_fix(rev, prior, self._view(), deskew=False)
        if got is None:
            self._check_strikes = 0
            return None
        fix, t_fix = got.fix, got.t_s
        e_fix = tr.predict(max(t_fix, tr.time_s))
        gap = float(np.hypot(*(fix.xy - e_fix.xy)))
        limit = max(cfg.check_disagreement_mm, 3.0 * math.hypot(e_fix.sigma_mm, fix.sigma_mm))
        if gap <= limit:
            self._check_strikes = 0
            return None
        self._check_strikes += 1
        if self._check_strikes < cfg.check_confirmations:
            return None
        self.events.append(
            f"revolution {rev.index}: track {gap:.0f} mm from this revolution's verified fix, "
            f"restarting there"
        )
        return self._start_track(rev, got)

    # ------------------------------------------------------------------ paper

    def _paper_revolution(self, rev: Revolution) -> ExtractionSteps[PoseRecord]:
        """The paper's pipeline (:mod:`lidar_ips.core.paper`) after this engine's
        acquisition of its first fix."""
        assert self._paper is not None
        t_end = float(rev.t_s[-1])
        if self._last_fix is None:
            found = yield from self._acq.first_fix(rev, self._view(), self._last_heading)
            if found is None:
                return self._no_fix(rev, t_end, self._acq.last_statuses)
            self._last_fix = found[0].xy.copy()
            self._last_heading = found[3]
        heading = self._last_heading if self._last_heading is not None else 0.0
        out = yield from self._paper.revolution(rev, self._rmap, self._last_fix, heading)
        if out.record is None:
            return self._no_fix(rev, t_end, out.statuses)
        self._last_fix, self._last_heading = out.fix, out.heading_deg
        if self.config.use_rpum:
            self._rmap = self._rmap.with_ref_xy(self._paper.ref_xy())
        return out.record

    # ------------------------------------------------------------------ output

    def _no_fix(
        self, rev: Revolution, t_end: float, statuses: tuple[ReferenceStatus, ...]
    ) -> PoseRecord:
        return PoseRecord(
            t_s=t_end,
            x_mm=math.nan,
            y_mm=math.nan,
            heading_deg=math.nan,
            sigma_mm=math.nan,
            cov=_nan_cov(),
            refs_used=(),
            residual_rms_mm=math.nan,
            quality="acquiring",
            revolution=rev.index,
            statuses=statuses,
        )

    def _record(
        self,
        rev: Revolution,
        est: Any,
        used: Sequence[RangeObservation],
        statuses: Sequence[ReferenceStatus],
        *,
        quality: Quality,
        residuals: F64,
        velocity: WallVelocity | None = None,
    ) -> PoseRecord:
        res = residuals[np.isfinite(residuals)] if residuals.size else residuals
        rms = float(np.sqrt(np.mean(res**2))) if res.size else math.nan
        heading = est.heading_deg if est.heading_deg is not None else math.nan
        cov = np.asarray(est.cov, np.float64) + self._model_cov(np.asarray(est.xy, np.float64))
        return PoseRecord(
            t_s=float(est.t_s),
            x_mm=float(est.xy[0]),
            y_mm=float(est.xy[1]),
            heading_deg=float(heading),
            sigma_mm=semi_major_mm(cov),
            cov=cov,
            refs_used=tuple(self._ids[o.ref_index] for o in used),
            residual_rms_mm=rms,
            quality=quality,
            revolution=rev.index,
            statuses=tuple(statuses),
            observations=tuple(used),
            velocity=velocity,
        )

    def _model_cov(self, xy: F64) -> F64:
        """(2, 2) position covariance caused by the range model's own error at ``xy``.

        The tracker averages ranges over time, which shrinks white noise but not an error of
        the model (a reference's coordinates, its bias): that is the same in every
        revolution. Its effect on a fix is ``(H' W H)^-1`` with ``W = diag(1 / s_i^2)`` and
        ``s_i`` the predicted-range uncertainty of reference i: the calibration posterior
        (joint), or the survey's 30 mm without calibration.
        """
        ref = self._ref_xy()
        if not self.config.use_ec:
            s2 = np.full(len(ref), self.config.survey_sigma_mm**2)
        elif self.calibration.covariance is not None:
            s2 = np.asarray(self.calibration.range_sigma_at(xy)[0], np.float64) ** 2
        else:
            return np.zeros((2, 2))
        return range_information_inverse(ref, float(xy[0]), float(xy[1]), s2)[1]

    # ------------------------------------------------------------------ state

    def to_state(self) -> dict[str, Any]:
        """JSON-safe state (the site, calibration and config are not included)."""
        if self.config.method == "paper":
            raise EstimationError("state export is supported for method 'ours' only")
        return {
            "version": STATE_VERSION,
            "node_id": self.node_id,
            "tracking": self._tracking,
            "tracker": self._tracker.to_state(),
            "last_fix": None if self._last_fix is None else [float(v) for v in self._last_fix],
            "last_heading": self._last_heading,
            "revolutions": self.revolutions,
            "misses": list(self._misses),
            "weak_revolutions": self._weak_revs,
            "check_strikes": self._check_strikes,
            "assembler": self._assembler.to_state(),
            "updater": None if self._updater is None else self._updater.to_state(),
            # A state taken mid-acquisition or mid-turn continues exactly.
            **self._acq.to_state(),
            "rejected_poses": self.rejected_poses,
        }

    @classmethod
    def from_state(
        cls,
        state: dict[str, Any],
        site: Site,
        calibration: Calibration | None = None,
        config: EngineConfig | None = None,
    ) -> PositioningEngine:
        """Inverse of :meth:`to_state`; ``EstimationError`` for a state it cannot use."""
        if not isinstance(state, dict):
            raise EstimationError("engine state must be a JSON object")
        try:
            return cls._from_state(state, site, calibration, config)
        except EstimationError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise EstimationError(f"malformed engine state: {exc!r}") from exc

    @classmethod
    def _from_state(
        cls,
        state: dict[str, Any],
        site: Site,
        calibration: Calibration | None = None,
        config: EngineConfig | None = None,
    ) -> PositioningEngine:
        if state.get("version") != STATE_VERSION:
            raise EstimationError(f"unsupported engine state version {state.get('version')!r}")
        eng = cls(site, state.get("node_id"), calibration, config)
        eng._tracker = Tracker.from_state(state["tracker"])
        eng._tracking = bool(state["tracking"])
        lf = state.get("last_fix")
        eng._last_fix = None if lf is None else np.array(lf, np.float64)
        lh = state.get("last_heading")
        eng._last_heading = None if lh is None else float(lh)
        eng.revolutions = int(state.get("revolutions", 0))
        if state.get("assembler") is not None:
            eng._assembler = RevolutionAssembler.from_state(state["assembler"])
        eng._weak_revs = int(state.get("weak_revolutions", 0))
        eng._check_strikes = int(state.get("check_strikes", 0))
        misses = state.get("misses")
        if misses is not None:
            if len(misses) != len(eng._misses):
                raise EstimationError("engine state does not match the site's references")
            eng._misses = [int(m) for m in misses]
        if state.get("updater") is not None:
            eng._updater = OnlineReferenceUpdater.from_state(state["updater"])
            eng._rmap = eng._rmap.with_ref_xy(eng._updater.current_ref_xy())
        eng._acq.load_state(state)
        eng.rejected_poses = int(state.get("rejected_poses", 0))
        return eng


class _Fused(NamedTuple):
    """What a tracking revolution fused: the observations whose range was accepted, their
    innovations (mm), every reference's status, and the walls' velocity when accepted."""

    used: list[RangeObservation]
    innovations: list[float]
    statuses: list[ReferenceStatus]
    walls: WallVelocity | None


def _with_status(statuses: list[ReferenceStatus], new: ReferenceStatus) -> list[ReferenceStatus]:
    """``statuses`` with its reference's entry replaced by ``new`` (order kept)."""
    return [new if s.ref_index == new.ref_index else s for s in statuses]


def _outlier(ref_index: int, why: str) -> ReferenceStatus:
    return ReferenceStatus(ref_index, False, RejectReason.OUTLIER, why)


class EngineBatchError(EstimationError):
    """Raised by :func:`process_revolutions` when some engines raised: ``errors`` maps the
    item's index to its exception; ``results`` holds every other item's pose (None for the
    failed ones), so none is lost. The first error is the ``__cause__``."""

    def __init__(self, results: list[PoseRecord | None], errors: dict[int, Exception]) -> None:
        super().__init__(
            f"{len(errors)} of {len(results)} engines failed: "
            + "; ".join(f"item {k}: {e!r}" for k, e in errors.items())
        )
        self.results = results
        self.errors = errors


def process_revolutions(
    items: Sequence[tuple[PositioningEngine, Revolution]],
) -> list[PoseRecord | None]:
    """:meth:`PositioningEngine.process_revolution` of each (engine, revolution) pair, for a
    gateway serving many nodes: every reference search of the engines (a tracking
    revolution's, its wider retries, the revolution check's and acquisition's fixes) runs in
    rounds, each one :func:`lidar_ips.core.extraction.extract_many` batch, whose cost is
    mostly per call, not per node. Each engine ends in exactly the state, and returns
    exactly the pose, that its own ``process_revolution`` would give. An engine may appear
    once per call (its revolutions are sequential); an engine that raises does not stop the
    others (see :class:`EngineBatchError`)."""
    seen: set[int] = set()
    for eng, _ in items:
        if id(eng) in seen:
            raise ValueError("an engine may appear at most once per process_revolutions call")
        seen.add(id(eng))
    errors: dict[int, Exception] = {}
    results = serve([eng._steps(rev) for eng, rev in items], errors)
    if errors:
        raise EngineBatchError(results, errors) from next(iter(errors.values()))
    return results
