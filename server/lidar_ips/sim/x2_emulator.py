"""A YDLIDAR X2 in a scene: genuine X2 bytes, batched into timed records like the node's.

Timing model (node clock, seconds from the start of the capture):

* Sample ``k`` (k = 0, 1, ...) is taken at ``t_k = k / (3000 (1 + eps))``; ``eps`` is the
  sample-clock rate error (``ErrorModel.sample_clock_sigma``, 0 by default).
* The mechanical angle (X2 frame, clockwise, unwrapped degrees) is a closed form::

      f(t)   = f0 (1 + sum_i a_i sin(w_i t + theta_i)),            w_i = 2 pi nu_i
      phi(t) = phi0 + 360 f0 (t + sum_i a_i / w_i (cos theta_i - cos(w_i t + theta_i)))

  four components with periods log-uniform in 2..60 s ("slow drift") and amplitudes
  ``a_i = wander sqrt(2 / 4)`` so the rate's std is ``ErrorModel.motor_wander``. A
  closed form makes every block of samples independent of how the stream is cut.
* Revolution ``n`` of sample ``k`` is ``floor((phi(t_k) - ring_start_deg) / 360)``. Where it
  changes, the X2 sends a ring-start packet (CT bit 0, LSN 1, one zero sample, FSA = LSA =
  ``ring_start_deg``; the real X2's sits near 348.64 deg, x2-protocol.md section 1.9) with
  CT bits 7..1 = the previous revolution's rate in 0.1 Hz (SDK "zero resolution"; off with
  ``ct_frequency=False``). It occupies no sample slot.
* Ordinary packets (CT 0) hold up to 40 samples, counted from each ring start (and from
  the capture's first sample). ``FSA``/``LSA`` are ``phi`` at the packet's first/last
  sample quantised to 1/64 deg. The decoder interpolates ``A_i = FSA + diff i / (LSN - 1)``
  (``diff`` + 360 across 0 deg), so the emulator computes exactly those ``A_i`` and makes
  the beam's true direction ``A_i + AngCorrect(d_i)`` (x2-protocol.md sections 1.7-1.8),
  solving ``d_i = cast(A_i + AngCorrect(d_i))`` by fixed-point iteration (a contraction:
  ``dAngCorrect/dd`` is ~2e-5 rad/mm at 1 m). Our decoder then recovers the geometry up to
  the 0.25 mm range quantisation. A sample whose iteration does not settle (only possible
  at a large depth jump close to the sensor) is reported as no return.
* Room bearing of a beam: ``heading(t_k) - angle`` (X2 angles are clockwise); the pose is
  the trajectory's at each sample's own time.
* Records: packets are grouped by the ``record_period_s`` window their first sample falls in
  (the node batches ~30 ms); a record's ``t_us`` is the acquisition time of the first
  sample of its first packet plus N(0, timestamp_jitter) (``lidar_ips.core.capture``).

Ranges follow :class:`~lidar_ips.sim.error_model.ErrorModel`. Randomness: the *scene* seed
is the installation; the *render* seed draws the motor phase and wander, noise, outliers,
dropouts, jitter and garbage, each from its own child stream per block of 3000 samples, so
``render`` and the incremental ``X2Emulator.records`` give byte-identical output.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from lidar_ips.core.capture import MAX_PAYLOAD_BYTES, encode_record
from lidar_ips.core.geometry import HIT_CIRCLE, HIT_SEGMENT, cast_rays
from lidar_ips.core.x2 import (
    ANGLE_UNITS_PER_DEG,
    MAX_LSN,
    PH_WORD,
    SAMPLE_RATE_HZ,
    angle_correction_deg,
)
from lidar_ips.errors import SceneError
from lidar_ips.sim.crowd import Crowd
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.trajectories import Pose, Trajectory

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]
BOOL = npt.NDArray[np.bool_]

SCAN_RESPONSE_FRAME: Final = bytes.fromhex("a55a0500004081")
"""Power-on response header: continuous mode, type 0x81 scan data (x2-protocol.md 1.2)."""
DEVICE_INFO_HEADER: Final = bytes.fromhex("a55a1400000004")
"""Device-info response header, 20-byte payload follows (x2-protocol.md 1.2)."""
DEVICE_INFO_PAYLOAD: Final = bytes([0x04, 0x01, 0x02, 0x01]) + bytes(range(1, 17))
"""Model 4 (X2-DevMan; the SDK lists 6), firmware 1.2, hardware 1, serial 01..16."""

DEFAULT_RING_START_DEG = 348.64
"""SDK-doc's example zero packet angle (x2-protocol.md section 1.9)."""
_FULL_TURN_UNITS: Final = 360 * ANGLE_UNITS_PER_DEG
_CONVERGE_DEG: Final = 1e-7
_MAX_ITERATIONS: Final = 12
_FAR_MM: Final = 1e9  # distance used for the angle correction of a ray that hits nothing
GARBAGE_MAX_BYTES = 16
PERSON_SURFACE: Final = -2
"""``SampleTruth.surface`` of a return from a person of the crowd (:mod:`lidar_ips.sim.crowd`)."""

