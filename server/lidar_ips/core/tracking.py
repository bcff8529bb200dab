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

Performance: the maths are compiled kernels (:mod:`lidar_ips.core._jit`; "model maths"
below) over the state's plain float64 arrays: numpy's per-call overhead on 4x4 arrays
exceeds the arithmetic, and so does the interpreter's on the same maths in Python floats
(0.4.2; a revolution of 4 ranges, 4 bearings and a pose: 260-400 -> 50-65 us,
``benchmarks/tracking.py``). What is left is the cost of calling them, so each update is
one call of a step kernel (the IMM step to its time, then the update; a range and its
bearing together in :meth:`Tracker.update_range_bearing`), each pose one call filling a
row from which one ``tolist`` gives every field (:meth:`Tracker.predict_many`: several
instants in one call), and the state one flat array: numba's dispatcher unboxes a 2-D
array argument in ~0.6 us, a 1-D one in ~0.05 us, a read-only one ~0.4 us slower than a
writable one. The engine's revolution of ``benchmarks/tracking.py`` (4 references, the
walls' velocity and heading, its predictions): 123 -> 68 us. The gate,
Huber inflation and mode reweighting of the range and velocity updates are one kernel
(:func:`_robust_reweight`). ``tests/core/_naive_tracking.py`` keeps the plain-Python filter
as the kernels' oracle.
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

from lidar_ips.core._jit import kernel, warmup_case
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
_GATED = UpdateStatus.REJECTED_GATE
_DID_STATUS = (UpdateStatus.ACCEPTED, UpdateStatus.INFLATED)
"""The status of an update kernel's ``did`` (accepted or inflated; a gate is handled apart)."""
_DID_VALUE = (_ACCEPTED, _INFLATED)
"""Its counter's key (an enum's ``.value`` is a property lookup on the hot path)."""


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


def _result(status: UpdateStatus, innovation: float, nis: float, weight: float) -> UpdateResult:
    """``UpdateResult(status, innovation, nis, weight)`` without the generated ``__new__``'s
    defaults handling (a third of an update's wrapper cost at ~40 updates/s per node)."""
    return tuple.__new__(UpdateResult, (status, innovation, nis, weight))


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


class PosePredictions:
    """:meth:`Tracker.predict_many`: the fields of :class:`PoseEstimate` at ``n`` instants
    as read-only arrays, row ``i`` for instant ``i`` (room frame, mm, s): ``t_s`` (n,),
    ``xy`` (n, 2), ``cov`` (n, 2, 2), ``sigma_mm`` (n,), ``velocity_mm_s`` (n, 2),
    ``velocity_cov`` (n, 2, 2); ``heading_deg``, ``heading_sigma_deg``, ``omega_deg_s``
    (n,), NaN while ``heading_known`` is False; ``mode_probabilities`` (the filter's, as in
    every :meth:`Tracker.predict`). The fields are views of one (n, 21) array
    (:data:`_N_POSE` layout), made when read: the engine reads four of ten."""

    __slots__ = ("_rows", "heading_known", "mode_probabilities")

    def __init__(
        self, rows: F64, heading_known: bool, mode_probabilities: tuple[float, ...]
    ) -> None:
        self._rows = rows
        self.heading_known = heading_known
        self.mode_probabilities = mode_probabilities

    def __len__(self) -> int:
        return int(self._rows.shape[0])

    @property
    def t_s(self) -> F64:
        return self._rows[:, 16]

    @property
    def xy(self) -> F64:
        return self._rows[:, 0:2]

    @property
    def cov(self) -> F64:
        return self._rows[:, 2:6].reshape(-1, 2, 2)

    @property
    def sigma_mm(self) -> F64:
        return self._rows[:, 15]

    @property
    def velocity_mm_s(self) -> F64:
        return self._rows[:, 6:8]

    @property
    def velocity_cov(self) -> F64:
        return self._rows[:, 8:12].reshape(-1, 2, 2)

    @property
    def heading_deg(self) -> F64:
        return self._rows[:, 12]

    @property
    def heading_sigma_deg(self) -> F64:
        return self._rows[:, 13]

    @property
    def omega_deg_s(self) -> F64:
        return self._rows[:, 14]


_new_object = object.__new__
_set_attribute = object.__setattr__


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
# The compiled kernels of the filter (plain loops over plain float64 arrays; see
# lidar_ips.core._jit). A tracker's state is five arrays: the model means ``m`` (4, 4), one
# row ``[x, y, vx, vy]`` (mm, mm/s, room frame) per model in MODEL_NAMES order; their
# covariances ``p`` (4, 10), each row the 10 unique entries of a symmetric 4x4 in the order
# xx xy xu xv yy yu yv uu uv vv (u = vx, v = vy); the mode probabilities ``mu`` (4,); the
# heading models ``h`` (2, 5), rows ``[psi, omega, Ppp, Ppw, Pww]`` (rad, rad/s; steady,
# turning); and their probabilities ``hmu`` (2,). The configuration reaches the kernels as
# the parameter vector of :func:`_params` (the ``_P_*`` slots).

_P_Q = 0  # 4 slots: stationary q (mm^2/s), then the CV models' q (mm^2/s^3)
_P_CROSS = 4  # 4 slots: cross-track over along-track noise density per model
_P_V0_2, _P_V_VAR, _P_GATE, _P_HUBER_K, _P_ONE_EPS = 8, 9, 10, 11, 12
_P_FLOOR_RANGE, _P_FLOOR_VELOCITY, _P_VELOCITY_GATE = 13, 14, 15
_P_OMEGA_Q = 16  # 2 slots: steady, turning (rad^2/s^3)
_P_HEADING_RATES = 18  # 2 slots: steady -> turning, turning -> steady (1/s)
_N_PARAMS = 20

# What an update kernel did (its first output); the Tracker maps it to an UpdateStatus.
_DID_ACCEPT, _DID_INFLATE, _DID_GATE = 0, 1, 2


@functools.lru_cache(maxsize=32)
def _params(cfg: TrackerConfig) -> F64:
    """``cfg`` as the kernels' parameter vector (the ``_P_*`` slots); read-only, shared."""
    par = np.empty(_N_PARAMS)
    par[_P_Q : _P_Q + 4] = (
        cfg.stationary_q_mm2_s,
        cfg.near_static_q_mm2_s3,
        cfg.walking_q_mm2_s3,
        cfg.manoeuvre_q_mm2_s3,
    )
    par[_P_CROSS : _P_CROSS + 4] = (
        1.0,
        1.0,
        cfg.walking_cross_q_ratio,
        cfg.manoeuvre_cross_q_ratio,
    )
    par[_P_V0_2] = cfg.anisotropy_speed_mm_s**2
    par[_P_V_VAR] = cfg.stationary_velocity_sigma_mm_s**2
    par[_P_GATE] = cfg.gate_sigma
    par[_P_HUBER_K] = cfg.huber_k
    par[_P_ONE_EPS] = 1.0 - cfg.outlier_probability
    par[_P_FLOOR_RANGE] = cfg.outlier_probability / cfg.outlier_span_mm
    par[_P_FLOOR_VELOCITY] = cfg.outlier_probability / cfg.outlier_span_mm_s**2
    # The velocity gate on the Mahalanobis distance: the square root of the 2-dof
    # chi-square at the range gate's two-sided tail probability (exp(-x / 2) = p).
    par[_P_VELOCITY_GATE] = math.sqrt(-2.0 * math.log(math.erfc(cfg.gate_sigma / math.sqrt(2.0))))
    par[_P_OMEGA_Q : _P_OMEGA_Q + 2] = (cfg.omega_q_steady_rad2_s3, cfg.omega_q_rad2_s3)
    par[_P_HEADING_RATES : _P_HEADING_RATES + 2] = cfg.heading_switch_rates_hz
    par.flags.writeable = False
    return par


