"""Tests of lidar_ips.core.rpum: the paper's RPUM and our observable online updater.

The installations come from tests/core/_installation.py (research/accuracy.md §1's draw), as
the calibration's tests do.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _installation import (
    MARKS,
    REV_S,
    BiasFn,
    F,
    Truth,
    loop_path,
    make_site,
    make_truth,
    measure,
    point_captures,
    standing,
)

from lidar_ips.core.calibration import (
    Calibration,
    PaperEC,
    PointCapture,
    WalkCapture,
    WalkEpoch,
    calibrate,
)
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.rpum import (
    CHI2_1E6,
    OnlineReferenceUpdater,
    PaperRPUM,
    ReferenceEvent,
    chi2_quantile,
    chi2_sf,
)
from lidar_ips.core.site import Site
from lidar_ips.core.trilateration import linear_trilateration, linear_trilateration_or_nan
from lidar_ips.errors import EstimationError

FOURTH = {"E": (0.0, 4300.0)}  # accuracy.md §2: the best 4th spot, left wall
B_MOVE = np.array([30.0, -40.0])  # 50 mm


def captures(
    truth: Truth,
    rng: np.random.Generator,
    marks: dict[str, tuple[float, float]] = MARKS,
    n_rev: int = 18,
    bias_fn: BiasFn | None = None,
) -> list[PointCapture]:
    return point_captures(truth, rng, n_rev=n_rev, marks=marks, bias_fn=bias_fn)[0]


def calibrated(
    seed: int, extra: dict[str, tuple[float, float]] | None
) -> tuple[Site, Truth, Calibration]:
    rng = np.random.default_rng(seed)
    site = make_site(extra)
    truth = make_truth(site, rng)
    pos, period = loop_path()
    revs = measure(truth, lambda t: pos(t - 100.0), 100.0, int(period / REV_S), rng)
    walk = WalkCapture(tuple(WalkEpoch(tuple(r)) for r in revs))
    return site, truth, calibrate(site, captures(truth, rng), [walk])


def gn_fix(p: F, b: F, s: float, obs: list[RangeObservation], *, v: F, te: float) -> F:
    """The tracker's stand-in: weighted GN fix of one revolution, de-skewed with velocity v."""
    refs = np.array([o.ref_index for o in obs])
    r = (np.array([o.range_mm for o in obs]) - b[refs]) / (1.0 + s)
    w = 1.0 / np.array([o.sigma_mm for o in obs]) ** 2
    shift = (np.array([o.t_s for o in obs]) - te)[:, None] * v[None, :]
    x = np.array([2600.0, 3700.0])
    for _ in range(8):
        diff = x + shift - p[refs]
        d = np.hypot(*diff.T)
        J = diff / d[:, None]
        x = x + np.linalg.solve(J.T @ (w[:, None] * J), J.T @ (w * (r - d)))
    return x


def area_ranges(p: F, b: F, i: int) -> F:
    gx, gy = np.meshgrid(np.linspace(1748, 3394, 11), np.linspace(3035, 4433, 11))
    g = np.column_stack([gx.ravel(), gy.ravel()])
    return np.asarray(np.hypot(*(g - p[i]).T) + b[i])


def range_drift(p0: F, b0: F, p1: F, b1: F, i: int) -> float:
    """RMS change over the test area of the expected range to reference i (what matters)."""
    return float(np.sqrt(np.mean((area_ranges(p1, b1, i) - area_ranges(p0, b0, i)) ** 2)))