# Child random streams of a render seed.
_STREAM_MOTOR: Final = 11
_STREAM_NOISE: Final = 12
_STREAM_JITTER: Final = 13
_STREAM_GARBAGE: Final = 14
_STREAM_CLOCK: Final = 15


@dataclass(frozen=True)
class X2Config:
    """How the emulated X2 and its node behave (not errors: those are ``ErrorModel``).

    ``motor_hz`` nominal revolution rate (X2: 5-8 Hz, 6 typical); ``ring_start_deg`` the
    revolution boundary; ``ct_frequency`` put the rate in CT bits 7..1 of ring starts;
    ``max_lsn`` samples per packet (<= 40); ``record_period_s`` node batching window;
    ``garbage_rate`` probability that a packet is followed by 1..16 random bytes (line
    noise the decoder must skip); ``power_on_frames`` start with the device-info and the
    ``A5 5A 05 00 00 40 81`` scan response frames; ``block_samples`` generation block.
    """

    sample_rate_hz: float = SAMPLE_RATE_HZ
    motor_hz: float = 6.0
    ring_start_deg: float = DEFAULT_RING_START_DEG
    ct_frequency: bool = True
    max_lsn: int = MAX_LSN
    record_period_s: float = 0.03
    garbage_rate: float = 0.0
    power_on_frames: bool = False
    wander_components: int = 4
    wander_periods_s: tuple[float, float] = (2.0, 60.0)
    block_samples: int = 3000

    def validate(self) -> None:
        if not 1.0 <= self.motor_hz <= 12.0:
            # The decoder flags steps > 1.5 deg (12.5 Hz); CT holds at most 12.7 Hz.
            raise SceneError(f"motor_hz must be 1..12 Hz, got {self.motor_hz}")
        if not 1 <= self.max_lsn <= MAX_LSN:
            raise SceneError(f"max_lsn must be 1..{MAX_LSN}, got {self.max_lsn}")
        if not 0 < self.record_period_s <= 2.0:
            raise SceneError(f"record_period_s must be in (0, 2] s, got {self.record_period_s}")
        if not 0.0 <= self.garbage_rate <= 1.0:
            raise SceneError(f"garbage rate must be 0..1 per packet, got {self.garbage_rate}")
        if self.sample_rate_hz <= 0 or self.block_samples < 100:
            raise SceneError("sample_rate_hz must be > 0 and block_samples >= 100")
        lo, hi = self.wander_periods_s
        if self.wander_components < 1 or not 0 < lo <= hi:
            raise SceneError("motor wander needs >= 1 component and periods 0 < low <= high")


