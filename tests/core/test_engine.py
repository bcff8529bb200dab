"""The engine end to end on the simulator: bytes in, poses out (lidar_ips.core.engine)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lidar_ips.core.engine import (
    EngineBatchError,
    EngineConfig,
    PositioningEngine,
    process_revolutions,
)
from lidar_ips.core.extraction import serve
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.site import NodeConfig, Site
from lidar_ips.core.wall_motion import WallMotionConfig
from lidar_ips.core.x2 import PacketBatch, Revolution, RevolutionAssembler, StreamDecoder
from lidar_ips.errors import EstimationError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import Trajectory, parse_path
from lidar_ips.sim.x2_emulator import Capture, render


@cache
def _scene(variant: str = "nominal", seed: int = 3) -> Scene:
    return build_scene("paper-room", seed=seed, variant=variant)


def _capture(scene: Scene, path: str, seconds: float, seed: int = 1) -> Capture:
    traj = parse_path(path, scene.site, node_id="cart-1")
    return render(scene, "cart-1", traj, seconds, seed=seed)


def _batch(cap: Capture) -> PacketBatch:
    dec = StreamDecoder()
    a = dec.feed_many([(p, t) for t, p in cap.records])
    return PacketBatch.concat([a, dec.finish()])


def _run(engine: PositioningEngine, cap: Capture) -> list[PoseRecord]:
    return engine.feed(_batch(cap)) + engine.finish()


def _errors(recs: list[PoseRecord], cap: Capture, t_min: float = 0.0) -> npt.NDArray[np.float64]:
    fixes = [r for r in recs if r.has_fix and r.t_s >= t_min]
    t = np.array([r.t_s for r in fixes])
    x, y, _ = cap.truth_at(t)
    ex = np.array([r.x_mm for r in fixes]) - x
    ey = np.array([r.y_mm for r in fixes]) - y
    return np.asarray(np.hypot(ex, ey), dtype=np.float64)


def _ideal_truth_site() -> tuple[Scene, Site]:
    """An error-free installation and its true site: the engine must be exact up to noise."""
    scene = build_scene("paper-room", seed=3, variant="ideal")
    return scene, scene.true_site()


def test_static_node_with_a_perfect_map_is_located_to_a_millimetre() -> None:
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "static:M", 6.0)
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, use_rpum=False))
    recs = _run(eng, cap)
    err = _errors(recs, cap, t_min=4.0)
    assert err.size > 10
    assert float(np.mean(err)) < 1.0


def test_one_pose_per_revolution_in_time_order_and_causal() -> None:
    scene = _scene()
    cap = _capture(scene, "static:M", 4.0)
    eng = PositioningEngine(scene.site, "cart-1", config=EngineConfig(use_ec=False))
    recs = _run(eng, cap)
    n_rev = len(cap.ring_starts.t_s) if hasattr(cap.ring_starts, "t_s") else None
    t = np.array([r.t_s for r in recs])
    assert np.all(np.diff(t) >= 0)
    assert t[-1] <= cap.truth.t_s[-1] + 1e-9  # never later than the data it used
    if n_rev is not None:
        assert len(recs) >= n_rev
    assert {r.quality for r in recs} <= {"ok", "degraded", "coasting", "acquiring", "reinit"}
    # once tracking, most revolutions fuse all three references (a 160 mm plate at 4.5 m is
    # two or three beams, and uncalibrated a 30 mm survey error puts the predicted plate beside
    # the real one: such misses, ~1 in 4 here, are carried by the track)
    settled = [r for r in recs if r.t_s > 1.0]
    ok = [r for r in settled if r.quality == "ok"]
    assert len(ok) >= 0.6 * len(settled)
    assert all(set(r.refs_used) == {"A", "B", "C"} for r in ok)


def test_uncalibrated_static_error_is_the_survey_error() -> None:
    scene = _scene()
    cap = _capture(scene, "static:M", 5.0)
    eng = PositioningEngine(scene.site, "cart-1", config=EngineConfig(use_ec=False))
    err = _errors(_run(eng, cap), cap, t_min=3.0)
    # 30 mm survey errors of the references do not average away (accuracy.md section 2)
    assert 1.0 < float(np.median(err)) < 120.0


def test_no_calibration_runs_uncalibrated_whatever_the_config_says() -> None:
    # `locate` without --calibration and a gateway node without a calibration in force pass
    # no calibration with the default config (use_ec=True): the engine must run as
    # uncalibrated (the survey's error weighs the ranges), not apply the identity model.
    scene = _scene()
    cap = _capture(scene, "line:1300,3720,3840,3720;wait=1;accel=1500;gait", 6.0)
    default = PositioningEngine(scene.site, "cart-1")
    assert default.config.use_ec is False
    plain = PositioningEngine(scene.site, "cart-1", config=EngineConfig(use_ec=False))
    got, want = _run(default, cap), _run(plain, cap)
    assert [_exact(r) for r in got] == [_exact(r) for r in want]
    settled = [r for r in got if r.t_s > 1.0]
    assert sum(r.quality == "ok" for r in settled) >= 0.75 * len(settled)


def test_pose_is_found_from_the_scan_alone_without_initial_pose_or_heading() -> None:
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "static:K", 5.0)
    eng = PositioningEngine(site, None, config=EngineConfig(use_ec=False))
    recs = _run(eng, cap)
    fixes = [r for r in recs if r.has_fix]
    assert fixes, eng.events
    assert fixes[0].t_s < 2.6  # within about two seconds of data
    assert float(np.mean(_errors(recs, cap, t_min=4.0))) < 2.0
    assert abs((fixes[-1].heading_deg - 90.0 + 180.0) % 360.0 - 180.0) < 0.5


def test_walking_node_is_tracked_in_real_time() -> None:
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "line:1300,3720,3840,3720;wait=1.5;accel=1500", 5.5)
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False))
    recs = _run(eng, cap)
    fixes = [r for r in recs if r.has_fix and 2.5 < r.t_s < 3.3]  # cruising at 1.4 m/s
    err = _errors(fixes, cap)
    assert err.size >= 4
    # a per-revolution solution would lag ~117 mm behind (accuracy.md section 3)
    assert float(np.median(err)) < 40.0


def test_wall_velocity_takes_the_lag_out_of_a_start() -> None:
    """A 1.5 m/s^2 start on an error-free installation: the velocity measured from the walls
    each revolution (core/wall_motion.py) takes the track out of the stationary model and
    onto the node's speed within a revolution or two; ranges alone leave it lagging."""
    scene, site = _ideal_truth_site()
    errs: dict[bool, list[float]] = {True: [], False: []}
    for seed, y in enumerate((3050, 3720, 4420)):
        cap = _capture(scene, f"line:1300,{y},3840,{y};wait=1.5;accel=1500;gait", 4.0, seed)
        for on in (True, False):
            cfg = EngineConfig(use_ec=False)
            if not on:
                cfg = replace(cfg, wall_motion=None)
            eng = PositioningEngine(site, "cart-1", config=cfg)
            recs = _run(eng, cap)
            fixes = [r for r in recs if r.has_fix and 2.0 < r.t_s < 3.3]  # ramp end, cruise
            errs[on] += _errors(fixes, cap).tolist()
            fused = [r.velocity for r in fixes if r.velocity is not None]
            if on:
                assert len(fused) >= len(fixes) - 1
                assert all(v.n_walls >= 3 for v in fused)
            else:
                assert not fused
    with_walls, without = float(np.mean(errs[True])), float(np.mean(errs[False]))
    print(f"start and cruise: {with_walls:.1f} mm with wall velocities, {without:.1f} without")
    assert with_walls < 0.5 * without
    assert with_walls < 15.0


