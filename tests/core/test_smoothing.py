"""The offline two-filter smoother: closed forms, segments, and real walks through the engine."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.metrics import along_cross_track
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.poses import PoseRecord, Quality
from lidar_ips.core.smoothing import _fuse, _segments, smooth_track
from lidar_ips.core.tracking import Tracker
from lidar_ips.core.x2 import PacketBatch, StreamDecoder
from lidar_ips.errors import EstimationError
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render


@cache
def _ideal() -> Scene:
    return build_scene("paper-room", seed=3, variant="ideal")


@cache
def _nominal() -> Scene:
    return build_scene("paper-room", seed=5)


def _capture(scene: Scene, path: str, seconds: float, seed: int) -> Capture:
    traj = parse_path(path, scene.site, node_id="cart-1")
    return render(scene, "cart-1", traj, seconds, seed=seed)


def _run(engine: PositioningEngine, cap: Capture) -> list[PoseRecord]:
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    return engine.feed(batch) + engine.finish()


def _err(recs: list[PoseRecord], cap: Capture, t0: float, t1: float) -> tuple[float, float]:
    """Mean error and mean along-track error over the fixes with t0 <= t_s < t1."""
    fixes = [r for r in recs if r.has_fix and t0 <= r.t_s < t1]
    t = np.array([r.t_s for r in fixes])
    x, y, _ = cap.truth_at(t)
    x2, y2, _ = cap.truth_at(t + 1e-3)
    est = np.array([[r.x_mm, r.y_mm] for r in fixes])
    true = np.stack([x, y], axis=1)
    vel = (np.stack([x2, y2], axis=1) - true) / 1e-3
    err = np.hypot(*(est - true).T)
    return float(np.mean(err)), float(np.mean(along_cross_track(est, true, vel)[:, 0]))


def _record(t: float, xy: tuple[float, float], quality: str = "ok") -> PoseRecord:
    return PoseRecord(
        t_s=t, x_mm=xy[0], y_mm=xy[1], heading_deg=90.0, sigma_mm=5.0, cov=np.eye(2) * 25.0,
        refs_used=(), residual_rms_mm=math.nan, quality=quality,  # type: ignore[arg-type]
        revolution=0,
    )  # fmt: skip


def test_fusion_is_the_information_weighted_mean() -> None:
    p = np.array([[40.0, 10.0], [10.0, 20.0]])
    xs, ps = _fuse(np.array([0.0, 0.0]), p, np.array([10.0, -4.0]), p)
    np.testing.assert_allclose(xs, [5.0, -2.0], atol=1e-12)  # equal weights: the midpoint
    np.testing.assert_allclose(ps, p / 2.0, rtol=1e-12)
    # One side far less certain: the result stays with the other.
    xs, ps = _fuse(np.array([0.0, 0.0]), p, np.array([100.0, 100.0]), p * 1e8)
    np.testing.assert_allclose(xs, [0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(ps, p, rtol=1e-6)


def test_segments_split_at_reinitialisations_and_gaps() -> None:
    nan = (math.nan, math.nan)
    recs = [
        _record(0.0, nan, "acquiring"),
        _record(0.1, (1.0, 1.0), "reinit"),
        _record(0.2, (1.0, 1.0)),
        _record(0.3, nan, "coasting"),
        _record(0.4, (1.0, 1.0), "degraded"),
        _record(0.5, (1.0, 1.0), "reinit"),
        _record(0.6, (1.0, 1.0)),
    ]
    assert _segments(recs) == [(1, 3), (4, 5), (5, 7)]
    assert _segments([]) == []


def test_smoothing_removes_the_walking_lag_and_lowers_the_error() -> None:
    """1.4 m/s walks with the gait and a 1.5 m/s^2 start on an error-free installation (its
    true site; range quantisation only): the causal track lags through the ramp, the
    smoother uses the ranges (and wall velocities) after each pose too, so the lag cancels.
    Measured: causal 6.7 mm (along -5.4), smoothed 5.1 (along -4.0); without the wall
    velocities 35.1 (-27.3) and 15.6 (-9.8): the walls took most of the lag the smoother
    used to remove."""
    scene = _ideal()
    site = scene.true_site()
    errs: dict[str, list[float]] = {"causal": [], "smoothed": []}
    along: dict[str, list[float]] = {"causal": [], "smoothed": []}
    for seed, y in enumerate((3050, 3720, 4420)):
        cap = _capture(scene, f"line:1300,{y},3840,{y};wait=1.5;accel=1500;gait", 4.0, seed)
        eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False))
        recs = _run(eng, cap)
        smooth = eng.smooth(recs)
        assert [r.t_s for r in smooth] == [r.t_s for r in recs]
        assert all(s.smoothed for s in smooth)
        assert not any(r.smoothed for r in recs)
        for name, rs in (("causal", recs), ("smoothed", smooth)):
            e, a = _err(rs, cap, 2.0, 3.3)  # the end of the start ramp and the cruise
            errs[name].append(e)
            along[name].append(a)
    c, s = float(np.mean(errs["causal"])), float(np.mean(errs["smoothed"]))
    ca, sa = float(np.mean(along["causal"])), float(np.mean(along["smoothed"]))
    print(f"walking: causal {c:.1f} mm (along {ca:+.1f}), smoothed {s:.1f} mm (along {sa:+.1f})")
    assert s < 0.85 * c
    assert abs(sa) < 0.85 * abs(ca)


def test_smoothing_a_standing_node_keeps_it_where_it_is() -> None:
    scene = _nominal()
    cap = _capture(scene, "static:M", 4.0, seed=2)
    eng = PositioningEngine(scene.site, "cart-1", config=EngineConfig(use_ec=False))
    recs = _run(eng, cap)
    smooth = eng.smooth(recs)
    fixed = [(r, s) for r, s in zip(recs, smooth, strict=True) if r.has_fix and r.t_s > 1.0]
    assert len(fixed) > 10
    # The survey error is the same in both filters: smoothing moves a standing node by much
    # less than its own sigma, and never claims more than the range model allows.
    shift = [math.hypot(r.x_mm - s.x_mm, r.y_mm - s.y_mm) for r, s in fixed]
    assert max(shift) < 10.0
    assert all(s.sigma_mm <= r.sigma_mm + 1e-9 for r, s in fixed)
    assert all(s.sigma_mm >= 0.5 * r.sigma_mm for r, s in fixed)  # the model error stays


def test_records_without_a_fix_are_kept_and_the_paper_method_is_refused() -> None:
    recs = [_record(0.0, (math.nan, math.nan), "acquiring"), _record(0.2, (1.0, 2.0), "reinit")]
    eng = PositioningEngine(_ideal().true_site(), "cart-1", config=EngineConfig(use_ec=False))
    out = eng.smooth(recs)
    assert out[0].smoothed and math.isnan(out[0].x_mm) and out[0].quality == "acquiring"
    # a lone record: nothing after it, so the smoother has nothing to add
    assert (out[1].x_mm, out[1].y_mm) == (1.0, 2.0) and out[1].smoothed
    assert smooth_track([], eng.range_model()) == []
    paper = PositioningEngine(
        _ideal().true_site(), "cart-1", config=EngineConfig(method="paper", use_ec=False)
    )
    with pytest.raises(EstimationError, match="method 'ours'"):
        paper.smooth(recs)


def test_a_backward_filter_that_diverges_restarts_instead_of_dragging_the_track(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The last second's ranges are those of a node a metre away (a swapped log): the
    backward filter starts on them and must not drag the poses before them. The wall
    velocities (zero, the node stands) deny the jump, so the backward estimate and the
    forward one disagree and the backward filter restarts at each such pose; when its
    divergence guard trips (forced below once, on the clean log), it restarts too."""
    scene = _ideal()
    site = scene.true_site()
    cap = _capture(scene, "static:M", 5.0, seed=4)
    eng = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False))
    recs = _run(eng, cap)
    other = _run(
        PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False)),
        _capture(scene, "static:K", 5.0, seed=5),
    )
    by_rev = {r.revolution: r for r in other}
    spliced = [
        replace(r, observations=by_rev[r.revolution].observations)
        if r.t_s > 4.0 and r.revolution in by_rev
        else r
        for r in recs
    ]

    def early_error(smooth: list[PoseRecord]) -> float:
        early = [s for r, s in zip(recs, smooth, strict=True) if r.has_fix and 1.5 < r.t_s < 3.0]
        x, y, _ = cap.truth_at(np.array([s.t_s for s in early]))
        ex = np.array([s.x_mm for s in early]) - x
        return float(np.max(np.hypot(ex, np.array([s.y_mm for s in early]) - y)))

    assert early_error(eng.smooth(spliced)) < 5.0
    starts: list[float] = []
    real_init = Tracker.initialise

    def spy(self: Tracker, t_s: float, *args: Any, **kwargs: Any) -> None:
        starts.append(t_s)
        real_init(self, t_s, *args, **kwargs)

    tripped = [False]

    def trip_once(self: Tracker) -> bool:
        if not tripped[0] and self.time_s < -3.9:  # not before the backward pass reaches 3.9 s
            return False
        if not tripped[0]:
            tripped[0] = True
            return True
        return False

    monkeypatch.setattr(Tracker, "initialise", spy)
    eng.smooth(spliced)
    assert len(starts) >= 2 and all(t < -3.9 for t in starts)  # restarts in the swapped second
    starts.clear()
    monkeypatch.setattr(Tracker, "needs_reinit", property(trip_once))
    smooth = eng.smooth(recs)
    assert len(starts) == 2 and -4.1 < starts[1] < -3.6  # the segment end, then the restart
    assert early_error(smooth) < 5.0