@dataclass(frozen=True)
class Motor:
    """The closed-form motor angle of the module docstring (X2 frame, degrees)."""

    f0_hz: float
    phase0_deg: float
    amplitude: F64
    nu_hz: F64
    theta: F64

    @staticmethod
    def draw(config: X2Config, error_model: ErrorModel, seed: int) -> Motor:
        rng = np.random.default_rng([seed, _STREAM_MOTOR])
        k = config.wander_components
        lo, hi = config.wander_periods_s
        periods = np.exp(rng.uniform(math.log(lo), math.log(hi), k))
        theta = rng.uniform(0.0, 2 * math.pi, k)
        phase0 = float(rng.uniform(0.0, 360.0))
        amp = np.full(k, error_model.motor_wander * math.sqrt(2.0 / k))
        return Motor(config.motor_hz, phase0, amp, 1.0 / periods, theta)

    def freq_hz(self, t_s: npt.ArrayLike) -> F64:
        t = np.asarray(t_s, dtype=np.float64)[..., None]
        w = 2 * np.pi * self.nu_hz
        return np.asarray(
            self.f0_hz * (1.0 + np.sum(self.amplitude * np.sin(w * t + self.theta), -1))
        )

    def angle_deg(self, t_s: npt.ArrayLike) -> F64:
        """Unwrapped mechanical angle phi(t), degrees."""
        t = np.asarray(t_s, dtype=np.float64)
        w = 2 * np.pi * self.nu_hz
        wobble = np.sum(
            self.amplitude / w * (np.cos(self.theta) - np.cos(w * t[..., None] + self.theta)), -1
        )
        return np.asarray(self.phase0_deg + 360.0 * self.f0_hz * (t + wobble))

    def crossing_time_s(self, target_deg: npt.ArrayLike) -> F64:
        """Times where phi(t) = target (unwrapped degrees); Newton on a monotone phi."""
        target = np.asarray(target_deg, dtype=np.float64)
        t = (target - self.phase0_deg) / (360.0 * self.f0_hz)
        for _ in range(8):
            t = t - (self.angle_deg(t) - target) / (360.0 * self.freq_hz(t))
        return t


@dataclass(frozen=True)
class SampleTruth:
    """Truth of every ordinary sample (m,), in stream order.

    ``k`` sample index; ``t_s`` true acquisition time (node clock); ``x_mm``, ``y_mm``,
    ``heading_deg`` the node's true pose then; ``beam_deg`` the beam's true X2 angle
    (clockwise, [0, 360)); ``first_level_deg`` the decoder's interpolated angle ``A_i``;
    ``range_true_mm`` geometric distance to the surface hit (inf: none); ``range_mm`` the
    range reported before quantisation (0: no return); ``si`` the raw word sent;
    ``surface`` index into ``scene.geometry.surface_ids`` (-1: none, :data:`PERSON_SURFACE`:
    a person of the crowd); ``incidence_rad``; ``outlier`` whether an outlier replaced the
    range; ``hidden_surface`` the scene surface a person hid from the beam (-1: none hidden).
    """

    k: I64
    t_s: F64
    x_mm: F64
    y_mm: F64
    heading_deg: F64
    beam_deg: F64
    first_level_deg: F64
    range_true_mm: F64
    range_mm: F64
    si: npt.NDArray[np.uint16]
    surface: I64
    incidence_rad: F64
    outlier: BOOL
    hidden_surface: I64

    @property
    def n(self) -> int:
        return int(self.k.size)

    @staticmethod
    def concat(parts: list[SampleTruth]) -> SampleTruth:
        if not parts:
            raise ValueError("no parts to concatenate")
        names = SampleTruth.__dataclass_fields__
        return SampleTruth(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})


@dataclass(frozen=True)
class RingStarts:
    """Ring-start packets (r,): ``k`` index of the first sample of the new revolution,
    ``t_s`` its time, ``crossing_s`` exact boundary crossing time, ``freq_hz`` the rate of
    the previous revolution (what CT reports when enabled)."""

    k: I64
    t_s: F64
    crossing_s: F64
    freq_hz: F64

    @staticmethod
    def concat(parts: list[RingStarts]) -> RingStarts:
        if not parts:
            z = np.zeros(0)
            return RingStarts(np.zeros(0, np.int64), z, z, z)
        return RingStarts(
            np.concatenate([p.k for p in parts]),
            np.concatenate([p.t_s for p in parts]),
            np.concatenate([p.crossing_s for p in parts]),
            np.concatenate([p.freq_hz for p in parts]),
        )


@dataclass
class StreamCounts:
    """What the emulator put on the wire, counted as the decoder counts it
    (:class:`lidar_ips.core.x2.DecodeStats`): ``packets`` and ``samples`` include the
    ring-start packets and their one sample each, so ``lidar-ips sim`` and ``lidar-ips
    decode`` give the same figures for the same file."""

    packets: int = 0
    ring_starts: int = 0
    samples: int = 0
    garbage_bytes: int = 0
    power_on_bytes: int = 0
    unsettled_samples: int = 0
    records: int = 0
    bytes_out: int = 0


@dataclass(frozen=True)
class Block:
    """One generation block: records completed by it and the truth of its samples."""

    index: int
    records: list[tuple[int, bytes]]
    truth: SampleTruth
    ring_starts: RingStarts


