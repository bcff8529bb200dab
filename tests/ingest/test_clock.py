"""Node clock to gateway time: offset and drift from the lower envelope of the latencies."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_ips.ingest.clock import MAX_DRIFT, NodeClock


def _stream(
    seed: int, n: int, drift: float, offset_s: float, boot_us: int = 3_000_000
) -> list[tuple[int, float, float]]:
    """(node_clock_us, arrival_s, true_gateway_s) of frames every 50 ms with Wi-Fi latency."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        node_us = boot_us + i * 50_000
        true_s = 1.7e9 + offset_s + node_us * 1e-6 * (1 + drift)
        # latency: 2 ms floor, exponential tail, 2 % of frames retried 50-300 ms late
        lat = 0.002 + rng.exponential(0.004)
        if rng.random() < 0.02:
            lat += rng.uniform(0.05, 0.3)
        out.append((node_us, true_s + lat, true_s))
    return out


@pytest.mark.parametrize("drift", [0.0, 40e-6, -25e-6])
def test_the_mapping_follows_offset_and_drift_within_a_few_ms(drift: float) -> None:
    clock = NodeClock()
    errs = []
    for i, (node_us, arrival, true_s) in enumerate(_stream(1, 4000, drift, 12.5)):
        clock.observe(node_us, arrival)
        if i > 200:
            errs.append(clock.to_gateway(node_us) - true_s)
    e = np.array(errs)
    # never earlier than the truth by more than noise, never later than the latency floor
    assert e.min() > -0.001
    assert np.percentile(e, 99) < 0.004
    fit = clock.fit
    assert fit is not None and abs(fit.drift - drift) < 10e-6


def test_late_frames_do_not_pull_the_mapping() -> None:
    clock = NodeClock()
    stream = _stream(2, 400, 0.0, 0.0)
    for node_us, arrival, _ in stream:
        clock.observe(node_us, arrival)
    before = clock.to_gateway(stream[-1][0])
    # one frame 2 s late
    clock.observe(stream[-1][0] + 50_000, stream[-1][1] + 0.05 + 2.0)
    assert abs(clock.to_gateway(stream[-1][0]) - before) < 0.001


def test_a_reboot_starts_a_new_fit() -> None:
    clock = NodeClock()
    for node_us, arrival, _ in _stream(3, 100, 0.0, 0.0, boot_us=900_000_000):
        clock.observe(node_us, arrival)
    # the node restarts: its clock is back near zero while the wall clock went on
    late = _stream(4, 50, 0.0, 905.0, boot_us=1_000_000)
    for node_us, arrival, _ in late:
        clock.observe(node_us, arrival)
    assert clock.resets == 1
    assert abs(clock.to_gateway(late[-1][0]) - late[-1][2]) < 0.01


def test_a_clock_that_runs_wild_is_clamped_to_a_plausible_drift() -> None:
    clock = NodeClock()
    for i in range(200):
        clock.observe(i * 50_000, 1.7e9 + i * 0.05 * 1.01)  # 1 % fast: not a crystal
    assert clock.fit is not None and abs(clock.fit.drift) <= MAX_DRIFT


def test_no_observation_no_mapping() -> None:
    with pytest.raises(ValueError, match="no observations"):
        NodeClock().to_gateway(0)


def _reference_minima(pairs: list[tuple[float, float]], buckets: int) -> list[tuple[float, float]]:
    """The bucket minima as the clock's docstring defines them, written plainly."""
    t0, span = pairs[0][0], pairs[-1][0] - pairs[0][0]
    n_b = buckets if span > 0 else 1
    minima: list[tuple[float, float] | None] = [None] * n_b
    for node_s, arrival_s in pairs:
        b = min(int((node_s - t0) / span * n_b), n_b - 1) if span > 0 else 0
        cur = minima[b]
        if cur is None or arrival_s - node_s < cur[1]:
            minima[b] = (node_s, arrival_s - node_s)
    return [m for m in minima if m is not None]


def test_the_fit_goes_through_the_lower_envelope_of_each_bucket() -> None:
    clock = NodeClock(window_pairs=300)
    pairs: list[tuple[float, float]] = []
    for node_us, arrival, _ in _stream(4, 500, 30e-6, 3.0):
        clock.observe(node_us, arrival)
        pairs = [*pairs, (node_us * 1e-6, arrival)][-300:]
    fit = clock._refit()
    pts = _reference_minima(pairs, 8)
    assert fit.pairs == 300 and len(pts) == 8
    # on or below every minimum, touching one
    gaps = [lag - (fit.to_gateway(x) - x) for x, lag in pts]
    assert min(gaps) == pytest.approx(0.0, abs=1e-9) and all(g >= -1e-9 for g in gaps)
    # and the least-squares slope through them (within the drift clamp)
    xs, ys = np.array(pts).T
    slope = np.polyfit(xs - xs.mean(), ys - ys.mean(), 1)[0]  # centred: lags are ~1.7e9 s
    assert fit.drift == pytest.approx(max(-MAX_DRIFT, min(MAX_DRIFT, slope)), abs=1e-9)


def test_a_new_lower_envelope_point_is_taken_at_once_and_keeps_the_line_below() -> None:
    clock = NodeClock()
    stream = _stream(5, 200, 20e-6, 1.0)
    for node_us, arrival, _ in stream:
        clock.observe(node_us, arrival)
    before = clock.fit
    assert before is not None
    # The next frame arrives 1 ms earlier than the mapping says it could: the mapping
    # moves down through it at once, keeping its drift, so it stays under every pair.
    node_us = stream[-1][0] + 10_000
    arrival = clock.to_gateway(node_us) - 0.001
    after = clock.observe(node_us, arrival)
    assert after.to_gateway(node_us * 1e-6) == pytest.approx(arrival, abs=1e-9)
    assert after.drift == before.drift
    assert after.offset_s == pytest.approx(before.offset_s - 0.001, abs=1e-9)
    assert all(after.to_gateway(n * 1e-6) <= a + 1e-9 for n, a, _ in stream)