def run_walk(
    up: OnlineReferenceUpdater,
    truth: Truth,
    loops: int,
    seed: int,
    *,
    paper: PaperRPUM | None = None,
    cal: Calibration | None = None,
) -> list[tuple[int, ReferenceEvent]]:
    """Walk ``loops`` loops at 1 m/s feeding the updater (and optionally the paper's RPUM)."""
    rng = np.random.default_rng(1000 + seed)
    pos, period = loop_path()
    events = []
    for k, obs in enumerate(
        measure(truth, lambda t: pos(t - 500.0), 500.0, int(loops * period / REV_S), rng)
    ):
        te = float(np.mean([o.t_s for o in obs]))
        v = (pos(te - 500.0 + 0.01) - pos(te - 500.0 - 0.01)) / 0.02
        x = gn_fix(up.current_ref_xy(), up.current_bias(), up.scale, obs, v=v, te=te)
        refs = np.array([o.ref_index for o in obs])
        ranges = np.array([o.range_mm for o in obs])
        sig = np.array([o.sigma_mm for o in obs])
        ts = np.array([o.t_s for o in obs])
        for e in up.observe(x, None, refs, ranges, sig, ts, epoch_t_s=te, velocity_mm_s=v):
            events.append((k, e))
        if paper is not None and cal is not None:
            r = np.full(len(cal.references), np.nan)
            r[refs] = ranges
            paper.step(cal.correct_ranges(r, x), te)
    return events


# ------------------------------------------------------------------------------------------
# The paper's RPUM
# ------------------------------------------------------------------------------------------


def test_paper_rpum_applies_ema_then_linear_trilateration() -> None:
    site = make_site()
    p = site.ref_xy()
    x = np.array([2500.0, 3700.0])
    r = np.hypot(*(x - p).T)
    rp = PaperRPUM(p, None, alpha=0.5, update_references=False)
    fix, info = rp.step(r, 0.0)
    np.testing.assert_allclose(fix, x, atol=1e-6)
    assert info.ok and info.used == (0, 1, 2) and info.region is None
    # one step of +10 mm on A: the EMA passes half of it (alpha 0.5)
    _, info = rp.step(r + np.array([10.0, 0.0, 0.0]), 0.2)
    assert info.residuals_mm[0] != 0.0
    rp2 = PaperRPUM(p, None, alpha=0.5, update_references=False)
    rp2.step(r, 0.0)
    fix_half, _ = rp2.step(r + np.array([10.0, 0.0, 0.0]), 0.2)
    rp3 = PaperRPUM(p, None, alpha=1.0, update_references=False)
    fix_5, _ = rp3.step(r + np.array([5.0, 0.0, 0.0]), 0.0)
    np.testing.assert_allclose(fix_half, fix_5, atol=1e-9)
    # missing references: no fix until three are known
    rp4 = PaperRPUM(p, None)
    fix, info = rp4.step(np.array([r[0], np.nan, r[2]]), 0.0)
    assert not info.ok and np.all(np.isnan(fix))


def strong_c(i: int, x: F) -> float:
    """C's uneven surface (paper §4.2): a bias strongly dependent on the bearing from C."""
    if i != 2:
        return 0.0
    ang = math.degrees(math.atan2(x[1] - 1406.0, x[0] - 5970.0))
    return 80.0 * ((ang - 145.0) / 14.0) ** 2


def expanded_regions() -> dict[str, tuple[float, float]]:
    """Paper §4.2: six points at equal intervals each way around every region centre."""
    out = {}
    for pid, (x, y) in MARKS.items():
        out[pid] = (x, y)
        for k, dd in enumerate((-600.0, -400.0, -200.0, 200.0, 400.0, 600.0)):
            out[f"{pid}{k + 1}x"] = (x + dd, y)
            out[f"{pid}{k + 1}y"] = (x, y + dd)
    return out


def paper_path_error(rp: PaperRPUM, truth: Truth, rng: np.random.Generator) -> float:
    """The paper's dynamic test: points along lateral and longitudinal lines (1 s each)."""
    path = [np.array([x, y]) for y in (3050.0, 3720.0, 4420.0) for x in np.linspace(1500, 3650, 12)]
    path += [
        np.array([x, y]) for x in (1750.0, 2590.0, 3390.0) for y in np.linspace(2850, 4600, 12)
    ]
    errs = []
    fix = np.full(2, np.nan)
    for xy in path:
        for obs in measure(truth, standing(xy), 0.0, 6, rng, bias_fn=strong_c):
            r = np.full(3, np.nan)
            for o in obs:
                r[o.ref_index] = o.range_mm
            fix, _ = rp.step(r, obs[0].t_s)
        errs.append(float(np.hypot(*(fix - xy))))
    return float(np.mean(errs))


