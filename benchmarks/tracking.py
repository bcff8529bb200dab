"""Cost of ``lidar_ips.core.tracking.Tracker`` and ``trilateration.solve_position`` per call.

The engine's budget is <= 150 us per revolution per node for the whole pipeline; a
revolution feeds the tracker ~3-4 range updates, as many bearing updates and one
``predict`` for the published pose. This script builds (untimed) a walking node at 1.4 m/s
in the paper's room (references A, B, C plus a 4th on the left wall), with ranges and
bearings at the times the beam of a 6 Hz X2 crosses each reference, then times

* ``update_range`` alone, ``update_bearing`` alone, ``update_velocity`` alone, ``predict``
  alone (us per call), ``predict_many`` at n instants (us per call),
* one revolution = n range + n bearing updates + 1 predict (us per revolution),
* an engine's revolution: n range + n bearing updates, the walls' velocity and heading,
  one ``predict_model``, one ``predict_many`` at the n beam-pass instants and 3
  ``predict``, each range and bearing in one ``update_range_bearing`` (what
  ``PositioningEngine._track`` calls while tracking a walker; us per revolution), and the
  same with separate range and bearing updates and a ``predict`` per instant instead of
  ``predict_many`` (7 ``predict``: the engine before either),
* ``solve_position`` (weighted Gauss-Newton, n references) and ``linear_trilateration_batch``
  per fix, for comparison.

Usage: ``.venv/bin/python benchmarks/tracking.py [--revolutions 3000] [--repeat 5] [--refs 4]``
Prints the best of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np

from lidar_ips.core.tracking import Tracker
from lidar_ips.core.trilateration import (
    linear_trilateration_batch,
    range_sigma_mm,
    solve_position,
)

ALL_REFS = np.array([[0.0, 1406.0], [2536.0, 7647.0], [5970.0, 1406.0], [0.0, 4300.0]])
REFS = ALL_REFS
REV_HZ = 6.0
HEADING_DEG = 30.0

Obs = tuple[float, int, float, float, float]  # t, ref, range, sigma, x2 angle


def build(revolutions: int, seed: int = 1) -> list[list[Obs]]:
    """Per revolution, one observation per reference of a node walking 1.4 m/s back and forth."""
    rng = np.random.default_rng(seed)
    out: list[list[Obs]] = []
    for k in range(revolutions):
        rev: list[Obs] = []
        for i, ref in enumerate(REFS):
            t = k / REV_HZ
            for _ in range(3):
                phase = (1400.0 * t / 3000.0) % 2.0
                s = 3000.0 * (phase if phase < 1.0 else 2.0 - phase)
                xy = np.array([1500.0 + s, 3700.0])
                b = math.degrees(math.atan2(ref[1] - xy[1], ref[0] - xy[0]))
                a = (HEADING_DEG - b) % 360.0
                t = k / REV_HZ + a / 360.0 / REV_HZ
            d = float(np.hypot(*(ref - xy)))
            sig = float(range_sigma_mm(d))
            rev.append((t, i, d + rng.normal(0.0, sig), sig, (a + rng.normal(0, 0.25)) % 360))
        rev.sort()
        out.append(rev)
    return out


def velocity(k: int) -> np.ndarray:
    """The walker's velocity (mm/s) at the end of revolution ``k`` (1.4 m/s back and forth)."""
    phase = (1400.0 * (k + 1) / REV_HZ / 3000.0) % 2.0
    return np.array([1400.0 if phase < 1.0 else -1400.0, 0.0])


