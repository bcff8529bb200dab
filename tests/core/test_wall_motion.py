"""Wall motion: the velocity from one revolution's wall returns (core/wall_motion.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from _naive_wall_motion import _huber, naive_wall_velocity
from _scan_synth import ROOM_OUTLINE, Scene, paper_scene, synth_revolution
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.geometry import polygon_segments
from lidar_ips.core.wall_motion import (
    WallMotionConfig,
    WallVelocity,
    _gauss_jordan,
    _huber_weights,
    _upper_median,
    wall_velocity,
)
from lidar_ips.core.x2 import Revolution
from lidar_ips.errors import EstimationError

# The whole module tests the wall fit's kernel (scripts/test runs it in plain Python too).
pytestmark = pytest.mark.kernel

WALLS = polygon_segments(np.array(ROOM_OUTLINE))
HEADING = 30.0


def _targets() -> tuple[np.ndarray, np.ndarray]:
    site, _ = paper_scene()
    xy = np.array([[r.x, r.y] for r in site.reference_points])
    return xy, np.full(len(xy), 80.0)


def _fit(
    rev: Revolution,
    *,
    xy0: tuple[float, float],
    v0: tuple[float, float],
    heading_deg: float = HEADING,
    omega_deg_s: float = 0.0,
    walls: np.ndarray = WALLS,
    config: WallMotionConfig | None = None,
) -> WallVelocity | None:
    txy, half = _targets()
    return wall_velocity(
        rev.t_s, rev.angle_deg, rev.distance_mm, t0=float(rev.t_s[0]), xy0=np.array(xy0),
        v0=np.array(v0), heading_deg=heading_deg, omega_deg_s=omega_deg_s, walls=walls,
        target_xy=txy, target_half_mm=half, config=config,
    )  # fmt: skip


def test_noise_free_sweep_recovers_velocity_and_heading_error() -> None:
    # Moving at (1200, 300) mm/s; the prediction is 250 mm/s, 40 mm and 0.3 deg off.
    _, scene = paper_scene()
    v = (1200.0, 300.0)
    rev = synth_revolution(scene, (2000.0, 3000.0, HEADING), None, velocity_mm_s=v)
    got = _fit(rev, xy0=(2040.0, 2970.0), v0=(v[0] + 200.0, v[1] - 150.0), heading_deg=30.3)
    assert got is not None
    # Ranges are quantised to 0.25 mm: a few mm/s over one sweep.
    np.testing.assert_allclose(got.velocity_mm_s, v, atol=5.0)
    assert got.heading_error_deg == pytest.approx(0.3, abs=0.02)
    assert got.n_walls == 4
    assert got.rms_mm < 0.5
    assert rev.t_s[0] < got.t_s < rev.t_s[-1]


def test_a_prediction_left_decimetres_behind_still_measures_the_walk() -> None:
    # A track left 350 mm behind a walker (a start it lagged, flush plates confirming the
    # stale position): the walls' returns sit 350 mm off their lines at the prediction, so
    # each wall's gate is centred on its own returns, not on its line (the old gate, +-80 mm
    # around the line, left only the walls parallel to the walk: no velocity).
    _, scene = paper_scene()
    v = (0.0, 1400.0)
    rev = synth_revolution(scene, (2600.0, 3700.0, HEADING), None, velocity_mm_s=v)
    got = _fit(rev, xy0=(2600.0, 3350.0), v0=(0.0, 0.0))
    assert got is not None
    np.testing.assert_allclose(got.velocity_mm_s, v, atol=30.0)
    assert got.n_walls >= 3
    narrow = _fit(rev, xy0=(2600.0, 3350.0), v0=(0.0, 0.0), config=WallMotionConfig(search_mm=80.0))
    assert narrow is None


def test_a_wrong_heading_rate_is_absorbed() -> None:
    # The prediction turns at 1.5 deg/s, the node does not: without the rate in the fit the
    # walls' tilt across the sweep would read as ~100 mm/s.
    _, scene = paper_scene()
    rev = synth_revolution(scene, (2600.0, 3700.0, HEADING), None, velocity_mm_s=(0.0, 1400.0))
    got = _fit(rev, xy0=(2600.0, 3700.0), v0=(0.0, 1400.0), omega_deg_s=1.5)
    assert got is not None
    np.testing.assert_allclose(got.velocity_mm_s, (0.0, 1400.0), atol=20.0)
    stiff = _fit(
        rev, xy0=(2600.0, 3700.0), v0=(0.0, 1400.0), omega_deg_s=1.5,
        config=WallMotionConfig(omega_sigma_deg_s=1e-4),
    )  # fmt: skip
    assert stiff is not None
    assert float(np.hypot(*(stiff.velocity_mm_s - (0.0, 1400.0)))) > 30.0


def test_noise_gives_an_honest_covariance() -> None:
    # Standing, nominal range noise: the errors' chi-square averages about 2 (2 dof) at
    # cov_scale 1; a little less, as the variance factor is floored at 1 and the Huber
    # weights take some of the residuals' weight (measured 1.43: conservative, never
    # over-confident).
    rng = np.random.default_rng(5)
    _, scene = paper_scene()
    cfg = WallMotionConfig(cov_scale=1.0)
    z2: list[float] = []
    sds: list[float] = []
    for i in range(120):
        rev = synth_revolution(scene, (2590.0, 3050.0, HEADING), rng, t0=i / 6.0)
        got = _fit(rev, xy0=(2590.0, 3050.0), v0=(0.0, 0.0), config=cfg)
        assert got is not None
        e = got.velocity_mm_s
        z2.append(float(e @ np.linalg.solve(got.cov, e)))
        sds.append(math.sqrt(0.5 * (got.cov[0, 0] + got.cov[1, 1])))
    assert 1.2 < float(np.mean(z2)) < 2.5
    sd = float(np.mean(sds))
    assert 5.0 < sd < 80.0  # a useful measurement: a walker's start lag is ~250 mm/s


def test_a_range_bias_on_the_walls_does_not_read_as_motion() -> None:
    # A constant range bias moves each return along its beam, so off its wall's line by
    # bias * cos(incidence), which changes across an asymmetric sweep as a velocity would
    # (measured before the fit had a bias per wall: 90-190 mm/s for a node standing near
    # the left wall with 10 mm biases). Noise-free, standing.
    _, scene = paper_scene()
    scene.bias_mm[scene.names["walls"]] = 10.0
    rev = synth_revolution(scene, (1300.0, 3720.0, HEADING), None)
    got = _fit(rev, xy0=(1300.0, 3720.0), v0=(0.0, 0.0))
    assert got is not None
    np.testing.assert_allclose(got.velocity_mm_s, (0.0, 0.0), atol=5.0)


def test_clutter_in_front_of_a_wall_is_rejected() -> None:
    _, scene = paper_scene()
    # A cabinet 40 mm in front of the right wall and a box in the room.
    scene.add_polygon("cabinet", [(5930.0, 3000.0), (5930.0, 4200.0), (5970.0, 4200.0)])
    scene.add_polygon("box", [(900.0, 5200.0), (1500.0, 5200.0), (1500.0, 5600.0), (900.0, 5600.0)])
    v = (900.0, -400.0)
    rev = synth_revolution(scene, (2600.0, 3700.0, HEADING), None, velocity_mm_s=v)
    got = _fit(rev, xy0=(2600.0, 3700.0), v0=(700.0, -300.0))
    assert got is not None
    np.testing.assert_allclose(got.velocity_mm_s, v, atol=8.0)


def test_parallel_walls_only_give_nothing() -> None:
    # A corridor: two long parallel walls, the along-corridor velocity is not observed.
    scene = Scene()
    walls = np.array([[[-5000.0, 0.0], [5000.0, 0.0]], [[5000.0, 2000.0], [-5000.0, 2000.0]]])
    scene.add_segments("walls", walls)
    rev = synth_revolution(scene, (0.0, 1000.0, 0.0), None, velocity_mm_s=(1000.0, 0.0))
    txy = np.zeros((0, 2))
    got = wall_velocity(
        rev.t_s, rev.angle_deg, rev.distance_mm, t0=0.0, xy0=np.array([0.0, 1000.0]),
        v0=np.zeros(2), heading_deg=0.0, omega_deg_s=0.0, walls=walls, target_xy=txy,
        target_half_mm=np.zeros(0),
    )  # fmt: skip
    assert got is None


def test_no_walls_or_no_returns_give_nothing() -> None:
    _, scene = paper_scene()
    rev = synth_revolution(scene, (2600.0, 3700.0, HEADING), None)
    assert _fit(rev, xy0=(2600.0, 3700.0), v0=(0.0, 0.0), walls=WALLS[:1]) is None
    empty = replace(rev, distance_mm=np.zeros_like(rev.distance_mm))
    assert _fit(empty, xy0=(2600.0, 3700.0), v0=(0.0, 0.0)) is None
    # A prediction far off the walls: no return lies near a wall line.
    assert _fit(rev, xy0=(2600.0, 3700.0), v0=(0.0, 0.0), heading_deg=HEADING + 45.0) is None


@settings(max_examples=60, deadline=None)
@given(
    gate=st.floats(-10.0, 200.0),
    margin=st.floats(-10.0, 500.0),
    n_min=st.integers(-2, 30),
    angle=st.floats(-10.0, 120.0),
    scale=st.floats(-1.0, 10.0),
    omega=st.floats(-1.0, 10.0),
    iters=st.integers(-1, 5),
    search=st.floats(-10.0, 800.0),
)
def test_config_is_validated(  # noqa: PLR0917 - hypothesis passes the fields by keyword
    gate: float,
    margin: float,
    n_min: int,
    angle: float,
    scale: float,
    omega: float,
    iters: int,
    search: float,
) -> None:
    ok = (
        gate > 0 and margin >= 0 and n_min >= 3 and 0 < angle <= 90 and scale > 0 and omega > 0
        and iters >= 1 and search > 0
    )  # fmt: skip
    kw = {
        "gate_mm": gate, "end_margin_mm": margin, "min_returns_per_wall": n_min,
        "min_wall_angle_deg": angle, "cov_scale": scale, "omega_sigma_deg_s": omega,
        "irls_iterations": iters, "search_mm": search,
    }  # fmt: skip
    if ok:
        WallMotionConfig(**kw)  # type: ignore[arg-type]
    else:
        with pytest.raises(EstimationError):
            WallMotionConfig(**kw)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- the kernel


def _oracle_case(seed: int) -> tuple[Revolution, dict[str, object]]:
    """A seeded revolution and prediction: a pose anywhere in the paper room, walking or
    standing, the prediction off in position, velocity, heading and rate, sometimes with
    clutter, wall biases, a widened gate or a config off its defaults."""
    rng = np.random.default_rng(seed)
    _, scene = paper_scene()
    if seed % 3 == 0:
        scene.add_polygon("cabinet", [(5930.0, 3000.0), (5930.0, 4200.0), (5970.0, 4200.0)])
    if seed % 4 == 1:
        scene.bias_mm[scene.names["walls"]] = float(rng.uniform(-15.0, 15.0))
    x, y = float(rng.uniform(900.0, 5000.0)), float(rng.uniform(900.0, 6700.0))
    heading = float(rng.uniform(0.0, 360.0))
    v = (float(rng.normal(0.0, 800.0)), float(rng.normal(0.0, 800.0))) if seed % 2 else (0, 0)
    rev = synth_revolution(
        scene, (x, y, heading), rng, t0=seed / 6.0, velocity_mm_s=(float(v[0]), float(v[1]))
    )
    cfg = None if seed % 5 else WallMotionConfig(irls_iterations=1 + seed % 4, gate_mm=60.0)
    txy, half = _targets()
    t_mid = float(0.5 * (rev.t_s[0] + rev.t_s[-1]))
    # The synthetic revolution's pose is at t0 (its first sample); the prediction at t_mid.
    xy_mid = np.array([x, y]) + np.array(v, dtype=float) * (t_mid - seed / 6.0)
    kw: dict[str, object] = {
        "t0": t_mid,
        "xy0": xy_mid + rng.normal(0.0, 40.0, 2),
        "v0": np.array(v, dtype=float) + rng.normal(0.0, 200.0, 2),
        # every sixth a heading 2-3 deg off (beyond the linearised model's 1 deg)
        "heading_deg": heading + float(rng.normal(0.0, 0.3)) + (2.5 if seed % 6 == 2 else 0),
        "omega_deg_s": float(rng.normal(0.0, 3.0)),
        "walls": WALLS[:3] if seed % 6 == 4 else WALLS[1:3] if seed % 8 == 7 else WALLS,
        "target_xy": txy,
        "target_half_mm": half,
        "position_sigma_mm": float(rng.uniform(0.0, 60.0)),
        "config": cfg,
    }
    return rev, kw


@pytest.mark.parametrize("seed", range(24))
def test_the_kernel_is_the_numpy_oracle(seed: int) -> None:
    """The compiled fit gives the numpy version's result (tests/core/_naive_wall_motion.py)
    to rounding: the same returns, walls and weights; the sums in another order."""
    rev, kw = _oracle_case(seed)
    got = wall_velocity(rev.t_s, rev.angle_deg, rev.distance_mm, **kw)  # type: ignore[arg-type]
    want = naive_wall_velocity(rev.t_s, rev.angle_deg, rev.distance_mm, **kw)  # type: ignore[arg-type]
    assert (got is None) == (want is None)
    if got is None or want is None:
        return
    assert (got.n_returns, got.n_walls) == (want.n_returns, want.n_walls)
    np.testing.assert_allclose(got.velocity_mm_s, want.velocity_mm_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(got.cov, want.cov, rtol=1e-8, atol=1e-9)
    for name in ("t_s", "heading_error_deg", "heading_deg", "heading_sigma_deg", "rms_mm"):
        assert getattr(got, name) == pytest.approx(getattr(want, name), rel=1e-9, abs=1e-9), name


def test_the_oracle_cases_reach_every_outcome() -> None:
    """The cases above are fits of several kinds, not all None or all alike."""
    outcomes = set()
    for seed in range(24):
        rev, kw = _oracle_case(seed)
        got = naive_wall_velocity(rev.t_s, rev.angle_deg, rev.distance_mm, **kw)  # type: ignore[arg-type]
        outcomes.add("none" if got is None else f"{got.n_walls} walls")
    assert {"none", "2 walls", "3 walls", "4 walls"} <= outcomes, outcomes


def test_gauss_jordan_solves_and_inverts_like_lapack() -> None:
    rng = np.random.default_rng(11)
    for p in (1, 2, 5, 12):
        a = rng.normal(size=(p, p))
        N = a @ a.T + 0.1 * np.eye(p)
        b = rng.normal(size=p)
        ok, x, inv = _gauss_jordan(N, b, True)
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(N, b), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(inv, np.linalg.inv(N), rtol=1e-10, atol=1e-12)
        ok, x2, none = _gauss_jordan(N, b, False)
        assert ok and none.shape == (0, 0)
        np.testing.assert_array_equal(x2, x)
    # A zero pivot even after the row exchange: singular, as LAPACK reports it.
    singular = np.array([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]])
    assert not _gauss_jordan(singular, np.ones(3), True)[0]
    # A zero on the diagonal that a row exchange removes.
    swap = np.array([[0.0, 1.0], [1.0, 0.0]])
    ok, x, _ = _gauss_jordan(swap, np.array([2.0, 3.0]), False)
    assert ok and x.tolist() == [3.0, 2.0]


def test_median_and_huber_weights_are_the_numpy_versions() -> None:
    rng = np.random.default_rng(12)
    for m in (1, 2, 3, 7, 8, 500, 501):
        v = rng.normal(0.0, 3.0, m)
        assert _upper_median(v) == float(np.partition(v, m // 2)[m // 2])
        ties = np.round(v)  # repeated values, a sorted and a reversed input
        for t in (ties, np.sort(ties), np.sort(ties)[::-1].copy(), np.zeros(m)):
            assert _upper_median(t) == float(np.partition(t, m // 2)[m // 2])
        w0 = rng.uniform(0.1, 1.0, m)
        z = rng.standard_t(2.0, m) * 3.0
        out = np.empty(m)
        _huber_weights(z, w0, out)
        np.testing.assert_array_equal(out, _huber(z, w0))