def test_paper_rpum_region_points_correct_the_uneven_reference() -> None:
    # Paper §3.2/§4.2: RPUM "updated the reference points in the regions" by adding N1..N6
    # around each region centre; the dynamic error caused by C's surface then drops.
    sparse, dense, averaged = [], [], []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        site = make_site()
        truth = make_truth(site, rng)
        few = PaperEC.fit(captures(truth, rng, n_rev=20, bias_fn=strong_c), site)
        many = PaperEC.fit(captures(truth, rng, expanded_regions(), 20, strong_c), site)
        assert many.point_xy.shape == (4 * 13, 2)
        sparse.append(
            paper_path_error(PaperRPUM(site.ref_xy(), few, update_references=False), truth, rng)
        )
        dense.append(
            paper_path_error(PaperRPUM(site.ref_xy(), many, update_references=False), truth, rng)
        )
        averaged.append(paper_path_error(PaperRPUM(site.ref_xy(), few), truth, rng))
    assert np.mean(dense) < 0.6 * np.mean(sparse)
    # The abstract's moving-average correction of the reference coordinates does not observe
    # the reference errors (accuracy.md §4-5): it does not make the path better.
    assert np.mean(averaged) > 0.9 * np.mean(sparse)


def test_paper_rpum_moving_average_update_moves_references_without_observing_them() -> None:
    # C mis-surveyed by 50 mm, 3 references, a slow walk: the update makes the recent
    # residuals vanish (the references "are corrected" in that sense), but the coordinates
    # random-walk along the unobservable directions and the fixes do not improve.
    err_on, err_off, drift_good, c_err = [], [], [], []
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        site = make_site()
        truth = Truth(site.ref_xy().copy(), np.zeros(3), 0.0)
        truth.ref_xy[2] += [-40.0, 30.0]
        on = PaperRPUM(site.ref_xy(), None, alpha=1.0, window=10)
        off = PaperRPUM(site.ref_xy(), None, alpha=1.0, update_references=False)
        pos, period = loop_path(300.0)
        for obs in measure(truth, pos, 0.0, int(2 * period / REV_S), rng):
            r = np.array([o.range_mm for o in obs])
            t = float(np.mean([o.t_s for o in obs]))
            a, info = on.step(r, t)
            b, _ = off.step(r, t)
            err_on.append(float(np.hypot(*(a - pos(t)))))
            err_off.append(float(np.hypot(*(b - pos(t)))))
        assert np.all(np.abs(info.residuals_mm) < 20.0)
        drift_good.append(float(np.max(info.ref_shift_mm[:2])))
        c_err.append(float(np.hypot(*(on.ref_xy()[2] - truth.ref_xy[2]))))
    assert np.mean(err_on) > 0.9 * np.mean(err_off)
    assert np.mean(drift_good) > 5.0  # good references dragged
    assert np.mean(c_err) > 25.0  # the mis-surveyed one is not found (it was 50 mm off)


# ------------------------------------------------------------------------------------------
# Ours
# ------------------------------------------------------------------------------------------


