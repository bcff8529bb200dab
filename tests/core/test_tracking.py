"""Tests of lidar_ips.core.tracking: the IMM tracker on synthetic X2 scans (seeded).

The scans are generated here: a 6 Hz X2 whose beam sweeps clockwise (X2 angle grows), so a
reference at room bearing ``b`` is sampled at X2 angle ``a = heading - b`` at time
``t_rev + a / 360 / 6`` (solved by fixed point for a moving, turning node), with the range
noise law of :func:`range_sigma_mm` and 0.25 degree bearing noise. Errors are scored in real
time: the estimate predicted to the end of each revolution against the truth at that time.
"""

from __future__ import annotations

import copy
import json
import math
import pickle
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import pytest
from _naive_tracking import NaiveTracker
from _naive_tracking import wrap as _wrap_naive

from lidar_ips.core.tracking import (
    _DID_SET,
    _DID_UNDEFINED,
    _N_POSE,
    _N_STATE,
    _S_H,
    _S_HMU,
    _S_M,
    _S_MU,
    _S_P,
    MODEL_NAMES,
    PoseEstimate,
    Tracker,
    TrackerConfig,
    UpdateStatus,
    _advance_models,
    _bearing_geometry,
    _bearing_step,
    _heading_moments_state,
    _heading_predict,
    _heading_step,
    _heading_update,
    _moment_match,
    _pose,
    _pose_into,
    _predict_cv,
    _range_innovation,
    _range_step,
    _range_update,
    _scalar_apply,
    _velocity_apply,
    _velocity_innovation,
    _velocity_step,
    _velocity_update,
    _wrap,
)
from lidar_ips.core.trilateration import (
    crlb_cov,
    linear_trilateration,
    range_sigma_mm,
    solve_position,
)
from lidar_ips.errors import EstimationError

REFS = np.array([[0.0, 1406.0], [2536.0, 7647.0], [5970.0, 1406.0]])  # A, B, C
REV_HZ = 6.0
SIGMA_DEG = 0.25
CHI2_2_95 = 5.991  # 95 % quantile of chi-square with 2 dof

Trajectory = Callable[[float], tuple[np.ndarray, float]]  # t -> (xy mm, heading deg)


class Obs(NamedTuple):
    t: float
    rev: int
    ref: int
    range_mm: float
    sigma_mm: float
    x2_angle_deg: float


class Output(NamedTuple):
    t: float
    pose: PoseEstimate
    xy: np.ndarray
    heading_deg: float


# --------------------------------------------------------------------------- scenarios


def observe(traj: Trajectory, t_end: float, rng: np.random.Generator) -> list[Obs]:
    """Ranges and X2 angles of every reference at the times the beam crosses it."""
    out: list[Obs] = []
    for k in range(round(t_end * REV_HZ)):
        t_rev = k / REV_HZ
        for i, ref in enumerate(REFS):
            xy, hd = traj(t_rev)
            a0 = (hd - math.degrees(math.atan2(ref[1] - xy[1], ref[0] - xy[0]))) % 360.0
            a = a0
            for _ in range(5):  # fixed point, unwrapped around a0 (no jump at 0/360)
                xy, hd = traj(t_rev + a / 360.0 / REV_HZ)
                b = math.degrees(math.atan2(ref[1] - xy[1], ref[0] - xy[0]))
                a = a0 + ((hd - b - a0 + 180.0) % 360.0 - 180.0)
            t = t_rev + a / 360.0 / REV_HZ
            d = float(np.hypot(*(ref - xy)))
            s = float(range_sigma_mm(d))
            ang = (a + rng.normal(0.0, SIGMA_DEG)) % 360.0
            out.append(Obs(t, k, i, d + rng.normal(0.0, s), s, ang))
    out.sort()
    return out


def corrupt(obs: list[Obs], rng: np.random.Generator, fraction: float) -> list[Obs]:
    """accuracy.md section 1: half mixed pixels (+20..200 mm), half occlusions (x0.3..0.95)."""
    out = []
    for o in obs:
        r = o.range_mm
        if rng.random() < fraction:
            r = r + rng.uniform(20.0, 200.0) if rng.random() < 0.5 else r * rng.uniform(0.3, 0.95)
        out.append(o._replace(range_mm=r))
    return out


def first_fix(obs: list[Obs]) -> tuple[np.ndarray, np.ndarray]:
    """Weighted GN fix of the first revolution (how the engine initialises)."""
    first = sorted((o for o in obs if o.rev == 0), key=lambda o: o.ref)
    fix = solve_position(REFS, [o.range_mm for o in first], [o.sigma_mm for o in first])
    return fix.xy, fix.cov


def track(
    obs: list[Obs],
    traj: Trajectory,
    t_end: float,
    *,
    config: TrackerConfig | None = None,
    bearings: bool = True,
    init_motion_sigma_mm: float = 250.0,
) -> tuple[Tracker, list[Output]]:
    """Initialise from the first revolution, then fuse and publish at each revolution's end."""
    tr = Tracker(config)
    xy0, cov0 = first_fix(obs)
    t0 = 1.0 / REV_HZ
    # The fix is up to one revolution of motion old: inflate its covariance accordingly.
    tr.initialise(t0, xy0, cov0 + np.eye(2) * init_motion_sigma_mm**2, traj(t0)[1], 3.0)
    rest = [o for o in obs if o.t > t0]
    j = 0
    out: list[Output] = []
    for k in range(2, round(t_end * REV_HZ) + 1):
        te = k / REV_HZ
        while j < len(rest) and rest[j].t <= te:
            o = rest[j]
            tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
            if bearings:
                tr.update_bearing(o.t, REFS[o.ref], o.x2_angle_deg, SIGMA_DEG)
            j += 1
        xy, hd = traj(te)
        out.append(Output(te, tr.predict(te), xy, hd))
    return tr, out


def standing(xy: np.ndarray, heading: float = 40.0) -> Trajectory:
    return lambda t: (xy, heading)


def walking_line(p0: np.ndarray, u: tuple[float, float], gait: bool = True) -> Trajectory:
    """1.4 m/s along ``u``; gait: +-7 % speed at 1.8 Hz, +-10 mm sway at 0.9 Hz (section 3)."""
    d = np.asarray(u, dtype=np.float64) / np.hypot(*u)
    n = np.array([-d[1], d[0]])
    w1, w2 = 2 * math.pi * 1.8, 2 * math.pi * 0.9
    g = 1.0 if gait else 0.0

    def traj(t: float) -> tuple[np.ndarray, float]:
        s = 1400.0 * t - g * (1400.0 * 0.07 / w1) * math.cos(w1 * t)
        return p0 + s * d + g * 10.0 * math.sin(w2 * t) * n, 75.0

    return traj


