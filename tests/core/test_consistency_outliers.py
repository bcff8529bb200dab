"""The consistency stage as the engine calls it: a tracker's prediction and a revolution's
observations in, the one range (or bearing) not to fuse out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidar_ips.core.consistency import bearing_outlier, range_outlier
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.tracking import Tracker

REF = np.array([[0.0, 0.0], [5000.0, 0.0], [5000.0, 6000.0], [0.0, 6000.0]])
XY = np.array([2400.0, 2900.0])
HEADING = 30.0


SETTLED_S = 3.0


def _tracker() -> Tracker:
    """A still node's track settled over 3 s of revolutions (6 Hz) of every reference."""
    tr = Tracker()
    tr.initialise(0.0, XY, np.eye(2) * 20.0**2, HEADING, 0.5)
    for rev in range(int(SETTLED_S * 6)):
        for o in _obs(100 + rev, {}, {}, t0=rev / 6.0):
            tr.update_range(o.t_s, REF[o.ref_index], o.range_mm, o.sigma_mm)
            tr.update_bearing(o.t_s, REF[o.ref_index], o.x2_angle_deg, o.sigma_angle_deg)
    return tr


def _obs(
    seed: int, range_err: dict[int, float], angle_err: dict[int, float], t0: float = SETTLED_S
) -> list[RangeObservation]:
    """One still revolution's observations of every reference from (XY, HEADING), with
    small seeded noise and the given errors (mm, deg) added."""
    rng = np.random.default_rng(seed)
    out = []
    for i, (rx, ry) in enumerate(REF):
        d = math.hypot(rx - XY[0], ry - XY[1])
        bearing = math.degrees(math.atan2(ry - XY[1], rx - XY[0]))
        angle = (HEADING - bearing) % 360.0
        out.append(
            RangeObservation(
                ref_index=i,
                t_s=t0 + 0.02 + 0.04 * i,
                range_mm=d + rng.normal(0.0, 2.0) + range_err.get(i, 0.0),
                x2_angle_deg=angle + rng.normal(0.0, 0.02) + angle_err.get(i, 0.0),
                sigma_mm=2.0,
                sigma_angle_deg=0.05,
                n_samples=8,
                fit_rms_mm=1.5,
            )
        )
    return out


def _range(obs: list[RangeObservation]) -> int | None:
    return range_outlier(_tracker(), obs, REF, None, map_var=0.0, prior_scale=3.0, z_max=4.0)


def _bearing(obs: list[RangeObservation]) -> int | None:
    return bearing_outlier(_tracker(), obs, REF, sigma_max_deg=0.5, sigma_scale=1.0, z_max=4.0)


@pytest.mark.parametrize("seed", range(5))
def test_consistent_observations_keep_every_range_and_bearing(seed: int) -> None:
    obs = _obs(seed, {}, {})
    assert _range(obs) is None
    assert _bearing(obs) is None


@pytest.mark.parametrize(("seed", "bad"), [(0, 0), (1, 2), (2, 3)])
def test_one_wrong_surface_is_the_range_dropped(seed: int, bad: int) -> None:
    # a person's leg 400 mm in front of the plate
    assert _range(_obs(seed, {bad: -400.0}, {})) == bad


@pytest.mark.parametrize(("seed", "bad"), [(0, 1), (3, 2)])
def test_one_bearing_a_degree_off_is_the_one_not_fused(seed: int, bad: int) -> None:
    assert _bearing(_obs(seed, {}, {bad: 1.0})) == bad


def test_too_few_observations_say_nothing() -> None:
    obs = _obs(0, {0: -400.0}, {0: 2.0})
    assert _range(obs[:2]) is None
    imprecise = [o if k == 0 else _imprecise(o) for k, o in enumerate(obs)]
    assert _bearing(imprecise) is None  # one precise bearing: nothing to compare it with


def test_the_range_model_is_applied_at_each_deskewed_position() -> None:
    seen: list[tuple[int, float, float]] = []

    def correct(o: RangeObservation, xy: np.ndarray) -> float:
        seen.append((o.ref_index, float(xy[0]), float(xy[1])))
        return o.range_mm

    obs = _obs(4, {}, {})
    got = range_outlier(_tracker(), obs, REF, correct, map_var=0.0, prior_scale=3.0, z_max=4.0)
    assert got is None
    assert [i for i, _, _ in seen] == [0, 1, 2, 3]
    for _, x, y in seen:  # a still track: every range at the tracked position
        assert math.hypot(x - XY[0], y - XY[1]) < 10.0


def _imprecise(o: RangeObservation) -> RangeObservation:
    return RangeObservation(
        o.ref_index, o.t_s, o.range_mm, o.x2_angle_deg, o.sigma_mm, 3.0, o.n_samples, o.fit_rms_mm
    )