@dataclass(frozen=True)
class _StandThenTurn(Trajectory):
    """Stands ``wait_s``, then turns on the spot, reaching ``rate`` at 360 deg/s^2."""

    x: float
    y: float
    heading_deg: float
    rate_deg_s: float
    wait_s: float = 2.0
    accel_deg_s2: float = 360.0

    def pose(self, t_s: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        tau = np.maximum(t - self.wait_s, 0.0)
        sgn, a = math.copysign(1.0, self.rate_deg_s), self.accel_deg_s2
        ta = abs(self.rate_deg_s) / a
        ramp = 0.5 * sgn * a * np.minimum(tau, ta) ** 2
        turn = ramp + self.rate_deg_s * np.maximum(tau - ta, 0.0)
        return (
            np.full(t.size, self.x),
            np.full(t.size, self.y),
            np.mod(self.heading_deg + turn, 360.0),
        )

    @property
    def motion_end_s(self) -> float:
        return math.inf


@pytest.mark.parametrize(("xy", "rate"), [((1750.0, 3720.0), -120.0), ((3390.0, 4420.0), 180.0)])
def test_a_cart_turning_on_the_spot_keeps_its_fix(xy: tuple[float, float], rate: float) -> None:
    """Stands, then turns (the issue: "a cart turning on the spot keeps its fix"), on an
    uncalibrated installation (its survey errors: some 20 mm). The wall velocity must not
    read the turn as motion: core/wall_motion.py leaves turns alone (measured without that:
    fixes 100-160 mm off in these turns)."""
    scene = _scene()
    cap = render(scene, "cart-1", _StandThenTurn(xy[0], xy[1], 90.0, rate), 7.0, seed=2)
    worst: dict[bool, float] = {}
    for on in (True, False):
        cfg = EngineConfig(
            use_ec=False, use_rpum=False, wall_motion=WallMotionConfig() if on else None
        )
        eng = PositioningEngine(scene.site, "cart-1", config=cfg, initial_xy=xy, heading_deg=90.0)
        recs = _run(eng, cap)
        turning = [r for r in recs if r.t_s > 2.0]
        err = _errors(turning, cap)
        assert err.size == len(turning)  # a fix in every revolution of the turn
        assert not any(r.quality == "reinit" for r in turning)
        _, _, h = cap.truth_at(np.array([r.t_s for r in turning[-5:]]))
        dh = (np.array([r.heading_deg for r in turning[-5:]]) - h + 180.0) % 360.0 - 180.0
        assert float(np.max(np.abs(dh))) < 3.0  # at 120-180 deg/s, 10 ms is 1.2-1.8 deg
        worst[on] = float(np.max(err))
    print(
        f"worst fix turning: {worst[True]:.0f} mm with wall velocities, {worst[False]:.0f} without"
    )
    assert worst[True] < 60.0
    assert worst[True] < worst[False] + 10.0


@pytest.mark.parametrize("rate", [90.0, -180.0])
def test_a_node_turning_from_the_start_is_acquired_and_tracked(rate: float) -> None:
    """Acquisition while turning on the spot: the rate is read from two revolutions' range
    profiles, the revolutions de-skewed to one heading and matched without the heading the
    node started at. Without it (``acquire_turn_deg_s`` beyond any turn) the scan match
    sees a scan turned 15-30 deg per revolution and finds no pose for seconds."""
    scene, site = _ideal_truth_site()
    cap = _capture(scene, f"turn:M;rate={rate}", 4.0)
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    eng = PositioningEngine(site, "cart-1", config=cfg)
    recs = _run(eng, cap)
    fixes = [r for r in recs if r.has_fix]
    assert fixes, eng.events
    assert fixes[0].t_s < 0.8  # the third revolution
    assert any("while turning" in e for e in eng.events)
    assert float(np.max(_errors(recs, cap))) < 15.0
    t = np.array([r.t_s for r in fixes])
    _, _, h = cap.truth_at(t)
    dh = (np.array([r.heading_deg for r in fixes]) - h + 180.0) % 360.0 - 180.0
    assert float(np.max(np.abs(dh))) < 6.0  # the first revolutions settle the rate
    assert float(np.max(np.abs(dh[-10:]))) < 4.0  # at 180 deg/s, 20 ms of the turn is 3.6 deg
    assert len(fixes) >= 0.9 * len([r for r in recs if r.t_s >= fixes[0].t_s])
    still = PositioningEngine(site, "cart-1", config=replace(cfg, acquire_turn_deg_s=1e9))
    late = [r.t_s for r in _run(still, cap) if r.has_fix]
    assert not late or late[0] > 3.0


@pytest.mark.parametrize("path", ["line:700,3720,5200,3720;gait", "line:2600,6300,2600,1200;gait"])
def test_a_node_walking_from_the_start_is_acquired_at_its_pose_and_speed(path: str) -> None:
    """No heading, no initial pose, walking at 1.4 m/s from the first revolution (a gateway
    restarted under a moving cart). The walls around the first one-revolution fix give the
    velocity; the revolution is de-skewed by it before the fix is verified, and the track
    starts at that velocity. Without it (``acquire_moving_mm_s`` beyond any walk) the first
    fix carried the revolution's travel: 110-190 mm off on this scene."""
    scene, site = _ideal_truth_site()
    site = replace(site, nodes=(NodeConfig("cart-1"),))
    cap = _capture(scene, path, 3.2)
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    eng = PositioningEngine(site, "cart-1", config=cfg)
    recs = _run(eng, cap)
    fixes = [r for r in recs if r.has_fix]
    assert fixes, eng.events
    assert fixes[0].t_s < 2.2  # the issue: a pose within about two seconds of data
    assert any("moving at" in e for e in eng.events), eng.events
    err = _errors(recs, cap)
    assert err[0] < 10.0
    assert float(np.max(err)) < 25.0
    skewed = PositioningEngine(site, "cart-1", config=replace(cfg, acquire_moving_mm_s=1e9))
    err_skewed = _errors(_run(skewed, cap), cap)
    assert err_skewed.size == 0 or err_skewed[0] > 60.0


def test_state_round_trip_continues_the_track() -> None:
    """Export mid-stream (mid-revolution), import into a fresh engine, continue: the same
    poses to the last bit."""
    scene = _scene()
    cap = _capture(scene, "static:M", 4.0)
    batch = _batch(cap)
    rings = np.flatnonzero(batch.ring_start)
    split = int(rings[len(rings) // 2]) + 7  # inside a revolution: its packets travel along
    cfg = EngineConfig(use_ec=False)
    whole = PositioningEngine(scene.site, "cart-1", config=cfg)
    ref = whole.feed(batch) + whole.finish()
    first = PositioningEngine(scene.site, "cart-1", config=cfg)
    a = first.feed(batch.select_packets(0, split))
    state = json.loads(json.dumps(first.to_state()))
    second = PositioningEngine.from_state(state, scene.site, config=cfg)
    b = second.feed(batch.select_packets(split, batch.n_packets)) + second.finish()
    got = a + b
    assert len(got) == len(ref)
    for r1, r2 in zip(ref, got, strict=True):
        assert r1.t_s == pytest.approx(r2.t_s, abs=1e-9)
        if r1.has_fix:
            assert r1.x_mm == pytest.approx(r2.x_mm, abs=1e-9)
            assert r1.y_mm == pytest.approx(r2.y_mm, abs=1e-9)
            assert r1.refs_used == r2.refs_used


def _exact(r: PoseRecord) -> tuple[object, ...]:
    """Everything a pose publishes, as bits (NaN compared as equal)."""
    nums = np.array([r.t_s, r.x_mm, r.y_mm, r.heading_deg, r.sigma_mm, r.residual_rms_mm])
    return (
        nums.tobytes(), np.asarray(r.cov).tobytes(), r.refs_used, r.quality, r.revolution,
        r.statuses, tuple(dataclasses.astuple(o) for o in r.observations).__repr__(),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("path", "seconds", "revs"),
    [
        ("static:M", 3.0, range(1, 16)),  # every moment of the acquisition
        ("turn:M;rate=90", 3.0, range(1, 16)),  # acquiring while turning (the turn prior)
        ("static:M", 7.0, range(26, 30)),  # re-acquiring after a pause (the reacquire prior)
    ],
)
def test_a_state_taken_at_any_revolution_continues_exactly(
    path: str, seconds: float, revs: range
) -> None:
    """The gateway checkpoints engines at any moment: mid-acquisition (the revolutions
    gathered for the scan match, the match's prior), mid-turn and mid-re-acquisition. A state
    taken there and restored into a fresh engine gives the same poses to the last bit."""
    scene = _scene()
    batch = _batch(_capture(scene, path, seconds))
    if seconds == 7.0:  # a 2.5 s pause after 4 s: the engine re-acquires around its last fix
        t = batch.t_s.copy()
        t[batch.first_sample[np.searchsorted(t[batch.first_sample], 4.0)] :] += 2.5
        batch = replace(batch, t_s=t)
    cfg = EngineConfig(use_ec=False)
    whole = PositioningEngine(scene.site, "cart-1", config=cfg)
    ref = [_exact(r) for r in whole.feed(batch) + whole.finish()]
    if seconds == 7.0:
        assert any("re-acquiring" in e for e in whole.events), whole.events
    if path.startswith("turn"):
        assert any("while turning" in e for e in whole.events), whole.events
    rings = np.flatnonzero(batch.ring_start)
    for k in revs:
        split = int(rings[k]) + 3  # inside a revolution
        first = PositioningEngine(scene.site, "cart-1", config=cfg)
        got = first.feed(batch.select_packets(0, split))
        state = json.loads(json.dumps(first.to_state()))
        second = PositioningEngine.from_state(state, scene.site, config=cfg)
        got += second.feed(batch.select_packets(split, batch.n_packets)) + second.finish()
        assert [_exact(r) for r in got] == ref, f"state taken in revolution {k}"


def test_paper_method_runs_as_published_without_calibration() -> None:
    scene = _scene()
    cap = _capture(scene, "static:M", 4.0)
    eng = PositioningEngine(
        scene.site, "cart-1", config=EngineConfig(method="paper", use_ec=False, use_rpum=False)
    )
    recs = _run(eng, cap)
    err = _errors(recs, cap, t_min=1.0)
    assert err.size > 10
    assert float(np.median(err)) < 200.0


@given(
    field_name=st.sampled_from(
        [
            "acquire_sigma_xy_mm",
            "bearing_sigma_scale",
            "bearing_range_nis_max",
            "consistency_z",
            "survey_sigma_mm",
            "check_disagreement_mm",
            "motion_margin_mm",
            "paper_alpha",
        ]
    ),
    value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(0.0)),
)
def test_engine_config_values_are_validated(field_name: str, value: float) -> None:
    if field_name == "motion_margin_mm":
        ok = value >= 0
    elif field_name == "paper_alpha":
        ok = 0 < value <= 1
    else:
        ok = value > 0
    kw: dict[str, Any] = {field_name: value}
    if ok:
        assert getattr(EngineConfig(**kw), field_name) == value
    else:
        with pytest.raises(EstimationError, match=f"EngineConfig.{field_name}"):
            EngineConfig(**kw)


def test_engine_config_counts_and_method_are_validated() -> None:
    with pytest.raises(EstimationError, match="check_confirmations"):
        EngineConfig(check_confirmations=0)
    with pytest.raises(EstimationError, match="reacquire_after_weak_revolutions"):
        EngineConfig(reacquire_after_weak_revolutions=2.5)  # type: ignore[arg-type]
    with pytest.raises(EstimationError, match="method"):
        EngineConfig(method="fast")  # type: ignore[arg-type]


def test_bad_configuration_is_refused_with_a_clear_message() -> None:
    scene = _scene()
    with pytest.raises(EstimationError, match="no node"):
        PositioningEngine(scene.site, "no-such-node")
    with pytest.raises(EstimationError, match="state version"):
        PositioningEngine.from_state({"version": 99}, scene.site)


def test_outliers_do_not_throw_a_static_fix() -> None:
    em = ErrorModel.nominal()
    assert em.outlier_rate > 0  # the nominal model carries 1 % bad ranges
    scene = _scene()
    cap = _capture(scene, "static:L", 6.0, seed=7)
    eng = PositioningEngine(scene.site, "cart-1", config=EngineConfig(use_ec=False))
    recs = _run(eng, cap)
    fixes = [r for r in recs if r.has_fix and r.t_s > 2.0]
    xy = np.array([[r.x_mm, r.y_mm] for r in fixes])
    spread = np.hypot(*(xy - np.median(xy, axis=0)).T)
    assert float(np.max(spread)) < 30.0


@pytest.mark.parametrize(
    "path",
    [
        # At (3390, 2585) plate B (nearly flush, 5 m) is missed in some revolutions: the
        # first scan match's fix failed verification there, and acquisition used to idle
        # until the next match, so the first fix came during the walk (a strict xfail up to
        # 0.3.0). The last match's pose is now retried on every revolution.
        "line:3390,2585,3390,4880;wait=1.5;accel=1500;gait",
        "line:3840,3720,1300,3720;wait=1.5;accel=1500;gait",
    ],
)
def test_walking_start_keeps_the_track_and_the_heading(path: str) -> None:
    """A 1.5 m/s^2 start from standing: the heading must not follow the position's lag
    (with one agile heading model it swung 2-6 degrees and the windows slid off the plates)."""
    # Nominal noise, outliers, gait and timing; biases, scale and survey error removed so the
    # true site is the calibrated model (the calibration is tested on its own).
    model = replace(
        ErrorModel.nominal(),
        range_scale_sigma=0.0,
        reference_bias_mm=(0.0, 0.0),
        rough_bias_mm=(0.0, 0.0),
        wall_bias_mm=(0.0, 0.0),
        incidence_bias_mm=0.0,
    )
    scene = build_scene("paper-room", seed=4, error_model=model)
    site = scene.true_site()
    traj = parse_path(path, site, node_id="cart-1")
    cap = render(scene, "cart-1", traj, traj.motion_end_s + 0.5, seed=11)
    x0, y0, h0 = (float(v[0]) for v in traj.pose(np.array([0.0])))
    # The map is exact here: no survey error to allow for.
    cfg = EngineConfig(use_ec=False, survey_sigma_mm=1.0)
    eng = PositioningEngine(site, None, config=cfg, initial_xy=(x0, y0), heading_deg=h0)
    recs = [r for r in _run(eng, cap) if r.has_fix and r.quality != "reinit"]
    err = _errors(recs, cap)
    head = np.array([abs((r.heading_deg - h0 + 180.0) % 360.0 - 180.0) for r in recs])
    print(f"start: worst fix {err.max():.0f} mm, worst heading {head.max():.2f} deg")
    assert len(recs) >= 0.9 * (traj.motion_end_s + 0.5) * 6.0 - 3
    assert float(np.max(err)) < 100.0
    assert float(np.max(head)) < 1.5


def test_a_track_latched_off_the_targets_is_restarted_by_the_revolution_check() -> None:
    """A revolution with fewer than three references fused is checked by its own verified
    fix: a track 200 mm off (as after wrong-surface picks) restarts there once two
    revolutions in a row disagree with it (one can hold a bad range); a good one is left
    alone."""
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "static:M", 6.0)
    m = site.calibration_point("M")
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, survey_sigma_mm=1.0))
    revs = eng._assembler.push(_batch(cap))
    for rev in revs[:12]:
        eng.process_revolution(rev)
    assert (
        serve([eng._check_track(revs[12])])[0] is None
    )  # the track agrees with the revolution's fix
    tr = eng._tracker
    off = tr.predict(tr.time_s).xy + np.array([200.0, 0.0])

    def latch(t_s: float) -> None:
        """A confident track standing 200 mm off the truth (as after wrong-surface picks)."""
        tr.initialise(
            t_s, off, np.eye(2) * 5.0**2, 90.0, 0.3,
            velocity_mm_s=[0.0, 0.0], velocity_cov=np.eye(2) * 5.0**2,
        )  # fmt: skip

    latch(float(revs[13].t_s[0]))
    assert (
        serve([eng._check_track(revs[13])])[0] is None
    )  # one disagreeing revolution is no evidence
    assert not any("restarting there" in e for e in eng.events)
    latch(float(revs[14].t_s[0]))
    rec = serve([eng._check_track(revs[14])])[0]
    assert rec is not None and rec.quality == "reinit"
    assert any("restarting there" in e for e in eng.events)
    assert float(np.hypot(rec.x_mm - m.x, rec.y_mm - m.y)) < 20.0


