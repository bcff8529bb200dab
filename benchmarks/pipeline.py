"""Engine cost per revolution per node on one core (static and walking, ours and paper).

    python benchmarks/pipeline.py

Decoding is excluded (see benchmarks/decode.py); each case renders a capture with the
simulator, decodes it once, then times PositioningEngine.feed over its revolutions (best of 3
runs, CPU time, so a busy machine inflates the figures less).

The second table is a gateway's view: N nodes (each its own capture, half standing, half
walking) stepped together with ``process_revolutions``, which batches their reference
searches, against the same nodes stepped one by one; once every node tracks.
"""

from __future__ import annotations

import time

import numpy as np

from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PositioningEngine, process_revolutions
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import PacketBatch, Revolution, RevolutionAssembler, StreamDecoder
from lidar_ips.sim.scene import Scene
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
    print()
    batched(site, scene)


def _revolutions(
    scene: Scene, site: Site, path: str, seconds: float, seed: int
) -> list[Revolution]:
    traj = parse_path(path, site, node_id="cart-1")
    cap = render(scene, "cart-1", traj, seconds, seed=seed)
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    return RevolutionAssembler().push(batch)


def batched(site: Site, scene: Scene) -> None:
    """us per revolution per node, N nodes stepped one by one and as one batch."""
    cfg = EngineConfig(method="ours", use_ec=False, use_rpum=False)
    print(
        f"{'nodes':>6}{'revolutions':>13}{'one by one us/rev/node':>24}{'batched us/rev/node':>21}"
    )
    for n_nodes in (1, 10, 40):
        revs = [
            _revolutions(scene, site, CASES[j % 2][1], 10.0, seed=100 + j) for j in range(n_nodes)
        ]
        n = min(len(r) for r in revs)
        # Warm up one by one until every node tracks, then time both ways from that state.
        warm = [
            PositioningEngine(site, "cart-1", Calibration.uncalibrated(site), cfg) for _ in revs
        ]
        k = 0
        while k < n and not all(e.tracking for e in warm):
            for e, r in zip(warm, revs, strict=True):
                e.process_revolution(r[k])
            k += 1
        states = [e.to_state() for e in warm]
        timed = n - k
        best_one = best_batch = np.inf
        for _ in range(3):
            engs = [PositioningEngine.from_state(s, site, config=cfg) for s in states]
            t0 = time.process_time()
            for i in range(k, n):
                for e, r in zip(engs, revs, strict=True):
                    e.process_revolution(r[i])
            best_one = min(best_one, time.process_time() - t0)
            engs = [PositioningEngine.from_state(s, site, config=cfg) for s in states]
            t0 = time.process_time()
            for i in range(k, n):
                process_revolutions([(e, r[i]) for e, r in zip(engs, revs, strict=True)])
            best_batch = min(best_batch, time.process_time() - t0)
        per = 1e6 / (timed * n_nodes)
        print(f"{n_nodes:>6}{timed:>13}{best_one * per:>24.0f}{best_batch * per:>21.0f}")


if __name__ == "__main__":
    main()
