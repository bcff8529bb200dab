"""Node clock to gateway time: an offset and a drift fitted over a sliding window.

A node stamps each frame with its own monotonic clock (``node_clock_us``, the microsecond of
the frame's first sample). The gateway sees the frame at ``arrival = true_time + latency``,
with a latency that is never negative and mostly near its minimum (Wi-Fi, TCP, the
node's batching). So the *lower envelope* of ``arrival - node_time`` is the clock offset plus
the minimum latency, and its slope is the drift between the two clocks (crystals: tens of
ppm). We keep a window of recent pairs, take the minimum of ``arrival - node_time`` in each
of a few buckets of node time, and fit a line through those minima: one late frame (a Wi-Fi
retry) cannot pull the mapping, and a real drift is followed as the window slides.

Gateway time then is ``node_time + offset + drift * (node_time - t_ref)``, in seconds since the
Unix epoch. It includes the least latency seen in the window (one-way latency cannot be told
from offset without a reply; on a quiet Wi-Fi it is 1-5 ms), so it is the earliest time the
gateway could have had the sample, the same for every frame of the node. A node that reboots
(its clock jumps back, or far forward) starts a new fit.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

#: pairs kept, and the node-time span they may cover (s)
WINDOW_PAIRS = 600
WINDOW_S = 120.0
#: buckets of node time whose minima the line is fitted through
BUCKETS = 8
#: |drift| beyond this is not a clock (ESP32 crystals: +-10-40 ppm; RC fallback < 1e-3)
MAX_DRIFT = 2e-3
#: refit at most this often (node time, s): a fit costs O(window) in Python, a frame O(1)
REFIT_EVERY_S = 1.0
#: until this many pairs, refit on every frame (the first second of a connection)
EAGER_PAIRS = 20
#: a node-clock step of more than this against the gateway's clock is a reboot or a reset (s)
MAX_STEP_S = 5.0


@dataclass(frozen=True)
class ClockFit:
    """``gateway_s = node_s + offset_s + drift * (node_s - ref_node_s)``."""

    offset_s: float
    drift: float
    ref_node_s: float
    pairs: int

    def to_gateway(self, node_s: float) -> float:
        return node_s + self.offset_s + self.drift * (node_s - self.ref_node_s)


class NodeClock:
    """The sliding-window mapping of one node's clock; feed it every frame's pair."""

    def __init__(
        self, window_pairs: int = WINDOW_PAIRS, window_s: float = WINDOW_S, buckets: int = BUCKETS
    ) -> None:
        self._pairs: deque[tuple[float, float]] = deque(maxlen=window_pairs)
        self._window_s = window_s
        self._buckets = buckets
        self._fit: ClockFit | None = None
        self._fitted_at_s = -float("inf")
        self.resets = 0

    @property
    def fit(self) -> ClockFit | None:
        return self._fit

    def observe(self, node_clock_us: int, arrival_s: float) -> ClockFit:
        """Add one frame's (node stamp, gateway arrival time) and return the updated fit."""
        node_s = node_clock_us * 1e-6
        if self._pairs:
            last_node, last_arrival = self._pairs[-1]
            # A reboot: the node clock goes back, or moves unlike the wall clock did.
            step_s = abs((node_s - last_node) - (arrival_s - last_arrival))
            if node_s < last_node or step_s > MAX_STEP_S:
                self._pairs.clear()
                self._fit = None
                self.resets += 1
        self._pairs.append((node_s, arrival_s))
        while self._pairs and node_s - self._pairs[0][0] > self._window_s:
            self._pairs.popleft()
        fit = self._fit
        if (
            fit is None
            or len(self._pairs) < EAGER_PAIRS
            or node_s - self._fitted_at_s >= REFIT_EVERY_S
        ):
            fit = self._refit()
            self._fit = fit
            self._fitted_at_s = node_s
        elif (gap := fit.to_gateway(node_s) - arrival_s) > 0:
            # A new lower envelope point: take it at once, O(1): the line moves down until
            # it passes through it, so it still lies on or below every bucket minimum (it
            # did before, and only went down). The drift is refitted on the usual cadence.
            # (A full refit here cost O(window) for ~1 frame in 10: the gateway's top item.)
            fit = ClockFit(fit.offset_s - gap, fit.drift, fit.ref_node_s, len(self._pairs))
            self._fit = fit
        return fit

    def to_gateway(self, node_clock_us: int) -> float:
        """Gateway time (s since the epoch) of a node stamp; needs at least one observation."""
        if self._fit is None:
            raise ValueError("the node clock has no observations yet")
        return self._fit.to_gateway(node_clock_us * 1e-6)

    def _refit(self) -> ClockFit:
        pairs = self._pairs
        t0 = pairs[0][0]
        span = pairs[-1][0] - t0
        n_b = self._buckets if span > 0 else 1
        # The bucket minima. This loop runs over the whole window once a second for every
        # node, so it is kept to plain locals (the gateway profile showed it at the top).
        lags = [math.inf] * n_b
        xs = [0.0] * n_b
        last = n_b - 1
        for node_s, arrival_s in pairs:
            b = int((node_s - t0) / span * n_b) if span > 0 else 0
            if b > last:  # noqa: PLR1730 (min() costs a call per pair)
                b = last
            lag = arrival_s - node_s
            if lag < lags[b]:
                lags[b] = lag
                xs[b] = node_s
        pts = [(x, lag) for x, lag in zip(xs, lags, strict=True) if lag != math.inf]
        if len(pts) < 2:
            return ClockFit(pts[0][1], 0.0, pts[0][0], len(pairs))
        # Least squares line lag = a + b (x - x_mean) through the bucket minima.
        x_mean = sum(p[0] for p in pts) / len(pts)
        y_mean = sum(p[1] for p in pts) / len(pts)
        sxx = sum((p[0] - x_mean) ** 2 for p in pts)
        sxy = sum((p[0] - x_mean) * (p[1] - y_mean) for p in pts)
        drift = sxy / sxx if sxx > 0 else 0.0
        drift = max(-MAX_DRIFT, min(MAX_DRIFT, drift))
        # The fitted line runs through the mean; lift it to lie on or below every minimum,
        # since each minimum is offset + the least latency seen in its bucket.
        lift = min(p[1] - (y_mean + drift * (p[0] - x_mean)) for p in pts)
        return ClockFit(y_mean + lift, drift, x_mean, len(pairs))
