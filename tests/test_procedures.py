"""Installer procedures: the data a calibration is computed from (lidar_ips.procedures)."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.calibration import PointCapture, WalkCapture, calibrate
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.x2 import PacketBatch, StreamDecoder
from lidar_ips.errors import CalibrationError
from lidar_ips.procedures import (
    POINT_CHECK_TOLERANCE_MM,
    check_capture_position,
    consensus,
    pinned_observations,
    point_capture,
    points_calibration,
    track_capture,
    walk_capture,
)
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render

MISSURVEYED_SEED = 128
"""An installation of the accuracy benchmark whose plate C is surveyed 79 mm off (-37, -70):
the uncalibrated engine standing on mark N drifted 70 mm and read C 40-90 mm long there."""


@cache
def _scene(seed: int = MISSURVEYED_SEED) -> Scene:
    return build_scene("paper-room", seed=seed)


def _static(scene: Scene, point: str, seconds: float = 3.0, seed: int = 7) -> Capture:
    mark = next(p for p in scene.calibration_points if p.id == point)  # the true floor mark
    traj = parse_path(f"static:{mark.x},{mark.y}", scene.site, node_id="cart-1")
    return render(scene, "cart-1", traj, seconds, seed=seed)


def _batches(cap: Capture) -> list[PacketBatch]:
    dec = StreamDecoder()
    return [dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()]


def _range_errors(
    scene: Scene, cap: Capture, obs: list[RangeObservation]
) -> dict[str, list[float]]:
    """Observed range minus the simulator's true range model (scale and surface bias), per
    reference id. The rough surface's incidence bias is left in (a few mm)."""
    ids = [r.id for r in scene.site.reference_points]
    true = {r.id: r for r in scene.references}
    scale = scene.range_scale["cart-1"]
    out: dict[str, list[float]] = {i: [] for i in ids}
    for o in obs:
        ref = true[ids[o.ref_index]]
        x, y, _ = cap.truth_at(np.array([o.t_s]))
        d = float(np.hypot(x[0] - ref.x, y[0] - ref.y))
        out[ref.id].append(o.range_mm - (d * (1.0 + scale) + ref.bias_mm))
    return out


def _survey_error_mm(scene: Scene, ref_id: str) -> float:
    s = scene.site.reference(ref_id)
    t = next(r for r in scene.references if r.id == ref_id)
    return float(np.hypot(s.x - t.x, s.y - t.y))


def test_the_missurveyed_installation_is_what_the_tests_say() -> None:
    assert _survey_error_mm(_scene(), "C") > 70.0


@pytest.mark.parametrize("point", ["N", "G", "H"])
def test_a_mark_searched_around_itself_reads_the_plates_not_their_walls(point: str) -> None:
    scene = _scene()
    cap = _static(scene, point)
    cp = scene.site.calibration_point(point)
    obs = pinned_observations(scene.site, _batches(cap), (cp.x, cp.y), 90.0)
    err = _range_errors(scene, cap, obs)
    for ref_id, e in err.items():
        assert len(e) >= 12, f"{ref_id}: found in {len(e)} of 18 revolutions"
        # the wall behind a plate reads +60..150 mm; the plates' own noise is a few mm at 3-5 m
        assert abs(float(np.median(e))) < 15.0, (ref_id, np.round(e, 1))
        assert np.mean(np.abs(e) > 50.0) <= 0.15, (ref_id, np.round(e, 1))


def test_point_capture_keeps_the_observations_of_the_pinned_search() -> None:
    scene = _scene()
    cap = _static(scene, "N")
    pc = point_capture(scene.site, "N", [("n.x2t", _batches(cap))], node_id=None, heading_deg=90.0)
    assert isinstance(pc, PointCapture)
    assert (pc.x, pc.y) == (
        scene.site.calibration_point("N").x,
        scene.site.calibration_point("N").y,
    )
    assert pc.sources == ("n.x2t",)
    err = _range_errors(scene, cap, list(pc.observations))
    assert all(abs(float(np.median(e))) < 15.0 for e in err.values())
    times = [o.t_s for o in pc.observations]
    assert times == sorted(times)


def test_point_capture_without_a_heading_takes_the_engines() -> None:
    scene = _scene(3)
    cap = _static(scene, "L")
    given_h = point_capture(scene.site, "L", [("l", _batches(cap))], node_id=None, heading_deg=90.0)
    found_h = point_capture(scene.site, "L", [("l", _batches(cap))], node_id=None, heading_deg=None)
    assert len(found_h.observations) >= 0.9 * len(given_h.observations)
    a = np.mean([o.range_mm for o in given_h.observations if o.ref_index == 0])
    b = np.mean([o.range_mm for o in found_h.observations if o.ref_index == 0])
    assert abs(a - b) < 3.0