# --------------------------------------------------------------------------- robustness


@cache
def _gate_engine() -> PositioningEngine:
    site = _ideal().true_site()
    return PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False, use_rpum=False))


def _obs(ref: int, t: float, rng_mm: float, sigma: float) -> RangeObservation:
    return RangeObservation(ref, t, rng_mm, 0.0, sigma, 0.5, 5, 1.0)


QUALITIES: list[Quality] = ["ok", "degraded", "coasting", "reinit", "acquiring"]


@st.composite
def _published_tracks(draw: st.DrawFn) -> list[PoseRecord]:
    """Tracks the engine could publish: every record passes its gate (finite, in the site),
    with any time steps (a clock gap of days included), covariances and observations."""
    eng = _gate_engine()
    n_refs = len(eng.site.reference_points)
    n = draw(st.integers(1, 12))
    t = draw(st.floats(0.0, 1e6))
    recs: list[PoseRecord] = []
    for i in range(n):
        t += draw(st.sampled_from([0.0, 1e-6, 0.17, 1.0, 2.5, 3600.0, 1.1e6]))
        x = draw(st.floats(-300.0, 6250.0))  # the outline (0..5970, 0..7647) + < 500 mm
        y = draw(st.floats(-300.0, 7900.0))
        s, s2 = draw(st.floats(1e-6, 1e6)), draw(st.floats(1e-6, 1e6))
        c = draw(st.floats(-0.99, 0.99)) * math.sqrt(s * s2)
        cov = np.array([[s, c], [c, s2]])
        obs = tuple(
            _obs(
                draw(st.integers(0, n_refs - 1)),
                t - draw(st.floats(0.0, 0.2)),
                draw(st.floats(0.0, 12000.0)),
                draw(st.floats(1e-3, 1e4)),
            )
            for _ in range(draw(st.integers(0, 5)))
        )
        quality: Quality = draw(st.sampled_from(QUALITIES))
        rec = PoseRecord(
            t, x, y, draw(st.floats(0.0, 360.0)), math.sqrt(max(s, s2)), cov, (), 1.0,
            quality, i, observations=obs,
        )  # fmt: skip
        if quality == "acquiring":
            rec = replace(rec, x_mm=math.nan, y_mm=math.nan, cov=np.full((2, 2), math.nan))
        assert eng.rejection(rec) is None
        recs.append(rec)
    return recs


@settings(max_examples=150, deadline=None)
@given(_published_tracks())
def test_the_smoother_never_fails_on_a_track_the_engine_could_publish(
    recs: list[PoseRecord],
) -> None:
    eng = _gate_engine()
    out = eng.smooth(recs)
    assert len(out) == len(recs)
    for before, after in zip(recs, out, strict=True):
        assert after.smoothed
        assert after.has_fix == before.has_fix
        assert eng.rejection(after) is None  # finite and in the site, like every pose


def test_a_clock_jump_of_days_splits_the_segment() -> None:
    recs = [_record(1.0, (1000.0, 1000.0)), _record(1.2, (1000.0, 1000.0))]
    recs.append(_record(1.1e6, (1000.0, 1000.0)))
    assert _segments(recs) == [(0, 2), (2, 3)]