def _same(a: PoseRecord | None, b: PoseRecord | None) -> bool:
    if a is None or b is None:
        return a is b
    return json.dumps(
        [a.t_s, a.x_mm, a.y_mm, a.heading_deg, a.sigma_mm, a.cov.tolist()]
    ) == json.dumps([b.t_s, b.x_mm, b.y_mm, b.heading_deg, b.sigma_mm, b.cov.tolist()]) and (
        a.quality,
        a.refs_used,
        a.statuses,
    ) == (b.quality, b.refs_used, b.statuses)


def test_a_batch_of_engines_gives_each_exactly_its_own_poses_and_state() -> None:
    """process_revolutions batches the reference searches of many nodes; every node must
    get bit for bit what its own process_revolution gives (poses and final state), in
    every phase: acquiring, tracking, walking with wider retries, the paper's method."""
    scene = _scene()
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    runs = [
        ("static:M", cfg, 1),
        ("static:K", cfg, 2),
        ("line:1300,3720,3840,3720,1300,3720;wait=1;accel=1500;gait", cfg, 3),
        ("line:1300,3720,3840,3720;wait=0.5;accel=1500;gait", cfg, 4),
        ("static:M", replace(cfg, method="paper"), 5),
    ]
    revs: list[list[Revolution]] = []
    for path, _, seed in runs:
        revs.append(RevolutionAssembler().push(_batch(_capture(scene, path, 6.0, seed=seed))))
    alone = [PositioningEngine(scene.site, "cart-1", config=c) for _, c, _ in runs]
    batch = [PositioningEngine(scene.site, "cart-1", config=c) for _, c, _ in runs]
    n = min(len(r) for r in revs)
    want = [
        [e.process_revolution(r[k]) for k in range(n)] for e, r in zip(alone, revs, strict=True)
    ]
    got: list[list[PoseRecord | None]] = [[] for _ in runs]
    for k in range(n):
        # node 1 joins late and skips a revolution: batches need not be complete or aligned
        items = [
            (e, r[k]) for j, (e, r) in enumerate(zip(batch, revs, strict=True)) if j != 1 or k >= 3
        ]
        for (e, _), rec in zip(items, process_revolutions(items), strict=True):
            got[batch.index(e)].append(rec)
    assert all(_same(a, b) for a, b in zip(want[0], got[0], strict=True))
    for j in (0, 2, 3, 4):
        assert len(got[j]) == n
        assert all(_same(a, b) for a, b in zip(want[j], got[j], strict=True)), j
        if runs[j][1].method == "ours":  # (the paper's has no exportable state)
            assert json.dumps(alone[j].to_state()) == json.dumps(batch[j].to_state())
    assert sum(r is not None and r.quality == "ok" for r in got[2]) > n // 2  # it tracked
    with pytest.raises(ValueError, match="at most once"):
        process_revolutions([(batch[0], revs[0][n - 1]), (batch[0], revs[0][n - 1])])
    assert process_revolutions([]) == []


