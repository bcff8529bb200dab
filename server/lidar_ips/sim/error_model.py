"""The simulator's error model: every number in one place, each with its source.

All values come from ``docs/research/accuracy.md`` (cited as "accuracy.md section N") or
the X2 protocol note. None of them has been measured on our own X2: accuracy.md section 1
says plainly that the X2 has no published range accuracy, so the noise law is an
*assumption* bracketed by the ``nominal`` and ``pessimistic`` presets. Replace the numbers
with a measured sigma(d, incidence) table once we have the hardware (accuracy.md section 6,
item 6). Never tune these to make a result look better; change them only with a source.

Where each effect acts (see ``lidar_ips.sim.x2_emulator``):

* installation (drawn once per scene seed): survey error of the reference points,
  floor-mark error of the calibration points, per-surface range bias, per-device range
  scale error;
* capture (drawn per render seed): motor speed wander, range noise, outliers, dropouts,
  record timestamp jitter.

The range a sample reports (before 0.25 mm quantisation, ``Si = round(4 d)``)::

    d = d_true * (1 + scale) + bias_surface + bias_incidence(inc) + N(0, sigma_r(d_true)^2)
    sigma_r(d) = sqrt(sigma0^2 + (k * d_m^2)^2)          d_m = d_true / 1000
    bias_incidence(inc) = incidence_bias_mm * (1 / cos(inc) - 1)   rough surfaces only

then with probability ``outlier_rate`` an outlier replaces it, with probability
``dropout_rate`` it becomes 0, and it is 0 when nothing is hit within ``max_range_mm`` or
the result is below ``min_range_mm``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ErrorModel:
    """Parameters of every simulated imperfection (mm, s, fractions). See the table below.

    ======================== =========== ==============================================
    field                    nominal     source / reasoning
    ======================== =========== ==============================================
    sigma0_mm                2.0         accuracy.md s.1 "Noise model used": floor of
                                         the d^2 law; nominal row (pessimistic 3.0)
    k_mm_per_m2              0.5         accuracy.md s.1: triangulation error grows as
                                         d^2/(f b) [R16, S4]; 3 sigma at 4 m = 0.6 % of
                                         range, inside the class "< 1 %" envelope
                                         (pessimistic 1.0, at the envelope)
    quantisation_mm          0.25        protocol: distance = Si / 4 (x2-protocol.md
                                         s.1.5); informational, the encoder quantises
    range_scale_sigma        0.002       accuracy.md s.1 "Other effects": per-device
                                         range scale error N(0, 0.2 %)
    motor_wander             0.003       accuracy.md s.1: motor-speed wander 0.3 %
                                         (relative std of the revolution rate)
    timestamp_jitter_s       0.001       accuracy.md s.1 and s.3: 1 ms jitter on record
                                         timestamps (the firmware's stamp)
    sample_clock_sigma       0.0         not in accuracy.md: X2 sample-clock rate error;
                                         no source, off; set it to study the effect
    outlier_rate             0.01        accuracy.md s.1: 1 % outlier ranges
    occlusion_share          0.5         accuracy.md s.1: half of them occlusions ...
    occlusion_factor         0.3..0.95   ... range x U(0.3, 0.95) ...
    mixed_pixel_mm           20..200     ... half mixed pixels + U(20, 200) mm
    reference_bias_mm        -10..10     accuracy.md s.1: per-reference bias A, B
                                         U(-10, 10) mm (smooth targets)
    rough_bias_mm            20..60      accuracy.md s.1: C U(20, 60) mm ("C's uneven
                                         surface"); applies to targets marked rough
    wall_bias_mm             -10..10     not in accuracy.md: walls are taken to be
                                         ordinary matte surfaces like A and B
    incidence_bias_mm        20.0        assumption: accuracy.md s.1 notes spot-smear
                                         bias on oblique surfaces "is not modelled";
                                         we add b (1/cos(inc) - 1) on rough surfaces
                                         only (the spot footprint grows as 1/cos);
                                         20 mm gives < 1.5 mm at the <= 21 deg of the
                                         nominal plates and up to ~10 mm at the 49 deg
                                         C sees when flush (accuracy.md s.2 table).
                                         Its stress variant sweeps C's bias 20-60 mm,
                                         so 20 is not extreme. Pessimistic 40.
    max_incidence_deg        80.0        cap of 1/cos in the incidence bias
    survey_sigma_mm          30.0        accuracy.md s.1: survey error of reference
                                         coordinates N(0, 30) per coordinate
    floor_mark_sigma_mm      3.0         accuracy.md s.1: floor marks N(0, 3)
    dropout_rate             0.005       assumption ("small", issue): 0.5 % zero
                                         samples on good surfaces; x2-protocol.md s.1.5
                                         Si = 0 means no return
    min_range_mm             120.0       X2 datasheet 0.12 m (accuracy.md s.1)
    max_range_mm             10000.0     datasheet 8 m at 80 % reflectivity; the X2
                                         sometimes reports beyond 8 m, so returns stop
                                         at 10 m (issue). The paper room is < 9.7 m
    ======================== =========== ==============================================
    """

    sigma0_mm: float = 2.0
    k_mm_per_m2: float = 0.5
    quantisation_mm: float = 0.25
    range_scale_sigma: float = 0.002
    motor_wander: float = 0.003
    timestamp_jitter_s: float = 0.001
    sample_clock_sigma: float = 0.0
    outlier_rate: float = 0.01
    occlusion_share: float = 0.5
    occlusion_factor: tuple[float, float] = (0.3, 0.95)
    mixed_pixel_mm: tuple[float, float] = (20.0, 200.0)
    reference_bias_mm: tuple[float, float] = (-10.0, 10.0)
    rough_bias_mm: tuple[float, float] = (20.0, 60.0)
    wall_bias_mm: tuple[float, float] = (-10.0, 10.0)
    incidence_bias_mm: float = 20.0
    max_incidence_deg: float = 80.0
    survey_sigma_mm: float = 30.0
    floor_mark_sigma_mm: float = 3.0
    dropout_rate: float = 0.005
    min_range_mm: float = 120.0
    max_range_mm: float = 10000.0

    # ------------------------------------------------------------------ presets

    @staticmethod
    def nominal() -> ErrorModel:
        """accuracy.md's nominal model (its section 5 main runs)."""
        return ErrorModel()

    @staticmethod
    def pessimistic() -> ErrorModel:
        """accuracy.md's pessimistic noise law (sigma0 3 mm, k 1.0 mm/m^2).

        Only the noise law changes in accuracy.md's pessimistic row; we also double the
        (assumed) incidence bias, since a noisier spot centroid on a rough surface is the
        same physics.
        """
        return ErrorModel(sigma0_mm=3.0, k_mm_per_m2=1.0, incidence_bias_mm=40.0)

    @staticmethod
    def ideal() -> ErrorModel:
        """No noise, bias, outliers, dropouts, jitter or survey error (only quantisation)."""
        return ErrorModel(
            sigma0_mm=0.0,
            k_mm_per_m2=0.0,
            range_scale_sigma=0.0,
            motor_wander=0.0,
            timestamp_jitter_s=0.0,
            sample_clock_sigma=0.0,
            outlier_rate=0.0,
            reference_bias_mm=(0.0, 0.0),
            rough_bias_mm=(0.0, 0.0),
            wall_bias_mm=(0.0, 0.0),
            incidence_bias_mm=0.0,
            survey_sigma_mm=0.0,
            floor_mark_sigma_mm=0.0,
            dropout_rate=0.0,
        )

    @staticmethod
    def preset(name: str) -> ErrorModel:
        """``nominal``, ``pessimistic`` or ``ideal``; ``ValueError`` otherwise."""
        presets = {
            "nominal": ErrorModel.nominal,
            "pessimistic": ErrorModel.pessimistic,
            "ideal": ErrorModel.ideal,
        }
        if name not in presets:
            raise ValueError(f"unknown error model {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    def with_(self, **changes: object) -> ErrorModel:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return replace(self, **changes)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, object]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    # ------------------------------------------------------------------ laws

    def sigma_mm(self, distance_mm: npt.ArrayLike) -> F64:
        """Range noise std (mm) at true distances (mm): ``sqrt(sigma0^2 + (k d_m^2)^2)``."""
        d_m = np.asarray(distance_mm, dtype=np.float64) / 1000.0
        return np.asarray(np.hypot(self.sigma0_mm, self.k_mm_per_m2 * d_m * d_m))

    def incidence_bias(self, incidence_rad: npt.ArrayLike) -> F64:
        """Extra range bias (mm) on a rough surface hit at ``incidence_rad`` (capped)."""
        inc = np.minimum(
            np.abs(np.asarray(incidence_rad, dtype=np.float64)),
            np.radians(self.max_incidence_deg),
        )
        return np.asarray(self.incidence_bias_mm * (1.0 / np.cos(inc) - 1.0))