def test_point_capture_names_an_unknown_point() -> None:
    scene = _scene(3)
    with pytest.raises(CalibrationError, match="not a calibration point"):
        point_capture(scene.site, "ZZ", [], node_id=None, heading_deg=90.0)


def _obs(ref: int, r: float, sigma: float = 2.0, t: float = 0.0) -> RangeObservation:
    return RangeObservation(ref, t, r, 0.0, sigma, 0.1, 3, 1.0)


def test_consensus_drops_a_different_surface_and_keeps_the_rest() -> None:
    rng = np.random.default_rng(5)
    good = [_obs(0, 4000.0 + rng.normal(0, 3), t=0.1 * k) for k in range(17)]
    wall = _obs(0, 4110.0, t=2.0)  # the wall behind the plate
    other = [_obs(1, 3000.0 + rng.normal(0, 3), t=0.1 * k + 0.05) for k in range(10)]
    kept, dropped = consensus([*good, wall, *other])
    assert dropped == 1
    assert wall not in kept
    assert len(kept) == 27
    assert [o.t_s for o in kept] == sorted(o.t_s for o in kept)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2),
            st.floats(200.0, 8000.0, allow_nan=False),
            st.floats(0.5, 50.0, allow_nan=False),
        ),
        max_size=40,
    )
)
def test_consensus_keeps_a_subset_within_its_bound(rows: list[tuple[int, float, float]]) -> None:
    obs = [_obs(i, r, s, t=float(k)) for k, (i, r, s) in enumerate(rows)]
    kept, dropped = consensus(obs)
    assert len(kept) + dropped == len(obs)
    assert all(o in obs for o in kept)
    for ref in {o.ref_index for o in obs}:
        group = [o for o in obs if o.ref_index == ref]
        mine = [o for o in kept if o.ref_index == ref]
        assert mine, "the median's own neighbourhood is never emptied"
        med = float(np.median([o.range_mm for o in group]))
        # every observation within its own sigma of the median is kept
        assert all(o in mine for o in group if abs(o.range_mm - med) <= o.sigma_mm)


def test_walks_are_tracked_with_the_points_calibration() -> None:
    scene = _scene()
    site = scene.site
    points = [
        point_capture(site, p, [(p, _batches(_static(scene, p, seed=11 + k)))], node_id=None,
                      heading_deg=90.0)
        for k, p in enumerate(("N", "L", "G", "H"))
    ]  # fmt: skip
    cal = points_calibration(site, points)
    assert cal is not None and cal.method == "joint"
    traj = parse_path("loop:N,L,G,H;speed=1000;dwell=0", site, node_id="cart-1")
    cap = render(scene, "cart-1", traj, 8.0, seed=21)
    start = (float(traj.pose(np.array([0.0]))[0][0]), float(traj.pose(np.array([0.0]))[1][0]))
    raw = walk_capture(
        site, "walk", _batches(cap), node_id=None, initial_xy=start, heading_deg=90.0
    )
    calibrated = walk_capture(
        site, "walk", _batches(cap), node_id=None, initial_xy=start, heading_deg=90.0,
        calibration=cal,
    )  # fmt: skip

    def pose_error(w: WalkCapture) -> float:
        errs = []
        for ep in w.epochs:
            assert ep.initial_xy is not None
            t = np.mean([o.t_s for o in ep.observations])
            x, y, _ = cap.truth_at(np.array([t]))
            errs.append(np.hypot(ep.initial_xy[0] - x[0], ep.initial_xy[1] - y[0]))
        return float(np.median(errs))

    # the epochs' start poses come from the calibrated track: closer to the truth
    assert len(calibrated.epochs) >= len(raw.epochs) - 2
    assert pose_error(calibrated) < pose_error(raw)
    # the observations stay raw (the calibration is fitted to them)
    recs = track_capture(
        site, _batches(cap), node_id=None, initial_xy=start, heading_deg=90.0, calibration=cal
    )
    assert all(o.range_mm > 0 for r in recs for o in r.observations)


def test_points_calibration_is_none_when_the_points_cannot_determine_one() -> None:
    scene = _scene(3)
    one = point_capture(
        scene.site, "N", [("n", _batches(_static(scene, "N")))], node_id=None, heading_deg=90.0
    )
    assert points_calibration(scene.site, [one]) is None