def test_a_failing_engine_in_a_batch_does_not_cost_the_others_their_poses() -> None:
    scene = _scene()
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    cap = _capture(scene, "static:M", 3.0)
    revs = RevolutionAssembler().push(_batch(cap))
    good = PositioningEngine(scene.site, "cart-1", config=cfg)
    bad = PositioningEngine(scene.site, "cart-1", config=cfg)
    for r in revs[:-1]:
        process_revolutions([(good, r), (bad, r)])
    assert good._tracking and bad._tracking
    broken = replace(revs[-1], angle_deg=revs[-1].angle_deg[:-1])  # a corrupt revolution
    with pytest.raises(EngineBatchError, match="1 of 2 engines failed") as info:
        process_revolutions([(bad, broken), (good, revs[-1])])
    assert set(info.value.errors) == {0}
    assert info.value.results[0] is None
    rec = info.value.results[1]
    assert rec is not None and rec.has_fix


@dataclass(frozen=True)
class _OneRevolution:
    """A node standing at M on the ideal scene (its engine's state after all but three
    revolutions), the next revolution, and which of its returns lie on plate A."""

    site: Site
    state: dict[str, Any]
    rev: Revolution
    on_a: npt.NDArray[np.bool_]

    def bearings_fused(self, r: Revolution, c: EngineConfig) -> int:
        """Bearings the engine fuses in revolution ``r`` (A's range is fused either way)."""
        e = PositioningEngine.from_state(self.state, self.site, config=c)
        before = sum(e._tracker.stats.bearing_counts.values())
        rec = e.process_revolution(r)
        assert rec is not None and self.site.reference_points[0].id in rec.refs_used
        return sum(e._tracker.stats.bearing_counts.values()) - before


