"""Acquisition: a node's first verified fix, from the scan alone or around a prior.

The engine (:mod:`lidar_ips.core.engine`) is in this stage while it has no track: at start,
after a divergence, after a pause of the data. Each revolution it is offered, the
:class:`Acquisition` tries, in order (:meth:`Acquisition.revolution`):

1. a node turning in place (its rate from two whole revolutions, :func:`localisation.
   rotation_rate`): the last revolutions de-skewed to one heading and matched against the
   map, the fix verified on this revolution de-skewed the same way;
2. around the last estimate, after a divergence (:attr:`Acquisition.reacquire`);
3. the scan matched against the map (:func:`localisation.localise` over about two seconds
   of revolutions: walls and targets, heading known or not), at most once per
   ``localisation_interval_s``, its pose tried again on the revolutions in between;
4. the node's ``initial`` pose of the site, when the map cannot localise.

Every candidate becomes a fix only through :meth:`Acquisition.verified_fix`: a fix from the
prior, then again from a tight prior at that fix, accepted when the two agree and the ranges
fit; a node found moving (the walls' velocity) is de-skewed to the revolution's middle
first. The tracking stage uses the same verified fix to check its degraded revolutions.

The map the stage searches (the reference map, the reference coordinates the ranges are
trilaterated against, the calibrated range model, the walls' fit) is the engine's and
changes under RPUM: it is passed in with every call as a :class:`MapView`. Everything the
stage keeps between revolutions is its state (:meth:`Acquisition.to_state`), so an engine
restored mid-acquisition or mid-turn continues exactly.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt

from lidar_ips.core.deskew import deskewed
from lidar_ips.core.extraction import (
    ExtractionRequest,
    ExtractionSteps,
    PosePrior,
    ReferenceMap,
    widening_steps,
)
from lidar_ips.core.geometry import semi_major_mm
from lidar_ips.core.localisation import localise, rotation_rate
from lidar_ips.core.observations import (
    RangeObservation,
    ReferenceStatus,
    RejectReason,
    heading_from_observations,
)
from lidar_ips.core.site import Site
from lidar_ips.core.trilateration import Fix, solve_position
from lidar_ips.core.wall_motion import WallVelocity
from lidar_ips.core.x2 import Revolution
from lidar_ips.errors import EstimationError

if TYPE_CHECKING:  # the engine imports this module
    from lidar_ips.core.engine import EngineConfig

F64 = npt.NDArray[np.float64]

TURN_REVOLUTIONS = 4
"""Revolutions a turning node is localised from (its rate is assumed constant over them)."""


class Found(NamedTuple):
    """A verified fix: the fix, its observations and statuses, the heading (deg) and the
    time ``t_s`` the fix holds at (its observations' mean time). ``motion``: the walls'
    velocity when the node was found moving; its revolution was then de-skewed to
    ``t_s`` (the revolution's middle) and the fix holds there."""

    fix: Fix
    obs: list[RangeObservation]
    statuses: list[ReferenceStatus]
    heading_deg: float
    t_s: float
    motion: WallVelocity | None = None


class WallsFit(Protocol):
    """The engine's walls' fit of a revolution around a prediction (``wall_velocity`` on its
    map and settings; None: disabled, no outline, or not determined)."""

    def __call__(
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
    ) -> WallVelocity | None: ...


class MapView(NamedTuple):
    """The engine's map as the acquisition searches it now: the reference map, the
    coordinates (n, 2) mm the ranges are trilaterated against, the calibrated range model
    (observation, position -> range to the reference point, mm) and the walls' fit."""

    rmap: ReferenceMap
    ref_xy: F64
    correct: Callable[[RangeObservation, F64], float]
    walls_fit: WallsFit


class Acquisition:
    """The acquisition stage of one node's engine (see the module docstring)."""

    def __init__(
        self,
        site: Site,
        config: EngineConfig,
        events: deque[str],
        *,
        initial_xy: tuple[float, float] | None,
        initial_heading: float | None,
    ) -> None:
        self.site = site
        self.config = config
        self.events = events  # the engine's: what was decided and why
        self._initial_xy = initial_xy
        self._initial_heading = initial_heading
        self._pending_revs: list[Revolution] = []
        self.reacquire: PosePrior | None = None
        """Search around this first (the last estimate, after a divergence); None: none."""
        self._scan_prior: PosePrior | None = None
        self._turn_prior: tuple[PosePrior, float] | None = None  # (pose, the time it holds at)
        self._next_localise_t = -math.inf
        self._next_turn_localise_t = -math.inf  # the turning path's own interval
        self.last_statuses: tuple[ReferenceStatus, ...] = ()
        """The references' statuses of the last search (what a revolution without a fix
        reports)."""

    def reset(self) -> None:
        """A track started: forget the revolutions gathered and the priors."""
        self._pending_revs = []
        self.reacquire = None
        self._scan_prior = None
        self._turn_prior = None

    def revolution(
        self, rev: Revolution, view: MapView, last_heading: float | None
    ) -> ExtractionSteps[tuple[Found, float] | None]:
        """This revolution's verified fix and the heading rate (deg/s) it was found turning
        at (0 when still), or None (keep acquiring). ``last_heading`` the last published
        heading (deg; None: none), the hint of a re-acquisition's scan match."""
        cfg = self.config
        prev = self._pending_revs[-1] if self._pending_revs else None
        omega = None
        # Two whole consecutive revolutions (the stream's first is cut at its start).
        if prev is not None and prev.index == rev.index - 1 and prev.complete and rev.complete:
            omega = rotation_rate(prev, rev)
        if omega is not None and abs(omega) >= cfg.acquire_turn_deg_s:
            turning = yield from self._turning(rev, omega, view)
            if turning is not None:
                return turning, omega
            # Not found turning (or the rate was wrong): the still node's way, as before.
        found = yield from self.first_fix(rev, view, last_heading)
        return None if found is None else (found, 0.0)

    def _turning(
        self, rev: Revolution, omega: float, view: MapView
    ) -> ExtractionSteps[Found | None]:
        """A verified fix of a node turning at ``omega`` deg/s: the revolutions gathered are
        de-skewed to the heading at this revolution's middle ``t0`` (X2 angle ``a - omega (t
        - t0)``, constant rate assumed over the last few revolutions), matched against the map
        without a heading, and the fix verified on this revolution de-skewed the same way.
        Its observations' angles are de-skewed; its heading is turned on to their mean time."""
        cfg = self.config
        if self.site.outline is None:
            return None
        t0 = 0.5 * (float(rev.t_s[0]) + float(rev.t_s[-1]))
        cur = deskewed(rev, t0, omega_deg_s=omega)
        t_now = float(rev.t_s[-1])
        if t_now >= self._next_turn_localise_t:
            self._next_turn_localise_t = t_now + cfg.localisation_interval_s
            older = self._pending_revs[-(TURN_REVOLUTIONS - 1) :]
            recent = [*(deskewed(r, t0, omega_deg_s=omega) for r in older), cur]
            try:
                loc = localise(recent, self.site, heading_deg=None)
            except EstimationError as exc:
                self.events.append(
                    f"revolution {rev.index}: localisation while turning at {omega:.0f} deg/s "
                    f"failed: {exc}"
                )
                self._turn_prior = None
                return None
            # The match's heading is the heading at t0; the next revolutions turn it on.
            self._turn_prior = (loc.prior(), t0)
        if self._turn_prior is None:
            return None
        prior, t_prior = self._turn_prior
        if t0 != t_prior:
            prior = replace(prior, heading_deg=(prior.heading_deg + omega * (t0 - t_prior)) % 360.0)
        got = yield from self.verified_fix(cur, prior, view, deskew=False)
        if got is None:
            got = yield from self.verified_fix(cur, prior.scaled(2.0), view, deskew=False)
        if got is None:
            return None
        self.events.append(
            f"revolution {rev.index}: localised while turning at {omega:.0f} deg/s at "
            f"({got.fix.xy[0]:.0f}, {got.fix.xy[1]:.0f}) mm, heading {got.heading_deg:.1f} deg"
        )
        return got._replace(heading_deg=(got.heading_deg + omega * (got.t_s - t0)) % 360.0)

    def first_fix(
        self, rev: Revolution, view: MapView, last_heading: float | None
    ) -> ExtractionSteps[Found | None]:
        """A verified first fix, or None (keep acquiring).

        Order: a re-acquisition around the last estimate (after divergence); then the scan
        matched against the map (``localisation.localise``: walls and targets, heading known
        or not), which does not depend on how good a node's ``initial`` pose is; then, when
        the map cannot localise (no outline, ambiguity), the ``initial`` pose itself. Every
        candidate goes through :meth:`verified_fix`.
        """
        cfg = self.config
        self._pending_revs.append(rev)
        del self._pending_revs[: -cfg.localisation_revolutions]
        self.last_statuses = ()
        if self.reacquire is not None:
            got = yield from self.verified_fix(rev, self.reacquire, view)
            if got is not None:
                return got
        span = float(rev.t_s[-1] - self._pending_revs[0].t_s[0])
        heading_hint = self._initial_heading if self.reacquire is None else last_heading
        # ``span`` runs from the first to the last sample: 12 revolutions are ~1/6 s short of
        # 12/6 s, so compare with one revolution of slack.
        span += 1.0 / 6.0
        ready = span >= cfg.localisation_seconds or (
            heading_hint is not None and len(self._pending_revs) >= 2
        )
        t_now = float(rev.t_s[-1])
        if ready and self.site.outline is not None and t_now >= self._next_localise_t:
            # One scan match per localisation interval at most: it costs ~0.2 s.
            self._next_localise_t = t_now + cfg.localisation_interval_s
            try:
                loc = localise(self._pending_revs, self.site, heading_deg=heading_hint)
            except EstimationError as exc:
                self.events.append(f"revolution {rev.index}: localisation failed: {exc}")
                self._scan_prior = None
            else:
                self._scan_prior = loc.prior()
                got = yield from self._from_scan_prior(rev, "", view)
                if got is not None:
                    return got
        elif self._scan_prior is not None:
            # Between scan matches, the last one's pose is tried again on every revolution:
            # its verification failed on one revolution (a plate of two or three returns
            # missed, a wrong surface refit away), not the match; a verified fix costs a
            # few milliseconds, the match ~0.2 s. Before, acquisition then idled for the
            # rest of the interval (a second at 6 Hz).
            got = yield from self._from_scan_prior(rev, " (last scan match)", view)
            if got is not None:
                return got
        if (
            self._initial_xy is not None
            and self._initial_heading is not None
            and (self.site.outline is None or span >= cfg.localisation_seconds)
        ):
            prior = PosePrior(
                self._initial_xy[0],
                self._initial_xy[1],
                self._initial_heading,
                cfg.acquire_sigma_xy_mm,
                cfg.acquire_sigma_heading_deg,
            )
            return (yield from self.verified_fix(rev, prior, view))
        return None

    def _from_scan_prior(
        self, rev: Revolution, note: str, view: MapView
    ) -> ExtractionSteps[Found | None]:
        """A verified fix around the last scan match, logged as an event (``note`` appended)
        when found. Its own prior first: a plate nearly flush with its wall (no evidence
        against the wall) is taken by its predicted location only, which a doubled heading
        sigma (1 degree: 87 mm at 5 m) makes ambiguous."""
        prior = self._scan_prior
        if prior is None:
            return None
        got = yield from self.verified_fix(rev, prior, view)
        if got is None:
            got = yield from self.verified_fix(rev, prior.scaled(2.0), view)
        if got is not None:
            moving = ""
            if got.motion is not None:
                vx, vy = got.motion.velocity_mm_s
                moving = f", moving at ({vx:.0f}, {vy:.0f}) mm/s"
            self.events.append(
                f"revolution {rev.index}: localised at ({got.fix.xy[0]:.0f}, "
                f"{got.fix.xy[1]:.0f}) mm, heading {got.heading_deg:.1f} deg{moving}{note}"
            )
        return got

    def _solve(
        self, rev: Revolution, prior: PosePrior, view: MapView, *, widen: bool
    ) -> ExtractionSteps[tuple[Fix, list[RangeObservation], list[ReferenceStatus]] | None]:
        cfg = self.config
        if widen:
            # Widen only up to widen_max_mm of position sigma: a 9x search of a 300 mm prior
            # (2.7 m) spans the whole revolution in hundreds of chunks, for a prior that
            # says nothing in a room a few metres across.
            scales = tuple(
                s
                for s in (1.0, 3.0, 9.0)
                if s == 1.0
                or (
                    s * prior.sigma_xy_mm <= cfg.widen_max_mm
                    and s * prior.sigma_heading_deg <= cfg.widen_max_heading_deg
                )
            )
            obs, statuses = yield from widening_steps(
                rev.t_s, rev.angle_deg, rev.distance_mm, view.rmap, prior,
                config=cfg.extraction, scales=scales,
            )  # fmt: skip
        else:
            obs, statuses = yield ExtractionRequest(
                rev.t_s, rev.angle_deg, rev.distance_mm, view.rmap, prior, config=cfg.extraction
            )
        self.last_statuses = tuple(statuses)
        if len(obs) < 3:
            return None
        xy0 = np.array([prior.x_mm, prior.y_mm])
        ref = view.ref_xy
        idx = [o.ref_index for o in obs]
        ranges = np.array([view.correct(o, xy0) for o in obs])
        sig = np.array([o.sigma_mm for o in obs])
        try:
            fix = solve_position(ref[idx], ranges, sig, x0=xy0)
        except EstimationError:
            return None
        if not fix.converged or not np.all(np.isfinite(fix.xy)):
            return None
        return fix, obs, statuses

    def verified_fix(
        self, rev: Revolution, prior: PosePrior, view: MapView, *, deskew: bool = True
    ) -> ExtractionSteps[Found | None]:
        """Fix from ``prior``, then again from a tight prior at that fix; accepted only when
        the two agree and the ranges fit (a wrong surface picked under a loose prior moves the
        second search away or leaves a residual).

        ``deskew``: when the walls around the first fix say the node is moving
        (:meth:`_moving`), the second search runs on the revolution de-skewed to its middle
        by that velocity, and the fix holds there. A walker's revolution otherwise puts its
        targets up to a revolution of travel apart (233 mm at 1.4 m/s): its one-revolution
        fix came 100-190 mm off, and a track started still behind a walker lagged by 70-150
        mm for a second (measured on the ideal scene, docs/positioning.md)."""
        cfg = self.config
        first = yield from self._solve(rev, prior, view, widen=True)
        if first is None:
            return None
        fix1, obs1, _ = first
        heading1 = self._heading(view, fix1.xy, obs1, prior.heading_deg)
        xy1 = fix1.xy
        motion = self._moving(rev, fix1, heading1, view) if deskew else None
        t_mid = 0.5 * (float(rev.t_s[0]) + float(rev.t_s[-1]))
        if motion is not None:
            # fix1 holds near its observations' mean time: move it to the middle.
            t1 = float(np.mean([o.t_s for o in obs1]))
            xy1 = fix1.xy + motion.velocity_mm_s * (t_mid - t1)
            rev = deskewed(rev, t_mid, heading_deg=heading1, velocity_mm_s=motion.velocity_mm_s)
        tight = PosePrior(
            float(xy1[0]),
            float(xy1[1]),
            heading1,
            max(2.0 * fix1.sigma_mm, cfg.motion_margin_mm),
            1.0,
        )
        second = yield from self._solve(rev, tight, view, widen=False)
        if second is None:
            return None
        fix2, obs2, statuses2 = second
        if motion is not None:
            # xy1 came from the skewed revolution, and a search's prior pulls its ranges
            # towards itself: search the de-skewed revolution again around its own fix.
            again = replace(tight, x_mm=float(fix2.xy[0]), y_mm=float(fix2.xy[1]))
            third = yield from self._solve(rev, again, view, widen=False)
            if third is not None:
                fix2, obs2, statuses2 = third
        moved = float(np.hypot(*(fix2.xy - xy1)))
        worst = float(np.max(np.abs(fix2.residuals_mm)))
        if moved > cfg.acquire_agreement_mm or worst > cfg.acquire_residual_mm:
            self.events.append(
                f"revolution {rev.index}: candidate fix rejected (refits {moved:.0f} mm away, "
                f"worst residual {worst:.0f} mm)"
            )
            return None
        heading2 = self._heading(view, fix2.xy, obs2, heading1)
        t_fix = t_mid if motion is not None else float(np.mean([o.t_s for o in obs2]))
        return Found(fix2, obs2, statuses2, heading2, t_fix, motion)

    def _moving(
        self, rev: Revolution, fix: Fix, heading_deg: float, view: MapView
    ) -> WallVelocity | None:
        """The walls' velocity of ``rev`` around a one-revolution ``fix`` (a still
        prediction at the revolution's middle) when it says the node moves: faster than
        ``acquire_moving_mm_s`` and beyond 3 sigma; else None."""
        t_mid = 0.5 * (float(rev.t_s[0]) + float(rev.t_s[-1]))
        # The fix is off by up to half a revolution of travel: widen the walls' gate by it.
        sigma = math.hypot(fix.sigma_mm, self.config.acquire_skew_mm)
        wv = view.walls_fit(
            rev, view.ref_xy, t0=t_mid, xy0=fix.xy, v0=np.zeros(2), heading_deg=heading_deg,
            omega_deg_s=0.0, sigma_mm=sigma,
        )  # fmt: skip
        if wv is None:
            return None
        speed = float(np.hypot(*wv.velocity_mm_s))
        if speed < self.config.acquire_moving_mm_s or speed < 3.0 * semi_major_mm(wv.cov):
            return None
        return wv

    def _heading(
        self, view: MapView, xy: F64, obs: Sequence[RangeObservation], fallback: float
    ) -> float:
        """Heading (deg) from the X2 angles of the observations precise enough
        (``bearing_sigma_max_deg``): :func:`observations.heading_from_observations`."""
        return heading_from_observations(
            view.ref_xy, xy, obs, self.config.bearing_sigma_max_deg, fallback
        )

    # ------------------------------------------------------------------ state

    def to_state(self) -> dict[str, Any]:
        """JSON-safe state: the revolutions gathered for the scan match, the priors it
        searches with, and when it may match again."""
        return {
            "pending_revolutions": [r.to_state() for r in self._pending_revs],
            "reacquire_prior": _prior_state(self.reacquire),
            "scan_prior": _prior_state(self._scan_prior),
            "turn_prior": None
            if self._turn_prior is None
            else [_prior_state(self._turn_prior[0]), self._turn_prior[1]],
            "next_localise_t": _finite_or_none(self._next_localise_t),
            "next_turn_localise_t": _finite_or_none(self._next_turn_localise_t),
            "last_statuses": [
                [st.ref_index, st.used, st.reason, st.detail] for st in self.last_statuses
            ],
        }

    def load_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`to_state` gave (keys absent in states before 0.5: an
        acquisition then starts its gathering afresh)."""
        self._pending_revs = [
            Revolution.from_state(r) for r in state.get("pending_revolutions", [])
        ]
        self.reacquire = _prior_from_state(state.get("reacquire_prior"))
        self._scan_prior = _prior_from_state(state.get("scan_prior"))
        turn = state.get("turn_prior")
        if turn is not None:
            prior = _prior_from_state(turn[0])
            if prior is None:
                raise EstimationError("engine state: a turn prior without its pose")
            self._turn_prior = (prior, float(turn[1]))
        self._next_localise_t = _float_or(state.get("next_localise_t"), -math.inf)
        self._next_turn_localise_t = _float_or(state.get("next_turn_localise_t"), -math.inf)
        self.last_statuses = tuple(
            ReferenceStatus(int(i), bool(used), None if why is None else RejectReason(why), str(d))
            for i, used, why, d in state.get("last_statuses", [])
        )


def _prior_state(p: PosePrior | None) -> list[float] | None:
    if p is None:
        return None
    return [p.x_mm, p.y_mm, p.heading_deg, p.sigma_xy_mm, p.sigma_heading_deg]


def _prior_from_state(v: Sequence[float] | None) -> PosePrior | None:
    return None if v is None else PosePrior(*(float(x) for x in v))


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _float_or(v: float | None, default: float) -> float:
    return default if v is None else float(v)
