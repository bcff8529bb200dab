"""Engine cost per revolution per node on one core (static and walking, ours and paper).

    python benchmarks/pipeline.py

Decoding is excluded (see benchmarks/decode.py); each case renders a capture with the
simulator, decodes it once, then times PositioningEngine.feed over its revolutions (best of 3
runs, CPU time, so a busy machine inflates the figures less).
"""

from __future__ import annotations

import time

import numpy as np

from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.x2 import PacketBatch, RevolutionAssembler, StreamDecoder
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render

CASES = (
    ("static at M", "static:M", 20.0),
    ("walking 1.4 m/s", "line:1300,3720,3840,3720,1300,3720;wait=1;accel=1500;gait", 10.0),
)


def main() -> None:
    scene = build_scene("paper-room", seed=0)
    site = scene.site
    print(f"{'case':<18}{'method':<10}{'revolutions':>12}{'us/rev':>10}{'tracking us/rev':>17}")
    for label, path, seconds in CASES:
        traj = parse_path(path, site, node_id="cart-1")
        cap = render(scene, "cart-1", traj, seconds, seed=1)
        dec = StreamDecoder()
        batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
        n_rev = len(RevolutionAssembler().push(batch))
        for method in ("ours", "paper"):
            best = np.inf
            best_track = np.inf
            for _ in range(3):
                eng = PositioningEngine(
                    site,
                    "cart-1",
                    Calibration.uncalibrated(site),
                    EngineConfig(method=method, use_ec=False, use_rpum=False),
                )
                t0 = time.process_time()
                recs = eng.feed(batch)
                dt = time.process_time() - t0
                best = min(best, dt / max(len(recs), 1))
                # cost once tracking (acquisition's scan match excluded)
                t_acq = next((r.t_s for r in recs if r.has_fix), 0.0)
                n_track = sum(1 for r in recs if r.t_s > t_acq)
                eng2 = PositioningEngine(
                    site,
                    "cart-1",
                    Calibration.uncalibrated(site),
                    EngineConfig(method=method, use_ec=False, use_rpum=False),
                )
                revs = RevolutionAssembler().push(batch)
                k = next(i for i, r in enumerate(revs) if r.t_s[-1] >= t_acq)
                for r in revs[: k + 1]:
                    eng2.process_revolution(r)
                t0 = time.process_time()
                for r in revs[k + 1 :]:
                    eng2.process_revolution(r)
                best_track = min(best_track, (time.process_time() - t0) / max(n_track, 1))
            print(f"{label:<18}{method:<10}{n_rev:>12}{best * 1e6:>10.0f}{best_track * 1e6:>17.0f}")
    print("target: <= 150 us per revolution per node (issue 3)")


if __name__ == "__main__":
    main()