def _standing_at_m(cfg: EngineConfig) -> _OneRevolution:
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "static:M", 4.0)
    revs = RevolutionAssembler().push(_batch(cap))
    eng = PositioningEngine(site, "cart-1", config=cfg)
    for rev in revs[:-3]:
        eng.process_revolution(rev)
    state = json.loads(json.dumps(eng.to_state()))
    rev = revs[-3]
    x, y, h = cap.truth_at(rev.t_s)
    phi = np.radians(h - rev.angle_deg)
    a = site.reference_points[0]
    px = x + rev.distance_mm * np.cos(phi)
    py = y + rev.distance_mm * np.sin(phi)
    on_a = (np.hypot(px - a.x, py - a.y) < 150.0) & (rev.distance_mm > 0)
    assert on_a.sum() >= 3
    return _OneRevolution(site, state, rev, on_a)


def test_a_bearing_the_revolutions_others_contradict_is_not_fused() -> None:
    """One revolution's bearings share the heading's error (and its rate's): a bearing
    that alone moves by a degree or more (a plate of two returns picked beside its edge
    under a lagging prior, traced on harness seed 144) is left out
    (``bearing_consistency_z``), while the whole scene turned by as much (a real turn) is
    fused whole. Here: a standing node (heading sigma ~0.2 deg); in one revolution the X2
    angles around plate A turned by 1.5 deg, or every X2 angle."""
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    one = _standing_at_m(cfg)
    rev, on_a = one.rev, one.on_a
    # A's sector (the plate and the wall around it) turned alone, or the whole scene.
    ca = float(np.median(rev.angle_deg[on_a]))
    sector = np.abs((rev.angle_deg - ca + 180.0) % 360.0 - 180.0) < 8.0
    moved = replace(rev, angle_deg=np.where(sector, (rev.angle_deg + 1.5) % 360.0, rev.angle_deg))
    turned = replace(rev, angle_deg=(rev.angle_deg + 1.5) % 360.0)

    off = replace(cfg, bearing_consistency_z=math.inf)
    assert one.bearings_fused(moved, off) == 3
    assert one.bearings_fused(moved, cfg) == 2
    assert one.bearings_fused(turned, cfg) == 3