@dataclass(frozen=True)
class Capture:
    """A rendered capture: timed records plus the truth behind them."""

    records: list[tuple[int, bytes]]
    truth: SampleTruth
    ring_starts: RingStarts
    trajectory: Trajectory
    counts: StreamCounts
    seconds: float
    node_id: str
    motor: Motor

    def truth_at(self, t_s: npt.ArrayLike) -> Pose:
        """True (x_mm, y_mm, heading_deg) at node-clock times ``t_s`` (n,)."""
        return self.trajectory.pose(t_s)

    def raw_bytes(self) -> bytes:
        """The byte stream as it left the X2 (a ``.bin`` dump)."""
        return b"".join(p for _, p in self.records)

    def x2t_bytes(self) -> bytes:
        """The capture as ``.x2t`` records."""
        return b"".join(encode_record(t, p) for t, p in self.records)


def _raw_units(angle_deg: F64) -> I64:
    """Angle field units (1/64 deg, mod 360) as the encoder writes them."""
    return np.mod(np.round(angle_deg * ANGLE_UNITS_PER_DEG), _FULL_TURN_UNITS).astype(np.int64)


@dataclass
class _Pending:
    index: int
    t_us: int
    payload: bytearray


@dataclass
class X2Emulator:
    """Incremental X2 emulator for one node of a scene (see the module docstring).

    ``records(seconds)`` yields ``(t_us, payload)`` in time order (forever when
    ``seconds`` is None); ``blocks`` also yields the truth. ``render`` collects them.
    """

    scene: Scene
    node_id: str
    trajectory: Trajectory
    seed: int = 0
    config: X2Config = field(default_factory=X2Config)
    counts: StreamCounts = field(default_factory=StreamCounts)
    crowd: Crowd | None = None
    """People walking through the room (moving occluders); None: an empty room."""

    def __post_init__(self) -> None:
        self.config.validate()
        self.scene.node(self.node_id)  # raises SceneError for an unknown node
        em = self.scene.error_model
        self.motor = Motor.draw(self.config, em, self.seed)
        eps = float(np.random.default_rng([self.seed, _STREAM_CLOCK]).normal(0.0, 1.0))
        self.sample_rate_true_hz = self.config.sample_rate_hz * (1.0 + em.sample_clock_sigma * eps)
        self.range_scale = float(self.scene.range_scale.get(self.node_id, 0.0))
        # Two full revolutions at the slowest plausible rate, plus a packet.
        slow = self.config.motor_hz * (1.0 - 10.0 * em.motor_wander)
        self._lookback = int(2.0 * self.sample_rate_true_hz / max(slow, 0.5)) + MAX_LSN + 2
        self._last_t_us = 0

    # ------------------------------------------------------------------ public

    def n_samples(self, seconds: float) -> int:
        """Samples with ``t_k < seconds``."""
        if not (seconds > 0 and math.isfinite(seconds)):
            raise SceneError(f"seconds must be a positive finite number, got {seconds}")
        return math.ceil(seconds * self.sample_rate_true_hz - 1e-9)

    def blocks(self, seconds: float | None = None) -> Iterator[Block]:
        total = self.n_samples(seconds) if seconds is not None else None
        # Each call is a fresh stream from power-on: same bytes, counters from zero.
        self.counts = StreamCounts()
        self._last_t_us = 0
        pending: _Pending | None = None
        b = 0
        while total is None or b * self.config.block_samples < total:
            k0 = b * self.config.block_samples
            k1 = k0 + self.config.block_samples
            if total is not None:
                k1 = min(k1, total)
            items, truth, rings = self._render_block(b, k0, k1, total)
            done, pending = self._assemble(b, items, pending)
            last = total is not None and k1 >= total
            if last and pending is not None:
                done.append((pending.t_us, bytes(pending.payload)))
                pending = None
            self.counts.records += len(done)
            self.counts.bytes_out += sum(len(p) for _, p in done)
            yield Block(b, done, truth, rings)
            b += 1

    def records(self, seconds: float | None = None) -> Iterator[tuple[int, bytes]]:
        for block in self.blocks(seconds):
            yield from block.records

    # ------------------------------------------------------------------ blocks

    def _times(self, k: npt.ArrayLike) -> F64:
        return np.asarray(k, dtype=np.float64) / self.sample_rate_true_hz

    def _revolution(self, k: I64) -> I64:
        phi = self.motor.angle_deg(self._times(k))
        return np.floor((phi - self.config.ring_start_deg) / 360.0).astype(np.int64)

    def _packet_layout(self, k0: int, k1: int, total: int | None) -> tuple[I64, I64, I64]:
        """Owned packets of block [k0, k1): (starts, ends, ring-start sample indices)."""
        lsn = self.config.max_lsn
        w0 = max(0, k0 - self._lookback)
        w1 = k1 + lsn + 1
        if total is not None:
            w1 = min(w1, total)
        ks = np.arange(w0 - 1, w1, dtype=np.int64)
        rev = self._revolution(ks)
        rev_starts = ks[1:][np.diff(rev) > 0]
        anchors = rev_starts
        if w0 == 0:
            anchors = np.union1d(np.array([0], np.int64), rev_starts)
        if anchors.size == 0 or anchors[0] > k0:
            raise SceneError("motor too slow for the emulator's look-back window")
        bounds: list[I64] = []
        for j, a in enumerate(anchors):
            stop = int(anchors[j + 1]) if j + 1 < anchors.size else w1
            bounds.append(np.arange(int(a), stop, lsn, dtype=np.int64))
        starts_all = np.concatenate(bounds)
        if total is not None and w1 == total:
            starts_all = np.append(starts_all, total)
        # The last owned start s < k1 has its successor in the list: s + lsn < w1, an
        # anchor before that, or the capture-end sentinel.
        idx = np.flatnonzero((starts_all >= k0) & (starts_all < k1))
        assert idx.size == 0 or idx[-1] + 1 < starts_all.size
        starts = starts_all[idx]
        ends = starts_all[idx + 1]
        rings = rev_starts[(rev_starts >= k0) & (rev_starts < k1)]
        return starts, ends, rings

    def _render_block(
        self, b: int, k0: int, k1: int, total: int | None
    ) -> tuple[_Items, SampleTruth, RingStarts]:
        cfg = self.config
        em = self.scene.error_model
        geo = self.scene.geometry
        starts, ends, ring_k = self._packet_layout(k0, k1, total)
        lsn = ends - starts
        n_p = int(starts.size)
        m = int(lsn.sum())
        packet = np.repeat(np.arange(n_p, dtype=np.int64), lsn)
        first = np.zeros(n_p, np.int64)
        if n_p:
            np.cumsum(lsn[:-1], out=first[1:])
        i_in = np.arange(m, dtype=np.int64) - first[packet]
        k = starts[packet] + i_in
        t = self._times(k)

        # First-level angles exactly as the decoder rebuilds them (x2-protocol.md 1.7).
        phi_first = self.motor.angle_deg(self._times(starts))
        phi_last = self.motor.angle_deg(self._times(ends - 1))
        fsa_u = _raw_units(phi_first)
        lsa_u = _raw_units(phi_last)
        fsa = fsa_u / ANGLE_UNITS_PER_DEG
        lsa = lsa_u / ANGLE_UNITS_PER_DEG
        diff = lsa - fsa
        diff = np.where(diff < 0, diff + 360.0, diff)
        denom = np.maximum(lsn - 1, 1).astype(np.float64)
        a_first = fsa[packet] + (diff / denom)[packet] * i_in

        x, y, heading = self.trajectory.pose(t)
        origins = np.stack([x, y], axis=1)

        # Fixed point d = cast(A + AngCorrect(d)) (x2-protocol.md 1.8), on the unsettled rows.
        corr = angle_correction_deg(np.full(m, 3000.0))
        dist = np.full(m, np.inf)
        kind = np.zeros(m, np.int8)
        index = np.full(m, -1, np.int64)
        incidence = np.full(m, np.nan)
        used = corr.copy()
        person = np.full(m, -1, np.int64)  # the person the beam hit, -1: a scene surface
        active = np.arange(m)
        for _ in range(_MAX_ITERATIONS):
            if active.size == 0:
                break
            beam = a_first[active] + corr[active]
            bearing = np.radians(heading[active] - beam)
            hits = cast_rays(origins[active], bearing, geo.segments, geo.circles)
            d_hit = hits.distance
            if self.crowd is not None:
                # Each beam meets the bodies where they are at its own sample time.
                d_body, who = self.crowd.hit_distance(
                    t[active], x[active], y[active], np.cos(bearing), np.sin(bearing)
                )
                body = d_body < d_hit
                person[active] = np.where(body, who, -1)
                d_hit = np.where(body, d_body, d_hit)
            dist[active] = d_hit
            kind[active] = hits.kind
            index[active] = hits.index
            incidence[active] = hits.incidence_rad
            used[active] = corr[active]
            new = angle_correction_deg(np.where(np.isfinite(d_hit), d_hit, _FAR_MM))
            settled = np.abs(new - corr[active]) < _CONVERGE_DEG
            corr[active] = new
            active = active[~settled]
        unsettled = np.zeros(m, bool)
        unsettled[active] = True
        self.counts.unsettled_samples += int(active.size)

        surface = np.full(m, -1, np.int64)
        seg = kind == HIT_SEGMENT
        surface[seg] = geo.segment_surface[index[seg]]
        cir = kind == HIT_CIRCLE
        surface[cir] = geo.circle_surface[index[cir]]
        body = person >= 0
        hidden = np.full(m, -1, np.int64)
        hidden[body] = surface[body]  # the surface the body stands in front of
        surface[body] = PERSON_SURFACE
        incidence[body] = np.nan

        # Error model (lidar_ips.sim.error_model): all draws made for every sample.
        rng = np.random.default_rng([self.seed, _STREAM_NOISE, b])
        noise = rng.standard_normal(m)
        u_out = rng.random(m)
        u_kind = rng.random(m)
        u_occ = rng.uniform(*em.occlusion_factor, m)
        u_mix = rng.uniform(*em.mixed_pixel_mm, m)
        u_drop = rng.random(m)
        hit = (surface >= 0) | body
        d_true = np.where(hit, dist, 0.0)
        on_scene = surface >= 0
        bias = np.where(on_scene, geo.surface_bias_mm[np.maximum(surface, 0)], 0.0)
        rough = on_scene & geo.surface_rough[np.maximum(surface, 0)]
        inc_bias = np.where(rough, em.incidence_bias(np.where(rough, incidence, 0.0)), 0.0)
        d = d_true * (1.0 + self.range_scale) + bias + inc_bias + noise * em.sigma_mm(d_true)
        outlier = hit & (u_out < em.outlier_rate)
        occl = outlier & (u_kind < em.occlusion_share)
        d = np.where(occl, d * u_occ, d)
        d = np.where(outlier & ~occl, d + u_mix, d)
        valid = (
            hit
            & ~unsettled
            & (d_true <= em.max_range_mm)
            & (u_drop >= em.dropout_rate)
            & (d >= em.min_range_mm)
        )
        si = np.where(valid, np.clip(np.round(4.0 * d), 1, 0xFFFF), 0).astype(np.uint16)
        range_mm = np.where(valid, d, 0.0)

        truth = SampleTruth(
            k=k,
            t_s=t,
            x_mm=x,
            y_mm=y,
            heading_deg=heading,
            beam_deg=np.mod(a_first + used, 360.0),
            first_level_deg=np.mod(a_first, 360.0),
            range_true_mm=np.where(hit, dist, np.inf),
            range_mm=range_mm,
            si=si,
            surface=surface,
            incidence_rad=incidence,
            outlier=outlier & valid,
            hidden_surface=hidden,
        )

        # Ring starts: exact crossing times give the previous revolution's rate.
        rev_n = self._revolution(ring_k)
        targets = cfg.ring_start_deg + 360.0 * rev_n.astype(np.float64)
        cross = self.motor.crossing_time_s(np.stack([targets, targets - 360.0]))
        freq = 1.0 / (cross[0] - cross[1]) if ring_k.size else np.zeros(0)
        rings = RingStarts(ring_k, self._times(ring_k), cross[0], freq)

        items = _Items.build(
            starts=starts,
            lsn=lsn,
            fsa_u=fsa_u,
            lsa_u=lsa_u,
            first=first,
            si=si,
            ring_k=ring_k,
            ring_freq=freq if cfg.ct_frequency else None,
            ring_deg=cfg.ring_start_deg,
            t_first=self._times(np.concatenate([starts, ring_k])),
        )
        # Ring-start packets (LSN 1) are packets with one sample to the decoder too.
        self.counts.packets += n_p + int(ring_k.size)
        self.counts.ring_starts += int(ring_k.size)
        self.counts.samples += m + int(ring_k.size)
        return items, truth, rings

    # ------------------------------------------------------------------ records

    def _assemble(
        self, b: int, items: _Items, pending: _Pending | None
    ) -> tuple[list[tuple[int, bytes]], _Pending | None]:
        """Bytes of the block's items, grouped into records (the last one left pending)."""
        cfg = self.config
        em = self.scene.error_model
        n = items.n
        g_rng = np.random.default_rng([self.seed, _STREAM_GARBAGE, b])
        g_on = g_rng.random(n) < cfg.garbage_rate
        g_len = np.where(g_on, g_rng.integers(1, GARBAGE_MAX_BYTES + 1, n), 0).astype(np.int64)
        stream, offsets = items.encode(g_len, g_rng)
        self.counts.garbage_bytes += int(g_len.sum())

        rec = np.floor(items.t_s / cfg.record_period_s).astype(np.int64)

        def byte_at(item: int) -> int:
            return int(offsets[item]) if item < n else len(stream)

        done: list[tuple[int, bytes]] = []
        i = 0
        if pending is not None and n and rec[0] == pending.index:
            i = int(np.argmax(rec != pending.index)) if np.any(rec != pending.index) else n
            pending.payload += stream[: byte_at(i)]
        change = np.flatnonzero(rec[i + 1 :] != rec[i:-1]) + i + 1 if i < n else np.zeros(0)
        opens = [i, *change.tolist()] if i < n else []
        jitter = np.random.default_rng([self.seed, _STREAM_JITTER, b]).normal(0.0, 1.0, len(opens))
        for j, start in enumerate(opens):
            stop = opens[j + 1] if j + 1 < len(opens) else n
            first_ever = b == 0 and j == 0 and pending is None
            if pending is not None:
                done.append((pending.t_us, bytes(pending.payload)))
            t_true = float(items.t_s[start]) + em.timestamp_jitter_s * float(jitter[j])
            payload = bytearray(stream[byte_at(start) : byte_at(stop)])
            if cfg.power_on_frames and first_ever:
                head = DEVICE_INFO_HEADER + DEVICE_INFO_PAYLOAD + SCAN_RESPONSE_FRAME
                payload[:0] = head
                self.counts.power_on_bytes += len(head)
            # Capture files never go back in time (docs/capture-format.md); 1 ms of jitter
            # on 30 ms records practically never would, the clamp makes it certain.
            t_us = max(self._last_t_us, int(np.round(t_true * 1e6)))
            self._last_t_us = t_us
            pending = _Pending(int(rec[start]), t_us, payload)
        if pending is not None and len(pending.payload) > MAX_PAYLOAD_BYTES:
            raise SceneError("a record grew beyond 65535 bytes; shorten record_period_s")
        return done, pending


