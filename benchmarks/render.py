"""Render speed of the X2 emulator (``lidar_ips.sim.x2_emulator.render``) on one core.

Renders the paper room (nominal error model) for a node walking ``line:N,L,G,H`` with the
gait, 10 s and 60 s, best of ``--repeat`` runs, and prints the wall time, samples/s and
the real-time factor (samples/s / 3000). The issue's target: a 10 s capture well under
one second. Also times the incremental path (``X2Emulator.records``), which ``--serial``
and the simulated-node ingest use, and a static capture for comparison.

Usage: ``.venv/bin/python benchmarks/render.py [--repeat 3] [--variant nominal]``
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial

from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import paper_room
from lidar_ips.sim.trajectories import Trajectory, parse_path
from lidar_ips.sim.x2_emulator import X2Config, X2Emulator, render


def _best(repeat: int, fn: Callable[[], object]) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _incremental(scene: Scene, traj: Trajectory, seconds: float) -> int:
    emu = X2Emulator(scene, "cart-1", traj, 1, X2Config())
    return sum(len(p) for _, p in emu.records(seconds))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--variant", default="nominal")
    args = parser.parse_args()

    scene = paper_room(seed=1, variant=args.variant)
    site = scene.true_site()
    walk = parse_path("line:N,L,G,H;gait", site)
    stand = parse_path("static:M", site)
    render(scene, "cart-1", walk, 1.0)  # warm-up (imports, first allocations)
    segments = scene.geometry.segments.shape[0] + scene.geometry.circles.shape[0]
    print(f"scene paper-room:{scene.variant}, {segments} surfaces, 3000 samples/s")
    print(f"{'case':<34} {'seconds':>8} {'wall s':>8} {'samples/s':>12} {'x real time':>12}")
    cases = [
        ("render, walking with gait", walk, 10.0, False),
        ("render, walking with gait", walk, 60.0, False),
        ("render, static at M", stand, 10.0, False),
        ("incremental records, walking", walk, 60.0, True),
    ]
    for name, traj, seconds, incremental in cases:
        fn = (
            partial(_incremental, scene, traj, seconds)
            if incremental
            else partial(render, scene, "cart-1", traj, seconds, 1)
        )
        wall = _best(args.repeat, fn)
        rate = seconds * 3000.0 / wall
        print(f"{name:<34} {seconds:>8.0f} {wall:>8.3f} {rate:>12,.0f} {rate / 3000:>12.0f}")


if __name__ == "__main__":
    main()