def test_a_bearing_is_not_fused_when_its_own_range_is_far_off() -> None:
    """A bearing turns the heading with the track's position held; a range 3 sigma and more
    off says the position (a start the track lags) or the target's fit is off, so that
    target's bearing is left out (``bearing_range_nis_max``). Traced on the benchmark's
    harness (installation 134, a lateral walk): one such bearing, 2.8 deg off in a start,
    turned the heading by 1.3 deg and its rate to -27 deg/s, and the track then published a
    fix 190 mm off. Here: a standing node, then one revolution in which plate A's returns
    read 95 mm long (about 3.5 sigma of an uncalibrated range): the range is still fused
    (Huber-inflated), its bearing is not, unless the guard is switched off."""
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    one = _standing_at_m(cfg)
    long = one.rev.distance_mm.copy()
    long[one.on_a] += 95.0
    bad = replace(one.rev, distance_mm=long)
    fused = {
        name: one.bearings_fused(bad, c)
        for name, c in (("default", cfg), ("off", replace(cfg, bearing_range_nis_max=math.inf)))
    }
    assert fused["off"] == 3
    assert fused["default"] == 2


# --------------------------------------------------------------------------- publication gate


def test_a_fix_outside_the_site_is_a_failed_fix_never_a_pose() -> None:
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "static:M", 3.0)
    x, _, _ = cap.truth_at(np.array([0.0]))
    # The gate's polygon alone (localisation keeps the real walls): 2 m wide, ending 1 m
    # west of the node, so every right fix lies outside it.
    x0 = float(x[0]) - 3000.0
    box = ((x0, 0.0), (x0 + 2000.0, 0.0), (x0 + 2000.0, 6000.0), (x0, 6000.0))
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, use_rpum=False))
    eng._outline = np.array(box)
    recs = _run(eng, cap)
    assert recs and not any(r.has_fix for r in recs)
    assert eng.rejected_poses > 0
    assert any("outside the site (margin 500 mm)" in e for e in eng.events)
    # The same site with its own outline: fixes, none rejected.
    ok = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, use_rpum=False))
    assert sum(r.has_fix for r in _run(ok, cap)) > 10 and ok.rejected_poses == 0