def best_of(repeat: int, fn: Callable[[], None]) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--revolutions", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--refs", type=int, choices=(3, 4), default=4, help="A, B, C (+ left wall)")
    args = ap.parse_args()
    global REFS  # noqa: PLW0603 - the scenario's reference set, chosen once at start
    REFS = ALL_REFS[: args.refs]
    revs = build(args.revolutions)
    refs = [(float(r[0]), float(r[1])) for r in REFS]
    n_rev = len(revs)
    n_obs = sum(len(r) for r in revs)

    def fresh() -> Tracker:
        tr = Tracker()
        tr.initialise(0.0, [1500.0, 3700.0], np.eye(2) * 100.0, HEADING_DEG, 2.0)
        return tr

    def ranges_only() -> None:
        tr = fresh()
        for rev in revs:
            for t, i, r, s, _ in rev:
                tr.update_range(t, refs[i], r, s)

    def bearings_only() -> None:
        tr = fresh()
        for rev in revs:
            for t, i, _, _, a in rev:
                tr.update_bearing(t, refs[i], a, 0.25)

    def range_bearings() -> None:
        tr = fresh()
        for rev in revs:
            for t, i, r, s, a in rev:
                tr.update_range_bearing(t, refs[i], r, s, a, 0.25)

    def velocities() -> None:
        tr = fresh()
        r = np.eye(2) * 900.0
        for k, rev in enumerate(revs):
            tr.update_velocity(rev[-1][0], velocity(k), r)

    tr_pred = fresh()
    for rev in revs[:10]:
        for t, i, r, s, _ in rev:
            tr_pred.update_range(t, refs[i], r, s)

    def predicts() -> None:
        t_end = tr_pred.time_s
        for k in range(n_rev):
            tr_pred.predict(t_end + 0.001 * (k % 100))

    spread = np.arange(len(REFS)) * 0.04  # the references' beam-pass instants, s apart
    instants = [tr_pred.time_s + 0.001 * (k % 100) + spread for k in range(n_rev)]

    def predict_manys() -> None:
        for ts in instants:
            tr_pred.predict_many(ts)

    def full() -> None:
        tr = fresh()
        for k, rev in enumerate(revs):
            for t, i, r, s, a in rev:
                tr.update_range(t, refs[i], r, s)
                tr.update_bearing(t, refs[i], a, 0.25)
            tr.predict((k + 1) / REV_HZ)

    # The beam-pass instants of each revolution's references (the engine's beam_pass_times).
    t_pass = [np.array([o[0] for o in rev]) for rev in revs]

    def engine() -> None:
        tr = fresh()
        r = np.eye(2) * 900.0
        for k, rev in enumerate(revs):
            t_end = (k + 1) / REV_HZ
            tr.predict(max(rev[0][0], tr.time_s))
            tr.predict_many(np.maximum(t_pass[k], tr.time_s))
            for t, i, rg, s, a in rev:
                tr.update_range_bearing(t, refs[i], rg, s, a, 0.25)
            tr.predict(t_end)
            tr.update_velocity(t_end, velocity(k), r)
            tr.update_heading(t_end, HEADING_DEG, 0.5)
            tr.predict_model(t_end, 2)
            tr.predict(t_end)

    def engine_predicts() -> None:
        tr = fresh()
        r = np.eye(2) * 900.0
        for k, rev in enumerate(revs):
            t_end = (k + 1) / REV_HZ
            tr.predict(max(rev[0][0], tr.time_s))
            for t, *_ in rev:
                tr.predict(max(t, tr.time_s))
            for t, i, rg, s, a in rev:
                tr.update_range(t, refs[i], rg, s)
                tr.update_bearing(t, refs[i], a, 0.25)
            tr.predict(t_end)
            tr.update_velocity(t_end, velocity(k), r)
            tr.update_heading(t_end, HEADING_DEG, 0.5)
            tr.predict_model(t_end, 2)
            tr.predict(t_end)

    ranges = np.array([[o[2] for o in sorted(rev, key=lambda o: o[1])] for rev in revs])
    sigmas = np.array([[o[3] for o in sorted(rev, key=lambda o: o[1])] for rev in revs])
    n_gn = min(n_rev, 1000)

    def gn() -> None:
        for k in range(n_gn):
            solve_position(REFS, ranges[k], sigmas[k])

    def batch() -> None:
        linear_trilateration_batch(REFS, ranges)

    rep = args.repeat
    t_r = best_of(rep, ranges_only) / n_obs * 1e6
    t_b = best_of(rep, bearings_only) / n_obs * 1e6
    t_rb = best_of(rep, range_bearings) / n_obs * 1e6
    t_v = best_of(rep, velocities) / n_rev * 1e6
    t_p = best_of(rep, predicts) / n_rev * 1e6
    t_pm = best_of(rep, predict_manys) / n_rev * 1e6
    t_f = best_of(rep, full) / n_rev * 1e6
    t_e = best_of(rep, engine) / n_rev * 1e6
    t_e7 = best_of(rep, engine_predicts) / n_rev * 1e6
    t_gn = best_of(rep, gn) / n_gn * 1e6
    t_lin = best_of(rep, batch) / n_rev * 1e6
    per = len(REFS)
    print(f"tracker, {n_rev} revolutions x {per} references, best of {rep}")
    print(f"  update_range          {t_r:8.2f} us/update")
    print(f"  update_bearing        {t_b:8.2f} us/update")
    print(f"  update_range_bearing  {t_rb:8.2f} us/update (a range and its bearing)")
    print(f"  update_velocity       {t_v:8.2f} us/update")
    print(f"  predict               {t_p:8.2f} us/call")
    print(f"  predict_many ({per} instants) {t_pm:8.2f} us/call")
    print(f"  revolution ({per} range + {per} bearing + predict) {t_f:8.2f} us/revolution")
    print(
        f"  engine's revolution (update_range_bearing + velocity, heading, predict_many, "
        f"3 predict) {t_e:8.2f} us/revolution"
    )
    print(f"  engine's revolution (+ velocity, heading, 7 predict) {t_e7:8.2f} us/revolution")
    print(f"solve_position (weighted GN, {per} refs)   {t_gn:8.2f} us/fix")
    print(f"linear_trilateration_batch              {t_lin:8.3f} us/fix")


if __name__ == "__main__":
    main()