def test_a_plate_mounted_off_its_surveyed_facing_is_calibrated_to_its_true_facing() -> None:
    """The issue's calibration estimates the plates' facing angles: plate A's survey says it
    faces 6 deg away from where it was mounted. Its face lines, fitted per revolution from
    the returns alone (the extraction's prior on the surveyed facing removed), put it back
    within a degree and a half; B and C stay at their (right) surveyed facings."""
    scene = _scene(3)
    true = {r.id: r.facing_deg for r in scene.references}
    refs = tuple(
        replace(r, facing_deg=(r.facing_deg or 0.0) + 6.0) if r.id == "A" else r
        for r in scene.site.reference_points
    )
    site = replace(scene.site, reference_points=refs)
    points = [
        point_capture(site, p, [(p, _batches(_static(scene, p, seed=11 + k)))], node_id=None,
                      heading_deg=90.0)
        for k, p in enumerate(("N", "L", "G", "H"))
    ]  # fmt: skip
    traj = parse_path("loop:N,L,G,H;speed=1000;dwell=0", site, node_id="cart-1")
    cap = render(scene, "cart-1", traj, 15.0, seed=21)
    start = (float(traj.pose(np.array([0.0]))[0][0]), float(traj.pose(np.array([0.0]))[1][0]))
    walk = walk_capture(
        site, "walk", _batches(cap), node_id=None, initial_xy=start, heading_deg=90.0,
        calibration=points_calibration(site, points),
    )  # fmt: skip
    cal = calibrate(site, points, [walk], method="joint")
    for r in cal.references:
        assert r.facing_estimated and r.facing_deg is not None and r.facing_sigma_deg is not None
        err = math.remainder(r.facing_deg - (true[r.ref_id] or 0.0), 360.0)
        print(f"{r.ref_id}: facing {r.facing_deg:.2f} +- {r.facing_sigma_deg:.2f}, {err:+.2f} off")
        assert abs(err) < 1.5
        assert r.facing_sigma_deg < 1.0
    assert not any("facing" in m for m in cal.not_determined)


# --------------------------------------------------------------------------- captures checked


def test_a_capture_of_another_point_is_refused_naming_both() -> None:
    # Before: one point's capture given for four points moved a reference by 180 mm.
    scene = _scene(3)
    cap = _static(scene, "G")
    with pytest.raises(CalibrationError, match=r"point N: g\.x2t: the scan puts the node") as e:
        point_capture(scene.site, "N", [("g.x2t", _batches(cap))], node_id=None, heading_deg=90.0)
    assert "looks like a capture of point G" in str(e.value)
    assert f"tolerance {POINT_CHECK_TOLERANCE_MM:g} mm" in str(e.value)


def test_the_capture_of_the_point_itself_passes_the_check() -> None:
    scene = _scene(3)
    pc = point_capture(
        scene.site, "G", [("g.x2t", _batches(_static(scene, "G")))], node_id=None, heading_deg=90.0
    )
    assert pc.observations


@pytest.mark.parametrize("heading", [90.0, None])
def test_an_empty_capture_is_an_error_naming_the_point(heading: float | None) -> None:
    # Before: `calibrate --point H empty.x2t` exited 0.
    scene = _scene(3)
    with pytest.raises(CalibrationError, match=r"point H: empty\.x2t: no (fix|reference obs)"):
        point_capture(scene.site, "H", [("empty.x2t", [])], node_id=None, heading_deg=heading)


def test_a_capture_that_observes_nothing_is_an_error() -> None:
    # A capture of another room: the node sees walls, never the references.
    scene = _scene(3)
    far = replace(
        scene.site,
        reference_points=tuple(
            replace(r, x=r.x + 50_000.0, y=r.y + 50_000.0) for r in scene.site.reference_points
        ),
        outline=None,
    )
    cap = _static(scene, "H")
    with pytest.raises(CalibrationError, match=r"point H: h\.x2t: no (fix|reference observed)"):
        point_capture(far, "H", [("h.x2t", _batches(cap))], node_id=None, heading_deg=90.0)


def test_check_capture_position_names_the_point_and_the_distance() -> None:
    site = _scene(3).site
    cp = site.calibration_point("H")
    check_capture_position(site, "H", "h.x2t", (cp.x + POINT_CHECK_TOLERANCE_MM, cp.y))
    with pytest.raises(CalibrationError, match=r"point H: h\.x2t: .* 260 mm from the point"):
        check_capture_position(site, "H", "h.x2t", (cp.x, cp.y + 260.0))
