"""Synthetic installations of the paper's room, for the calibration and RPUM tests.

Drawn as research/accuracy.md §1 does: refs A, B, C surveyed at the paper's coordinates,
truth = survey + N(0, 30) per coordinate, biases A, B U(-10, 10) and C U(20, 60), scale
N(0, 0.2 %), range noise sigma = sqrt(2^2 + (0.5 d_m^2)^2), 0.25 mm quantisation, floor marks
N, L, G, H with +-3 mm error, 18 revolutions (3 s at 6 Hz) per mark, a 1 m/s loop through the
area with each range at its own sample time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lidar_ips.core.calibration import PointCapture
from lidar_ips.core.observations import RangeObservation
from lidar_ips.core.site import CalibrationPoint, ReferencePoint, Site

F = np.ndarray
SURVEY = {"A": (0.0, 1406.0), "B": (2536.0, 7647.0), "C": (5970.0, 1406.0)}
MARKS = {"N": (1764.0, 3035.0), "L": (3394.0, 3092.0), "G": (3352.0, 4433.0), "H": (1748.0, 4411.0)}
REV_S = 1.0 / 6.0


def sigma_law(d_mm: float) -> float:
    dm = d_mm / 1000.0
    return math.sqrt(2.0**2 + (0.5 * dm**2) ** 2)


@dataclass
class Truth:
    ref_xy: F
    bias: F
    scale: float


def make_site(extra: dict[str, tuple[float, float]] | None = None) -> Site:
    """The paper's room: references A, B, C (plus ``extra``), the marks N, L, G, H."""
    refs = dict(SURVEY)
    refs.update(extra or {})
    return Site(
        name="room209",
        reference_points=tuple(ReferencePoint(k, x, y) for k, (x, y) in refs.items()),
        calibration_points=tuple(CalibrationPoint(k, x, y) for k, (x, y) in MARKS.items()),
    )


def make_truth(site: Site, rng: np.random.Generator) -> Truth:
    n = len(site.reference_points)
    ref = site.ref_xy() + rng.normal(0.0, 30.0, (n, 2))
    bias = rng.uniform(-10.0, 10.0, n)
    bias[2] = rng.uniform(20.0, 60.0)  # C: the paper's uneven surface
    return Truth(ref, bias, float(rng.normal(0.0, 0.002)))


BiasFn = Callable[[int, F], float]


def standing(xy: F) -> Callable[[float], F]:
    """The trajectory of a node standing still at ``xy``."""
    return lambda t: xy


def measure(
    truth: Truth,
    pos: Callable[[float], F],
    t0: float,
    n_rev: int,
    rng: np.random.Generator,
    *,
    noise: bool = True,
    bias_fn: BiasFn | None = None,
    visible: tuple[int, ...] | None = None,
) -> list[list[RangeObservation]]:
    """Revolutions of observations; reference i is sampled at its bearing's phase."""
    n = truth.ref_xy.shape[0]
    revs = []
    for k in range(n_rev):
        obs = []
        for i in range(n) if visible is None else visible:
            dx, dy = truth.ref_xy[i] - np.array([2600.0, 3700.0])
            t = t0 + (k + (math.atan2(dy, dx) / (2 * math.pi)) % 1.0) * REV_S
            x = pos(t)
            d = float(np.hypot(*(x - truth.ref_xy[i])))
            sg = sigma_law(d)
            b = truth.bias[i] + (bias_fn(i, x) if bias_fn else 0.0)
            r = (1.0 + truth.scale) * d + b
            if noise:
                r = round((r + rng.normal(0.0, sg)) * 4.0) / 4.0
            obs.append(RangeObservation(i, t, r, 0.0, sg, 0.5, 5, 1.0))
        revs.append(obs)
    return revs


def point_captures(
    truth: Truth,
    rng: np.random.Generator,
    *,
    n_rev: int = 18,
    noise: bool = True,
    marks: dict[str, tuple[float, float]] = MARKS,
    bias_fn: BiasFn | None = None,
) -> tuple[list[PointCapture], dict[str, F]]:
    """Captures on the marks; the node stands at mark + N(0, 3) (the mark's own error)."""
    caps, true_xy = [], {}
    for j, (pid, mk) in enumerate(marks.items()):
        xy = np.array(mk) + (rng.normal(0.0, 3.0, 2) if noise else 0.0)
        revs = measure(truth, standing(xy), 10.0 * j, n_rev, rng, noise=noise, bias_fn=bias_fn)
        obs = tuple(o for r in revs for o in r)
        caps.append(PointCapture(pid, mk[0], mk[1], obs, 3.0, (f"{pid}.x2t",)))
        true_xy[pid] = xy
    return caps, true_xy


def loop_path(speed: float = 1000.0, radius: float = 400.0) -> tuple[Callable[[float], F], float]:
    """A rounded rectangle through the test area, counter-clockwise, at constant speed."""
    x0, x1, y0, y1 = 1500.0, 3650.0, 2800.0, 4650.0
    lx, ly, arc = x1 - x0 - 2 * radius, y1 - y0 - 2 * radius, math.pi * radius / 2
    parts = [
        ("L", (x0 + radius, y0), (1.0, 0.0), lx),
        ("A", (x1 - radius, y0 + radius), -math.pi / 2, arc),
        ("L", (x1, y0 + radius), (0.0, 1.0), ly),
        ("A", (x1 - radius, y1 - radius), 0.0, arc),
        ("L", (x1 - radius, y1), (-1.0, 0.0), lx),
        ("A", (x0 + radius, y1 - radius), math.pi / 2, arc),
        ("L", (x0, y1 - radius), (0.0, -1.0), ly),
        ("A", (x0 + radius, y0 + radius), math.pi, arc),
    ]
    perimeter = 2 * lx + 2 * ly + 4 * arc

    def pos(t: float) -> F:
        s = (t * speed) % perimeter
        for kind, a, b, length in parts:
            if s <= length:
                if kind == "L":
                    assert isinstance(b, tuple)
                    return np.array([a[0] + b[0] * s, a[1] + b[1] * s])
                assert isinstance(b, float)
                th = b + s / radius
                return np.array([a[0] + radius * math.cos(th), a[1] + radius * math.sin(th)])
            s -= length
        return np.array([x0 + radius, y0])

    return pos, perimeter / speed