def walk_cases(n: int) -> list[tuple[np.ndarray, tuple[float, float]]]:
    """Lateral walks (along x) and longitudinal ones (along y) across the test area."""
    cases = []
    for i in range(n):
        if i % 2 == 0:
            cases.append((np.array([700.0, (3050.0, 3720.0, 4420.0)[i // 2 % 3]]), (1.0, 0.0)))
        else:
            cases.append((np.array([(1750.0, 2590.0, 3390.0)[i // 2 % 3], 2200.0]), (0.0, 1.0)))
    return cases


def inside_95(out: Output) -> bool:
    e = out.pose.xy - out.xy
    return bool(e @ np.linalg.solve(out.pose.cov, e) <= CHI2_2_95)


# --------------------------------------------------------------------------- (1) static


def test_static_converges_below_per_scan_crlb_and_stationary_dominates() -> None:
    errors: list[float] = []
    crlb_rms: list[float] = []
    p_stationary: list[float] = []
    for seed in range(12):
        rng = np.random.default_rng(700 + seed)
        xy = np.array([2600.0, 3700.0]) + rng.normal(0.0, 400.0, 2)
        traj = standing(xy)
        _, out = track(observe(traj, 6.0, rng), traj, 6.0)
        errors += [float(np.hypot(*(o.pose.xy - o.xy))) for o in out if o.t >= 4.0]
        s = range_sigma_mm(np.hypot(*(xy - REFS).T))
        crlb_rms.append(math.sqrt(np.trace(crlb_cov(REFS, xy, s))))
        p_stationary.append(out[-1].pose.mode_probabilities[0])
    mean, p95 = float(np.mean(errors)), float(np.percentile(errors, 95))
    print(f"static after 4 s: mean {mean:.2f} p95 {p95:.2f} mm; CRLB RMS {np.mean(crlb_rms):.1f}")
    # accuracy.md goal: <= 4 mm mean, <= 8 mm p95; per-scan CRLB ~10 mm RMS.
    assert mean < 3.0 and p95 < 6.0
    assert math.sqrt(np.mean(np.square(errors))) < 0.35 * np.mean(crlb_rms)
    assert min(p_stationary) > 0.8


# --------------------------------------------------------------------------- (2) walking


def test_walking_is_deskewed_in_real_time() -> None:
    errors: list[float] = []
    along: list[float] = []
    naive: list[float] = []
    naive_along: list[float] = []
    for seed, (p0, u) in enumerate(walk_cases(12)):
        rng = np.random.default_rng(100 + seed)
        traj = walking_line(p0, u)
        obs = observe(traj, 3.1, rng)
        _, out = track(obs, traj, 3.1)
        d = np.asarray(u)
        for o in out:
            if o.t >= 1.0:  # burn-in: the velocity is unknown at initialisation
                e = o.pose.xy - o.xy
                errors.append(float(np.hypot(*e)))
                along.append(float(e @ d))
        # The paper's way: trilaterate each revolution's three ranges, publish at its end.
        for k in range(6, round(3.1 * REV_HZ)):
            rev = sorted((o for o in obs if o.rev == k), key=lambda o: o.ref)
            if [o.ref for o in rev] != [0, 1, 2]:
                continue
            e = linear_trilateration(REFS, [o.range_mm for o in rev]) - traj((k + 1) / REV_HZ)[0]
            naive.append(float(np.hypot(*e)))
            naive_along.append(float(e @ d))
    mean, p95, bias = float(np.mean(errors)), float(np.percentile(errors, 95)), np.mean(along)
    print(
        f"walking 1.4 m/s: mean {mean:.1f} p95 {p95:.1f} along-track bias {bias:+.2f} mm; "
        f"naive per-revolution {np.mean(naive):.0f} mm (along {np.mean(naive_along):+.0f})"
    )
    # accuracy.md goals: <= 15 mm mean, <= 35 mm p95, |along-track bias| <= 3 mm.
    assert mean < 15.0 and p95 < 35.0
    assert abs(bias) < 3.0
    assert np.mean(naive) > 90.0 and np.mean(naive_along) < -90.0  # lag of ~117 mm


# --------------------------------------------------------------------------- (3) start-stop


def start_stop(p0: np.ndarray, u: tuple[float, float]) -> Trajectory:
    """Stand 2 s, accelerate at 1.5 m/s^2 to 1.4 m/s, cruise, brake to stand at 4.5 s."""
    d = np.asarray(u, dtype=np.float64) / np.hypot(*u)
    v, acc, t_a, t_b = 1400.0, 1500.0, 2.0, 4.5
    ta = v / acc
    s1 = 0.5 * acc * ta * ta

    def s_of(t: float) -> float:
        if t <= t_a:
            return 0.0
        if t <= t_a + ta:
            return 0.5 * acc * (t - t_a) ** 2
        if t <= t_b - ta:
            return s1 + v * (t - t_a - ta)
        s2 = s1 + v * (t_b - 2 * ta - t_a)
        if t <= t_b:
            dt = t - (t_b - ta)
            return s2 + v * dt - 0.5 * acc * dt * dt
        return s2 + s1

    return lambda t: (p0 + s_of(t) * d, 75.0)


def test_start_stop_settles() -> None:
    moving, settled, p_moving, p_still = [], [], [], []
    for seed in range(6):
        rng = np.random.default_rng(200 + seed)
        traj = start_stop(np.array([1200.0, 3700.0]), (1.0, 0.1))
        tr, out = track(observe(traj, 7.0, rng), traj, 7.0, init_motion_sigma_mm=30.0)
        for o in out:
            e = float(np.hypot(*(o.pose.xy - o.xy)))
            if 2.0 <= o.t < 4.5:
                moving.append(e)
            if 3.0 <= o.t < 3.5:
                p_moving.append(1.0 - o.pose.mode_probabilities[0])
            if o.t >= 6.0:
                settled.append(e)
                p_still.append(o.pose.mode_probabilities[0])
        assert not tr.needs_reinit
    print(
        f"start-stop: moving mean {np.mean(moving):.1f} max {np.max(moving):.1f}; settled "
        f"mean {np.mean(settled):.2f} p95 {np.percentile(settled, 95):.2f} mm"
    )
    assert np.mean(moving) < 25.0 and np.max(moving) < 100.0
    assert np.mean(settled) < 4.0 and np.percentile(settled, 95) < 8.0
    assert min(p_moving) > 0.9  # a moving model carries the cruise
    assert np.mean(p_still) > 0.8  # and the stationary one takes over after the stop


def test_cross_track_noise_ratio_keeps_a_start_on_its_line() -> None:
    """The walking model's cross-track noise is a tenth of its along-track noise (gait sway
    ~0.3 m/s^2 against ~1.1 m/s^2 of speed swing): isotropic noise lets the sideways velocity
    wander ~290 mm/s per revolution, which shows as sideways error after a start. Here, with
    ideal extraction, the gain is ~7 %; in the engine it is larger, because a sideways error
    moves the extraction windows off the plates (docs/accuracy.md)."""
    cross: dict[str, list[float]] = {"isotropic": [], "default": []}
    for seed in range(6):
        traj = start_stop(np.array([1200.0, 3700.0]), (1.0, 0.1))
        obs = observe(traj, 4.5, np.random.default_rng(200 + seed))
        d = np.array([1.0, 0.1]) / math.hypot(1.0, 0.1)
        n = np.array([-d[1], d[0]])
        iso_cfg = TrackerConfig(walking_cross_q_ratio=1.0)
        for name, cfg in (("isotropic", iso_cfg), ("default", None)):
            _, out = track(obs, traj, 4.5, config=cfg, init_motion_sigma_mm=30.0)
            cross[name] += [abs(float((o.pose.xy - o.xy) @ n)) for o in out if 2.0 <= o.t < 4.5]
    iso, dflt = float(np.mean(cross["isotropic"])), float(np.mean(cross["default"]))
    print(f"start and cruise, cross-track mean: isotropic {iso:.2f} mm, default {dflt:.2f} mm")
    assert dflt < 0.95 * iso


# --------------------------------------------------------------------------- (4) turning


def turning(xy: np.ndarray, rate: float = 90.0) -> Trajectory:
    """Stand, ramp to ``rate`` deg/s in 0.3 s, turn for 3.7 s, ramp down (carts turn in place)."""
    h0, t_on, ramp, t_off = 20.0, 1.5, 0.3, 5.5
    al = rate / ramp

    def hd(t: float) -> float:
        if t < t_on:
            return h0
        if t < t_on + ramp:
            return h0 + 0.5 * al * (t - t_on) ** 2
        h1 = h0 + 0.5 * al * ramp**2
        if t < t_off:
            return h1 + rate * (t - t_on - ramp)
        h2 = h1 + rate * (t_off - t_on - ramp)
        if t < t_off + ramp:
            dt = t - t_off
            return h2 + rate * dt - 0.5 * al * dt * dt
        return h2 + 0.5 * al * ramp**2

    return lambda t: (xy, hd(t))


def test_turning_on_the_spot_tracks_heading_and_keeps_position() -> None:
    heading_err, pos_err, omega = [], [], []
    for seed in range(4):
        rng = np.random.default_rng(300 + seed)
        traj = turning(np.array([2600.0, 3700.0]) + rng.normal(0.0, 200.0, 2))
        tr, out = track(observe(traj, 7.0, rng), traj, 7.0, init_motion_sigma_mm=30.0)
        for o in out:
            assert o.pose.heading_deg is not None and o.pose.omega_deg_s is not None
            heading_err.append(abs((o.pose.heading_deg - o.heading_deg + 180.0) % 360.0 - 180.0))
            if o.t >= 1.0:
                pos_err.append(float(np.hypot(*(o.pose.xy - o.xy))))
            if 2.5 <= o.t < 5.0:
                omega.append(o.pose.omega_deg_s)
        assert tr.stats.bearing_counts[UpdateStatus.REJECTED_GATE.value] == 0
    print(
        f"turning 90 deg/s: heading err mean {np.mean(heading_err):.2f} max "
        f"{np.max(heading_err):.2f} deg; omega {np.mean(omega):.1f} deg/s; position mean "
        f"{np.mean(pos_err):.2f} mm"
    )
    assert np.mean(heading_err) < 0.6 and np.max(heading_err) < 3.0
    assert abs(np.mean(omega) - 90.0) < 3.0
    assert np.mean(pos_err) < 5.0


def test_standing_heading_is_steady_and_a_turn_switches_model() -> None:
    """The heading IMM: a standing node's heading is steadier than with one agile model (the
    engine saw ~1 deg sigma with it); the turn of the test above still tracks (a constant
    rate is steady; the turning model carries the ramps)."""
    traj = standing(np.array([2400.0, 3500.0]), heading=40.0)
    obs = observe(traj, 6.0, np.random.default_rng(77))
    sig: dict[str, float] = {}
    err: dict[str, float] = {}
    agile = TrackerConfig(omega_q_steady_rad2_s3=TrackerConfig().omega_q_rad2_s3)
    for name, cfg in (("imm", None), ("agile", agile)):
        _, out = track(obs, traj, 6.0, config=cfg, init_motion_sigma_mm=30.0)
        late = [o for o in out if o.t >= 3.0]
        sig[name] = float(np.mean([o.pose.heading_sigma_deg or np.nan for o in late]))
        err[name] = float(
            np.sqrt(np.mean([((o.pose.heading_deg or np.nan) - 40.0) ** 2 for o in late]))
        )
    print(f"standing heading sigma / rms error: IMM {sig['imm']:.3f} / {err['imm']:.3f}, "
          f"one agile model {sig['agile']:.3f} / {err['agile']:.3f} deg")  # fmt: skip
    assert sig["imm"] < 0.65 * sig["agile"] and err["imm"] < 0.75 * err["agile"]
    assert err["imm"] < 2.0 * sig["imm"]  # honest


def test_heading_state_is_checked() -> None:
    tr = Tracker()
    tr.initialise(0.0, [1000.0, 2000.0], np.eye(2), 10.0)
    state = tr.to_state()
    bad = {**state, "heading": {**state["heading"], "models": [[0.0] * 5]}}
    with pytest.raises(EstimationError, match="2 models"):
        Tracker.from_state(bad)
    with pytest.raises(EstimationError, match="heading_switch_rates_hz"):
        TrackerConfig(heading_switch_rates_hz=(0.0, 1.0))


# --------------------------------------------------------------------------- (5) outliers


@pytest.mark.parametrize("kind", ["static", "walking"])
def test_one_percent_outliers_barely_change_p95(kind: str) -> None:
    clean: list[float] = []
    dirty: list[float] = []
    n_gated = 0
    for seed in range(30 if kind == "static" else 24):
        rng = np.random.default_rng(500 + seed)
        if kind == "static":
            traj = standing(np.array([2600.0, 3700.0]) + rng.normal(0.0, 400.0, 2))
            t_end, t_min = 8.0, 4.0
        else:
            p0, u = walk_cases(24)[seed]
            traj, t_end, t_min = walking_line(p0, u), 3.1, 1.0
        obs = observe(traj, t_end, rng)
        bad = corrupt(obs, np.random.default_rng(900 + seed), 0.01)
        for data, errs in ((obs, clean), (bad, dirty)):
            tr, out = track(data, traj, t_end)
            errs += [float(np.hypot(*(o.pose.xy - o.xy))) for o in out if o.t >= t_min]
        n_gated += tr.stats.range_counts[UpdateStatus.REJECTED_GATE.value]
    p95_clean, p95_dirty = np.percentile(clean, 95), np.percentile(dirty, 95)
    print(
        f"{kind} 1 % outliers: p95 {p95_clean:.2f} -> {p95_dirty:.2f} mm, max "
        f"{np.max(dirty):.1f}, {n_gated} gated"
    )
    assert n_gated > 0
    assert p95_dirty - p95_clean < 2.0  # accuracy.md goal
    assert np.max(dirty) < 100.0


# --------------------------------------------------------------------------- (6) covariance


def test_covariance_is_honest() -> None:
    static_in, walk_in = [], []
    for seed in range(30):
        rng = np.random.default_rng(1000 + seed)
        traj = standing(np.array([2600.0, 3700.0]) + rng.normal(0.0, 400.0, 2))
        _, out = track(observe(traj, 8.0, rng), traj, 8.0)
        static_in += [inside_95(o) for o in out if o.t >= 1.0]
    for seed, (p0, u) in enumerate(walk_cases(24)):
        rng = np.random.default_rng(1100 + seed)
        traj = walking_line(p0, u)
        _, out = track(observe(traj, 3.1, rng), traj, 3.1)
        walk_in += [inside_95(o) for o in out if o.t >= 1.0]
    fs, fw = float(np.mean(static_in)), float(np.mean(walk_in))
    print(f"inside the 95 % ellipse: static {fs:.3f} ({len(static_in)}), walking {fw:.3f}")
    assert 0.85 <= fs <= 0.99
    assert 0.85 <= fw <= 0.99


# --------------------------------------------------------------------------- (7) divergence


def test_a_teleport_is_followed_by_the_manoeuvring_model() -> None:
    """850 mm in one revolution (a node carried off): the high-q manoeuvring model takes the
    ranges that every other model gates out, and the track is at the new place within a
    second, without a re-initialisation."""
    rng = np.random.default_rng(5)
    xy0 = np.array([2600.0, 3700.0])
    jump = np.array([800.0, -300.0])

    def traj(t: float) -> tuple[np.ndarray, float]:
        return (xy0 if t < 3.0 else xy0 + jump), 40.0

    tr = Tracker()
    tr.initialise(1.0 / REV_HZ, xy0, np.eye(2) * 25.0, 40.0, 1.0)
    peak = 0.0
    for o in observe(traj, 6.0, rng):
        if o.t <= 1.0 / REV_HZ:
            continue
        res = tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
        if o.t < 3.0:
            assert res.accepted and not tr.needs_reinit
        else:
            peak = max(peak, tr.mode_probabilities[MODEL_NAMES.index("manoeuvring")])
    assert peak > 0.3
    assert tr.stats.range_counts[UpdateStatus.REJECTED_GATE.value] >= 1
    assert np.hypot(*(tr.predict(6.0).xy - (xy0 + jump))) < 6.0
    assert tr.mode_probabilities[0] > 0.9  # standing again
    assert tr.stats.initialisations == 1


def test_divergence_guard_after_a_teleport_it_cannot_follow_and_reinit() -> None:
    """With no model agile enough to follow (the manoeuvring model as slow as the walking
    one), the 850 mm teleport is gated out update after update: the guard trips within a
    few revolutions and a fresh fix restarts the track. (In the engine, a track holding
    wrong surfaces is caught by its weak-revolution count and the revolution check.)"""
    rng = np.random.default_rng(5)
    xy0 = np.array([2600.0, 3700.0])
    jump = np.array([800.0, -300.0])

    def traj(t: float) -> tuple[np.ndarray, float]:
        return (xy0 if t < 3.0 else xy0 + jump), 40.0

    obs = observe(traj, 6.0, rng)
    cfg = TrackerConfig(manoeuvre_q_mm2_s3=TrackerConfig().walking_q_mm2_s3)
    tr = Tracker(cfg)
    tr.initialise(1.0 / REV_HZ, xy0, np.eye(2) * 25.0, 40.0, 1.0)
    t_flag = None
    for o in obs:
        if o.t <= 1.0 / REV_HZ:
            continue
        res = tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
        if o.t < 3.0:
            assert res.accepted and not tr.needs_reinit
        if tr.needs_reinit:
            t_flag = o.t
            break
    assert t_flag is not None and 3.0 < t_flag < 3.0 + 4.0 / REV_HZ  # ~3 revolutions
    st = tr.stats
    assert st.consecutive_bad_ranges == cfg.divergence_count
    assert st.range_counts[UpdateStatus.REJECTED_GATE.value] >= 1
    assert st.range_nis_recent > 1.0
    # The engine re-initialises from a fresh fix of the next full revolution.
    k = math.ceil(t_flag * REV_HZ)
    rev = sorted((o for o in obs if o.rev == k), key=lambda o: o.ref)
    fix = solve_position(REFS, [o.range_mm for o in rev], [o.sigma_mm for o in rev])
    tr.initialise((k + 1) / REV_HZ, fix.xy, fix.cov + np.eye(2) * 50.0**2, 40.0, 2.0)
    assert not tr.needs_reinit and tr.stats.initialisations == 2
    for o in obs:
        if o.t > (k + 1) / REV_HZ:
            tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
    assert np.hypot(*(tr.predict(6.0).xy - (xy0 + jump))) < 6.0


# --------------------------------------------------------------------------- (8) state


def json_safe(x: Any) -> bool:
    if isinstance(x, dict):
        return all(isinstance(k, str) and json_safe(v) for k, v in x.items())
    if isinstance(x, list):
        return all(json_safe(v) for v in x)
    return type(x) in (float, int, str)


def test_state_round_trip_mid_stream_is_exact() -> None:
    rng = np.random.default_rng(42)
    traj = walking_line(np.array([700.0, 3720.0]), (1.0, 0.0))
    obs = observe(traj, 3.0, rng)
    tr = Tracker()
    xy0, cov0 = first_fix(obs)
    tr.initialise(1.0 / REV_HZ, xy0, cov0 + np.eye(2) * 250.0**2, 75.0, 3.0)
    rest = [o for o in obs if o.t > 1.0 / REV_HZ]
    half = len(rest) // 2
    for o in rest[:half]:
        tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
        tr.update_bearing(o.t, REFS[o.ref], o.x2_angle_deg, SIGMA_DEG)
    state = tr.to_state()
    assert json_safe(state)
    clone = Tracker.from_state(json.loads(json.dumps(state)))
    assert clone.to_state() == state
    for o in rest[half:]:
        a = tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
        b = clone.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
        assert a == b
        a = tr.update_bearing(o.t, REFS[o.ref], o.x2_angle_deg, SIGMA_DEG)
        b = clone.update_bearing(o.t, REFS[o.ref], o.x2_angle_deg, SIGMA_DEG)
        assert a == b
    pa, pb = tr.predict(3.0), clone.predict(3.0)
    np.testing.assert_allclose(pa.xy, pb.xy, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pa.cov, pb.cov, rtol=0, atol=1e-12)
    assert pa.heading_deg == pytest.approx(pb.heading_deg, abs=1e-12)
    assert pa.mode_probabilities == pb.mode_probabilities
    assert tr.to_state() == clone.to_state()


def test_from_state_rejects_bad_documents() -> None:
    tr = Tracker()
    tr.initialise(0.0, [1000.0, 2000.0], np.eye(2), 0.0)
    state = tr.to_state()
    with pytest.raises(EstimationError, match="version"):
        Tracker.from_state({**state, "version": 99})
    with pytest.raises(EstimationError, match="invalid tracker state"):
        Tracker.from_state({k: v for k, v in state.items() if k != "models"})
    with pytest.raises(EstimationError, match="4 x 4"):
        Tracker.from_state({**state, "models": [[0.0] * 4] * 2})
    with pytest.raises(EstimationError, match="configuration"):
        Tracker.from_state({**state, "config": {"no_such_knob": 1}})


# --------------------------------------------------------------------------- mechanics


def test_out_of_order_invalid_and_uninitialised_are_counted_not_raised() -> None:
    tr = Tracker()
    ref = REFS[0]
    assert tr.update_range(0.0, ref, 3000.0, 5.0).status is UpdateStatus.REJECTED_NOT_INITIALISED
    with pytest.raises(EstimationError, match="not initialised"):
        tr.predict(0.0)
    xy = np.array([2600.0, 3700.0])
    r = float(np.hypot(*(xy - ref)))
    tr.initialise(1.0, xy, np.eye(2) * 4.0, 0.0)
    assert tr.update_range(1.1, ref, r, 5.0).accepted
    # Within the tolerance (1 ms): fused at the filter time.
    assert tr.update_range(1.0995, ref, r, 5.0).accepted
    assert tr.time_s == pytest.approx(1.1)
    late = tr.update_range(1.05, ref, r, 5.0)
    assert late.status is UpdateStatus.REJECTED_OUT_OF_ORDER and not late.accepted
    assert tr.update_bearing(1.0, ref, 10.0, 0.3).status is UpdateStatus.REJECTED_OUT_OF_ORDER
    assert tr.update_range(1.2, ref, math.nan, 5.0).status is UpdateStatus.REJECTED_INVALID
    assert tr.update_range(1.2, ref, r, 0.0).status is UpdateStatus.REJECTED_INVALID
    assert tr.update_range(1.2, (math.inf, 0.0), r, 5.0).status is UpdateStatus.REJECTED_INVALID
    counts = tr.stats.range_counts
    assert counts[UpdateStatus.REJECTED_OUT_OF_ORDER.value] == 1
    assert counts[UpdateStatus.REJECTED_INVALID.value] == 3
    assert counts[UpdateStatus.REJECTED_NOT_INITIALISED.value] == 1
    assert counts[UpdateStatus.ACCEPTED.value] == 2
    assert tr.stats.bearing_counts[UpdateStatus.REJECTED_OUT_OF_ORDER.value] == 1
    assert tr.time_s == pytest.approx(1.1)  # rejected measurements do not move the clock
    with pytest.raises(EstimationError, match="before the filter time"):
        tr.predict(1.0)


def test_predict_does_not_change_the_filter() -> None:
    tr = Tracker()
    tr.initialise(0.0, [2000.0, 3000.0], np.eye(2) * 100.0, 10.0, 2.0, velocity_mm_s=[500, 0])
    before = tr.to_state()
    p1 = tr.predict(0.5)
    p2 = tr.predict(0.5)
    assert tr.to_state() == before
    np.testing.assert_array_equal(p1.xy, p2.xy)
    assert p1.t_s == 0.5
    # With velocity known, the moving models carry the position forward.
    assert p1.xy[0] > 2000.0
    assert p1.sigma_mm == pytest.approx(math.sqrt(np.linalg.eigvalsh(p1.cov)[-1]))
    assert len(p1.mode_probabilities) == len(MODEL_NAMES)


def test_predict_model_is_each_models_own_prediction() -> None:
    tr = Tracker()
    tr.initialise(0.0, [2000.0, 3000.0], np.eye(2) * 100.0, 10.0, 2.0, velocity_mm_s=[500, 0])
    before = tr.to_state()
    m0, p0 = tr.predict_model(0.2, 0)
    m2, p2 = tr.predict_model(0.2, 2)
    assert tr.to_state() == before
    np.testing.assert_allclose(m0, [2000.0, 3000.0, 0.0, 0.0])  # stationary: does not move
    np.testing.assert_allclose(m2, [2100.0, 3000.0, 500.0, 0.0])  # CV: x + v dt
    q = tr.config.walking_q_mm2_s3
    v_var = tr.config.initial_velocity_sigma_mm_s**2
    # P' = F P F' + Q per axis: 100 + dt^2 v_var + q dt^3 / 3.
    assert p2[0, 0] == pytest.approx(100.0 + 0.04 * v_var + q * 0.2**3 / 3.0)
    assert p2[0, 0] > p0[0, 0]
    # The mixture's mean is the mu-weighted mean of the models' means.
    mix = tr.predict(0.2)
    m1, _ = tr.predict_model(0.2, 1)
    mu = tr.mode_probabilities
    m3, _ = tr.predict_model(0.2, 3)
    np.testing.assert_allclose(m3, m2)  # the manoeuvring model: the same CV mean, more noise
    np.testing.assert_allclose(
        mix.xy, mu[0] * m0[:2] + mu[1] * m1[:2] + mu[2] * m2[:2] + mu[3] * m3[:2]
    )
    with pytest.raises(EstimationError):
        tr.predict_model(0.2, len(MODEL_NAMES))


def test_initial_mode_probabilities_can_be_given_and_are_checked() -> None:
    """A node measured moving at its start is started off the stationary model: the
    mixture then carries the whole velocity forward."""
    tr = Tracker()
    mu = (1e-6, 0.3, 0.4, 0.3 - 1e-6)
    tr.initialise(0.0, [2000.0, 3000.0], np.eye(2) * 100.0, 10.0, 2.0, velocity_mm_s=[1400, 0],
                  velocity_cov=np.eye(2) * 50.0**2, mode_probabilities=mu)  # fmt: skip
    assert tr.mode_probabilities == pytest.approx(mu)
    assert tr.predict(0.1).xy[0] == pytest.approx(2140.0, abs=0.1)
    uniform = Tracker()
    uniform.initialise(0.0, [2000.0, 3000.0], np.eye(2) * 100.0, 10.0, 2.0,
                       velocity_mm_s=[1400, 0], velocity_cov=np.eye(2) * 50.0**2)  # fmt: skip
    assert uniform.predict(0.1).xy[0] == pytest.approx(2105.0, abs=0.1)  # a quarter stands
    for bad in ((0.5, 0.5), (0.0, 0.5, 0.25, 0.25), (0.3, 0.3, 0.3, 0.3)):
        with pytest.raises(EstimationError, match="mode_probabilities"):
            Tracker().initialise(0.0, [0.0, 0.0], np.eye(2), mode_probabilities=bad)
    fresh = Tracker()
    with pytest.raises(EstimationError):
        fresh.initialise(0.0, [0.0, 0.0], np.eye(2), mode_probabilities=(1.0,))
    assert not fresh.initialised  # nothing half-set


def test_heading_unknown_is_set_by_the_first_bearing() -> None:
    tr = Tracker()
    xy = np.array([2600.0, 3700.0])
    tr.initialise(0.0, xy, np.eye(2) * 4.0)
    assert tr.predict(0.0).heading_deg is None
    heading = 123.0
    ref = REFS[1]
    b = math.degrees(math.atan2(ref[1] - xy[1], ref[0] - xy[0]))
    assert tr.update_bearing(0.01, ref, (heading - b) % 360.0, 0.2).accepted
    pose = tr.predict(0.01)
    assert pose.heading_deg == pytest.approx(heading, abs=1e-9)
    assert pose.heading_sigma_deg is not None and 0.19 < pose.heading_sigma_deg < 0.3
    # Wrapped innovations: a heading near 0/360 is updated across the wrap.
    tr2 = Tracker()
    tr2.initialise(0.0, xy, np.eye(2) * 4.0, heading_deg=359.5, heading_sigma_deg=1.0)
    res = tr2.update_bearing(0.01, ref, (0.5 - b) % 360.0, 0.2)
    assert res.accepted and res.innovation == pytest.approx(1.0, abs=0.01)
    h = tr2.predict(0.01).heading_deg
    assert h is not None and (h < 1.0 or h > 359.0)


def test_config_validation() -> None:
    with pytest.raises(EstimationError, match="walking_q_mm2_s3"):
        TrackerConfig(walking_q_mm2_s3=0.0)
    with pytest.raises(EstimationError, match="initial_mode_probabilities"):
        TrackerConfig(initial_mode_probabilities=(0.5, 0.5, 0.5))
    with pytest.raises(EstimationError, match=r"mode_switch_rates_hz\[0\]\[1\]"):
        TrackerConfig(mode_switch_rates_hz=((0.0, -1.0, 0.0, 0.0),) + ((0.0,) * 4,) * 3)
    with pytest.raises(EstimationError, match="mode_switch_rates_hz must be 4 x 4"):
        TrackerConfig(mode_switch_rates_hz=((0.0, 1.0, 1.0),) * 3)
    with pytest.raises(EstimationError, match=r"walking_cross_q_ratio must be in \(0, 1\]"):
        TrackerConfig(walking_cross_q_ratio=1.5)
    with pytest.raises(EstimationError, match="manoeuvre_cross_q_ratio"):
        TrackerConfig(manoeuvre_cross_q_ratio=0.0)
    cfg = TrackerConfig(walking_q_mm2_s3=2e5)
    assert TrackerConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(EstimationError, match="cov"):
        Tracker().initialise(0.0, [0.0, 0.0], -np.eye(2))


@pytest.mark.kernel
def test_transition_matrix_is_the_markov_exponential() -> None:
    tr = Tracker()
    gen = np.array(TrackerConfig().mode_switch_rates_hz)
    np.fill_diagonal(gen, -gen.sum(axis=1))
    pi = np.array(tr._transition(0.001))
    np.testing.assert_allclose(pi, np.eye(len(MODEL_NAMES)) + gen * 0.001, atol=1e-5)
    pi_a, pi_b = np.array(tr._transition(0.5)), np.array(tr._transition(1.0))
    np.testing.assert_allclose(pi_a @ pi_a, pi_b, atol=1e-12)  # Chapman-Kolmogorov
    np.testing.assert_allclose(pi_b.sum(axis=1), 1.0, atol=1e-15)


# --------------------------------------------------------------------------- numerics


def cov4(c: np.ndarray) -> np.ndarray:
    xx, xy, xu, xv, yy, yu, yv, uu, uv, vv = c
    return np.array([[xx, xy, xu, xv], [xy, yy, yu, yv], [xu, yu, uu, uv], [xv, yv, uv, vv]])


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A model's mean (4,) and the 10 unique entries (10,) of a random covariance."""
    a = rng.normal(size=(4, 4)) * [10.0, 10.0, 100.0, 100.0]
    p = a @ a.T + np.eye(4)
    m = np.array([2500.0, 3500.0, 700.0, -300.0]) + rng.normal(0.0, 50.0, 4)
    return m, p[np.triu_indices(4)]


def predicted_cv(  # noqa: PLR0917 - the kernel's arguments
    m: np.ndarray, p: np.ndarray, dt: float, q: float, cross: float = 1.0, v0_2: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """``_predict_cv`` (in place) on copies."""
    m2, p2 = m.copy(), p.copy()
    _predict_cv(m2, p2, dt, q, cross, v0_2)
    return m2, p2


@pytest.mark.kernel
def test_unrolled_maths_equal_matrix_kalman_filter() -> None:
    rng = np.random.default_rng(9)
    for _ in range(20):
        m, p = random_state(rng)
        dt, q = float(rng.uniform(0.001, 0.2)), 5e5
        # Prediction: x' = F x, P' = F P F' + Q (continuous white-noise acceleration).
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        qb = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        qm = np.zeros((4, 4))
        qm[np.ix_([0, 2], [0, 2])] = qb
        qm[np.ix_([1, 3], [1, 3])] = qb
        m2, p2 = predicted_cv(m, p, dt, q)
        np.testing.assert_allclose(m2, f @ m, rtol=1e-14)
        np.testing.assert_allclose(cov4(p2), f @ cov4(p) @ f.T + qm, rtol=1e-12, atol=1e-9)
        # Scalar range update: S = H P H' + R, K = P H' / S, x += K nu, P -= K S K'.
        ref, r, rr = (0.0, 1406.0), float(np.hypot(m2[0], m2[1] - 1406.0) + 7.0), 49.0
        a0, a1, a2, a3, s, _, nu, az, h = _range_innovation(m2, p2, *ref, r, rr)
        hm = np.array([[(m2[0] - ref[0]) / h, (m2[1] - ref[1]) / h, 0.0, 0.0]])
        pm = cov4(p2)
        s_ref = float((hm @ pm @ hm.T).item()) + rr
        k = pm @ hm.T / s_ref
        assert s == pytest.approx(s_ref, rel=1e-13) and nu == pytest.approx(7.0, abs=1e-9)
        assert az == pytest.approx(abs(nu) / math.sqrt(s_ref), rel=1e-13)
        m3, p3 = m2.copy(), p2.copy()
        _scalar_apply(m3, p3, a0, a1, a2, a3, s, nu)
        np.testing.assert_allclose(m3, m2 + k[:, 0] * nu, rtol=1e-13)
        np.testing.assert_allclose(cov4(p3), pm - k @ k.T * s_ref, rtol=1e-10, atol=1e-8)


@pytest.mark.kernel
def test_direction_dependent_process_noise_is_the_kronecker_product() -> None:
    """Q = Qt (x) Qs, Qs = q (c I + (1 - c) u u'), c = 1 - w (1 - ratio), w = s^2/(s^2+v0^2):
    along the velocity the density is q, across it q c; standing still it is isotropic."""
    rng = np.random.default_rng(11)
    q, ratio, v0 = 5e5, 0.1, 300.0
    for k in range(20):
        m, p = random_state(rng)
        if k == 0:
            m[2] = m[3] = 0.0
        dt = float(rng.uniform(0.001, 0.2))
        u = np.array(m[2:])
        s2 = float(u @ u)
        c = 1.0 - s2 / (s2 + v0 * v0) * (1.0 - ratio)
        uu = np.outer(u, u) / s2 if s2 > 0 else np.zeros((2, 2))
        qs = q * (c * np.eye(2) + (1.0 - c) * uu)
        qt = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        # State order [x, y, vx, vy]: Q[i, j] = Qt[ti, tj] Qs[si, sj] with t = (0, 0, 1, 1),
        # s = (0, 1, 0, 1).
        ti, si = [0, 0, 1, 1], [0, 1, 0, 1]
        qm = np.array([[qt[ti[i], ti[j]] * qs[si[i], si[j]] for j in range(4)] for i in range(4)])
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        _, p2 = predicted_cv(m, p, dt, q, ratio, v0 * v0)
        np.testing.assert_allclose(cov4(p2), f @ cov4(p) @ f.T + qm, rtol=1e-12, atol=1e-9)
        dq = cov4(p2) - f @ cov4(p) @ f.T
        vel_block = dq[2:, 2:] / dt
        if s2 > 0:
            along = u / math.sqrt(s2)
            across = np.array([-along[1], along[0]])
            assert along @ vel_block @ along == pytest.approx(q, rel=1e-9)
            assert across @ vel_block @ across == pytest.approx(q * c, rel=1e-9)
            assert c < 0.5  # random_state gives speeds of several hundred mm/s, above v0
        else:
            np.testing.assert_allclose(vel_block, q * np.eye(2), rtol=1e-9)


@pytest.mark.kernel
def test_moment_match_equals_mixture_moments() -> None:
    rng = np.random.default_rng(10)
    states = [random_state(rng) for _ in range(3)]
    w = [0.2, 0.5, 0.3]
    mean, c = np.empty(4), np.empty(10)
    _moment_match(
        np.array(w), np.array([s[0] for s in states]), np.array([s[1] for s in states]), mean, c
    )
    ms = np.array([s[0] for s in states])
    ref_mean = np.asarray(w) @ ms
    ref_cov = sum(
        wi * (cov4(s[1]) + np.outer(mi - ref_mean, mi - ref_mean))
        for wi, mi, s in zip(w, ms, states, strict=True)
    )
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-14)
    np.testing.assert_allclose(cov4(c), ref_cov, rtol=1e-12)


# --------------------------------------------------------------------------- velocity


@pytest.mark.kernel
def test_velocity_update_equals_matrix_kalman_filter() -> None:
    rng = np.random.default_rng(21)
    h = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    for _ in range(20):
        m, p = random_state(rng)
        a = rng.normal(size=(2, 2)) * 40.0
        r = a @ a.T + np.eye(2) * 25.0
        z = np.array(m[2:]) + rng.normal(0.0, 60.0, 2)
        s11, s12, s22, det, nx, ny, d2 = _velocity_innovation(
            m, p, float(z[0]), float(z[1]), r[0, 0], r[0, 1], r[1, 1]
        )
        pm = cov4(p)
        s_ref = h @ pm @ h.T + r
        nu = z - h @ m
        np.testing.assert_allclose([[s11, s12], [s12, s22]], s_ref, rtol=1e-13)
        assert det == pytest.approx(np.linalg.det(s_ref), rel=1e-10)
        assert d2 == pytest.approx(float(nu @ np.linalg.solve(s_ref, nu)), rel=1e-10)
        m2, p2 = m.copy(), p.copy()
        _velocity_apply(m2, p2, s11, s12, s22, det, nx, ny)
        k = pm @ h.T @ np.linalg.inv(s_ref)
        np.testing.assert_allclose(m2, m + k @ nu, rtol=1e-12)
        np.testing.assert_allclose(cov4(p2), pm - k @ h @ pm, rtol=1e-9, atol=1e-7)


def test_a_measured_velocity_takes_a_standing_track_out_of_the_stationary_model() -> None:
    # A node that has stood for a second starts walking: the ranges of one revolution cannot
    # tell (it moved by 7-20 mm), two wall velocities can (one is not enough: the outlier
    # floor of the likelihood keeps a single odd measurement from switching the model).
    xy = np.array([2600.0, 3700.0])
    tr = Tracker()
    tr.initialise(0.0, xy, np.eye(2) * 4.0, 40.0, 1.0)
    for k in range(6):
        t = (k + 1) / REV_HZ
        for i, ref in enumerate(REFS):
            tr.update_range(t + 0.05 * i, ref, float(np.hypot(*(xy - ref))), 3.0)
    assert tr.mode_probabilities[0] > 0.8
    res = tr.update_velocity(1.1, [450.0, 0.0], np.eye(2) * 40.0**2)
    assert res.accepted
    p1 = tr.mode_probabilities[0]
    assert tr.update_velocity(1.27, [700.0, 0.0], np.eye(2) * 40.0**2).accepted
    print("stationary probability after one and two measurements:", p1, tr.mode_probabilities)
    assert p1 < 0.95 and tr.mode_probabilities[0] < 0.05
    est = tr.predict(1.27)
    assert est.velocity_mm_s[0] > 400.0
    assert tr.stats.range_counts  # ranges and velocities are counted apart
    vc = tr.to_state()["stats"]["velocity_counts"]
    assert vc["accepted"] + vc["inflated"] == 2


def test_velocity_update_rejects_bad_input_and_gates_outliers() -> None:
    tr = Tracker()
    res = tr.update_velocity(0.0, [0.0, 0.0], np.eye(2))
    assert res.status is UpdateStatus.REJECTED_NOT_INITIALISED
    tr.initialise(1.0, [1000.0, 2000.0], np.eye(2) * 4.0, 0.0)
    before = tr.to_state()
    for v, c in (
        ([0.0, 0.0], [[-1.0, 0.0], [0.0, 1.0]]),  # not positive definite
        ([math.nan, 0.0], np.eye(2)),
        ([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]]),
        ([0.0, 0.0, 0.0], np.eye(2)),  # wrong shape
    ):
        assert tr.update_velocity(1.1, v, c).status is UpdateStatus.REJECTED_INVALID
    assert tr.update_velocity(0.5, [0.0, 0.0], np.eye(2)).status is (
        UpdateStatus.REJECTED_OUT_OF_ORDER
    )
    # 20 m/s with a 10 mm/s sigma: beyond every model's gate.
    assert tr.update_velocity(1.1, [20000.0, 0.0], np.eye(2) * 100.0).status is (
        UpdateStatus.REJECTED_GATE
    )
    after = tr.to_state()
    counts = after["stats"].pop("velocity_counts")
    before["stats"].pop("velocity_counts")
    assert counts["rejected_invalid"] == 4 and counts["rejected_gate"] == 1
    # Nothing rejected moved the models (the gated one advanced the clock only).
    np.testing.assert_allclose(
        np.array(after["models"])[:, :2], np.array(before["models"])[:, :2], atol=1e-9
    )


def test_a_heading_measurement_is_a_bearing_without_the_position_term() -> None:
    # A bearing a to a reference at direction beta, with the position's uncertainty
    # negligible at the reference's distance (1000 km here), is the heading beta + a;
    # update_heading must do what update_bearing does then.
    def fresh() -> Tracker:
        tr = Tracker()
        tr.initialise(0.0, [1000.0, 2000.0], np.eye(2) * 1e-9, 30.0, 2.0)
        return tr

    ref = np.array([1000.0 + 6e8, 2000.0 + 8e8])
    beta = math.degrees(math.atan2(ref[1] - 2000.0, ref[0] - 1000.0))
    a, b = fresh(), fresh()
    ra = a.update_bearing(0.1, ref, (31.0 - beta) % 360.0, 0.5)
    rb = b.update_heading(0.1, 31.0, 0.5)
    assert ra.status is rb.status is UpdateStatus.ACCEPTED
    ea, eb = a.predict(0.1), b.predict(0.1)
    assert ea.heading_deg == pytest.approx(eb.heading_deg, abs=1e-6)
    assert ea.heading_sigma_deg == pytest.approx(eb.heading_sigma_deg, rel=1e-6)
    assert 30.5 < float(eb.heading_deg or 0.0) <= 31.0  # pulled most of the way to 31
    assert b.to_state()["stats"]["heading_counts"]["accepted"] == 1
    assert b.update_heading(0.3, math.nan, 0.5).status is UpdateStatus.REJECTED_INVALID


# --------------------------------------------------------------------------- the kernels


def _start_walk_turn(t: float) -> tuple[np.ndarray, float]:
    """Standing 1 s at (2600, 3700), then a 1.5 m/s^2 start to 1.4 m/s along +x, turning
    at 15 deg/s from the start on."""
    tm = max(t - 1.0, 0.0)
    t_acc = 1400.0 / 1500.0
    s = 750.0 * tm * tm if tm < t_acc else 750.0 * t_acc**2 + 1400.0 * (tm - t_acc)
    return np.array([2600.0 + s, 3700.0]), 40.0 + 15.0 * tm


@pytest.mark.kernel
def test_kernels_equal_the_naive_filter_step_by_step() -> None:
    """The compiled filter against the plain-Python one of 0.4.2 (tests/core/_naive_tracking.py):
    a standing node that starts walking and turns, 5 % corrupted ranges, a few gross
    bearings and velocities; after every update the state and the result agree, and every
    branch (gated, inflated, accepted; mixing) is taken."""
    rng = np.random.default_rng(31)
    obs = corrupt(observe(_start_walk_turn, 4.0, rng), rng, 0.05)
    tr = Tracker()
    xy0, cov0 = first_fix(obs)
    t0 = 1.0 / REV_HZ
    tr.initialise(t0, xy0, cov0 + np.eye(2) * 100.0, 40.0, 3.0)
    naive = NaiveTracker(tr.to_state())
    seen: dict[str, set[str]] = {"range": set(), "bearing": set(), "velocity": set()}

    def same(res: Any, ref: tuple[str, float, float, float], kind: str) -> None:
        assert res.status.value == ref[0]
        np.testing.assert_allclose(res[1:], ref[1:], rtol=1e-9, atol=1e-12)
        seen[kind].add(ref[0])
        np.testing.assert_allclose(tr._m, naive.m, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(tr._p, naive.p, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(tr._mu, naive.mu, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(tr._h, naive.h, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(tr._hmu, naive.hmu, rtol=1e-9, atol=1e-15)

    rest = [o for o in obs if o.t > t0]
    j = 0
    for k in range(2, round(4.0 * REV_HZ) + 1):
        te = k / REV_HZ
        while j < len(rest) and rest[j].t <= te:
            o = rest[j]
            rx, ry = (float(v) for v in REFS[o.ref])
            same(
                tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm),
                naive.update_range(o.t, rx, ry, o.range_mm, o.sigma_mm),
                "range",
            )
            a = o.x2_angle_deg + (25.0 if j % 17 == 5 else 0.0)  # a gross bearing now and then
            same(
                tr.update_bearing(o.t, REFS[o.ref], a, SIGMA_DEG),
                naive.update_bearing(o.t, rx, ry, a, SIGMA_DEG),
                "bearing",
            )
            j += 1
        xa, _ = _start_walk_turn(te - 0.05)
        xb, hd = _start_walk_turn(te + 0.05)
        v = (xb - xa) / 0.1 + rng.normal(0.0, 30.0, 2) + (3000.0 if k % 7 == 3 else 0.0)
        r = np.array([[900.0, 150.0], [150.0, 1600.0]])
        same(tr.update_velocity(te, v, r), naive.update_velocity(te, v, r), "velocity")
        psi = math.radians(hd + rng.normal(0.0, 0.5))
        res = tr.update_heading(te, math.degrees(psi), 0.5)
        ref = naive.fuse_heading(te, _wrap_naive(psi), math.radians(0.5) ** 2)
        same(res, ref, "bearing")
        t_out = te + 0.02
        pose = tr.predict(t_out)
        mean, cov = naive.predict(t_out)
        np.testing.assert_allclose(pose.xy, mean[:2], rtol=1e-12)
        np.testing.assert_allclose(pose.velocity_mm_s, mean[2:], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(pose.cov, cov4(np.array(cov))[:2, :2], rtol=1e-9)
        np.testing.assert_allclose(pose.velocity_cov, cov4(np.array(cov))[2:, 2:], rtol=1e-9)
        hm = naive.predict_heading(t_out)
        assert pose.heading_deg == pytest.approx(math.degrees(hm[0]) % 360.0, abs=1e-9)
        assert pose.omega_deg_s == pytest.approx(math.degrees(hm[1]), rel=1e-9, abs=1e-12)
        m2, p2 = tr.predict_model(t_out, 2)
        np.testing.assert_allclose(m2, naive.predict_model(t_out, 2)[0], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(p2, cov4(np.array(naive.predict_model(t_out, 2)[1])), rtol=1e-9)
    assert seen["range"] == {"accepted", "inflated", "rejected_gate"}
    assert seen["bearing"] >= {"accepted", "inflated", "rejected_gate"}
    assert seen["velocity"] >= {"accepted", "rejected_gate"}


# --------------------------------------------------------------------------- fused calls


def _walked(heading: bool) -> Tracker:
    """A tracker two seconds into a start and turn with 5 % corrupted ranges: bearings (and
    a heading) only when ``heading``, a velocity at the end."""
    rng = np.random.default_rng(7)
    obs = corrupt(observe(_start_walk_turn, 2.0, rng), rng, 0.05)
    tr = Tracker()
    xy0, cov0 = first_fix(obs)
    t0 = 1.0 / REV_HZ
    tr.initialise(t0, xy0, cov0 + np.eye(2) * 100.0, 40.0 if heading else None, 3.0)
    for o in obs:
        if o.t > t0:
            tr.update_range(o.t, REFS[o.ref], o.range_mm, o.sigma_mm)
            if heading:
                tr.update_bearing(o.t, REFS[o.ref], o.x2_angle_deg, SIGMA_DEG)
    tr.update_velocity(tr.time_s, [1000.0, 200.0], np.eye(2) * 900.0)
    return tr


def _views(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(m, p, mu, h, hmu)`` of a flat state (tracking's ``_S_*`` layout), as numpy views."""
    return (
        s[_S_M:_S_P].reshape(4, 4),
        s[_S_P:_S_MU].reshape(4, 10),
        s[_S_MU:_S_H],
        s[_S_H:_S_HMU].reshape(2, 5),
        s[_S_HMU:_N_STATE],
    )


@pytest.mark.kernel
@pytest.mark.parametrize("heading", [True, False])
def test_predict_many_rows_are_predict(heading: bool) -> None:
    """Row i of predict_many(times) is predict(times[i]), exactly, and the filter is left
    unchanged (an instant within the tolerance before the filter time included)."""
    tr = _walked(heading)
    state = json.dumps(tr.to_state())
    t = tr.time_s
    times = np.array([t - 0.0005, t, t + 0.01, t + 0.05, t + 0.3])
    many = tr.predict_many(times)
    assert len(many) == times.size
    assert many.heading_known is heading
    assert not many.xy.flags.writeable
    for i, ti in enumerate(times.tolist()):
        e = tr.predict(ti)
        assert float(many.t_s[i]) == e.t_s
        np.testing.assert_array_equal(many.xy[i], e.xy)
        np.testing.assert_array_equal(many.cov[i], e.cov)
        assert float(many.sigma_mm[i]) == e.sigma_mm
        np.testing.assert_array_equal(many.velocity_mm_s[i], e.velocity_mm_s)
        np.testing.assert_array_equal(many.velocity_cov[i], e.velocity_cov)
        assert many.mode_probabilities == e.mode_probabilities
        if heading:
            assert (e.heading_deg, e.heading_sigma_deg, e.omega_deg_s) == (
                float(many.heading_deg[i]),
                float(many.heading_sigma_deg[i]),
                float(many.omega_deg_s[i]),
            )
        else:
            assert e.heading_deg is None and e.heading_sigma_deg is None and e.omega_deg_s is None
            assert np.isnan(many.heading_deg[i]) and np.isnan(many.omega_deg_s[i])
    assert json.dumps(tr.to_state()) == state
    assert len(tr.predict_many([])) == 0
    with pytest.raises(EstimationError, match="before the filter time"):
        tr.predict_many([t + 0.1, t - 0.01])
    with pytest.raises(EstimationError, match="finite"):
        tr.predict_many([t, math.nan])
    with pytest.raises(EstimationError, match="not initialised"):
        Tracker().predict_many([0.0])


@pytest.mark.kernel
def test_pose_into_is_pose_with_predicts_conversions() -> None:
    """The compiled row of _pose_into: _pose's blocks, and the heading converted exactly as
    Python's math.degrees, % 360 and sqrt(max(., 0)) convert it; the heading's moments of
    the flat state are _heading_predict's."""
    tr = _walked(True)
    rng = np.random.default_rng(3)
    m, p, mu, h, hmu = _views(tr._s)
    for _ in range(20):
        dt, dt_h = float(rng.uniform(0.0, 0.5)), float(rng.uniform(0.0, 0.5))
        t_f = 10.0
        t, t_h = t_f + dt, t_f + dt - dt_h
        out = np.empty(_N_POSE)
        _pose_into(tr._s, t, t_f, True, t_h, tr._par, out)
        o, sigma = _pose(m, p, mu, t - t_f, True, h, hmu, t - t_h, tr._par)
        psi, om, pp = (float(v) for v in o[12:15])
        np.testing.assert_array_equal(out[:12], o[:12])
        assert out[12:].tolist() == [
            math.degrees(psi) % 360.0,
            math.degrees(math.sqrt(max(pp, 0.0))),
            math.degrees(om),
            sigma,
            t,
            *mu.tolist(),
        ]
        want = tuple(_heading_predict(h, hmu, dt_h, tr._par).tolist())
        assert _heading_moments_state(tr._s, dt_h, tr._par) == want


@pytest.mark.kernel
def test_step_kernels_are_advance_then_update() -> None:
    """Each fused step kernel leaves the state and returns exactly what the kernels it
    fuses do one after the other: no advance, a prediction, a mixing and prediction."""
    tr = _walked(True)
    par = tr._par
    pi = np.array(tr._transition(0.17))
    rng = np.random.default_rng(11)
    for mode in (0, 1, 2):
        for _ in range(4):
            dt = 0.0 if mode == 0 else float(rng.uniform(0.001, 0.1))
            dt_h = float(rng.uniform(0.0, 0.1))
            adv = tr._s.copy()  # the state advanced by the separate kernel
            m, p, mu, _, _ = _views(adv)
            if mode:
                _advance_models(m, p, mu, pi, mode == 2, dt, par)
            pi_flat = pi.reshape(16)
            # A range (with an outlier now and then), a velocity, a heading, a bearing.
            rx, ry = (float(v) for v in REFS[int(rng.integers(3))])
            r = math.hypot(m[1, 0] - rx, m[1, 1] - ry) + float(rng.choice([0.0, 5.0, 300.0]))
            args = (rx, ry, r, 64.0, par)
            ref, s = adv.copy(), tr._s.copy()
            m_r, p_r, mu_r, h_r, hmu_r = _views(ref)
            want_r = _range_update(m_r, p_r, mu_r, *args)
            assert _range_step(s, pi_flat, mode, dt, *args) == want_r
            np.testing.assert_array_equal(s, ref)
            vel = (float(rng.normal(0.0, 800.0)), float(rng.normal(0.0, 800.0)), 900.0, 50.0, 400.0)
            ref, s = adv.copy(), tr._s.copy()
            m_r, p_r, mu_r, h_r, hmu_r = _views(ref)
            want_v = _velocity_update(m_r, p_r, mu_r, *vel, par)
            assert _velocity_step(s, pi_flat, mode, dt, *vel, par) == want_v
            np.testing.assert_array_equal(s, ref)
            psi, rr = _wrap(float(rng.uniform(-4.0, 4.0))), 1e-4
            ref, s = adv.copy(), tr._s.copy()
            m_r, p_r, mu_r, h_r, hmu_r = _views(ref)
            want_h = _heading_update(h_r, hmu_r, dt_h, psi, rr, par)
            assert _heading_step(s, pi_flat, mode, dt, True, dt_h, psi, rr, par) == want_h
            np.testing.assert_array_equal(s, ref)
            s = tr._s.copy()  # the heading unknown: only advanced, the caller sets it
            assert _heading_step(s, pi_flat, mode, dt, False, dt_h, psi, rr, par)[0] == _DID_SET
            np.testing.assert_array_equal(s, adv)
            a, var_a = float(rng.uniform(0.0, 6.0)), math.radians(0.3) ** 2
            ref, s = adv.copy(), tr._s.copy()
            m_r, p_r, mu_r, h_r, hmu_r = _views(ref)
            _, beta, rr_b = _bearing_geometry(m_r, p_r, mu_r, rx, ry, var_a)
            psi_b = _wrap(a + beta)
            want_b = (*_heading_update(h_r, hmu_r, dt_h, psi_b, rr_b, par), psi_b, rr_b)
            assert _bearing_step(s, pi_flat, mode, dt, rx, ry, a, var_a, True, dt_h, par) == want_b
            np.testing.assert_array_equal(s, ref)
            # On top of the reference: undefined, nothing fused (the advance stays).
            x, y = float(mu @ m[:, 0]), float(mu @ m[:, 1])
            s = tr._s.copy()
            got = _bearing_step(s, pi_flat, mode, dt, x, y, a, var_a, True, dt_h, par)
            assert got[0] == _DID_UNDEFINED
            np.testing.assert_array_equal(s, adv)


def test_a_copied_or_pickled_tracker_is_independent_and_equal() -> None:
    """The state is one buffer (its views are made on access): a deep copy or a pickle
    carries it whole, shares nothing with the original, and goes on exactly alike; the JSON
    state round trip is byte-identical."""
    tr = _walked(True)
    state = json.dumps(tr.to_state())
    assert json.dumps(Tracker.from_state(json.loads(state)).to_state()) == state
    for twin in (copy.deepcopy(tr), pickle.loads(pickle.dumps(tr))):
        assert json.dumps(twin.to_state()) == state
        t = tr.time_s + 0.05
        a = twin.update_range(t, REFS[0], 2500.0, 8.0)
        assert json.dumps(tr.to_state()) == state  # the original untouched
        assert tr.update_range(t, REFS[0], 2500.0, 8.0) == a
        assert json.dumps(twin.to_state()) == json.dumps(tr.to_state())
        tr = Tracker.from_state(json.loads(state))


@pytest.mark.kernel
def test_update_range_bearing_is_update_range_then_update_bearing() -> None:
    """update_range_bearing against the two calls the engine made before it, on twin
    trackers: the same results, the same state (JSON byte for byte) after every step,
    through gated and inflated ranges, a NIS cap, invalid and missing bearings, an
    unknown heading set by the first bearing, and a bearing on top of its reference."""
    rng = np.random.default_rng(17)
    obs = corrupt(observe(_start_walk_turn, 3.0, rng), rng, 0.1)
    t0 = 1.0 / REV_HZ
    xy0, cov0 = first_fix(obs)
    fused, twin = Tracker(), Tracker()
    for tr in (fused, twin):
        tr.initialise(t0, xy0, cov0 + np.eye(2) * 100.0, None, 3.0)
    seen: set[tuple[str, str]] = set()
    for j, o in enumerate(obs):
        if o.t <= t0:
            continue
        # A gross bearing now and then, and a few degrees off (inflated) now and then.
        off = (25.0 if j % 13 == 4 else 0.0) + (1.5 if j % 7 == 3 else 0.0)
        angle: float | None = o.x2_angle_deg + off
        sig_a = SIGMA_DEG if j % 11 != 7 else -1.0  # now and then an invalid bearing
        if j % 9 == 2:
            angle = None
        max_nis = 4.0 if j % 2 else math.inf
        ref_xy = REFS[o.ref]
        if j == 40:  # on top of the reference: the bearing is undefined
            ref_xy = fused.predict(o.t).xy.copy()
        got = fused.update_range_bearing(o.t, ref_xy, o.range_mm, o.sigma_mm, angle, sig_a, max_nis)
        want_r = twin.update_range(o.t, ref_xy, o.range_mm, o.sigma_mm)
        want_b = None
        if angle is not None and want_r.accepted and not want_r.nis > max_nis:
            want_b = twin.update_bearing(o.t, ref_xy, angle, sig_a)
        assert got == (want_r, want_b)
        assert json.dumps(fused.to_state()) == json.dumps(twin.to_state())
        seen.add((want_r.status.value, "-" if want_b is None else want_b.status.value))
    assert fused.update_range_bearing(t0, REFS[0], 2000.0, 8.0, 10.0, 0.3)[1] is None  # too old
    assert {r for r, _ in seen} == {"accepted", "inflated", "rejected_gate"}
    assert {b for _, b in seen} >= {
        "-",
        "accepted",
        "inflated",
        "rejected_gate",
        "rejected_invalid",
    }
