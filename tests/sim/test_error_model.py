"""The error model's laws and presets (values from docs/research/accuracy.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidar_ips.sim.error_model import ErrorModel


def test_nominal_noise_law_matches_accuracy_md_table() -> None:
    # accuracy.md section 1: sigma at 3 / 4 / 5 m = 4.9 / 8.2 / 12.7 mm (nominal).
    s = ErrorModel.nominal().sigma_mm([3000.0, 4000.0, 5000.0])
    np.testing.assert_allclose(s, [4.9, 8.2, 12.7], atol=0.05)
    assert ErrorModel.nominal().sigma_mm(0.0) == pytest.approx(2.0)


def test_pessimistic_noise_law_matches_accuracy_md_table() -> None:
    # accuracy.md section 1: 9.5 / 16.3 / 25.2 mm.
    s = ErrorModel.pessimistic().sigma_mm([3000.0, 4000.0, 5000.0])
    np.testing.assert_allclose(s, [9.5, 16.3, 25.2], atol=0.05)


def test_nominal_values_are_the_documented_ones() -> None:
    em = ErrorModel.nominal()
    assert (em.sigma0_mm, em.k_mm_per_m2, em.quantisation_mm) == (2.0, 0.5, 0.25)
    assert (em.range_scale_sigma, em.motor_wander, em.timestamp_jitter_s) == (0.002, 0.003, 0.001)
    assert (em.outlier_rate, em.occlusion_share) == (0.01, 0.5)
    assert em.occlusion_factor == (0.3, 0.95)
    assert em.mixed_pixel_mm == (20.0, 200.0)
    assert em.reference_bias_mm == (-10.0, 10.0)
    assert em.rough_bias_mm == (20.0, 60.0)
    assert (em.survey_sigma_mm, em.floor_mark_sigma_mm) == (30.0, 3.0)
    assert (em.min_range_mm, em.max_range_mm) == (120.0, 10000.0)


def test_ideal_has_no_error_left() -> None:
    em = ErrorModel.ideal()
    assert np.all(em.sigma_mm([0.0, 5000.0, 9000.0]) == 0.0)
    assert np.all(em.incidence_bias([0.0, 1.0]) == 0.0)
    for name in (
        "range_scale_sigma",
        "motor_wander",
        "timestamp_jitter_s",
        "outlier_rate",
        "survey_sigma_mm",
        "floor_mark_sigma_mm",
        "dropout_rate",
    ):
        assert getattr(em, name) == 0.0, name
    assert em.reference_bias_mm == em.rough_bias_mm == em.wall_bias_mm == (0.0, 0.0)


def test_incidence_bias_grows_as_one_over_cos_and_is_capped() -> None:
    em = ErrorModel.nominal()
    b = em.incidence_bias(np.radians([0.0, 60.0, 89.9]))
    assert b[0] == 0.0
    assert b[1] == pytest.approx(em.incidence_bias_mm * (2.0 - 1.0))
    cap = em.incidence_bias_mm * (1 / math.cos(math.radians(em.max_incidence_deg)) - 1)
    assert b[2] == pytest.approx(cap)


def test_presets_by_name_and_copies() -> None:
    assert ErrorModel.preset("pessimistic") == ErrorModel.pessimistic()
    with pytest.raises(ValueError, match="unknown error model"):
        ErrorModel.preset("optimistic")
    changed = ErrorModel.nominal().with_(dropout_rate=0.1)
    assert changed.dropout_rate == 0.1
    assert changed.as_dict()["sigma0_mm"] == 2.0