@dataclass(frozen=True)
class _Items:
    """Packets of a block in stream order (ring starts just before their revolution)."""

    ct: I64
    lsn: I64
    fsa_raw: I64
    lsa_raw: I64
    t_s: F64
    words: npt.NDArray[np.uint16]  # all sample words, item after item

    @property
    def n(self) -> int:
        return int(self.ct.size)

    @staticmethod
    def build(
        *,
        starts: I64,
        lsn: I64,
        fsa_u: I64,
        lsa_u: I64,
        first: I64,
        si: npt.NDArray[np.uint16],
        ring_k: I64,
        ring_freq: F64 | None,
        ring_deg: float,
        t_first: F64,
    ) -> _Items:
        """Items from the block's packets and ring starts; ``t_first`` (n_p + n_r,) times
        of their first samples, packets first."""
        n_p = int(starts.size)
        n_r = int(ring_k.size)
        # Sort key: sample index, ring start (0) before the packet (1) that starts there.
        key = np.concatenate([starts * 2 + 1, ring_k * 2])
        order = np.argsort(key, kind="stable")
        ct_ring = np.ones(n_r, np.int64)
        if ring_freq is not None:
            f_units = np.clip(np.round(ring_freq * 10.0), 0, 127).astype(np.int64)
            ct_ring |= f_units << 1
        ring_units = int(_raw_units(np.array([ring_deg]))[0])
        ct = np.concatenate([np.zeros(n_p, np.int64), ct_ring])[order]
        item_lsn = np.concatenate([lsn, np.ones(n_r, np.int64)])[order]
        fsa_raw = (np.concatenate([fsa_u, np.full(n_r, ring_units)]) << 1 | 1)[order]
        lsa_raw = (np.concatenate([lsa_u, np.full(n_r, ring_units)]) << 1 | 1)[order]
        t_s = t_first[order]
        # Words: packet p's samples are si[first[p] : first[p] + lsn[p]]; a ring start has [0].
        src_first = np.concatenate([first, np.full(n_r, -1)])[order]
        w_first = np.zeros(item_lsn.size, np.int64)
        if item_lsn.size:
            np.cumsum(item_lsn[:-1], out=w_first[1:])
        total = int(item_lsn.sum())
        item_of = np.repeat(np.arange(item_lsn.size), item_lsn)
        pos = np.arange(total) - w_first[item_of]
        src = np.where(src_first[item_of] >= 0, src_first[item_of] + pos, -1)
        words = np.append(si, np.uint16(0))[src]  # index -1: the ring start's zero word
        return _Items(ct, item_lsn, fsa_raw, lsa_raw, t_s, words.astype(np.uint16))

    def encode(self, garbage_len: I64, rng: np.random.Generator) -> tuple[bytes, I64]:
        """All items as bytes, each followed by its garbage: (stream, item byte offsets)."""
        n = self.n
        if n == 0:
            return b"", np.zeros(0, np.int64)
        w_first = np.zeros(n, np.int64)
        np.cumsum(self.lsn[:-1], out=w_first[1:])
        # CS = PH ^ FSA ^ S1 ^ ... ^ Sn ^ (CT | LSN << 8) ^ LSA (x2-protocol.md 1.6)
        xs = np.bitwise_xor.reduceat(self.words.astype(np.int64), w_first)
        cs = (PH_WORD ^ self.fsa_raw ^ (self.ct | self.lsn << 8) ^ self.lsa_raw ^ xs) & 0xFFFF
        lengths = 10 + 2 * self.lsn + garbage_len
        offsets = np.zeros(n, np.int64)
        np.cumsum(lengths[:-1], out=offsets[1:])
        out = np.zeros(int(lengths.sum()), np.uint8)
        out[offsets] = 0xAA
        out[offsets + 1] = 0x55
        out[offsets + 2] = self.ct
        out[offsets + 3] = self.lsn
        for off, value in ((4, self.fsa_raw), (6, self.lsa_raw), (8, cs)):
            out[offsets + off] = value & 0xFF
            out[offsets + off + 1] = value >> 8
        item_of = np.repeat(np.arange(n), self.lsn)
        pos = offsets[item_of] + 10 + 2 * (np.arange(item_of.size) - w_first[item_of])
        out[pos] = self.words & 0xFF
        out[pos + 1] = self.words >> 8
        g_total = int(garbage_len.sum())
        if g_total:
            g_item = np.repeat(np.arange(n), garbage_len)
            g_first = np.zeros(n, np.int64)
            np.cumsum(garbage_len[:-1], out=g_first[1:])
            g_pos = (
                offsets[g_item] + 10 + 2 * self.lsn[g_item] + (np.arange(g_total) - g_first[g_item])
            )
            out[g_pos] = rng.integers(0, 256, g_total, dtype=np.uint8)
        return out.tobytes(), offsets


def render(
    scene: Scene,
    node_id: str,
    trajectory: Trajectory,
    seconds: float,
    seed: int = 0,
    *,
    config: X2Config | None = None,
    crowd: Crowd | None = None,
) -> Capture:
    """Render ``seconds`` of the node's X2 stream with its truth (see the module docstring);
    ``crowd`` people walking through the room (:mod:`lidar_ips.sim.crowd`)."""
    emu = X2Emulator(
        scene, node_id, trajectory, seed, config if config is not None else X2Config(), crowd=crowd
    )
    records: list[tuple[int, bytes]] = []
    truths: list[SampleTruth] = []
    rings: list[RingStarts] = []
    for block in emu.blocks(seconds):
        records.extend(block.records)
        truths.append(block.truth)
        rings.append(block.ring_starts)
    return Capture(
        records=records,
        truth=SampleTruth.concat(truths),
        ring_starts=RingStarts.concat(rings),
        trajectory=trajectory,
        counts=emu.counts,
        seconds=seconds,
        node_id=node_id,
        motor=emu.motor,
    )