def test_moved_reference_is_detected_isolated_and_corrected_with_four_references() -> None:
    for seed in range(2):
        _, truth, cal = calibrated(seed, FOURTH)
        up = OnlineReferenceUpdater.from_calibration(cal)
        paper = PaperRPUM(cal.ref_xy(), None, alpha=1.0, window=10)
        p0, b0 = up.current_ref_xy(), up.current_bias()
        moved = Truth(truth.ref_xy.copy(), truth.bias, truth.scale)
        moved.ref_xy[1] += B_MOVE
        events = run_walk(up, moved, 4, seed, paper=paper, cal=cal)
        kinds = [(e.kind, e.ref_id) for _, e in events]
        first = events[0]
        assert first[1].kind == "moved" and first[1].ref_id == "B", kinds
        assert first[0] <= 60  # within 10 s at 6 Hz
        assert "reference B appears moved by ~" in first[1].message
        assert ("corrected", "B") in kinds
        assert all(k != "moved" or r == "B" for k, r in kinds)
        p1, b1 = up.current_ref_xy(), up.current_bias()
        # B's expected range over the area now follows the truth (it was off by ~40 mm)
        true_b = area_ranges(moved.ref_xy, moved.bias, 1) * (1 + truth.scale)
        cal_b = area_ranges(p0, b0, 1) * (1 + cal.scale)
        new_b = area_ranges(p1, b1, 1) * (1 + cal.scale)
        before = float(np.sqrt(np.mean((cal_b - true_b) ** 2)))
        after = float(np.sqrt(np.mean((new_b - true_b) ** 2)))
        assert before > 30.0 and after < 6.0
        ours = [range_drift(p0, b0, p1, b1, i) for i in (0, 2, 3)]
        theirs = [range_drift(p0, b0, paper.ref_xy(), b0, i) for i in (0, 2, 3)]
        assert max(ours) < 3.0
        assert np.mean(ours) < np.mean(theirs) / 3.0


def test_with_three_references_a_move_is_at_least_detected_and_reported() -> None:
    for seed in range(2):
        _, truth, cal = calibrated(seed, None)
        up = OnlineReferenceUpdater.from_calibration(cal)
        moved = Truth(truth.ref_xy.copy(), truth.bias, truth.scale)
        moved.ref_xy[1] += B_MOVE
        events = run_walk(up, moved, 3, seed)
        assert events, "a 50 mm move must be detected"
        k, e = events[0]
        assert k <= 60 and e.kind in ("moved", "ambiguous")
        assert 1 in e.candidates
        assert e.statistic > e.threshold


def test_on_a_known_point_three_references_isolate_the_moved_one() -> None:
    _, truth, cal = calibrated(3, None)
    up = OnlineReferenceUpdater.from_calibration(cal)
    moved = Truth(truth.ref_xy.copy(), truth.bias, truth.scale)
    moved.ref_xy[1] += B_MOVE
    rng = np.random.default_rng(77)
    events = []
    for mark in MARKS.values():  # 10 s on each mark: the pose prior makes all ranges count
        xy = np.array(mark)
        for obs in measure(moved, standing(xy), 0.0, 60, rng):
            refs = np.array([o.ref_index for o in obs])
            events += up.observe(
                xy,
                np.eye(2) * 9.0,
                refs,
                np.array([o.range_mm for o in obs]),
                np.array([o.sigma_mm for o in obs]),
                np.array([o.t_s for o in obs]),
            )
    moved_events = [e for e in events if e.kind == "moved"]
    assert moved_events and moved_events[0].ref_id == "B"


def test_no_events_and_little_drift_without_a_move() -> None:
    for extra in (None, FOURTH):
        site, truth, cal = calibrated(5, extra)
        up = OnlineReferenceUpdater.from_calibration(cal)
        p0, b0 = up.current_ref_xy(), up.current_bias()
        events = run_walk(up, truth, 6, 5)
        assert events == []
        p1, b1 = up.current_ref_xy(), up.current_bias()
        assert max(range_drift(p0, b0, p1, b1, i) for i in range(len(site.reference_points))) < 2.0


def test_state_round_trip_continues_identically() -> None:
    _, truth, cal = calibrated(6, FOURTH)
    up = OnlineReferenceUpdater.from_calibration(cal)
    moved = Truth(truth.ref_xy.copy(), truth.bias, truth.scale)
    moved.ref_xy[1] += B_MOVE
    run_walk(up, moved, 1, 6)  # mid-way: a detection happened, B is settling
    state = json.loads(json.dumps(up.to_state(), allow_nan=False))
    twin = OnlineReferenceUpdater.from_state(state)
    a = run_walk(up, moved, 1, 7)
    b = run_walk(twin, moved, 1, 7)
    assert [(k, e.kind, e.ref_index) for k, e in a] == [(k, e.kind, e.ref_index) for k, e in b]
    np.testing.assert_array_equal(up.current_ref_xy(), twin.current_ref_xy())
    np.testing.assert_array_equal(up.current_bias(), twin.current_bias())
    with pytest.raises(EstimationError, match="not an updater state"):
        OnlineReferenceUpdater.from_state({"kind": "other"})