@kernel
def _copy_into(src: F64, dst: F64) -> None:
    """``dst[:] = src`` for two 2-D arrays of one shape, as a loop (numba compiles a slice
    assignment's broadcasting in seconds, the loop in a fraction)."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@kernel
def _wrap(a: float) -> float:
    """Angle ``a`` (rad) wrapped to (-pi, pi]."""
    a = np.fmod(a + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return float(a - math.pi)


@kernel
def _predict_cv(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, dt: float, q: float, cross: float, v0_2: float
) -> None:
    """CV prediction of one model in place, ``m`` (4,) and ``p`` (10,) (mm, mm/s, room
    frame) by ``dt`` (s): ``x' = F x``, ``P' = F P F' + Q`` written out per entry.

    ``Q = Qt (x) Qs`` with ``Qt = [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` and the spatial spectral
    density ``Qs = q (u u' + c (I - u u'))`` (``q`` mm^2/s^3): ``u`` the unit vector of the
    model's velocity, ``c = 1 - w (1 - cross)`` with ``w = s^2 / (s^2 + v0^2)`` at speed
    ``s`` (``v0_2 = v0^2``, mm^2/s^2), so the cross-track density is ``cross`` times the
    along-track one when moving and the noise is isotropic when standing (``cross = 1``:
    isotropic always)."""
    x, y, u, v = m[0], m[1], m[2], m[3]
    pxx, pxy, pxu, pxv, pyy, pyu, pyv, puu, puv, pvv = (
        p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9]
    )  # fmt: skip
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
    m[0] = x + dt * u
    m[1] = y + dt * v
    p[0] = pxx + dt * (2.0 * pxu) + dt2 * puu + sxx * h3
    p[1] = pxy + dt * (pxv + pyu) + dt2 * puv + sxy * h3
    p[2] = pxu + dt * puu + sxx * h2
    p[3] = pxv + dt * puv + sxy * h2
    p[4] = pyy + dt * (2.0 * pyv) + dt2 * pvv + syy * h3
    p[5] = pyu + dt * puv + sxy * h2
    p[6] = pyv + dt * pvv + syy * h2
    p[7] = puu + sxx * dt
    p[8] = puv + sxy * dt
    p[9] = pvv + syy * dt


@kernel
def _predict_stationary(m: F64, p: F64, dt: float, q_pos: float, v_var: float) -> None:
    """Stationary prediction of one model in place, ``m`` (4,) and ``p`` (10,) by ``dt``
    (s): ``F = [[I, 0], [0, 0]]``, ``Q = diag(q dt, q dt, v_var, v_var)`` (``q_pos``
    mm^2/s, ``v_var`` mm^2/s^2)."""
    qd = q_pos * dt
    m[2] = 0.0
    m[3] = 0.0
    p[0] += qd
    p[4] += qd
    p[2] = p[3] = p[5] = p[6] = p[8] = 0.0
    p[7] = p[9] = v_var


@kernel
def _predict_model(m: F64, p: F64, model: int, dt: float, par: F64) -> None:
    """Model ``model`` (MODEL_NAMES index) predicted in place by ``dt`` (s): ``m`` (4,),
    ``p`` (10,); stationary for model 0, CV with its own noise for the others."""
    if model == 0:
        _predict_stationary(m, p, dt, par[_P_Q], par[_P_V_VAR])
    else:
        _predict_cv(m, p, dt, par[_P_Q + model], par[_P_CROSS + model], par[_P_V0_2])


@kernel
def _moment_match(w: F64, ms: F64, ps: F64, out_m: F64, out_p: F64) -> None:
    """Moments of a Gaussian mixture into ``out_m`` (4,) and ``out_p`` (10,): weights ``w``
    (n,) summing to 1, means ``ms`` (n, 4), covariances ``ps`` (n, 10);
    ``m = sum w_i m_i``, ``P = sum w_i (P_i + d_i d_i')`` with ``d_i = m_i - m``."""
    n = w.shape[0]
    x = y = u = v = 0.0
    for i in range(n):
        wi = w[i]
        x += wi * ms[i, 0]
        y += wi * ms[i, 1]
        u += wi * ms[i, 2]
        v += wi * ms[i, 3]
    out_m[0] = x
    out_m[1] = y
    out_m[2] = u
    out_m[3] = v
    for k in range(10):
        out_p[k] = 0.0
    for i in range(n):
        wi = w[i]
        ax, ay, au, av = ms[i, 0] - x, ms[i, 1] - y, ms[i, 2] - u, ms[i, 3] - v
        bx, by, bu, bv = wi * ax, wi * ay, wi * au, wi * av
        out_p[0] += wi * ps[i, 0] + bx * ax
        out_p[1] += wi * ps[i, 1] + bx * ay
        out_p[2] += wi * ps[i, 2] + bx * au
        out_p[3] += wi * ps[i, 3] + bx * av
        out_p[4] += wi * ps[i, 4] + by * ay
        out_p[5] += wi * ps[i, 5] + by * au
        out_p[6] += wi * ps[i, 6] + by * av
        out_p[7] += wi * ps[i, 7] + bu * au
        out_p[8] += wi * ps[i, 8] + bu * av
        out_p[9] += wi * ps[i, 9] + bv * av


@kernel
def _advance_models(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, mu: F64, pi: F64, mix: bool, dt: float, par: F64
) -> None:
    """One step of the translation IMM in place (``m`` (4, 4), ``p`` (4, 10), ``mu`` (4,)):
    when ``mix``, the interaction with the mode transition matrix ``pi`` (4, 4),
    ``c_j = sum_i Pi_ij mu_i``, ``w_ij = Pi_ij mu_i / c_j``, mixed initial conditions by
    moment matching, ``mu_j = c_j / sum c`` (Bar-Shalom et al. 2001, section 11.6.6); then
    every model predicted by ``dt`` (s, >= 0)."""
    n = mu.shape[0]
    if mix:
        c = np.zeros(n)
        for j in range(n):
            for i in range(n):
                c[j] += pi[i, j] * mu[i]
        new_m = np.empty((n, 4))
        new_p = np.empty((n, 10))
        w = np.empty(n)
        for j in range(n):
            for i in range(n):
                w[i] = pi[i, j] * mu[i] / c[j]
            _moment_match(w, m, p, new_m[j], new_p[j])
        _copy_into(new_m, m)
        _copy_into(new_p, p)
        total = 0.0
        for j in range(n):
            total += c[j]
        for j in range(n):
            mu[j] = c[j] / total
    for j in range(n):
        _predict_model(m[j], p[j], j, dt, par)


@kernel
def _robust_reweight(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    mu: F64, dist: F64, lik: F64, gate: float, k: float, one_eps: float, floor: float, f: F64
) -> tuple[int, float]:
    """The gate, Huber inflation and mode reweighting shared by the range and velocity
    updates: ``(did, weight)``.

    ``dist`` (n,): each model's normalised innovation (``|z|`` of a range, the Mahalanobis
    distance of a velocity); ``lik`` (n,): its Gaussian density. Rejected (``_DID_GATE``,
    nothing changed) when ``dist > gate`` for every model: the most lenient credible model
    decides. Otherwise ``f`` (n,) receives each model's variance inflation (Huber 1964):
    ``S' = S f`` with ``f = dist / k`` above ``k``, else 1; ``mu`` (n,) becomes the posterior
    with the contaminated-Gaussian likelihood ``(1 - eps) N + floor`` (uninflated ``S``;
    ``one_eps = 1 - eps``, ``floor = eps / L``), each at least :data:`_MU_FLOOR`. ``weight``
    is the Huber weight ``min(1, k / dist)`` of the most probable prior model, and ``did``
    is ``_DID_INFLATE`` when it is below 1."""
    n = mu.shape[0]
    dmin = dist[0]
    best = 0
    for j in range(1, n):
        dmin = min(dmin, dist[j])
        if mu[j] > mu[best]:
            best = j
    if dmin > gate:
        return _DID_GATE, 0.0
    did = _DID_ACCEPT
    weight = 1.0
    total = 0.0
    for j in range(n):
        mu[j] = mu[j] * (one_eps * lik[j] + floor)
        total += mu[j]
        f[j] = 1.0
        if dist[j] > k:
            f[j] = dist[j] / k
            if j == best:
                did = _DID_INFLATE
                weight = k / dist[j]
    inv_total = 1.0 / total
    for j in range(n):
        mu[j] = max(mu[j] * inv_total, _MU_FLOOR)
    return did, weight


@kernel
def _range_innovation(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, rx: float, ry: float, r: float, rr: float
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Range innovation of one model (``m`` (4,), ``p`` (10,)) for the range ``r`` (mm,
    variance ``rr`` mm^2) to the reference at ``(rx, ry)`` (mm, room frame):
    ``(PH'_0..3, S, sqrt S, nu, |z|, h)``.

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


@kernel
def _scalar_apply(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, a0: float, a1: float, a2: float, a3: float, s: float, nu: float
) -> None:
    """Scalar Kalman update of one model in place (``m`` (4,), ``p`` (10,)) given
    ``a = P H'`` and the (possibly inflated) ``S``: ``K = a / S``, ``x += K nu``,
    ``P -= a a' / S`` (no matrix inverse)."""
    inv = 1.0 / s
    g = nu * inv
    b0 = a0 * inv
    b1 = a1 * inv
    b2 = a2 * inv
    b3 = a3 * inv
    m[0] += a0 * g
    m[1] += a1 * g
    m[2] += a2 * g
    m[3] += a3 * g
    p[0] -= a0 * b0
    p[1] -= a0 * b1
    p[2] -= a0 * b2
    p[3] -= a0 * b3
    p[4] -= a1 * b1
    p[5] -= a1 * b2
    p[6] -= a1 * b3
    p[7] -= a2 * b2
    p[8] -= a2 * b3
    p[9] -= a3 * b3


@kernel
def _range_update(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, mu: F64, rx: float, ry: float, r: float, rr: float, par: F64
) -> tuple[int, float, float, float, float]:
    """Fuse the range ``r`` (mm, variance ``rr``) to the reference at ``(rx, ry)`` (mm) into
    every model (state in place; module docstring, "Range update"): ``(did, innovation,
    nis, weight, zmin)``. ``innovation = r - sum mu_j h_j`` (mm) and ``nis`` its square over
    the mixture's predicted variance ``sum mu_j (S_j + h_j^2) - (sum mu_j h_j)^2``, both
    with the prior ``mu``; ``zmin`` the smallest ``|z|`` over the models."""
    n = mu.shape[0]
    pre = np.empty((n, 9))
    dist = np.empty(n)
    lik = np.empty(n)
    h_mix = 0.0
    h2_mix = 0.0
    zmin = 0.0
    for j in range(n):
        a0, a1, a2, a3, s, sq, nu, az, h = _range_innovation(m[j], p[j], rx, ry, r, rr)
        pre[j, 0], pre[j, 1], pre[j, 2], pre[j, 3] = a0, a1, a2, a3
        pre[j, 4], pre[j, 6] = s, nu
        dist[j] = az
        zmin = az if j == 0 else min(zmin, az)
        lik[j] = math.exp(-0.5 * az * az) / (_SQRT_2PI * sq)
        # Moments of the mixture's predicted range: sum mu_j h_j and sum mu_j (S_j + h_j^2).
        h_mix += mu[j] * h
        h2_mix += mu[j] * (s + h * h)
    innov = r - h_mix
    nis = innov * innov / max(h2_mix - h_mix * h_mix, 1e-300)
    f = np.empty(n)
    did, weight = _robust_reweight(
        mu, dist, lik, par[_P_GATE], par[_P_HUBER_K], par[_P_ONE_EPS], par[_P_FLOOR_RANGE], f
    )
    if did != _DID_GATE:
        for j in range(n):
            _scalar_apply(
                m[j], p[j], pre[j, 0], pre[j, 1], pre[j, 2], pre[j, 3], pre[j, 4] * f[j], pre[j, 6]
            )
    return did, float(innov), float(nis), float(weight), float(zmin)


@kernel
def _velocity_innovation(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, zx: float, zy: float, r11: float, r12: float, r22: float
) -> tuple[float, float, float, float, float, float, float]:
    """Velocity innovation of one model (``m`` (4,), ``p`` (10,)) for the measured velocity
    ``(zx, zy)`` (mm/s) of covariance ``[[r11, r12], [r12, r22]]``: ``(S11, S12, S22,
    det S, nu_x, nu_y, d^2)`` with ``H = [0 I]``, ``S = P_vv + R``, ``nu = z - v``,
    ``d^2 = nu' S^-1 nu`` (the closed-form 2x2 inverse)."""
    s11, s12, s22 = p[7] + r11, p[8] + r12, p[9] + r22
    det = s11 * s22 - s12 * s12
    nu_x, nu_y = zx - m[2], zy - m[3]
    d2 = (s22 * nu_x * nu_x - 2.0 * s12 * nu_x * nu_y + s11 * nu_y * nu_y) / det
    return s11, s12, s22, det, nu_x, nu_y, d2


@kernel
def _velocity_apply(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64,
    p: F64,
    s11: float,
    s12: float,
    s22: float,
    det: float,
    nu_x: float,
    nu_y: float,
) -> None:
    """Kalman update of one model's velocity in place (``m`` (4,), ``p`` (10,)) given the
    (possibly inflated) ``S`` and its determinant: ``C = P H'`` (the u and v columns of
    ``P``), ``K = C S^-1``, ``x += K nu``, ``P -= K C'``."""
    i11, i12, i22 = s22 / det, -s12 / det, s11 / det
    cu = (p[2], p[5], p[7], p[8])  # P[:, u] over rows x, y, u, v
    cv = (p[3], p[6], p[8], p[9])  # P[:, v]
    ka = np.empty(4)
    kb = np.empty(4)
    for i in range(4):
        ka[i] = cu[i] * i11 + cv[i] * i12
        kb[i] = cu[i] * i12 + cv[i] * i22
    for i in range(4):
        m[i] = m[i] + ka[i] * nu_x + kb[i] * nu_y
    n = 0
    for a in range(4):
        for b in range(a, 4):
            p[n] = p[n] - (ka[a] * cu[b] + kb[a] * cv[b])
            n += 1


@kernel
def _velocity_update(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64,
    p: F64,
    mu: F64,
    zx: float,
    zy: float,
    r11: float,
    r12: float,
    r22: float,
    par: F64,
) -> tuple[int, float, float, float]:
    """Fuse the measured velocity ``(zx, zy)`` (mm/s, room frame) of covariance
    ``[[r11, r12], [r12, r22]]`` into every model (state in place; linear, ``H = [0 I]``):
    ``(did, d_min, d2_min, weight)`` with ``d_min`` the smallest Mahalanobis distance over
    the models and ``d2_min`` the smallest square (gated at the range gate's tail
    probability, Huber-inflated above k)."""
    n = mu.shape[0]
    d_min = d2_min = 0.0
    pre = np.empty((n, 6))
    dist = np.empty(n)
    lik = np.empty(n)
    for j in range(n):
        s11, s12, s22, det, nu_x, nu_y, d2 = _velocity_innovation(m[j], p[j], zx, zy, r11, r12, r22)
        pre[j, 0], pre[j, 1], pre[j, 2], pre[j, 3], pre[j, 4], pre[j, 5] = (
            s11, s12, s22, det, nu_x, nu_y
        )  # fmt: skip
        dist[j] = math.sqrt(max(d2, 0.0))
        d_min = dist[j] if j == 0 else min(d_min, dist[j])
        d2_min = d2 if j == 0 else min(d2_min, d2)
        lik[j] = math.exp(-0.5 * d2) / (_TWO_PI * math.sqrt(det))
    f = np.empty(n)
    did, weight = _robust_reweight(
        mu,
        dist,
        lik,
        par[_P_VELOCITY_GATE],
        par[_P_HUBER_K],
        par[_P_ONE_EPS],
        par[_P_FLOOR_VELOCITY],
        f,
    )
    if did != _DID_GATE:
        for j in range(n):
            fj = f[j]  # Huber on the Mahalanobis distance: S' = S d / k
            _velocity_apply(
                m[j],
                p[j],
                pre[j, 0] * fj,
                pre[j, 1] * fj,
                pre[j, 2] * fj,
                pre[j, 3] * fj * fj,
                pre[j, 4],
                pre[j, 5],
            )
    return did, float(d_min), float(d2_min), float(weight)


@kernel
def _heading_pi(dt: float, a: float, b: float) -> tuple[float, float, float, float]:
    """Two-state Markov transition probabilities over ``dt`` (s): (P00, P01, P10, P11).

    Generator ``[[-a, a], [b, -b]]`` (a: steady -> turning, b: back, 1/s), closed form
    ``P = (1 / s) [[b + a e, a (1 - e)], [b (1 - e), a + b e]]``, ``s = a + b``,
    ``e = exp(-s dt)``.
    """
    sab = a + b
    e = math.exp(-sab * dt) if dt > 0.0 else 1.0
    return (b + a * e) / sab, a * (1.0 - e) / sab, b * (1.0 - e) / sab, (a + b * e) / sab


@kernel
def _predict_heading_model(h: F64, dt: float, q: float, out: F64) -> None:
    """Constant-rate prediction of one heading model ``h`` (5,) ``[psi, omega, Ppp, Ppw,
    Pww]`` (rad, rad/s) by ``dt`` (s) into ``out`` (5,), white angular acceleration ``q``
    (rad^2/s^3): ``F = [[1, dt], [0, 1]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``."""
    psi, om, pp, pw, ww = h[0], h[1], h[2], h[3], h[4]
    if dt <= 0.0:
        for i in range(5):
            out[i] = h[i]
        return
    q1 = q * dt
    q2 = 0.5 * q1 * dt
    q3 = q2 * dt * (2.0 / 3.0)
    out[0] = _wrap(psi + dt * om)
    out[1] = om
    out[2] = pp + dt * (2.0 * pw + dt * ww) + q3
    out[3] = pw + dt * ww + q2
    out[4] = ww + q1


@kernel
def _mix_heading(w0: float, w1: float, hs: F64, out: F64) -> None:
    """Moments of a two-component heading mixture (weights ``w0``, ``w1``; components
    ``hs`` (2, 5)) into ``out`` (5,), angles taken relative to the first component."""
    d = _wrap(hs[1, 0] - hs[0, 0])
    dpsi = w1 * d
    om = w0 * hs[0, 1] + w1 * hs[1, 1]
    a0, b0 = -dpsi, hs[0, 1] - om
    a1, b1 = d - dpsi, hs[1, 1] - om
    out[0] = _wrap(hs[0, 0] + dpsi)
    out[1] = om
    out[2] = w0 * (hs[0, 2] + a0 * a0) + w1 * (hs[1, 2] + a1 * a1)
    out[3] = w0 * (hs[0, 3] + a0 * b0) + w1 * (hs[1, 3] + a1 * b1)
    out[4] = w0 * (hs[0, 4] + b0 * b0) + w1 * (hs[1, 4] + b1 * b1)


@kernel
def _heading_predict(h: F64, hmu: F64, dt: float, par: F64) -> F64:
    """The heading mixture (models ``h`` (2, 5), probabilities ``hmu`` (2,)) predicted by
    ``dt`` (s), the state unchanged: ``[psi, omega, Ppp, Ppw, Pww]`` (5,) (rad, rad/s)."""
    p00, _, p10, _ = _heading_pi(dt, par[_P_HEADING_RATES], par[_P_HEADING_RATES + 1])
    c0 = hmu[0] * p00 + hmu[1] * p10
    preds = np.empty((2, 5))
    for j in range(2):
        _predict_heading_model(h[j], dt, par[_P_OMEGA_Q + j], preds[j])
    out = np.empty(5)
    _mix_heading(c0, 1.0 - c0, preds, out)
    return out


@kernel
def _heading_update(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    h: F64, hmu: F64, dt: float, psi_meas: float, rr: float, par: F64
) -> tuple[int, float, float, float, float]:
    """The heading IMM's cycle for a heading measurement ``psi_meas`` (rad, room frame) of
    variance ``rr`` (rad^2) taken ``dt`` (s, >= 0) after the heading's clock, state
    (``h`` (2, 5), ``hmu`` (2,)) in place: mix with the two-state chain, predict, update,
    reweight. ``(did, innovation, nis, weight, az_min)``: the mixture's innovation (rad,
    wrapped) and its NIS, the Huber weight of the most probable model after the update,
    the smallest ``|z|`` over the models. Gated (``_DID_GATE``) when every model's ``|z|``
    exceeds the gate: then the prediction is kept (the clock advances)."""
    p00, p01, p10, p11 = _heading_pi(dt, par[_P_HEADING_RATES], par[_P_HEADING_RATES + 1])
    mu0, mu1 = hmu[0], hmu[1]
    c0 = mu0 * p00 + mu1 * p10
    c1 = mu0 * p01 + mu1 * p11
    mixed = np.empty((2, 5))
    if c0 > 0.0:
        _mix_heading(mu0 * p00 / c0, mu1 * p10 / c0, h, mixed[0])
    else:
        _copy_into(h[0:1], mixed[0:1])
    if c1 > 0.0:
        _mix_heading(mu0 * p01 / c1, mu1 * p11 / c1, h, mixed[1])
    else:
        _copy_into(h[1:2], mixed[1:2])
    preds = np.empty((2, 5))
    nus = np.empty(2)
    ss = np.empty(2)
    azs = np.empty(2)
    for j in range(2):
        _predict_heading_model(mixed[j], dt, par[_P_OMEGA_Q + j], preds[j])
        nus[j] = _wrap(psi_meas - preds[j, 0])
        ss[j] = preds[j, 2] + rr
        azs[j] = abs(nus[j]) / math.sqrt(ss[j])
    # Mixture innovation and its variance (for the statistics and the result).
    hm = np.empty(5)
    _mix_heading(c0, c1, preds, hm)
    nu_mix = _wrap(psi_meas - hm[0])
    d1 = _wrap(preds[1, 0] - preds[0, 0])
    s_mix = c0 * ss[0] + c1 * ss[1] + c0 * c1 * d1 * d1
    nis = nu_mix * nu_mix / s_mix
    az_min = min(azs[0], azs[1])
    if az_min > par[_P_GATE]:
        _copy_into(preds, h)
        hmu[0] = c0
        hmu[1] = c1
        return _DID_GATE, nu_mix, float(nis), 0.0, float(az_min)
    k = par[_P_HUBER_K]
    lik = np.empty(2)
    weights = np.ones(2)
    for j in range(2):
        psi, om, pp, pw, ww = preds[j, 0], preds[j, 1], preds[j, 2], preds[j, 3], preds[j, 4]
        nu, sj, az = nus[j], ss[j], azs[j]
        lik[j] = math.exp(-0.5 * az * az) / (_SQRT_2PI * math.sqrt(sj))
        if az > k:
            sj *= az / k
            weights[j] = k / az
        k0 = pp / sj
        k1 = pw / sj
        h[j, 0] = _wrap(psi + k0 * nu)
        h[j, 1] = om + k1 * nu
        h[j, 2] = pp - pp * k0
        h[j, 3] = pw - pp * k1
        h[j, 4] = ww - pw * k1
    w0, w1 = c0 * lik[0], c1 * lik[1]
    tot = w0 + w1
    if tot > 0.0 and math.isfinite(tot):
        hmu[0] = max(w0 / tot, _MU_FLOOR)
        hmu[1] = max(w1 / tot, _MU_FLOOR)
    else:
        hmu[0] = c0
        hmu[1] = c1
    weight = weights[0] if hmu[0] >= hmu[1] else weights[1]
    did = _DID_INFLATE if weight < 1.0 else _DID_ACCEPT
    return did, nu_mix, float(nis), float(weight), float(az_min)


@kernel
def _bearing_geometry(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64, p: F64, mu: F64, rx: float, ry: float, var_a: float
) -> tuple[float, float, float]:
    """The room bearing of the reference at ``(rx, ry)`` (mm) from the IMM's combined
    position, and its variance as a consider parameter: ``(d2, beta, R)`` with ``d2`` the
    squared distance (mm^2), ``beta = atan2(ry - y, rx - x)`` (rad) and
    ``R = var_a + g' P_xy g``, ``g = (dy, -dx) / d^2`` (``var_a``: the angle's own variance,
    rad^2; ``P_xy`` the mixture's position covariance, model spread included)."""
    n = mu.shape[0]
    x = 0.0
    y = 0.0
    for j in range(n):
        x += mu[j] * m[j, 0]
    for j in range(n):
        y += mu[j] * m[j, 1]
    cxx = cxy = cyy = 0.0
    for j in range(n):
        dx = m[j, 0] - x
        dy = m[j, 1] - y
        cxx += mu[j] * (p[j, 0] + dx * dx)
        cxy += mu[j] * (p[j, 1] + dx * dy)
        cyy += mu[j] * (p[j, 4] + dy * dy)
    ddx = rx - x
    ddy = ry - y
    d2 = ddx * ddx + ddy * ddy
    if d2 < 1.0:  # within 1 mm of the reference: its bearing is undefined
        return float(d2), 0.0, 0.0
    # Consider noise: d(beta)/d(x, y) = (ddy, -ddx) / d^2.
    gx = ddy / d2
    gy = -ddx / d2
    rr = var_a + gx * gx * cxx + 2.0 * gx * gy * cxy + gy * gy * cyy
    return float(d2), math.atan2(ddy, ddx), float(rr)


@kernel
def _pose(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    m: F64,
    p: F64,
    mu: F64,
    dt: float,
    heading: bool,
    h: F64,
    hmu: F64,
    dt_head: float,
    par: F64,
) -> tuple[F64, float]:
    """The filter's combined estimate predicted by ``dt`` (s, >= 0) and, when ``heading``,
    the heading's by ``dt_head`` (s, >= 0), the state unchanged: ``(out, sigma)``.

    ``out`` (15,) = ``[x, y, Pxx, Pxy, Pxy, Pyy, vx, vy, Puu, Puv, Puv, Pvv, psi, omega,
    Ppp]`` (mm, mm/s, room frame: the translation mixture's mean and 2x2 blocks row by row;
    rad, rad/s: the heading mixture's, NaN without ``heading``); ``sigma`` the semi-major
    axis of the 1-sigma position ellipse (mm), ``sqrt(l_max)``,
    ``l_max = (Pxx + Pyy) / 2 + hypot((Pxx - Pyy) / 2, Pxy)``."""
    ms = np.empty((mu.shape[0], 4))
    ps = np.empty((mu.shape[0], 10))
    _copy_into(m, ms)
    _copy_into(p, ps)
    if dt > 0.0:
        for j in range(mu.shape[0]):
            _predict_model(ms[j], ps[j], j, dt, par)
    cm = np.empty(4)
    c = np.empty(10)
    _moment_match(mu, ms, ps, cm, c)
    cxx, cxy, cyy = c[0], c[1], c[4]
    lmax = 0.5 * (cxx + cyy) + math.hypot(0.5 * (cxx - cyy), cxy)
    out = np.empty(15)
    out[0] = cm[0]
    out[1] = cm[1]
    out[2] = cxx
    out[3] = out[4] = cxy
    out[5] = cyy
    out[6] = cm[2]
    out[7] = cm[3]
    out[8] = c[7]
    out[9] = out[10] = c[8]
    out[11] = c[9]
    out[12] = out[13] = out[14] = math.nan
    if heading:
        hm = _heading_predict(h, hmu, dt_head, par)
        out[12] = hm[0]
        out[13] = hm[1]
        out[14] = hm[2]
    return out, math.sqrt(max(float(lmax), 0.0))


# The state as one flat buffer ``s`` (72,): the model means ``m`` (4, 4), their
# covariances ``p`` (4, 10), the mode probabilities ``mu`` (4,), the heading models ``h``
# (2, 5) and their probabilities ``hmu`` (2,), in this order. One 1-D argument instead of
# five arrays, three of them 2-D: numba's dispatcher unboxes a 2-D array argument in
# ~0.6 us, a 1-D one in ~0.05 us, which was most of a kernel call's cost from the Tracker.
_S_M, _S_P, _S_MU, _S_H, _S_HMU, _N_STATE = 0, 16, 56, 60, 70, 72
_N_POSE = 21
"""Per pose of :func:`_pose_into`: ``[x, y, Pxx, Pxy, Pxy, Pyy, vx, vy, Puu, Puv, Puv, Pvv,
heading_deg, heading_sigma_deg, omega_deg_s, sigma_mm, t_s, mu_0..3]`` (a PoseEstimate's
fields in one ``tolist``)."""

# What a heading step did beyond _DID_*: the bearing's direction undefined (within 1 mm of
# the reference; nothing fused), or the heading unknown until now (the caller sets it).
_DID_UNDEFINED, _DID_SET = 3, 4


@kernel
def _state_views(s: F64) -> tuple[F64, F64, F64, F64, F64]:
    """The views ``(m (4, 4), p (4, 10), mu (4,), h (2, 5), hmu (2,))`` of the flat state
    ``s`` (72,) (layout above)."""
    return (
        s[_S_M:_S_P].reshape((_N_MODELS, 4)),
        s[_S_P:_S_MU].reshape((_N_MODELS, 10)),
        s[_S_MU:_S_H],
        s[_S_H:_S_HMU].reshape((2, 5)),
        s[_S_HMU:_N_STATE],
    )


@kernel
def _advance_state(s: F64, pi: F64, mode: int, dt: float, par: F64) -> None:
    """The translation IMM of the flat state ``s`` (72,) advanced in place: ``mode`` 0
    nothing, 1 every model predicted by ``dt`` (s, >= 0), 2 mixed with the transition
    matrix ``pi`` (16,) (the (4, 4) row by row) and then predicted (:func:`_advance_models`)."""
    if mode == 0:
        return
    m, p, mu, _, _ = _state_views(s)
    _advance_models(m, p, mu, pi.reshape((_N_MODELS, _N_MODELS)), mode == 2, dt, par)


@kernel
def _pose_into(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64, t: float, t_f: float, heading: bool, t_head: float, par: F64, out: F64
) -> None:
    """:func:`_pose` of the flat state ``s`` (72,) at filter time ``t_f`` and heading time
    ``t_head`` (s) predicted to ``t`` (s; not before either: the state's own time then),
    into ``out`` (21,) (the :data:`_N_POSE` layout; the state is unchanged).

    The position and velocity blocks are :func:`_pose`'s; the heading in degrees,
    ``psi * 180 / pi mod 360`` in [0, 360), its sigma ``sqrt(max(Ppp, 0)) * 180 / pi`` and
    rate ``omega * 180 / pi`` (deg/s, CCW), NaN without ``heading``; then ``sigma_mm``,
    ``t_s = max(t, t_f)`` and the mode probabilities (4,)."""
    m, p, mu, h, hmu = _state_views(s)
    o, sigma = _pose(
        m, p, mu, t - t_f if t > t_f else 0.0, heading, h, hmu,
        t - t_head if t > t_head else 0.0, par,
    )  # fmt: skip
    for i in range(12):
        out[i] = o[i]
    if heading:
        pp = o[14]
        out[12] = math.degrees(o[12]) % 360.0
        out[13] = math.degrees(math.sqrt(0.0 if pp < 0.0 else pp))  # max(pp, 0), NaN kept
        out[14] = math.degrees(o[13])
    else:
        out[12] = out[13] = out[14] = math.nan
    out[15] = sigma
    out[16] = t if t > t_f else t_f
    for j in range(_N_MODELS):
        out[17 + j] = mu[j]


@kernel
def _poses_into(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64, ts: F64, t_f: float, heading: bool, t_head: float, par: F64, out: F64
) -> None:
    """:func:`_pose_into` at each of the ``n`` instants ``ts`` (n,) (s) in one call, into
    ``out`` (21 n,), row ``i`` at ``out[21 i : 21 i + 21]``."""
    for k in range(ts.shape[0]):
        _pose_into(s, ts[k], t_f, heading, t_head, par, out[k * _N_POSE : (k + 1) * _N_POSE])


@kernel
def _heading_moments_state(s: F64, dt: float, par: F64) -> tuple[float, float, float, float, float]:
    """:func:`_heading_predict` of the flat state ``s`` (72,) by ``dt`` (s, >= 0) as floats:
    ``(psi, omega, Ppp, Ppw, Pww)`` (rad, rad/s). The state is unchanged."""
    _, _, _, h, hmu = _state_views(s)
    hm = _heading_predict(h, hmu, dt, par)
    return hm[0], hm[1], hm[2], hm[3], hm[4]


@kernel
def _range_step(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64, pi: F64, mode: int, dt: float, rx: float, ry: float, r: float, rr: float, par: F64
) -> tuple[int, float, float, float, float]:
    """:func:`_advance_state` then :func:`_range_update` of the flat state ``s`` (72,) in
    place, in one call: the range ``r`` (mm, variance ``rr`` mm^2) to the reference at
    ``(rx, ry)`` (mm, room frame). Returns :func:`_range_update`'s ``(did, innovation, nis,
    weight, zmin)``."""
    _advance_state(s, pi, mode, dt, par)
    m, p, mu, _, _ = _state_views(s)
    return _range_update(m, p, mu, rx, ry, r, rr, par)


@kernel
def _velocity_step(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64,
    pi: F64,
    mode: int,
    dt: float,
    zx: float,
    zy: float,
    r11: float,
    r12: float,
    r22: float,
    par: F64,
) -> tuple[int, float, float, float]:
    """:func:`_advance_state` then :func:`_velocity_update` of the flat state ``s`` (72,) in
    place, in one call: the velocity ``(zx, zy)`` (mm/s, room frame) of covariance
    ``[[r11, r12], [r12, r22]]`` (mm^2/s^2). Returns ``(did, d_min, d2_min, weight)``."""
    _advance_state(s, pi, mode, dt, par)
    m, p, mu, _, _ = _state_views(s)
    return _velocity_update(m, p, mu, zx, zy, r11, r12, r22, par)


@kernel
def _fuse_heading_state(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64, known: bool, dt_head: float, psi_meas: float, rr: float, par: F64
) -> tuple[int, float, float, float, float]:
    """The heading IMM of the flat state ``s`` (72,) updated in place with the heading
    ``psi_meas`` (rad, room frame) of variance ``rr`` (rad^2) taken ``dt_head`` (s, >= 0)
    after the heading's clock (:func:`_heading_update`'s result); ``(_DID_SET, nan, ...)``
    and nothing changed while the heading is not ``known`` (the caller sets it)."""
    if not known:
        return _DID_SET, math.nan, math.nan, math.nan, math.nan
    _, _, _, h, hmu = _state_views(s)
    return _heading_update(h, hmu, dt_head, psi_meas, rr, par)


@kernel
def _heading_step(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64,
    pi: F64,
    mode: int,
    dt: float,
    known: bool,
    dt_head: float,
    psi_meas: float,
    rr: float,
    par: F64,
) -> tuple[int, float, float, float, float]:
    """:func:`_advance_state` then :func:`_fuse_heading_state` of the flat state ``s``
    (72,) in place, in one call: a measured heading ``psi_meas`` (rad, room frame, in
    (-pi, pi]) of variance ``rr`` (rad^2)."""
    _advance_state(s, pi, mode, dt, par)
    return _fuse_heading_state(s, known, dt_head, psi_meas, rr, par)


@kernel
def _bearing_fuse(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64,
    rx: float,
    ry: float,
    a_rad: float,
    var_a: float,
    known: bool,
    dt_head: float,
    par: F64,
) -> tuple[int, float, float, float, float, float, float]:
    """The X2 angle ``a_rad`` (rad, clockwise, sensor frame; variance ``var_a`` rad^2) of
    the reference at ``(rx, ry)`` (mm, room frame) as the heading ``psi = wrap(a + beta)``
    of variance ``R`` (:func:`_bearing_geometry`: the reference's room bearing ``beta``
    from the mixture's position, whose uncertainty ``R`` includes), fused by
    :func:`_fuse_heading_state`; the flat state ``s`` (72,) in place.

    Returns ``(did, innovation, nis, weight, az_min, psi, R)``; ``did`` is
    ``_DID_UNDEFINED`` (nothing fused) within 1 mm of the reference."""
    m, p, mu, _, _ = _state_views(s)
    d2, beta, rr = _bearing_geometry(m, p, mu, rx, ry, var_a)
    if d2 < 1.0:  # within 1 mm of the reference: its bearing is undefined
        return _DID_UNDEFINED, math.nan, math.nan, 0.0, math.nan, math.nan, math.nan
    psi = _wrap(a_rad + beta)
    did, nu, nis, weight, az_min = _fuse_heading_state(s, known, dt_head, psi, rr, par)
    return did, nu, nis, weight, az_min, psi, rr


@kernel
def _bearing_step(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64,
    pi: F64,
    mode: int,
    dt: float,
    rx: float,
    ry: float,
    a_rad: float,
    var_a: float,
    known: bool,
    dt_head: float,
    par: F64,
) -> tuple[int, float, float, float, float, float, float]:
    """:func:`_advance_state` then :func:`_bearing_fuse` of the flat state ``s`` (72,) in
    place, in one call (its result)."""
    _advance_state(s, pi, mode, dt, par)
    return _bearing_fuse(s, rx, ry, a_rad, var_a, known, dt_head, par)


@kernel
def _range_bearing_step(  # noqa: PLR0917 - a kernel's arguments are positional (numba)
    s: F64,
    pi: F64,
    mode: int,
    dt: float,
    rx: float,
    ry: float,
    r: float,
    rr: float,
    bearing: bool,
    a_rad: float,
    var_a: float,
    known: bool,
    dt_head: float,
    max_nis: float,
    par: F64,
) -> tuple[int, float, float, float, float, int, float, float, float, float, float, float]:
    """:func:`_range_step`, then, when ``bearing`` and the range was fused with a NIS not
    above ``max_nis``, :func:`_bearing_fuse` of the same reference's X2 angle at the same
    instant (no advance: the range's brought the models there): the flat state ``s``
    (72,) in place, in one call. Returns the range's ``(did, innovation, nis, weight,
    zmin)``, then the bearing's ``(did, innovation, nis, weight, az_min, psi, R)`` with
    ``did = -1`` when it was not fused."""
    did, innov, nis, weight, zmin = _range_step(s, pi, mode, dt, rx, ry, r, rr, par)
    if bearing and did != _DID_GATE and not nis > max_nis:
        b_did, nu, b_nis, b_weight, az_min, psi, rr_b = _bearing_fuse(
            s, rx, ry, a_rad, var_a, known, dt_head, par
        )
        return did, innov, nis, weight, zmin, b_did, nu, b_nis, b_weight, az_min, psi, rr_b
    nan = math.nan
    return did, innov, nis, weight, zmin, -1, nan, nan, 0.0, nan, nan, nan


@kernel
def _expm(a: F64) -> F64:
    """Matrix exponential of the square ``a`` (n, n) by scaling and squaring with a
    degree-12 Taylor series (Moler and Van Loan, "Nineteen dubious ways to compute the
    exponential of a matrix", SIAM Review 45(1), 2003, method 3): ``a`` scaled by ``2^-s``
    to an infinity norm <= 0.5, ``sum_k (a / 2^s)^k / k!``, squared ``s`` times."""
    n = a.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(a[i, j])
        norm = max(norm, row)
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    scale = 2.0**s
    b = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            b[i, j] = a[i, j] / scale
    term = np.eye(n)
    out = np.eye(n)
    nxt = np.empty((n, n))
    for k in range(1, 13):
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += term[i, m] * b[m, j]
                nxt[i, j] = acc / k
        for i in range(n):
            for j in range(n):
                term[i, j] = nxt[i, j]
                out[i, j] += nxt[i, j]
    for _ in range(s):
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for m in range(n):
                    acc += out[i, m] * out[m, j]
                nxt[i, j] = acc
        _copy_into(nxt, out)
    return out


@kernel
def _markov_transition(rates: F64, dt: float) -> F64:
    """``Pi = expm(G dt)`` (n, n) of the continuous-time Markov chain with switching rates
    ``rates`` (n, n, 1/s, off the diagonal; the diagonal is ignored) over ``dt`` (s):
    ``G_ij = rates_ij`` (i != j), ``G_ii = -sum_j!=i rates_ij``; rounding's negative entries
    clipped to 0 and the rows renormalised to sum to 1."""
    n = rates.shape[0]
    gen = np.empty((n, n))
    for i in range(n):
        total = 0.0
        for j in range(n):
            gen[i, j] = rates[i, j] if i != j else 0.0
            total += gen[i, j]
        gen[i, i] = -total
    for i in range(n):
        for j in range(n):
            gen[i, j] *= dt
    mat = _expm(gen)
    for i in range(n):
        total = 0.0
        for j in range(n):
            mat[i, j] = max(mat[i, j], 0.0)
            total += mat[i, j]
        for j in range(n):
            mat[i, j] /= total
    return mat


@functools.lru_cache(maxsize=4096)
def _transition_matrix(rates: tuple[tuple[float, ...], ...], dt_ms: int) -> F64:
    """:func:`_markov_transition` (4, 4) of the mode-switch ``rates`` over ``dt_ms``
    milliseconds. Read-only: shared by every tracker with these rates."""
    mat = _markov_transition(np.array(rates, dtype=np.float64), dt_ms / 1000.0)
    mat.flags.writeable = False
    return mat


@functools.lru_cache(maxsize=4096)
def _transition_flat(rates: tuple[tuple[float, ...], ...], dt_ms: int) -> F64:
    """:func:`_transition_matrix` as the (16,) array :func:`_advance_state` takes. Writable
    (numba's dispatcher types a read-only argument ~0.4 us slower) but never written: shared
    like the matrix."""
    return _transition_matrix(rates, dt_ms).reshape(_N_MODELS * _N_MODELS).copy()


_NO_MIX_FLAT = np.eye(_N_MODELS).reshape(_N_MODELS * _N_MODELS)
"""The transition matrix argument of an advance without mixing (not read; writable for the
same reason)."""


_COV4_INDEX = np.array([[0, 1, 2, 3], [1, 4, 5, 6], [2, 5, 7, 8], [3, 6, 8, 9]])
"""Where each entry of a symmetric 4x4 is among its 10 unique ones (xx xy xu xv yy ...)."""


def _cov4_to_array(c: F64) -> F64:
    """The (4, 4) covariance of its 10 unique entries (10,) (a new array)."""
    out: F64 = c[_COV4_INDEX]
    return out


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
        # A writable copy: numba's dispatcher types a read-only array argument ~0.4 us slower
        # than a writable one (off its fast path), on every kernel call.
        self._par = _params(cfg).copy()
        self._v_var = cfg.stationary_velocity_sigma_mm_s**2
        self._rates = tuple(tuple(float(v) for v in row) for row in cfg.mode_switch_rates_hz)
        # Hot-path copies of the configuration (attribute chains cost at 40 updates/s/node).
        self._div_z = cfg.divergence_z
        self._nis_alpha = cfg.nis_ema_alpha
        self._ooo_tol = cfg.out_of_order_tolerance_s
        self._mix_interval = cfg.mix_interval_s
        self._initialised = False
        self._t = 0.0
        self._t_mix = 0.0
        # The kernels' state (see "model maths"): means, covariances and probabilities of the
        # translation models, the heading models and theirs, in one flat buffer (the
        # ``_S_*`` layout; the properties ``_m`` ... ``_hmu`` are its views).
        self._s = np.zeros(_N_STATE)
        self._mu[:] = cfg.initial_mode_probabilities
        self._heading_known = False
        self._t_head = 0.0
        self._hmu[:] = 0.5
        self._range_counts = {s.value: 0 for s in UpdateStatus}
        self._bearing_counts = {s.value: 0 for s in UpdateStatus}
        self._velocity_counts = {s.value: 0 for s in UpdateStatus}
        self._heading_counts = {s.value: 0 for s in UpdateStatus}
        self._range_nis_sum = 0.0
        self._range_nis_n = 0
        self._range_nis_ema = 1.0
        self._bearing_nis_sum = 0.0
        self._bearing_nis_n = 0
        self._bearing_nis_ema = 1.0
        self._bad_ranges = 0
        self._bad_bearings = 0
        self._initialisations = 0

    # The views of the flat state ``_s`` (made on each access: a copy or a pickle of the
    # tracker then holds one buffer, not views that no longer share it).

    @property
    def _m(self) -> F64:
        """The model means (4, 4), rows ``[x, y, vx, vy]`` (mm, mm/s), a view of ``_s``."""
        return self._s[_S_M:_S_P].reshape(_N_MODELS, 4)

    @property
    def _p(self) -> F64:
        """The model covariances (4, 10) (10 unique entries each), a view of ``_s``."""
        return self._s[_S_P:_S_MU].reshape(_N_MODELS, 10)

    @property
    def _mu(self) -> F64:
        """The mode probabilities (4,), a view of ``_s``."""
        return self._s[_S_MU:_S_H]

    @property
    def _h(self) -> F64:
        """The heading models (2, 5), rows ``[psi, omega, Ppp, Ppw, Pww]``, a view of ``_s``."""
        return self._s[_S_H:_S_HMU].reshape(2, 5)

    @property
    def _hmu(self) -> F64:
        """The heading models' probabilities (2,), a view of ``_s``."""
        return self._s[_S_HMU:_N_STATE]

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
        models, covs = self._m, self._p
        for j in range(_N_MODELS):
            if j == 0:
                models[j] = [float(x[0]), float(x[1]), 0.0, 0.0]
                uu, uv, vv = self._v_var, 0.0, self._v_var
            else:
                models[j] = [float(x[0]), float(x[1]), float(v[0]), float(v[1])]
                uu, uv, vv = float(vc[0, 0]), float(vc[0, 1]), float(vc[1, 1])
            covs[j] = [pos[0], pos[1], 0.0, 0.0, pos[2], 0.0, 0.0, uu, uv, vv]
        self._mu[:] = [float(p) for p in mu]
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
        return tuple(self._mu.tolist())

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

    def _transition(self, dt: float) -> F64:
        """``Pi = expm(G dt)`` (4, 4), ``Pi[i][j] = P(model j at the end | model i at the
        start)``.

        Cached by whole milliseconds of ``dt`` (mixing intervals repeat; a millisecond changes
        switching probabilities by < 0.1 % of themselves), across trackers: every node of a
        gateway shares the few hundred intervals that occur.
        """
        return _transition_matrix(self._rates, round(dt * 1000.0))

    def _advance(self, t: float) -> tuple[int, F64, float]:
        """The clocks moved to a measurement at ``t`` (>= filter time - tolerance) and the
        arguments ``(mode, pi, dt)`` of :func:`_advance_state` that bring the models there,
        which the update's step kernel runs first: mix if a cycle has elapsed (``pi`` the
        transition matrix over it, flat), predict every model to ``t``."""
        dt = t - self._t
        if t - self._t_mix >= self._mix_interval:
            pi = _transition_flat(self._rates, round((t - self._t_mix) * 1000.0))
            self._t_mix = t
            if dt > 0.0:
                self._t = t
                return 2, pi, dt
            return 2, pi, 0.0
        if dt > 0.0:
            self._t = t
            return 1, _NO_MIX_FLAT, dt
        return 0, _NO_MIX_FLAT, 0.0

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
        mode, pi, dt = self._advance(t)
        did, innov, nis, weight, zmin = _range_step(
            self._s, pi, mode, dt, rx, ry, r, sig * sig, self._par
        )
        return self._ranged(did, innov, nis, weight, zmin)

    def _ranged(
        self, did: int, innov: float, nis: float, weight: float, zmin: float
    ) -> UpdateResult:
        """The bookkeeping after a range's update kernel (:func:`_range_update`'s result)."""
        counts = self._range_counts
        if did == _DID_GATE:
            counts[_REJECTED_GATE] += 1
            self._bad_ranges += 1
            return _result(_GATED, innov, nis, 0.0)
        counts[_DID_VALUE[did]] += 1
        self._range_nis_sum += nis
        self._range_nis_n += 1
        self._range_nis_ema += self._nis_alpha * (nis - self._range_nis_ema)
        if zmin > self._div_z:
            self._bad_ranges += 1
        else:
            self._bad_ranges = 0
        return _result(_DID_STATUS[did], innov, nis, weight)

    def update_range_bearing(  # noqa: PLR0917 - update_range's and update_bearing's
        self,
        t_s: float,
        ref_xy: npt.ArrayLike | tuple[float, float],
        range_mm: float,
        sigma_mm: float,
        x2_angle_deg: float | None,
        sigma_deg: float,
        max_range_nis: float = math.inf,
    ) -> tuple[UpdateResult, UpdateResult | None]:
        """:meth:`update_range`, then, when the range was accepted with a NIS not above
        ``max_range_nis`` and ``x2_angle_deg`` is not None, :meth:`update_bearing` of the same
        reference at the same instant (``x2_angle_deg``, ``sigma_deg``): both results (the
        bearing's None when it was not fused). The state and results are those of the two
        calls; one kernel call instead of two (the engine fuses a reference's bearing right
        after its range)."""
        t = float(t_s)
        r = float(range_mm)
        sig = float(sigma_mm)
        reason, rx, ry = self._admit(t, r, sig, ref_xy, self._range_counts)
        if reason is not None:
            return UpdateResult(reason), None
        bearing = x2_angle_deg is not None
        a_meas = float(x2_angle_deg) if x2_angle_deg is not None else math.nan
        sig_a = float(sigma_deg)
        # The bearing's admission as update_bearing's after an admitted range: the range leaves
        # the filter time at t (or later within the tolerance), so only its values can fail.
        valid = math.isfinite(t + a_meas + sig_a + rx + ry) and sig_a > 0.0
        mode, pi, dt = self._advance(t)
        t_eff = t if t > self._t_head else self._t_head
        out = _range_bearing_step(
            self._s, pi, mode, dt, rx, ry, r, sig * sig, bearing and valid,
            math.radians(a_meas), math.radians(sig_a) ** 2, self._heading_known,
            t_eff - self._t_head, float(max_range_nis), self._par,
        )  # fmt: skip
        did, innov, nis, weight, zmin, b_did, nu, b_nis, b_weight, az_min, psi, rr = out
        res = self._ranged(did, innov, nis, weight, zmin)
        if not (bearing and res.accepted and not nis > max_range_nis):
            return res, None
        counts = self._bearing_counts
        if not valid or b_did == _DID_UNDEFINED:  # within 1 mm of the reference: undefined
            counts[UpdateStatus.REJECTED_INVALID.value] += 1
            return res, UpdateResult(UpdateStatus.REJECTED_INVALID)
        return res, self._fused_heading(t_eff, b_did, nu, b_nis, b_weight, az_min, psi, rr, counts)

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
            # As Python floats at once (an element read of an array costs a tenth of a us).
            zx, zy = np.asarray(velocity_mm_s, dtype=np.float64).reshape(2).tolist()
            r11, r_xy, r_yx, r22 = np.asarray(cov, dtype=np.float64).reshape(4).tolist()
        except ValueError:
            counts[UpdateStatus.REJECTED_INVALID.value] += 1
            return UpdateResult(UpdateStatus.REJECTED_INVALID)
        r12 = 0.5 * (r_xy + r_yx)
        # A valid covariance is finite and positive definite (sigma < 0 marks it invalid).
        valid = r11 > 0.0 and r11 * r22 - r12 * r12 > 0.0 and math.isfinite(r11 + r12 + r22)
        reason, _, _ = self._admit(t, zx + zy, 1.0 if valid else -1.0, (0.0, 0.0), counts)
        if reason is not None:
            return UpdateResult(reason)
        mode, pi, dt = self._advance(t)
        did, d_min, d2_min, weight = _velocity_step(
            self._s, pi, mode, dt, zx, zy, r11, r12, r22, self._par
        )
        status = _GATED if did == _DID_GATE else _DID_STATUS[did]
        counts[status.value] += 1
        return _result(status, d_min, d2_min, weight)

    # ------------------------------------------------------------------ heading

    def _set_heading(self, psi: float, var: float, omega: float = 0.0) -> None:
        """Both heading models at ``psi`` (rad) with variance ``var``, rate ``omega`` (rad/s)
        +- the configured initial rate sigma; equal model probabilities (a new heading says
        nothing about turning)."""
        ww = math.radians(self.config.initial_omega_sigma_deg_s) ** 2
        self._h[:] = [[psi, omega, var, 0.0, ww], [psi, omega, var, 0.0, ww]]
        self._hmu[:] = 0.5

    def _predict_heading(self, t: float) -> tuple[float, float, float, float, float]:
        """The heading mixture predicted to ``t`` (>= the heading's clock): (psi, omega, Ppp,
        Ppw, Pww) (rad, rad/s)."""
        return _heading_moments_state(self._s, t - self._t_head, self._par)

    def heading_moments(self, t_s: float) -> tuple[float, float, float, float, float] | None:
        """The heading mixture predicted to ``t_s`` (not before the heading's own clock), in
        radians: ``(psi, omega, P_psi_psi, P_psi_omega, P_omega_omega)``; None while the
        heading is unknown. Changes nothing."""
        if not self._heading_known:
            return None
        return self._predict_heading(max(float(t_s), self._t_head))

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
        mode, pi, dt = self._advance(t)
        t_eff = t if t > self._t_head else self._t_head
        did, nu, nis, weight, az_min, psi, rr = _bearing_step(
            self._s, pi, mode, dt, rx, ry, math.radians(a_meas), math.radians(sig) ** 2,
            self._heading_known, t_eff - self._t_head, self._par,
        )  # fmt: skip
        if did == _DID_UNDEFINED:  # within 1 mm of the reference: its bearing is undefined
            counts[UpdateStatus.REJECTED_INVALID.value] += 1
            return UpdateResult(UpdateStatus.REJECTED_INVALID)
        return self._fused_heading(t_eff, did, nu, nis, weight, az_min, psi, rr, counts)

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
        mode, pi, dt = self._advance(t)
        t_eff = t if t > self._t_head else self._t_head
        psi_meas = _wrap(math.radians(psi))
        rr = math.radians(sig) ** 2
        did, nu, nis, weight, az_min = _heading_step(
            self._s, pi, mode, dt, self._heading_known, t_eff - self._t_head, psi_meas, rr,
            self._par,
        )  # fmt: skip
        return self._fused_heading(t_eff, did, nu, nis, weight, az_min, psi_meas, rr, counts)

    def _fused_heading(  # noqa: PLR0917 - a step kernel's result, passed on
        self,
        t_eff: float,
        did: int,
        nu: float,
        nis: float,
        weight: float,
        az_min: float,
        psi_meas: float,
        rr: float,
        counts: dict[str, int],
    ) -> UpdateResult:
        """The bookkeeping after the heading IMM's update (:func:`_fuse_heading_state`'s
        result) with a heading measurement ``psi_meas`` (rad) of variance ``rr`` (rad^2):
        a reference's bearing plus its direction, or the walls' heading; ``t_eff`` the
        heading clock's new time. The first heading (``_DID_SET``) sets it."""
        if did == _DID_SET:
            self._set_heading(psi_meas, rr)
            self._t_head = t_eff
            self._heading_known = True
            counts[_ACCEPTED] += 1
            return _result(UpdateStatus.ACCEPTED, 0.0, 0.0, 1.0)
        self._t_head = t_eff
        innov_deg = math.degrees(nu)
        if did == _DID_GATE:
            counts[_REJECTED_GATE] += 1
            self._bad_bearings += 1
            return _result(_GATED, innov_deg, nis, 0.0)
        counts[_DID_VALUE[did]] += 1
        self._bearing_nis_sum += nis
        self._bearing_nis_n += 1
        self._bearing_nis_ema += self._nis_alpha * (nis - self._bearing_nis_ema)
        if az_min > self._div_z:
            self._bad_bearings += 1
        else:
            self._bad_bearings = 0
        return _result(_DID_STATUS[did], innov_deg, nis, weight)

    # ------------------------------------------------------------------ output

    def _check_predict(self, t: float, what: str) -> None:
        """Raise unless the tracker is initialised and ``t`` (s) finite and not before the
        filter time (beyond the tolerance)."""
        if not self._initialised:
            raise EstimationError(f"{what}: the tracker is not initialised")
        if not math.isfinite(t):
            raise EstimationError(f"{what}: t_s must be finite")
        if t < self._t - self._ooo_tol:
            raise EstimationError(f"{what}: t_s {t:.6f} is before the filter time {self._t:.6f}")

    def predict(self, t_s: float) -> PoseEstimate:
        """The combined estimate predicted to ``t_s`` (s); does not change the filter.

        ``t_s`` may be up to ``out_of_order_tolerance_s`` before the filter time (then the
        estimate at the filter time is returned); earlier raises :class:`EstimationError`.
        """
        if not self._initialised:
            raise EstimationError("predict: the tracker is not initialised")
        t = float(t_s)
        t_f = self._t
        if not (t >= t_f - self._ooo_tol and t - t_f < math.inf):  # NaN and inf fail too
            self._check_predict(t, "predict")  # raises
        out = np.empty(_N_POSE)
        _pose_into(self._s, t, t_f, self._heading_known, self._t_head, self._par, out)
        v = out.tolist()
        known = self._heading_known
        out.setflags(write=False)  # the views below share it; a PoseEstimate is a value
        blocks = out[:12].reshape(6, 2)  # xy, the cov's rows, velocity, its cov's rows
        est = _new_object(PoseEstimate)
        # The frozen dataclass's fields set at once (its generated __init__ sets them one by
        # one through object.__setattr__: 1.5 us of a ~3 us predict).
        _set_attribute(est, "__dict__", {
            "t_s": v[16],
            "xy": blocks[0],
            "cov": blocks[1:3],
            "sigma_mm": v[15],
            "velocity_mm_s": blocks[3],
            "velocity_cov": blocks[4:6],
            "heading_deg": v[12] if known else None,
            "heading_sigma_deg": v[13] if known else None,
            "omega_deg_s": v[14] if known else None,
            "mode_probabilities": tuple(v[17:21]),
        })  # fmt: skip
        return est

    def predict_many(self, times_s: npt.ArrayLike) -> PosePredictions:
        """:meth:`predict` at each of ``times_s`` (n,) (s, each within :meth:`predict`'s
        bounds), in one kernel call and as arrays: row ``i`` of every field is what
        ``predict(times_s[i])`` gives (``heading_*`` and ``omega_deg_s`` NaN while
        ``heading_known`` is False). Does not change the filter. For the engine's search
        priors: one per reference, at the instant the beam passes it."""
        if not self._initialised:
            raise EstimationError("predict_many: the tracker is not initialised")
        ts = np.asarray(times_s, dtype=np.float64).reshape(-1)
        t_f = self._t
        for t in ts.tolist():
            if not (t >= t_f - self._ooo_tol and t - t_f < math.inf):  # NaN and inf fail too
                self._check_predict(t, "predict_many")  # raises
        n = ts.shape[0]
        known = self._heading_known
        out = np.empty(n * _N_POSE)
        _poses_into(self._s, ts, t_f, known, self._t_head, self._par, out)
        out.setflags(write=False)  # the fields' views share it
        return PosePredictions(out.reshape(n, _N_POSE), known, tuple(self._s[_S_MU:_S_H].tolist()))

    def predict_model(self, t_s: float, model: int) -> tuple[F64, F64]:
        """One model's (``MODEL_NAMES`` index) mean (4,) ``[x, y, vx, vy]`` and covariance
        (4, 4) predicted to ``t_s`` (>= the filter time; earlier gives the filter time's);
        does not change the filter. The walking model is the honest prior of a start, when
        the stationary model still dominates the mixture."""
        if not self._initialised:
            raise EstimationError("predict_model: the tracker is not initialised")
        if not 0 <= model < _N_MODELS:
            raise EstimationError(f"predict_model: model must be 0..{_N_MODELS - 1}, got {model}")
        s = self._s
        m = s[_S_M + 4 * model : _S_M + 4 * model + 4].copy()
        p = s[_S_P + 10 * model : _S_P + 10 * model + 10].copy()
        dt = float(t_s) - self._t
        if dt > 0.0:
            _predict_model(m, p, model, dt, self._par)
        return m, _cov4_to_array(p)

    def model_states(self) -> list[tuple[F64, F64]]:
        """Per model (``MODEL_NAMES`` order): mean (4,) ``[x, y, vx, vy]`` and covariance (4, 4)
        at the filter time (for diagnostics and tests)."""
        return [(m.copy(), _cov4_to_array(p)) for m, p in zip(self._m, self._p, strict=True)]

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
            "models": self._m.tolist(),
            "covariances": self._p.tolist(),
            "mode_probabilities": self._mu.tolist(),
            "heading": {
                "known": int(self._heading_known),
                "t": self._t_head,
                "models": self._h.tolist(),
                "mode_probabilities": self._hmu.tolist(),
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
            tr._m[:], tr._p[:], tr._mu[:] = models, covs, mu
            hd = d["heading"]
            tr._heading_known = bool(hd["known"])
            tr._t_head = float(hd["t"])
            hms = [[float(v) for v in h] for h in hd["models"]]
            hmu = [float(v) for v in hd["mode_probabilities"]]
            if len(hms) != 2 or any(len(h) != 5 for h in hms) or len(hmu) != 2:
                raise EstimationError("tracker state: heading needs 2 models of 5 and 2 weights")
            tr._h[:], tr._hmu[:] = hms, hmu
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


# --------------------------------------------------------------------------- warm-up


@warmup_case
def _warm_tracker() -> None:
    """A walking node's first second: every update kind, a mixing, every output (so every
    kernel of the module runs with the engine's argument types)."""
    tr = Tracker()
    tr.initialise(0.0, [2000.0, 2000.0], np.eye(2) * 100.0, 30.0, 2.0)
    for k in range(8):
        t = 0.05 * (k + 1)
        tr.update_range(t, (0.0, 1406.0), 2085.0 + 10.0 * k, 8.0)
        tr.update_bearing(t, (0.0, 1406.0), 46.0, 0.3)
    tr.update_velocity(0.4, np.array([200.0, 0.0]), np.eye(2) * 400.0)
    tr.update_heading(0.4, 30.0, 0.5)
    tr.update_range_bearing(0.42, (0.0, 1406.0), 2165.0, 8.0, 46.0, 0.3, 25.0)
    tr.predict(0.45)
    tr.predict_many(np.array([0.45, 0.5]))
    tr.predict_model(0.45, 2)
    tr.heading_moments(0.45)