@pytest.mark.parametrize("field", ["t_s", "x_mm", "y_mm", "heading_deg", "sigma_mm", "cov"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_the_gate_names_every_non_finite_field(field: str, value: float) -> None:
    _, site = _ideal_truth_site()
    eng = PositioningEngine(site, "cart-1")
    good = PoseRecord(1.0, 2000.0, 3000.0, 90.0, 2.0, np.eye(2), ("A",), 1.0, "ok", 3)
    assert eng.rejection(good) is None
    if field == "cov":
        bad = replace(good, cov=np.full((2, 2), value))
    else:
        bad = replace(good, **{field: value})  # type: ignore[arg-type]
    why = eng.rejection(bad)
    if field in ("x_mm", "y_mm"):
        assert why is None or field in why  # a NaN position is no fix at all
        assert not bad.has_fix or field in (why or "")
    else:
        assert why is not None and field in why


@given(st.floats(-1e12, 1e12), st.floats(-1e12, 1e12))
def test_the_gate_passes_exactly_the_points_near_the_outline(x: float, y: float) -> None:
    _, site = _ideal_truth_site()
    eng = PositioningEngine(site, "cart-1")
    rec = PoseRecord(1.0, x, y, 0.0, 2.0, np.eye(2), (), 1.0, "ok", 0)
    outline = site.outline_array()
    assert outline is not None
    lo, hi = outline.min(axis=0) - 500.0, outline.max(axis=0) + 500.0
    inside_box = lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]
    if eng.rejection(rec) is None:
        assert inside_box  # never a pose far outside the room


def test_without_an_outline_the_references_bound_the_site() -> None:
    _, site = _ideal_truth_site()
    eng = PositioningEngine(replace(site, outline=None), "cart-1")
    ref = site.ref_xy()
    near = PoseRecord(
        1.0, float(ref[0, 0]), float(ref[0, 1]), 0.0, 2.0, np.eye(2), (), 1.0, "ok", 0
    )
    assert eng.rejection(near) is None
    far = replace(near, x_mm=float(ref[:, 0].max()) + 9000.0)
    assert "outside the site" in (eng.rejection(far) or "")


def test_a_pause_of_the_stream_makes_the_track_re_acquire() -> None:
    scene, site = _ideal_truth_site()
    cap = _capture(scene, "static:M", 4.0)
    late = [(t + (30_000_000 if t > 2_000_000 else 0), p) for t, p in cap.records]
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, use_rpum=False))
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in late]), dec.finish()])
    assert dec.stats.time_gaps == 1  # confirmed by the records after it: a real pause
    recs = eng.feed(batch) + eng.finish()
    assert any("s without data, re-acquiring" in e for e in eng.events)
    fixes = [r for r in recs if r.has_fix]
    assert fixes and max(r.t_s for r in fixes) > 30.0
    assert eng.rejected_poses == 0