def test_bad_inputs_raise_estimation_errors() -> None:
    site = make_site()
    with pytest.raises(EstimationError, match="alpha"):
        PaperRPUM(site.ref_xy(), alpha=0.0)
    with pytest.raises(EstimationError, match="shape"):
        PaperRPUM(site.ref_xy()).step(np.zeros(2), 0.0)
    up = OnlineReferenceUpdater(["A", "B", "C"], site.ref_xy(), np.zeros(3), np.eye(9) * 100.0)
    with pytest.raises(EstimationError, match="out of range"):
        up.observe(np.zeros(2), None, [0, 1, 7], np.ones(3), np.ones(3), 0.0)
    with pytest.raises(EstimationError, match="covariance"):
        OnlineReferenceUpdater.from_calibration(Calibration.uncalibrated(site))
    assert up.observe(np.zeros(2), None, [], np.zeros(0), np.zeros(0), 0.0) == []
    assert chi2_quantile(2) == pytest.approx(27.631)
    for k, q in enumerate(CHI2_1E6, start=1):  # the table is the closed form
        assert chi2_quantile(k) == pytest.approx(q, abs=2e-3)
    assert chi2_quantile(4) == pytest.approx(33.377, abs=2e-3)  # exp(-x/2)(1 + x/2) = 1e-6
    assert chi2_sf(chi2_quantile(5), 5) == pytest.approx(1e-6, rel=1e-6)


def test_the_paper_linear_fix_is_the_engine_s_with_more_than_three_references() -> None:
    """RPUM's linear solution is trilateration.linear_trilateration's, also with four noisy
    ranges (a private copy subtracted the last circle instead of the first: the two agree only
    with exactly three references)."""
    rng = np.random.default_rng(7)
    refs = np.array([[0.0, 0.0], [6000.0, 0.0], [6000.0, 5000.0], [0.0, 5000.0]])
    truth = np.array([2500.0, 1800.0])
    ranges = np.hypot(*(truth - refs).T) + rng.normal(0.0, 20.0, 4)
    rp = PaperRPUM(refs, None, alpha=1.0, update_references=False, position_calibration=False)
    fix, info = rp.step(ranges, 0.0)
    assert info.used == (0, 1, 2, 3)
    np.testing.assert_allclose(fix, linear_trilateration(refs, ranges), rtol=0, atol=1e-9)
    # Subtracting the last circle is a different least-squares problem with four ranges.
    last = refs[-1]
    a = 2.0 * (last - refs[:-1])
    b = ranges[:-1] ** 2 - ranges[-1] ** 2 - np.sum(refs[:-1] ** 2, axis=1) + last @ last
    other = np.linalg.lstsq(a, b, rcond=None)[0]
    assert float(np.hypot(*(other - fix))) > 0.01
    collinear = np.array([[0.0, 0.0], [1000.0, 0.0], [2000.0, 0.0]])
    assert np.isnan(linear_trilateration_or_nan(collinear, np.array([1.0, 2.0, 3.0]))).all()


def test_the_detection_window_sums_its_epochs_as_numpy_sums_the_list() -> None:
    from collections import deque

    from lidar_ips.core.rpum import _DetectionWindow

    rng = np.random.default_rng(8)
    win = _DetectionWindow(7, 3)
    ref: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=7)
    for k in range(20):
        epoch = (rng.normal(size=(3, 3, 3)), rng.normal(size=(3, 3)), rng.normal(size=(3, 3)))
        win.append(epoch)
        ref.append(epoch)
        if k == 12:
            win.clear()
            ref.clear()
            continue
        got = win.sums()
        for j in range(3):
            want = np.sum([e[j] for e in ref], axis=0)
            assert np.array_equal(got[j], want)  # bit for bit, not approximately
        assert [e[0] is r[0] for e, r in zip(win, ref, strict=True)] == [True] * len(ref)
