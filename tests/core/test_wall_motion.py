"""Wall motion: the velocity from one revolution's wall returns (core/wall_motion.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from _scan_synth import ROOM_OUTLINE, Scene, paper_scene, synth_revolution
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.geometry import polygon_segments
from lidar_ips.core.wall_motion import WallMotionConfig, WallVelocity, wall_velocity
from lidar_ips.core.x2 import Revolution
from lidar_ips.errors import EstimationError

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
