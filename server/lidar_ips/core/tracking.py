"""The motion filter: ranges and bearings fused one at a time, each at its own sample time.

Why per-sample fusion: the X2's beam passes the references at different instants of a
revolution, and at 1.4 m/s the node moves 233 mm per revolution. Trilaterating the three
ranges of a revolution as if simultaneous and publishing at its end lags by ~117 mm and
skews by ~30 mm (accuracy.md section 3); a motion model fed each range at its own time does
the de-skew for free, and the output is predicted to the time it is published.

State (room frame). Translation ``[x, y, vx, vy]`` in mm and mm/s; heading ``[psi, omega]``
with ``psi`` the room bearing of the X2's 0-degree mark (rad internally, CCW from +x, wrapped
to (-pi, pi]; degrees at the API) and ``omega`` its rate (rad/s). Together that is the
6-vector ``[x, y, vx, vy, psi, omega]``; its covariance is kept block-diagonal between
translation and heading (see below).

Translation: an IMM (Blom & Bar-Shalom 1988; Bar-Shalom, Li, Kirubarajan 2001, section 11.6)
over four models, all on the same 4-vector:

0. ``stationary``: velocity forced to 0 (``F = [[I, 0], [0, 0]]``, velocity reset to
   ``N(0, sigma_v^2)`` each step) and a tiny position random walk; so a standing node averages
   every range it sees and walking noise does not leak into its estimate.
1. ``near_static``: constant velocity (CV), white acceleration ``q = 2e3 mm^2/s^3`` (smooth
   motion: a cart creeping or rolling at constant speed; see TrackerConfig for why not 1e2).
2. ``walking``: CV with ``q = 5e5 mm^2/s^3`` (gait at cruise; accuracy.md section 4).
3. ``manoeuvring``: CV with ``q = 3e6 mm^2/s^3``, entered on starts, stops and sharp speed
   changes and left within a second. A 1.5 m/s^2 start from standing is a ramp no CV model
   follows: with only the walking model the velocity trailed the ramp by 250-300 mm/s for a
   revolution after the IMM left the stationary model, the position lagged 30-50 mm, and a
   plate was then read on its wall; raising the walking model's q instead loosens every
   cruise revolution (measured worse). Walks of 40 benchmark installations: mean 17.5 ->
   17.0 mm, walks with a mean above 50 mm 10 -> 6 of 479, fixes more than 100 mm off in 18
   -> 12 walks; static unchanged (docs/accuracy.md).

CV discretisation per axis: ``F = [[1, dt], [0, 1]]``,
``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` (continuous white-noise acceleration). The
walking model's noise is direction dependent: the spatial density is ``q`` along its own
velocity and ``c q`` across it, ``Qs = q (c I + (1 - c) u u')`` with ``u`` the unit velocity
and ``c`` falling from 1 (standing, direction unknown) to ``walking_cross_q_ratio`` (0.1) as
the speed passes ``anisotropy_speed_mm_s``; ``Q = Qt (x) Qs``. The gait of accuracy.md section
3 swings the speed by +-7 % at 1.8 Hz (+-1.1 m/s^2) but sways only +-10 mm at 0.9 Hz
(+-0.3 m/s^2): acceleration variance across the walk is ~(0.3 / 1.1)^2 = 0.08 of that along
it. With isotropic noise the cross-track velocity could wander ~290 mm/s per revolution;
after a start it did, the position swung 50 mm sideways, and a plate was read on its wall
(walks of 20 + 40 benchmark installations: mean 16.5 -> 13.9 and 17.3 -> 15.7 mm, p95 35.4
-> 30.4 and 39.1 -> 34.9 mm; docs/accuracy.md). Turns are left to the manoeuvring model,
which stays isotropic.

The IMM cycle is the mixing interval (default one revolution): at the first measurement at
least ``mix_interval_s`` after the last mixing, the model posteriors are mixed with the
Markov transition matrix ``Pi = expm(G T)`` over the elapsed time ``T`` (``G`` from
``mode_switch_rates_hz``). Between mixings each model filter predicts and updates on its own
and the mode probabilities are multiplied by the measurement likelihoods (the regime is
assumed constant inside a cycle). Mixing at every measurement (``mix_interval_s`` ~ 0) was
measured on the test scenarios: walking p95 30.1 -> 28.9 mm and 95 % ellipse coverage
91 -> 94 %, for ~20 us more per revolution; one mixing per revolution is the default for
the engine's budget.

Range update (per model, scalar EKF): ``h = |p - ref|``, ``H = [(p - ref)/h, 0, 0]``,
``S = H P H' + R``, ``nu = r - h``, ``z = nu / sqrt(S)``. A measurement with ``|z| > 5`` for
*every* model is rejected (the most lenient credible model decides, so the first ranges of
a start from standing are not thrown away by the dominant stationary model). Otherwise each
model applies Huber's variance inflation (Huber 1964): for ``|z| > k`` (k = 2),
``S' = S |z| / k``, i.e. ``R' = S' - H P H'``, which caps the correction at ``k`` sigma;
``K = P H' / S'``, ``x += K nu``, ``P -= P H' H P / S'`` (no inverse needed). Mode likelihoods
use a contaminated Gaussian ``(1 - eps) N(nu; 0, S) + eps / L`` so that one gross outlier
cannot flip the mode probabilities.

Heading: a two-model IMM on ``[psi, omega]`` shared by all translation models, updated by
bearings only: ``steady`` (white angular acceleration ``omega_q_steady``, a node standing or
going straight) and ``turning`` (``omega_q``, a cart starting a turn on the spot), mixed at
every bearing with the two-state Markov chain of ``heading_switch_rates_hz``. One agile
model alone (q = 4) left a standing node's heading sigma at ~1 degree and let the lagging
position of a walking start pull the heading 2-6 degrees off within a revolution, which
moved the extraction windows off the plates (walking mean 30.8 -> 17.7 mm on 8
installations with q = 0.05; the IMM keeps the 90 deg/s turn of the tests). The X2 angle of
a reference is
``a = psi - atan2(ref_y - y, ref_x - x)`` (X2 angles grow clockwise: a return at X2 angle
``a`` lies at room bearing ``psi - a``). Innovations are wrapped to (-pi, pi]. The position
enters as a *consider* parameter: its uncertainty is added to the bearing noise,
``R = sigma_a^2 + g' P_xy g`` with ``g = (dy, -dx) / d^2``, and bearings do not update the
position. Deliberate: one bearing at 4 m carries ~15-20 mm cross-range information (0.2-0.3
degree centre-of-target noise) against ~8 mm from a range, and target-centre bearings are
bias-prone (sample spacing 0.72 degrees, angle correction); keeping them out of the position
keeps the position estimate honest and the update cheap. The price is a covariance that
ignores the (weak) position-heading correlation.

Performance: per-update maths are unrolled plain-float code over the 10 unique entries of
each 4x4 covariance (numpy's per-call overhead on 4x4 arrays exceeds the arithmetic), see
``benchmarks/tracking.py``.

Everything is pure Python and numpy (for the transition matrix and outputs only).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from enum import StrEnum
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from lidar_ips.errors import EstimationError

F64 = npt.NDArray[np.float64]

MODEL_NAMES: tuple[str, ...] = ("stationary", "near_static", "walking", "manoeuvring")
"""Order of the IMM models in every per-model tuple (probabilities, state export)."""
STATE_VERSION = 3
_TWO_PI = 2.0 * math.pi
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_N_MODELS = 4
_MU_FLOOR = 1e-300  # keeps every mode probability > 0 (a zero would never come back)


def _valid_mode_probabilities(mu: Sequence[float]) -> bool:
    """One positive probability per model, summing to 1."""
    return len(mu) == _N_MODELS and all(p > 0.0 for p in mu) and abs(sum(mu) - 1.0) <= 1e-9


def _wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(a + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - math.pi


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class TrackerConfig:
    """Every tunable of :class:`Tracker`, with its reason.

    Translation models (mm, s):

    * ``stationary_q_mm2_s`` (0.05): position random walk of the stationary model, mm^2/s
      (~1.7 mm per minute). Not 0 so that a node standing for minutes does not become
      infinitely confident (thermal drift, floor creep); with ~18 ranges/s of ~8 mm its
      steady state is ``sqrt(q / I) ~ 0.8 mm``, below what 4-10 s of averaging reach anyway.
    * ``stationary_velocity_sigma_mm_s`` (2.0): velocity spread the stationary model hands to
      the others at mixing (it predicts exactly 0).
    * ``near_static_q_mm2_s3`` (2e3): smooth motion (a cart creeping or rolling at constant
      speed: velocity random walk ~45 mm/s per sqrt(s)). accuracy.md section 4 proposes 1e2;
      with it a walker's gait (+-7 % speed at 1.8 Hz = +-9 mm of position, under the range
      noise) fits this model better than the walking one, so it carries the walk with a
      covariance 3-4x too small (the 95 % ellipse held 84 % of walking errors). At 2e3 the
      ellipse holds ~91 %, at the same walking error; smooth-motion error rises 6 -> 8 mm.
    * ``walking_q_mm2_s3`` (5e5): accuracy.md section 4 (covers gait +-7 % at 1.8 Hz).
    * ``manoeuvre_q_mm2_s3`` (3e6): the manoeuvring model, ``q ~ a^2 T`` for a 1.5 m/s^2
      start over ~1 s. 1.5e6 and 1e7 were measured no better (docs/accuracy.md).
    * ``walking_cross_q_ratio`` (0.1): the walking model's cross-track noise density over its
      along-track one, at speed (module docstring: gait sway against speed swing, ~0.08).
      0.05 measured the same, 0.2 worse.
    * ``manoeuvre_cross_q_ratio`` (1.0): the same for the manoeuvring model; isotropic,
      because it also carries turns (0.3 and 0.5 measured no better).
    * ``anisotropy_speed_mm_s`` (300): the speed at which the noise is halfway between
      isotropic and the ratio (``w = s^2 / (s^2 + v0^2)``): below it the velocity's direction
      is too uncertain to lean on. 150 and 600 measured the same.
    * ``mode_switch_rates_hz``: Markov generator, ``rates[i][j]`` = rate of switching from model
      i to j (1/s, diagonal ignored), in :data:`MODEL_NAMES` order. Mean dwell times: ~125 s
      standing, 2.2 s creeping, ~4 s walking, 0.6 s manoeuvring (a start or stop). Standing
      is left for the manoeuvring model at 0.005/s: 0.01/s walked slightly better but
      widened a standing node's ellipse past 99 % coverage. Standing is left rarely on
      purpose: the probability the prior keeps on the moving models while standing, times
      their wide covariances, otherwise dominates the combined covariance of a standing
      node (at 0.15/s the 95 % ellipse held ~100 % of static errors; at 0.003/s 97-98 %).
      Starts are still caught within a revolution or two, because the likelihoods of a
      moving node's ranges, not the prior, decide (the start-stop test: worst error during
      a 1.5 m/s^2 start 80 mm, against 73 mm at 0.15/s).
    * ``initial_mode_probabilities``: at (re)initialisation; uniform, because a fresh fix
      says nothing about motion.
    * ``mix_interval_s`` (1/6): one IMM cycle per revolution.
    * ``initial_velocity_sigma_mm_s`` (1500): velocity unknown at (re)initialisation; covers
      walking speed.

    Heading (rad internally; degrees here):

    * ``omega_q_rad2_s3`` (2.0): white angular acceleration of the *turning* heading model. A
      cart starting a 90 deg/s turn on the spot reaches the rate in ~0.3 s (~5 rad/s^2);
      ``q ~ a^2 T`` at one revolution gives ~4; with the IMM, 2 keeps the tests' 90 deg/s
      turn (heading error mean 0.24, max 1.9 deg) and is less eager to explain a walking
      start's position lag as a turn.
    * ``omega_q_steady_rad2_s3`` (0.05): the *steady* heading model (standing, going
      straight: a walker's trolley yaws slowly).
    * ``heading_switch_rates_hz`` ((0.02, 1.0)): steady -> turning and turning -> steady
      rates (1/s). Turning is entered rarely (the likelihood of a real turn's bearings
      decides within a few bearings) and left within a second.
    * ``initial_omega_sigma_deg_s`` (90): rate unknown at (re)initialisation.

    Measurement robustness (accuracy.md section 4):

    * ``huber_k`` (2.0): |z| above which the variance is inflated (Huber 1964; the classic
      k = 1.345 gives 95 % efficiency on Gaussian data, 2 is gentler: only ~5 % of clean
      ranges are touched).
    * ``gate_sigma`` (5.0): hard rejection; 1 % outliers of +20..200 mm or x0.3..0.95 at 3-5 m
      are mostly 3-50 sigma out.
    * ``outlier_probability`` (0.01, the 1 % of accuracy.md section 1) and ``outlier_span_mm``
      (500, the spread of occlusion and mixed-pixel errors at 3-5 m): the contaminated-Gaussian
      mode likelihood ``(1 - eps) N + eps / L`` of a range.
    * ``out_of_order_tolerance_s`` (1e-3): a measurement up to this much older than the filter
      time is fused at the filter time (timestamp jitter); older ones are rejected.

    Divergence guard:

    * ``divergence_z`` (3.0): an update is "bad" when even the most lenient model sees
      ``|z|`` above this (or it was rejected).
    * ``divergence_count`` (10): consecutive bad range (or bearing) updates before
      :attr:`Tracker.needs_reinit`: three revolutions of three to four references.
    * ``nis_ema_alpha`` (0.05): smoothing of the recent-NIS statistic (~20 updates).
    """

    stationary_q_mm2_s: float = 0.05
    stationary_velocity_sigma_mm_s: float = 2.0
    near_static_q_mm2_s3: float = 2e3
    walking_q_mm2_s3: float = 5e5
    manoeuvre_q_mm2_s3: float = 3e6
    walking_cross_q_ratio: float = 0.1
    manoeuvre_cross_q_ratio: float = 1.0
    anisotropy_speed_mm_s: float = 300.0
    mode_switch_rates_hz: tuple[tuple[float, ...], ...] = (
        (0.0, 0.001, 0.002, 0.005),
        (0.2, 0.0, 0.2, 0.05),
        (0.1, 0.05, 0.0, 0.1),
        (0.5, 0.1, 1.0, 0.0),
    )
    initial_mode_probabilities: tuple[float, ...] = (0.25, 0.25, 0.25, 0.25)
    mix_interval_s: float = 1.0 / 6.0
    initial_velocity_sigma_mm_s: float = 1500.0
    omega_q_rad2_s3: float = 2.0
    omega_q_steady_rad2_s3: float = 0.05
    heading_switch_rates_hz: tuple[float, float] = (0.02, 1.0)
    initial_omega_sigma_deg_s: float = 90.0
    huber_k: float = 2.0
    gate_sigma: float = 5.0
    outlier_probability: float = 0.01
    outlier_span_mm: float = 500.0
    outlier_span_mm_s: float = 3000.0
    out_of_order_tolerance_s: float = 1e-3
    divergence_z: float = 3.0
    divergence_count: int = 10
    nis_ema_alpha: float = 0.05

    def __post_init__(self) -> None:
        positive = (
            "stationary_q_mm2_s",
            "stationary_velocity_sigma_mm_s",
            "near_static_q_mm2_s3",
            "walking_q_mm2_s3",
            "manoeuvre_q_mm2_s3",
            "walking_cross_q_ratio",
            "manoeuvre_cross_q_ratio",
            "anisotropy_speed_mm_s",
            "mix_interval_s",
            "initial_velocity_sigma_mm_s",
            "omega_q_rad2_s3",
            "omega_q_steady_rad2_s3",
            "initial_omega_sigma_deg_s",
            "huber_k",
            "gate_sigma",
            "outlier_span_mm",
            "outlier_span_mm_s",
            "divergence_z",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise EstimationError(f"TrackerConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("walking_cross_q_ratio", "manoeuvre_cross_q_ratio"):
            if getattr(self, name) > 1.0:
                raise EstimationError(
                    f"TrackerConfig.{name} must be in (0, 1] (cross-track noise at most the "
                    f"along-track noise), got {getattr(self, name)!r}"
                )
        if not 0.0 <= self.outlier_probability < 1.0:
            raise EstimationError("TrackerConfig.outlier_probability must be in [0, 1)")
        if not 0.0 < self.nis_ema_alpha <= 1.0:
            raise EstimationError("TrackerConfig.nis_ema_alpha must be in (0, 1]")
        if self.out_of_order_tolerance_s < 0.0:
            raise EstimationError("TrackerConfig.out_of_order_tolerance_s must be >= 0")
        if self.divergence_count < 1:
            raise EstimationError("TrackerConfig.divergence_count must be >= 1")
        rates = self.mode_switch_rates_hz
        if len(rates) != _N_MODELS or any(len(row) != _N_MODELS for row in rates):
            raise EstimationError(
                f"TrackerConfig.mode_switch_rates_hz must be {_N_MODELS} x {_N_MODELS}"
            )
        for i, row in enumerate(rates):
            for j, v in enumerate(row):
                if i != j and not (math.isfinite(v) and v >= 0.0):
                    raise EstimationError(
                        f"TrackerConfig.mode_switch_rates_hz[{i}][{j}] must be >= 0, got {v!r}"
                    )
        hs = self.heading_switch_rates_hz
        if len(hs) != 2 or not all(math.isfinite(v) and v > 0.0 for v in hs):
            raise EstimationError("TrackerConfig.heading_switch_rates_hz must be 2 rates > 0 (1/s)")
        if not _valid_mode_probabilities(self.initial_mode_probabilities):
            raise EstimationError(
                f"TrackerConfig.initial_mode_probabilities must be {_N_MODELS} positive numbers "
                "summing to 1"
            )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mode_switch_rates_hz"] = [list(row) for row in self.mode_switch_rates_hz]
        d["initial_mode_probabilities"] = list(self.initial_mode_probabilities)
        d["heading_switch_rates_hz"] = list(self.heading_switch_rates_hz)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrackerConfig:
        kw = dict(d)
        rates = kw.get("mode_switch_rates_hz")
        if rates is not None:
            kw["mode_switch_rates_hz"] = tuple(tuple(float(v) for v in r) for r in rates)
        mu = kw.get("initial_mode_probabilities")
        if mu is not None:
            kw["initial_mode_probabilities"] = tuple(float(v) for v in mu)
        hs = kw.get("heading_switch_rates_hz")
        if hs is not None:
            kw["heading_switch_rates_hz"] = (float(hs[0]), float(hs[1]))
        try:
            return cls(**kw)
        except TypeError as exc:
            raise EstimationError(f"invalid tracker configuration: {exc}") from exc


# --------------------------------------------------------------------------- results


class UpdateStatus(StrEnum):
    """What a measurement update did (counted per kind in :class:`TrackerStats`)."""

    ACCEPTED = "accepted"
    INFLATED = "inflated"  # accepted with Huber variance inflation (|z| > huber_k somewhere)
    REJECTED_GATE = "rejected_gate"  # |z| > gate_sigma for every model
    REJECTED_OUT_OF_ORDER = "rejected_out_of_order"  # older than the filter time
    REJECTED_INVALID = "rejected_invalid"  # non-finite value or sigma <= 0
    REJECTED_NOT_INITIALISED = "rejected_not_initialised"  # before initialise()


_ACCEPTED = UpdateStatus.ACCEPTED.value
_INFLATED = UpdateStatus.INFLATED.value
_REJECTED_GATE = UpdateStatus.REJECTED_GATE.value


class UpdateResult(NamedTuple):
    """Outcome of one update (a named tuple: cheap to build at ~40 updates/s per node).

    ``innovation``: measurement minus the IMM mixture's predicted measurement (mm for a range,
    degrees for a bearing; NaN when not computed); ``nis``: its normalised square
    ``innovation^2 / S`` with ``S`` the mixture's predicted variance
    ``sum_j mu_j (S_j + h_j^2) - (sum_j mu_j h_j)^2`` (chi-square with 1 dof, mean 1, for a
    consistent filter); ``weight``: the Huber weight ``min(1, k/|z|)`` applied by the most
    probable model (0 when rejected). ``INFLATED`` also refers to the most probable model.
    """

    status: UpdateStatus
    innovation: float = math.nan
    nis: float = math.nan
    weight: float = 0.0

    @property
    def accepted(self) -> bool:
        return self.status is UpdateStatus.ACCEPTED or self.status is UpdateStatus.INFLATED


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """The tracker's estimate predicted to ``t_s`` (room frame, mm, s).

    ``xy`` (2,) and ``cov`` (2, 2): the IMM's combined mean and covariance (model covariances
    plus the spread of the model means, so it stays honest while the modes disagree).
    ``sigma_mm``: semi-major axis of the 1-sigma ellipse, ``sqrt(max eigenvalue of cov)`` (the
    worst-direction 1-sigma error; conservative against ``sqrt(trace/2)``). ``velocity_mm_s``
    (2,), ``velocity_cov`` (2, 2). ``heading_deg`` in [0, 360) and ``heading_sigma_deg``,
    ``omega_deg_s`` (CCW positive): None until a heading is known. ``mode_probabilities`` in
    :data:`MODEL_NAMES` order.
    """

    t_s: float
    xy: F64
    cov: F64
    sigma_mm: float
    velocity_mm_s: F64
    velocity_cov: F64
    heading_deg: float | None
    heading_sigma_deg: float | None
    omega_deg_s: float | None
    mode_probabilities: tuple[float, ...]

    @property
    def speed_mm_s(self) -> float:
        return float(math.hypot(float(self.velocity_mm_s[0]), float(self.velocity_mm_s[1])))


@dataclass(frozen=True)
class TrackerStats:
    """Counters since construction (``*_counts`` keyed by :class:`UpdateStatus` value) and
    innovation statistics: mean NIS of accepted updates (1 for a consistent filter) overall
    and as an exponential moving average, and the current bad-update streaks."""

    range_counts: dict[str, int]
    bearing_counts: dict[str, int]
    range_nis_mean: float
    range_nis_recent: float
    bearing_nis_mean: float
    bearing_nis_recent: float
    consecutive_bad_ranges: int
    consecutive_bad_bearings: int
    initialisations: int


# --------------------------------------------------------------------------- model maths
#
# A 4x4 symmetric covariance over [x, y, u=vx, v=vy] is a list of its 10 unique entries in
# the order  xx xy xu xv yy yu yv uu uv vv.


def _predict_cv(  # noqa: PLR0917 - positional: runs 4x per range, 40x per second
    m: list[float], p: list[float], dt: float, q: float, cross: float = 1.0, v0_2: float = 1.0
) -> tuple[list[float], ...]:
    """CV prediction: ``x' = F x``, ``P' = F P F' + Q`` written out per entry.

    ``Q = Qt (x) Qs`` with ``Qt = [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` and the spatial spectral
    density ``Qs = q (u u' + c (I - u u'))``: ``u`` the unit vector of the model's velocity,
    ``c = 1 - w (1 - cross)`` with ``w = s^2 / (s^2 + v0^2)`` at speed ``s``, so the
    cross-track density is ``cross`` times the along-track one when moving and the noise is
    isotropic when standing (``cross = 1``: isotropic always)."""
    x, y, u, v = m
    pxx, pxy, pxu, pxv, pyy, pyu, pyv, puu, puv, pvv = p
    dt2 = dt * dt
    if cross == 1.0:
        sxx = syy = q
        sxy = 0.0
    else:
        s2 = u * u + v * v
        # c - 1 = -w (1 - cross); Qs = q (c I + (1 - c) u u') with u u' = (u, v)(u, v)' / s^2.
        c = 1.0 - s2 / (s2 + v0_2) * (1.0 - cross)
        k = q * (1.0 - c) / s2 if s2 > 0.0 else 0.0
        sxx = q * c + k * u * u
        syy = q * c + k * v * v
        sxy = k * u * v
    h2 = 0.5 * dt2
    h3 = dt2 * dt / 3.0
    return (
        [x + dt * u, y + dt * v, u, v],
        [
            pxx + dt * (2.0 * pxu) + dt2 * puu + sxx * h3,
            pxy + dt * (pxv + pyu) + dt2 * puv + sxy * h3,
            pxu + dt * puu + sxx * h2,
            pxv + dt * puv + sxy * h2,
            pyy + dt * (2.0 * pyv) + dt2 * pvv + syy * h3,
            pyu + dt * puv + sxy * h2,
            pyv + dt * pvv + syy * h2,
            puu + sxx * dt,
            puv + sxy * dt,
            pvv + syy * dt,
        ],
    )


def _predict_stationary(
    m: list[float], p: list[float], dt: float, q_pos: float, v_var: float
) -> tuple[list[float], ...]:
    """Stationary prediction: ``F = [[I, 0], [0, 0]]``, ``Q = diag(q dt, q dt, v_var, v_var)``."""
    qd = q_pos * dt
    return (
        [m[0], m[1], 0.0, 0.0],
        [p[0] + qd, p[1], 0.0, 0.0, p[4] + qd, 0.0, 0.0, v_var, 0.0, v_var],
    )


def _range_innovation(  # noqa: PLR0917 - positional: this runs 3x per range, 40x per second
    m: list[float], p: list[float], rx: float, ry: float, r: float, rr: float
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Range innovation of one model: ``(PH'_0..3, S, sqrt S, nu, |z|, h)``.

    ``h = |p - ref|``, ``H = [(x - rx)/h, (y - ry)/h, 0, 0]``, ``S = H P H' + R``,
    ``nu = r - h``, ``z = nu / sqrt(S)``. On top of the reference (h ~ 0) H is 0: no
    information, and S = R.
    """
    dx = m[0] - rx
    dy = m[1] - ry
    h = math.hypot(dx, dy)
    if h < 1e-6:
        hx = hy = 0.0
    else:
        hx = dx / h
        hy = dy / h
    a0 = p[0] * hx + p[1] * hy
    a1 = p[1] * hx + p[4] * hy
    a2 = p[2] * hx + p[5] * hy
    a3 = p[3] * hx + p[6] * hy
    s = a0 * hx + a1 * hy + rr
    sq = math.sqrt(s)
    nu = r - h
    return a0, a1, a2, a3, s, sq, nu, abs(nu) / sq, h


def _scalar_apply(  # noqa: PLR0917 - positional: this runs 3x per range, 40x per second
    m: list[float],
    p: list[float],
    a0: float,
    a1: float,
    a2: float,
    a3: float,
    s: float,
    nu: float,
) -> tuple[list[float], list[float]]:
    """Scalar Kalman update given ``a = P H'`` and the (possibly inflated) ``S``:
    ``K = a / S``, ``x += K nu``, ``P -= a a' / S`` (no matrix inverse)."""
    inv = 1.0 / s
    g = nu * inv
    b0 = a0 * inv
    b1 = a1 * inv
    b2 = a2 * inv
    b3 = a3 * inv
    return (
        [m[0] + a0 * g, m[1] + a1 * g, m[2] + a2 * g, m[3] + a3 * g],
        [
            p[0] - a0 * b0,
            p[1] - a0 * b1,
            p[2] - a0 * b2,
            p[3] - a0 * b3,
            p[4] - a1 * b1,
            p[5] - a1 * b2,
            p[6] - a1 * b3,
            p[7] - a2 * b2,
            p[8] - a2 * b3,
            p[9] - a3 * b3,
        ],
    )


def _velocity_innovation(  # noqa: PLR0917 - positional, like the range's
    m: list[float], p: list[float], zx: float, zy: float, r11: float, r12: float, r22: float
) -> tuple[float, float, float, float, float, float, float]:
    """Velocity innovation of one model: ``(S11, S12, S22, det S, nu_x, nu_y, d^2)`` with
    ``H = [0 I]``, ``S = P_vv + R``, ``nu = z - v``, ``d^2 = nu' S^-1 nu``."""
    s11, s12, s22 = p[7] + r11, p[8] + r12, p[9] + r22
    det = s11 * s22 - s12 * s12
    nu_x, nu_y = zx - m[2], zy - m[3]
    d2 = (s22 * nu_x * nu_x - 2.0 * s12 * nu_x * nu_y + s11 * nu_y * nu_y) / det
    return s11, s12, s22, det, nu_x, nu_y, d2


def _velocity_apply(  # noqa: PLR0917 - positional, like _scalar_apply
    m: list[float],
    p: list[float],
    s11: float,
    s12: float,
    s22: float,
    det: float,
    nu_x: float,
    nu_y: float,
) -> tuple[list[float], list[float]]:
    """Kalman update on the velocity given the (possibly inflated) ``S``: ``C = P H'`` (the
    u and v columns of ``P``), ``K = C S^-1``, ``x += K nu``, ``P -= K C'``."""
    i11, i12, i22 = s22 / det, -s12 / det, s11 / det
    cu = (p[2], p[5], p[7], p[8])  # P[:, u] over rows x, y, u, v
    cv = (p[3], p[6], p[8], p[9])  # P[:, v]
    ka = [cu[i] * i11 + cv[i] * i12 for i in range(4)]
    kb = [cu[i] * i12 + cv[i] * i22 for i in range(4)]
    mn = [m[i] + ka[i] * nu_x + kb[i] * nu_y for i in range(4)]
    pairs = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))
    pn = [p[n] - (ka[a] * cu[b] + kb[a] * cv[b]) for n, (a, b) in enumerate(pairs)]
    return mn, pn


def _moment_match(
    w: list[float], ms: list[list[float]], ps: list[list[float]]
) -> tuple[list[float], list[float]]:
    """Moments of a Gaussian mixture (weights ``w`` summing to 1):
    ``m = sum w_i m_i``, ``P = sum w_i (P_i + d_i d_i')`` with ``d_i = m_i - m``."""
    x = y = u = v = 0.0
    for wi, mi in zip(w, ms, strict=True):
        x += wi * mi[0]
        y += wi * mi[1]
        u += wi * mi[2]
        v += wi * mi[3]
    out = [0.0] * 10
    for wi, mi, pi in zip(w, ms, ps, strict=True):
        ax, ay, au, av = mi[0] - x, mi[1] - y, mi[2] - u, mi[3] - v
        bx, by, bu, bv = wi * ax, wi * ay, wi * au, wi * av
        out[0] += wi * pi[0] + bx * ax
        out[1] += wi * pi[1] + bx * ay
        out[2] += wi * pi[2] + bx * au
        out[3] += wi * pi[3] + bx * av
        out[4] += wi * pi[4] + by * ay
        out[5] += wi * pi[5] + by * au
        out[6] += wi * pi[6] + by * av
        out[7] += wi * pi[7] + bu * au
        out[8] += wi * pi[8] + bu * av
        out[9] += wi * pi[9] + bv * av
    return [x, y, u, v], out


def _expm(a: F64) -> F64:
    """Matrix exponential by scaling and squaring with a degree-12 Taylor series (3x3 use)."""
    norm = float(np.max(np.sum(np.abs(a), axis=1)))
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    b = a / (2.0**s)
    term = np.eye(a.shape[0])
    out = term.copy()
    for k in range(1, 13):
        term = term @ b / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return np.asarray(out, dtype=np.float64)


@functools.lru_cache(maxsize=4096)
def _transition_matrix(rates: tuple[tuple[float, ...], ...], dt_ms: int) -> list[list[float]]:
    """``expm(G dt)`` of the mode-switch generator ``G`` (``rates`` off the diagonal, rows
    summing to 0) over ``dt_ms`` milliseconds, rows renormalised. Read-only: shared."""
    gen = np.array(rates, dtype=np.float64)
    np.fill_diagonal(gen, 0.0)
    np.fill_diagonal(gen, -gen.sum(axis=1))
    mat = _expm(gen * (dt_ms / 1000.0))
    mat = np.clip(mat, 0.0, None)
    mat /= mat.sum(axis=1, keepdims=True)
    out: list[list[float]] = mat.tolist()
    return out


def _cov4_to_array(c: list[float]) -> F64:
    xx, xy, xu, xv, yy, yu, yv, uu, uv, vv = c
    return np.array(
        [[xx, xy, xu, xv], [xy, yy, yu, yv], [xu, yu, uu, uv], [xv, yv, uv, vv]],
        dtype=np.float64,
    )


# --------------------------------------------------------------------------- the tracker


class Tracker:
    """One node's motion filter (see the module docstring for the models and maths).

    Feed it :meth:`update_range` / :meth:`update_bearing` in time order (sample times on the
    node clock, s), read :meth:`predict` at the time an output is published. Start with
    :meth:`initialise` (e.g. from :func:`lidar_ips.core.trilateration.solve_position`) and
    re-initialise when :attr:`needs_reinit` turns True. :meth:`to_state` /
    :meth:`from_state` export and import the full state (JSON-safe, exact).
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config if config is not None else TrackerConfig()
        cfg = self.config
        self._q = (
            cfg.stationary_q_mm2_s,
            cfg.near_static_q_mm2_s3,
            cfg.walking_q_mm2_s3,
            cfg.manoeuvre_q_mm2_s3,
        )
        self._v_var = cfg.stationary_velocity_sigma_mm_s**2
        self._cross = (1.0, 1.0, cfg.walking_cross_q_ratio, cfg.manoeuvre_cross_q_ratio)
        self._v0_2 = cfg.anisotropy_speed_mm_s**2
        self._rates = tuple(tuple(float(v) for v in row) for row in cfg.mode_switch_rates_hz)
        # Hot-path copies of the configuration (attribute chains cost at 40 updates/s/node).
        self._gate = cfg.gate_sigma
        self._huber_k = cfg.huber_k
        self._one_minus_eps = 1.0 - cfg.outlier_probability
        self._div_z = cfg.divergence_z
        self._nis_alpha = cfg.nis_ema_alpha
        self._ooo_tol = cfg.out_of_order_tolerance_s
        self._mix_interval = cfg.mix_interval_s
        self._omega_q = (cfg.omega_q_steady_rad2_s3, cfg.omega_q_rad2_s3)
        self._h_rates = cfg.heading_switch_rates_hz
        self._lik_floor_range = cfg.outlier_probability / cfg.outlier_span_mm
        self._initialised = False
        self._t = 0.0
        self._t_mix = 0.0
        self._m: list[list[float]] = [[0.0] * 4 for _ in range(_N_MODELS)]
        self._p: list[list[float]] = [[0.0] * 10 for _ in range(_N_MODELS)]
        self._mu: list[float] = list(cfg.initial_mode_probabilities)
        self._heading_known = False
        self._t_head = 0.0
        # Heading models (steady, turning), each [psi, omega, Ppp, Ppw, Pww], and their
        # probabilities.
        self._h: list[list[float]] = [[0.0] * 5 for _ in range(2)]
        self._hmu: list[float] = [0.5, 0.5]
        self._range_counts = {s.value: 0 for s in UpdateStatus}
        self._bearing_counts = {s.value: 0 for s in UpdateStatus}
        self._velocity_counts = {s.value: 0 for s in UpdateStatus}
        self._heading_counts = {s.value: 0 for s in UpdateStatus}
        # 2-dof chi-square at the range gate's two-sided tail probability: exp(-x / 2) = p.
        self._velocity_gate2 = -2.0 * math.log(math.erfc(cfg.gate_sigma / math.sqrt(2.0)))
        self._lik_floor_velocity = cfg.outlier_probability / cfg.outlier_span_mm_s**2
        self._range_nis_sum = 0.0
        self._range_nis_n = 0
        self._range_nis_ema = 1.0
        self._bearing_nis_sum = 0.0
        self._bearing_nis_n = 0
        self._bearing_nis_ema = 1.0
        self._bad_ranges = 0
        self._bad_bearings = 0
        self._initialisations = 0

    # ------------------------------------------------------------------ set-up

    def initialise(
        self,
        t_s: float,
        xy: npt.ArrayLike,
        cov: npt.ArrayLike,
        heading_deg: float | None = None,
        heading_sigma_deg: float = 5.0,
        *,
        velocity_mm_s: npt.ArrayLike | None = None,
        velocity_cov: npt.ArrayLike | None = None,
        omega_deg_s: float = 0.0,
        mode_probabilities: Sequence[float] | None = None,
    ) -> None:
        """(Re)start the filter at ``t_s`` from a position ``xy`` (2,) mm with ``cov`` (2, 2).
        ``omega_deg_s``: the heading rate to start from (a node acquired while it turns), with
        the configured initial rate sigma. ``mode_probabilities`` (in :data:`MODEL_NAMES`
        order) replace the configured initial ones: a node measured moving is not standing.

        ``cov`` must be honest: a fix from one revolution while moving carries up to a
        revolution of motion (233 mm at 1.4 m/s) on top of its noise covariance. Velocity is 0
        with ``initial_velocity_sigma_mm_s`` unless given. ``heading_deg`` None leaves the
        heading unknown until the first bearing, which then sets it. Mode probabilities,
        divergence streaks and the mixing clock are reset; counters are kept.
        """
        x = np.asarray(xy, dtype=np.float64)
        c = np.asarray(cov, dtype=np.float64)
        if x.shape != (2,) or not np.all(np.isfinite(x)):
            raise EstimationError(f"initialise: xy must be a finite (2,) point, got {x!r}")
        if c.shape != (2, 2) or not np.all(np.isfinite(c)):
            raise EstimationError(f"initialise: cov must be a finite (2, 2) matrix, got {c!r}")
        c = 0.5 * (c + c.T)
        if float(np.linalg.eigvalsh(c)[0]) <= 0.0:
            raise EstimationError("initialise: cov must be positive definite")
        cfg = self.config
        if velocity_mm_s is None:
            v = np.zeros(2)
        else:
            v = np.asarray(velocity_mm_s, dtype=np.float64)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise EstimationError("initialise: velocity_mm_s must be a finite (2,) vector")
        if velocity_cov is None:
            vc = np.eye(2) * cfg.initial_velocity_sigma_mm_s**2
        else:
            vc = np.asarray(velocity_cov, dtype=np.float64)
            if vc.shape != (2, 2) or not np.all(np.isfinite(vc)):
                raise EstimationError("initialise: velocity_cov must be a finite (2, 2) matrix")
            vc = 0.5 * (vc + vc.T)
        mu = cfg.initial_mode_probabilities if mode_probabilities is None else mode_probabilities
        if not _valid_mode_probabilities(mu):
            raise EstimationError(
                f"initialise: mode_probabilities must be {_N_MODELS} positive numbers summing "
                f"to 1, got {list(mu)}"
            )
        pos = [float(c[0, 0]), float(c[0, 1]), float(c[1, 1])]
        t = float(t_s)
        if not math.isfinite(t):
            raise EstimationError("initialise: t_s must be finite")
        for j in range(_N_MODELS):
            if j == 0:
                self._m[j] = [float(x[0]), float(x[1]), 0.0, 0.0]
                uu, uv, vv = self._v_var, 0.0, self._v_var
            else:
                self._m[j] = [float(x[0]), float(x[1]), float(v[0]), float(v[1])]
                uu, uv, vv = float(vc[0, 0]), float(vc[0, 1]), float(vc[1, 1])
            self._p[j] = [pos[0], pos[1], 0.0, 0.0, pos[2], 0.0, 0.0, uu, uv, vv]
        self._mu = [float(p) for p in mu]
        self._t = t
        self._t_mix = t
        self._t_head = t
        if heading_deg is None:
            self._heading_known = False
        else:
            if not (math.isfinite(heading_deg) and heading_sigma_deg > 0.0):
                raise EstimationError("initialise: heading must be finite, its sigma > 0")
            if not math.isfinite(omega_deg_s):
                raise EstimationError("initialise: omega_deg_s must be finite")
            self._heading_known = True
            self._set_heading(
                _wrap(math.radians(heading_deg)),
                math.radians(heading_sigma_deg) ** 2,
                math.radians(omega_deg_s),
            )
        self._bad_ranges = 0
        self._bad_bearings = 0
        self._initialisations += 1
        self._initialised = True

    # ------------------------------------------------------------------ properties

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def time_s(self) -> float:
        """Filter time: the sample time of the last fused measurement (or of initialise)."""
        return self._t

    @property
    def mode_probabilities(self) -> tuple[float, ...]:
        return tuple(self._mu)

    @property
    def needs_reinit(self) -> bool:
        """True after ``divergence_count`` consecutive bad range (or bearing) updates.

        The engine then re-initialises from a fresh fix (:func:`solve_position` on the next
        revolution); ``heading_deg=None`` lets the first bearing set the heading again when the
        bearings were the ones that diverged (``stats.consecutive_bad_bearings``).
        """
        n = self.config.divergence_count
        return self._initialised and (self._bad_ranges >= n or self._bad_bearings >= n)

    @property
    def stats(self) -> TrackerStats:
        return TrackerStats(
            range_counts=dict(self._range_counts),
            bearing_counts=dict(self._bearing_counts),
            range_nis_mean=self._range_nis_sum / self._range_nis_n
            if self._range_nis_n
            else math.nan,
            range_nis_recent=self._range_nis_ema,
            bearing_nis_mean=self._bearing_nis_sum / self._bearing_nis_n
            if self._bearing_nis_n
            else math.nan,
            bearing_nis_recent=self._bearing_nis_ema,
            consecutive_bad_ranges=self._bad_ranges,
            consecutive_bad_bearings=self._bad_bearings,
            initialisations=self._initialisations,
        )

    # ------------------------------------------------------------------ time

    def _transition(self, dt: float) -> list[list[float]]:
        """``Pi = expm(G dt)``, ``Pi[i][j] = P(model j at the end | model i at the start)``.

        Cached by whole milliseconds of ``dt`` (mixing intervals repeat; a millisecond changes
        switching probabilities by < 0.1 % of themselves), across trackers: every node of a
        gateway shares the few hundred intervals that occur.
        """
        return _transition_matrix(self._rates, round(dt * 1000.0))

    def _mix(self, dt: float) -> None:
        """IMM interaction: ``c_j = sum_i Pi_ij mu_i``, ``w_ij = Pi_ij mu_i / c_j``, mixed
        initial conditions by moment matching (Bar-Shalom et al. 2001, section 11.6.6)."""
        pi = self._transition(dt)
        mu = self._mu
        ms, ps = self._m, self._p
        new_m: list[list[float]] = []
        new_p: list[list[float]] = []
        n = _N_MODELS
        c = [sum(pi[i][j] * mu[i] for i in range(n)) for j in range(n)]
        for j in range(n):
            cj = c[j]
            w = [pi[i][j] * mu[i] / cj for i in range(n)]
            mj, pj = _moment_match(w, ms, ps)
            new_m.append(mj)
            new_p.append(pj)
        self._m, self._p = new_m, new_p
        total = sum(c)
        self._mu = [cj / total for cj in c]

    def _advance(self, t: float) -> None:
        """Mix if a cycle has elapsed, then predict every model to ``t`` (>= filter time)."""
        mixed = False
        if t - self._t_mix >= self._mix_interval:
            self._mix(t - self._t_mix)
            self._t_mix = t
            mixed = True
        dt = t - self._t
        if dt <= 0.0 and not mixed:
            return
        dt = max(dt, 0.0)
        m, p, q = self._m, self._p, self._q
        m[0], p[0] = _predict_stationary(m[0], p[0], dt, q[0], self._v_var)
        for j in range(1, _N_MODELS):
            m[j], p[j] = _predict_cv(m[j], p[j], dt, q[j], self._cross[j], self._v0_2)
        self._t = max(self._t, t)

    def _admit(
        self, t: float, value: float, sigma: float, ref_xy: Any, counts: dict[str, int]
    ) -> tuple[UpdateStatus | None, float, float]:
        """Admission checks common to both updates: (reason or None, ref x, ref y).

        A rejected measurement is counted under its reason; nothing raises on bad data.
        """
        status: UpdateStatus | None = None
        rx = ry = math.nan
        if not self._initialised:
            status = UpdateStatus.REJECTED_NOT_INITIALISED
        else:
            try:
                rx = float(ref_xy[0])
                ry = float(ref_xy[1])
            except (TypeError, IndexError, ValueError):
                pass
            # One isfinite for five values: a sum of finite floats is finite (short of 1e308).
            if not (math.isfinite(t + value + sigma + rx + ry) and sigma > 0.0):
                status = UpdateStatus.REJECTED_INVALID
            elif t < self._t - self._ooo_tol:
                status = UpdateStatus.REJECTED_OUT_OF_ORDER
        if status is not None:
            counts[status.value] += 1
        return status, rx, ry

    # ------------------------------------------------------------------ range

    def update_range(
        self,
        t_s: float,
        ref_xy: npt.ArrayLike | tuple[float, float],
        range_mm: float,
        sigma_mm: float,
    ) -> UpdateResult:
        """Fuse one range ``range_mm`` (mm, X2 axis to reference) taken at ``t_s`` (s) to the
        reference at ``ref_xy`` (2,) mm, with 1-sigma noise ``sigma_mm``."""
        t = float(t_s)
        r = float(range_mm)
        sig = float(sigma_mm)
        counts = self._range_counts
        reason, rx, ry = self._admit(t, r, sig, ref_xy, counts)
        if reason is not None:
            return UpdateResult(reason)
        self._advance(t)
        rr = sig * sig
        mu = self._mu
        ms, ps = self._m, self._p
        # Per model: line of sight, P H', S, innovation (all before deciding anything).
        pre = [_range_innovation(ms[j], ps[j], rx, ry, r, rr) for j in range(_N_MODELS)]
        zmin = min(i[7] for i in pre)
        # Moments of the mixture's predicted range: sum mu_j h_j and sum mu_j (S_j + h_j^2).
        h_mix = sum(mu[j] * pre[j][8] for j in range(_N_MODELS))
        h2_mix = sum(mu[j] * (pre[j][4] + pre[j][8] * pre[j][8]) for j in range(_N_MODELS))
        innov = r - h_mix
        nis = innov * innov / max(h2_mix - h_mix * h_mix, 1e-300)
        if zmin > self._gate:
            counts[_REJECTED_GATE] += 1
            self._bad_ranges += 1
            return UpdateResult(UpdateStatus.REJECTED_GATE, innov, nis, 0.0)
        k = self._huber_k
        one_eps = self._one_minus_eps
        floor = self._lik_floor_range
        best = max(range(_N_MODELS), key=mu.__getitem__)
        inflated = False
        weight = 1.0
        new_mu = [0.0] * _N_MODELS
        for j in range(_N_MODELS):
            a0, a1, a2, a3, s, sq, nu, az, _ = pre[j]
            # Contaminated-Gaussian likelihood of this model (uses the un-inflated S).
            new_mu[j] = mu[j] * (one_eps * math.exp(-0.5 * az * az) / (_SQRT_2PI * sq) + floor)
            if az > k:  # Huber: S' = S |z| / k  (R' = S' - H P H')
                s *= az / k
                if j == best:
                    inflated = True
                    weight = k / az
            ms[j], ps[j] = _scalar_apply(ms[j], ps[j], a0, a1, a2, a3, s, nu)
        inv_total = 1.0 / sum(new_mu)
        self._mu = [max(v * inv_total, _MU_FLOOR) for v in new_mu]
        counts[_INFLATED if inflated else _ACCEPTED] += 1
        self._range_nis_sum += nis
        self._range_nis_n += 1
        self._range_nis_ema += self._nis_alpha * (nis - self._range_nis_ema)
        if zmin > self._div_z:
            self._bad_ranges += 1
        else:
            self._bad_ranges = 0
        return UpdateResult(
            UpdateStatus.INFLATED if inflated else UpdateStatus.ACCEPTED, innov, nis, weight
        )

    def update_velocity(
        self, t_s: float, velocity_mm_s: npt.ArrayLike, cov: npt.ArrayLike
    ) -> UpdateResult:
        """Fuse a measured velocity ``velocity_mm_s`` (2,) mm/s with covariance ``cov``
        (2, 2) at ``t_s`` (:func:`lidar_ips.core.wall_motion.wall_velocity`).

        Linear in every model: ``H = [0 I]``, ``S = P_vv + R``, ``K = P H' S^-1``. The
        stationary model's velocity is 0 +- ``stationary_velocity_sigma_mm_s``, so a moving
        node's measurement takes the mode probabilities out of it at once, which its range
        likelihoods cannot: a start's first revolutions move the node by less than the range
        noise. Gated on the smallest Mahalanobis distance over the models (chi-square with
        2 degrees of freedom at the range gate's tail probability), Huber-inflated above
        ``huber_k``; the result's ``innovation`` is that distance, ``nis`` its square."""
        t = float(t_s)
        counts = self._velocity_counts
        try:
            z = np.asarray(velocity_mm_s, dtype=np.float64).reshape(2)
            r = np.asarray(cov, dtype=np.float64).reshape(2, 2)
        except ValueError:
            counts[UpdateStatus.REJECTED_INVALID.value] += 1
            return UpdateResult(UpdateStatus.REJECTED_INVALID)
        zx, zy = float(z[0]), float(z[1])
        r11, r12, r22 = float(r[0, 0]), 0.5 * float(r[0, 1] + r[1, 0]), float(r[1, 1])
        # A valid covariance is finite and positive definite (sigma < 0 marks it invalid).
        valid = r11 > 0.0 and r11 * r22 - r12 * r12 > 0.0 and math.isfinite(r11 + r12 + r22)
        reason, _, _ = self._admit(t, zx + zy, 1.0 if valid else -1.0, (0.0, 0.0), counts)
        if reason is not None:
            return UpdateResult(reason)
        self._advance(t)
        mu = self._mu
        ms, ps = self._m, self._p
        pre = [_velocity_innovation(ms[j], ps[j], zx, zy, r11, r12, r22) for j in range(_N_MODELS)]
        d2min = min(i[6] for i in pre)
        d_min = math.sqrt(max(d2min, 0.0))
        if d2min > self._velocity_gate2:
            counts[_REJECTED_GATE] += 1
            return UpdateResult(UpdateStatus.REJECTED_GATE, d_min, d2min, 0.0)
        k = self._huber_k
        one_eps = self._one_minus_eps
        floor = self._lik_floor_velocity
        best = max(range(_N_MODELS), key=mu.__getitem__)
        inflated = False
        weight = 1.0
        new_mu = [0.0] * _N_MODELS
        for j in range(_N_MODELS):
            s11, s12, s22, det, nu_x, nu_y, d2 = pre[j]
            # Contaminated-Gaussian likelihood of this model (uses the un-inflated S).
            lik = math.exp(-0.5 * d2) / (_TWO_PI * math.sqrt(det))
            new_mu[j] = mu[j] * (one_eps * lik + floor)
            dj = math.sqrt(max(d2, 0.0))
            if dj > k:  # Huber on the Mahalanobis distance: S' = S d / k
                f = dj / k
                s11, s12, s22, det = s11 * f, s12 * f, s22 * f, det * f * f
                if j == best:
                    inflated = True
                    weight = k / dj
            ms[j], ps[j] = _velocity_apply(ms[j], ps[j], s11, s12, s22, det, nu_x, nu_y)
        inv_total = 1.0 / sum(new_mu)
        self._mu = [max(v * inv_total, _MU_FLOOR) for v in new_mu]
        counts[_INFLATED if inflated else _ACCEPTED] += 1
        return UpdateResult(
            UpdateStatus.INFLATED if inflated else UpdateStatus.ACCEPTED, d_min, d2min, weight
        )

    # ------------------------------------------------------------------ heading

    def _set_heading(self, psi: float, var: float, omega: float = 0.0) -> None:
        """Both heading models at ``psi`` (rad) with variance ``var``, rate ``omega`` (rad/s)
        +- the configured initial rate sigma; equal model probabilities (a new heading says
        nothing about turning)."""
        ww = math.radians(self.config.initial_omega_sigma_deg_s) ** 2
        self._h = [[psi, omega, var, 0.0, ww], [psi, omega, var, 0.0, ww]]
        self._hmu = [0.5, 0.5]

    def _heading_pi(self, dt: float) -> tuple[float, float, float, float]:
        """Two-state Markov transition probabilities over ``dt``: (P00, P01, P10, P11).

        Generator ``[[-a, a], [b, -b]]`` (a: steady -> turning, b: back), closed form
        ``P = (1 / s) [[b + a e, a (1 - e)], [b (1 - e), a + b e]]``, ``e = exp(-s dt)``.
        """
        a, b = self._h_rates
        sab = a + b
        e = math.exp(-sab * dt) if dt > 0.0 else 1.0
        return (b + a * e) / sab, a * (1.0 - e) / sab, b * (1.0 - e) / sab, (a + b * e) / sab

    @staticmethod
    def _predict_heading_model(h: list[float], dt: float, q: float) -> list[float]:
        """Constant-rate prediction of one heading model by ``dt`` with white angular
        acceleration ``q``: ``F = [[1, dt], [0, 1]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2,
        dt]]``."""
        psi, om, pp, pw, ww = h
        if dt <= 0.0:
            return [psi, om, pp, pw, ww]
        q1 = q * dt
        q2 = 0.5 * q1 * dt
        q3 = q2 * dt * (2.0 / 3.0)
        return [
            _wrap(psi + dt * om),
            om,
            pp + dt * (2.0 * pw + dt * ww) + q3,
            pw + dt * ww + q2,
            ww + q1,
        ]

    @staticmethod
    def _mix_heading(w: tuple[float, float], hs: Sequence[list[float]]) -> list[float]:
        """Moments of a two-component heading mixture (angles relative to the first)."""
        w0, w1 = w
        h0, h1 = hs
        d = _wrap(h1[0] - h0[0])
        dpsi = w1 * d
        psi = _wrap(h0[0] + dpsi)
        om = w0 * h0[1] + w1 * h1[1]
        a0, b0 = -dpsi, h0[1] - om
        a1, b1 = d - dpsi, h1[1] - om
        return [
            psi,
            om,
            w0 * (h0[2] + a0 * a0) + w1 * (h1[2] + a1 * a1),
            w0 * (h0[3] + a0 * b0) + w1 * (h1[3] + a1 * b1),
            w0 * (h0[4] + b0 * b0) + w1 * (h1[4] + b1 * b1),
        ]

    def _predict_heading(self, t: float) -> tuple[float, float, float, float, float]:
        """The heading mixture predicted to ``t``: (psi, omega, Ppp, Ppw, Pww)."""
        dt = t - self._t_head
        p00, _, p10, _ = self._heading_pi(dt)
        mu0, mu1 = self._hmu
        c0 = mu0 * p00 + mu1 * p10
        preds = [self._predict_heading_model(self._h[j], dt, self._omega_q[j]) for j in range(2)]
        psi, om, pp, pw, ww = self._mix_heading((c0, 1.0 - c0), preds)
        return psi, om, pp, pw, ww

    def heading_moments(self, t_s: float) -> tuple[float, float, float, float, float] | None:
        """The heading mixture predicted to ``t_s`` (not before the heading's own clock), in
        radians: ``(psi, omega, P_psi_psi, P_psi_omega, P_omega_omega)``; None while the
        heading is unknown. Changes nothing."""
        if not self._heading_known:
            return None
        return self._predict_heading(max(float(t_s), self._t_head))

    def _position_moments(self) -> tuple[float, float, float, float, float]:
        """Combined position mean and covariance at the filter time: (x, y, Pxx, Pxy, Pyy)."""
        mu = self._mu
        ms, ps = self._m, self._p
        x = sum(mu[j] * ms[j][0] for j in range(_N_MODELS))
        y = sum(mu[j] * ms[j][1] for j in range(_N_MODELS))
        cxx = cxy = cyy = 0.0
        for j in range(_N_MODELS):
            dx = ms[j][0] - x
            dy = ms[j][1] - y
            pj = ps[j]
            cxx += mu[j] * (pj[0] + dx * dx)
            cxy += mu[j] * (pj[1] + dx * dy)
            cyy += mu[j] * (pj[4] + dy * dy)
        return x, y, cxx, cxy, cyy

    def update_bearing(
        self,
        t_s: float,
        ref_xy: npt.ArrayLike | tuple[float, float],
        x2_angle_deg: float,
        sigma_deg: float,
    ) -> UpdateResult:
        """Fuse the X2 angle ``x2_angle_deg`` (deg, clockwise, sensor frame) at which the
        reference at ``ref_xy`` (2,) mm was seen at ``t_s`` (s), 1-sigma ``sigma_deg``.

        Model: ``a = psi - atan2(ref_y - y, ref_x - x)``; updates heading and rate only.
        """
        t = float(t_s)
        a_meas = float(x2_angle_deg)
        sig = float(sigma_deg)
        counts = self._bearing_counts
        reason, rx, ry = self._admit(t, a_meas, sig, ref_xy, counts)
        if reason is not None:
            return UpdateResult(reason)
        self._advance(t)
        x, y, cxx, cxy, cyy = self._position_moments()
        ddx = rx - x
        ddy = ry - y
        d2 = ddx * ddx + ddy * ddy
        if d2 < 1.0:  # within 1 mm of the reference: its bearing is undefined
            counts[UpdateStatus.REJECTED_INVALID.value] += 1
            return UpdateResult(UpdateStatus.REJECTED_INVALID)
        beta = math.atan2(ddy, ddx)
        # Consider noise: d(beta)/d(x, y) = (ddy, -ddx) / d^2.
        gx = ddy / d2
        gy = -ddx / d2
        rr = math.radians(sig) ** 2 + gx * gx * cxx + 2.0 * gx * gy * cxy + gy * gy * cyy
        return self._fuse_heading(t, _wrap(math.radians(a_meas) + beta), rr, counts)

    def update_heading(self, t_s: float, heading_deg: float, sigma_deg: float) -> UpdateResult:
        """Fuse a measured heading ``heading_deg`` (deg, room frame, CCW) with 1-sigma
        ``sigma_deg`` at ``t_s`` (s): the walls' fit of
        :func:`lidar_ips.core.wall_motion.wall_velocity`, whose heading is free of the
        position's uncertainty, unlike a reference's bearing. It keeps the heading rate
        honest, which the walls' velocity needs (a rate error of 1 deg/s reads as ~50 mm/s)."""
        t = float(t_s)
        psi = float(heading_deg)
        sig = float(sigma_deg)
        counts = self._heading_counts
        reason, _, _ = self._admit(t, psi, sig, (0.0, 0.0), counts)
        if reason is not None:
            return UpdateResult(reason)
        self._advance(t)
        return self._fuse_heading(t, _wrap(math.radians(psi)), math.radians(sig) ** 2, counts)

    def _fuse_heading(
        self, t: float, psi_meas: float, rr: float, counts: dict[str, int]
    ) -> UpdateResult:
        """The heading IMM's update with a heading measurement ``psi_meas`` (rad) of
        variance ``rr`` (rad^2) at ``t``: a reference's bearing plus its direction, or the
        walls' heading."""
        t_eff = max(t, self._t_head)
        if not self._heading_known:
            self._set_heading(psi_meas, rr)
            self._t_head = t_eff
            self._heading_known = True
            counts[UpdateStatus.ACCEPTED.value] += 1
            return UpdateResult(UpdateStatus.ACCEPTED, 0.0, 0.0, 1.0)
        # Two-model IMM on the heading (steady / turning): mix, predict, update, reweight.
        dt = t_eff - self._t_head
        p00, p01, p10, p11 = self._heading_pi(dt)
        mu0, mu1 = self._hmu
        c0 = mu0 * p00 + mu1 * p10
        c1 = mu0 * p01 + mu1 * p11
        hs = self._h
        mixed = (
            self._mix_heading((mu0 * p00 / c0, mu1 * p10 / c0), hs) if c0 > 0.0 else hs[0],
            self._mix_heading((mu0 * p01 / c1, mu1 * p11 / c1), hs) if c1 > 0.0 else hs[1],
        )
        preds = [self._predict_heading_model(mixed[j], dt, self._omega_q[j]) for j in range(2)]
        self._t_head = t_eff
        nus = [_wrap(psi_meas - h[0]) for h in preds]
        ss = [h[2] + rr for h in preds]
        azs = [abs(nu) / math.sqrt(sj) for nu, sj in zip(nus, ss, strict=True)]
        # Mixture innovation and its variance (for the statistics and the result).
        hm = self._mix_heading((c0, c1), preds)
        nu_mix = _wrap(psi_meas - hm[0])
        d1 = _wrap(preds[1][0] - preds[0][0])
        s_mix = c0 * ss[0] + c1 * ss[1] + c0 * c1 * d1 * d1
        nis = nu_mix * nu_mix / s_mix
        innov_deg = math.degrees(nu_mix)
        if min(azs) > self._gate:
            # Keep the prediction (clock advanced, so later predictions stay consistent).
            self._h = preds
            self._hmu = [c0, c1]
            counts[_REJECTED_GATE] += 1
            self._bad_bearings += 1
            return UpdateResult(UpdateStatus.REJECTED_GATE, innov_deg, nis, 0.0)
        k = self._huber_k
        lik = [0.0, 0.0]
        weights = [1.0, 1.0]
        new: list[list[float]] = []
        for j in range(2):
            psi, om, pp, pw, ww = preds[j]
            nu, sj, az = nus[j], ss[j], azs[j]
            lik[j] = math.exp(-0.5 * az * az) / (_SQRT_2PI * math.sqrt(sj))
            if az > k:
                sj *= az / k
                weights[j] = k / az
            k0 = pp / sj
            k1 = pw / sj
            new.append(
                [_wrap(psi + k0 * nu), om + k1 * nu, pp - pp * k0, pw - pp * k1, ww - pw * k1]
            )
        w0, w1 = c0 * lik[0], c1 * lik[1]
        tot = w0 + w1
        if tot > 0.0 and math.isfinite(tot):
            self._hmu = [max(w0 / tot, _MU_FLOOR), max(w1 / tot, _MU_FLOOR)]
        else:
            self._hmu = [c0, c1]
        self._h = new
        best = 0 if self._hmu[0] >= self._hmu[1] else 1
        weight = weights[best]
        status = UpdateStatus.INFLATED if weight < 1.0 else UpdateStatus.ACCEPTED
        counts[status.value] += 1
        self._bearing_nis_sum += nis
        self._bearing_nis_n += 1
        self._bearing_nis_ema += self._nis_alpha * (nis - self._bearing_nis_ema)
        if min(azs) > self._div_z:
            self._bad_bearings += 1
        else:
            self._bad_bearings = 0
        return UpdateResult(status, innov_deg, nis, weight)

    # ------------------------------------------------------------------ output

    def predict(self, t_s: float) -> PoseEstimate:
        """The combined estimate predicted to ``t_s`` (s); does not change the filter.

        ``t_s`` may be up to ``out_of_order_tolerance_s`` before the filter time (then the
        estimate at the filter time is returned); earlier raises :class:`EstimationError`.
        """
        if not self._initialised:
            raise EstimationError("predict: the tracker is not initialised")
        t = float(t_s)
        if not math.isfinite(t):
            raise EstimationError("predict: t_s must be finite")
        if t < self._t - self._ooo_tol:
            raise EstimationError(f"predict: t_s {t:.6f} is before the filter time {self._t:.6f}")
        dt = max(t - self._t, 0.0)
        q = self._q
        ms = [m[:] for m in self._m]
        ps = [p[:] for p in self._p]
        if dt > 0.0:
            ms[0], ps[0] = _predict_stationary(ms[0], ps[0], dt, q[0], self._v_var)
            for j in range(1, _N_MODELS):
                ms[j], ps[j] = _predict_cv(ms[j], ps[j], dt, q[j], self._cross[j], self._v0_2)
        m, c = _moment_match(self._mu, ms, ps)
        cxx, cxy, cyy = c[0], c[1], c[4]
        half_tr = 0.5 * (cxx + cyy)
        lmax = half_tr + math.hypot(0.5 * (cxx - cyy), cxy)
        heading_deg: float | None = None
        heading_sigma: float | None = None
        omega: float | None = None
        if self._heading_known:
            psi, om, pp, _, _ = self._predict_heading(max(t, self._t_head))
            heading_deg = math.degrees(psi) % 360.0
            heading_sigma = math.degrees(math.sqrt(max(pp, 0.0)))
            omega = math.degrees(om)
        # One array, four views: np.array calls dominate the cost of a 4-state output.
        out = np.array([m[0], m[1], cxx, cxy, cxy, cyy, m[2], m[3], c[7], c[8], c[8], c[9]])
        out.flags.writeable = False  # the views below share it; a PoseEstimate is a value
        return PoseEstimate(
            t_s=max(t, self._t),
            xy=out[0:2],
            cov=out[2:6].reshape(2, 2),
            sigma_mm=math.sqrt(max(lmax, 0.0)),
            velocity_mm_s=out[6:8],
            velocity_cov=out[8:12].reshape(2, 2),
            heading_deg=heading_deg,
            heading_sigma_deg=heading_sigma,
            omega_deg_s=omega,
            mode_probabilities=tuple(self._mu),
        )

    def predict_model(self, t_s: float, model: int) -> tuple[F64, F64]:
        """One model's (``MODEL_NAMES`` index) mean (4,) ``[x, y, vx, vy]`` and covariance
        (4, 4) predicted to ``t_s`` (>= the filter time; earlier gives the filter time's);
        does not change the filter. The walking model is the honest prior of a start, when
        the stationary model still dominates the mixture."""
        if not self._initialised:
            raise EstimationError("predict_model: the tracker is not initialised")
        if not 0 <= model < _N_MODELS:
            raise EstimationError(f"predict_model: model must be 0..{_N_MODELS - 1}, got {model}")
        dt = max(float(t_s) - self._t, 0.0)
        m, p = self._m[model][:], self._p[model][:]
        if dt > 0.0:
            if model == 0:
                m, p = _predict_stationary(m, p, dt, self._q[0], self._v_var)
            else:
                m, p = _predict_cv(m, p, dt, self._q[model], self._cross[model], self._v0_2)
        return np.array(m, dtype=np.float64), _cov4_to_array(p)

    def model_states(self) -> list[tuple[F64, F64]]:
        """Per model (``MODEL_NAMES`` order): mean (4,) ``[x, y, vx, vy]`` and covariance (4, 4)
        at the filter time (for diagnostics and tests)."""
        return [
            (np.array(m, dtype=np.float64), _cov4_to_array(p))
            for m, p in zip(self._m, self._p, strict=True)
        ]

    # ------------------------------------------------------------------ state

    def to_state(self) -> dict[str, Any]:
        """The full filter state as JSON-safe data (dicts, lists, floats, ints, str).

        Floats are exported as Python floats, whose JSON text round-trips exactly.
        """
        return {
            "version": STATE_VERSION,
            "config": self.config.to_dict(),
            "initialised": int(self._initialised),
            "t": self._t,
            "t_mix": self._t_mix,
            "models": [list(m) for m in self._m],
            "covariances": [list(p) for p in self._p],
            "mode_probabilities": list(self._mu),
            "heading": {
                "known": int(self._heading_known),
                "t": self._t_head,
                "models": [list(h) for h in self._h],
                "mode_probabilities": list(self._hmu),
            },
            "stats": {
                "range_counts": dict(self._range_counts),
                "bearing_counts": dict(self._bearing_counts),
                "velocity_counts": dict(self._velocity_counts),
                "heading_counts": dict(self._heading_counts),
                "range_nis": [self._range_nis_sum, self._range_nis_n, self._range_nis_ema],
                "bearing_nis": [
                    self._bearing_nis_sum,
                    self._bearing_nis_n,
                    self._bearing_nis_ema,
                ],
                "bad_ranges": self._bad_ranges,
                "bad_bearings": self._bad_bearings,
                "initialisations": self._initialisations,
            },
        }

    @classmethod
    def from_state(cls, d: dict[str, Any]) -> Tracker:
        """Rebuild a tracker from :meth:`to_state` output (exact round trip)."""
        try:
            if int(d["version"]) != STATE_VERSION:
                raise EstimationError(
                    f"tracker state version {d['version']!r} is not {STATE_VERSION}"
                )
            tr = cls(TrackerConfig.from_dict(d["config"]))
            tr._initialised = bool(d["initialised"])
            tr._t = float(d["t"])
            tr._t_mix = float(d["t_mix"])
            models = [[float(v) for v in m] for m in d["models"]]
            covs = [[float(v) for v in p] for p in d["covariances"]]
            mu = [float(v) for v in d["mode_probabilities"]]
            if len(models) != _N_MODELS or any(len(m) != 4 for m in models):
                raise EstimationError(f"tracker state: models must be {_N_MODELS} x 4")
            if len(covs) != _N_MODELS or any(len(p) != 10 for p in covs):
                raise EstimationError(f"tracker state: covariances must be {_N_MODELS} x 10")
            if len(mu) != _N_MODELS:
                raise EstimationError(f"tracker state: {_N_MODELS} mode probabilities expected")
            tr._m, tr._p, tr._mu = models, covs, mu
            hd = d["heading"]
            tr._heading_known = bool(hd["known"])
            tr._t_head = float(hd["t"])
            hms = [[float(v) for v in h] for h in hd["models"]]
            hmu = [float(v) for v in hd["mode_probabilities"]]
            if len(hms) != 2 or any(len(h) != 5 for h in hms) or len(hmu) != 2:
                raise EstimationError("tracker state: heading needs 2 models of 5 and 2 weights")
            tr._h, tr._hmu = hms, hmu
            st = d["stats"]
            for src, dst in (
                (st["range_counts"], tr._range_counts),
                (st["bearing_counts"], tr._bearing_counts),
                (st.get("velocity_counts", {}), tr._velocity_counts),
                (st.get("heading_counts", {}), tr._heading_counts),
            ):
                for key, val in src.items():
                    if key not in dst:
                        raise EstimationError(f"tracker state: unknown counter {key!r}")
                    dst[key] = int(val)
            tr._range_nis_sum = float(st["range_nis"][0])
            tr._range_nis_n = int(st["range_nis"][1])
            tr._range_nis_ema = float(st["range_nis"][2])
            tr._bearing_nis_sum = float(st["bearing_nis"][0])
            tr._bearing_nis_n = int(st["bearing_nis"][1])
            tr._bearing_nis_ema = float(st["bearing_nis"][2])
            tr._bad_ranges = int(st["bad_ranges"])
            tr._bad_bearings = int(st["bad_bearings"])
            tr._initialisations = int(st["initialisations"])
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise EstimationError(f"invalid tracker state: {exc!r}") from exc
        return tr
