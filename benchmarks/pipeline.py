"""Engine cost per revolution per node (issue 18's targets), on this machine, printed.

    python benchmarks/pipeline.py [--quick]

Every figure is CPU time of the thread that does the work (``time.thread_time``), so a busy
machine inflates it less than wall time; each case renders a capture with the simulator and
decodes it once (untimed) unless the line is about decoding.

1. **Per revolution** (one core, one node): ours standing and walking, the paper's pipeline,
   and a loop through the marks (the load benchmark's walk), each tracking revolution timed on
   its own (median, p99 and mean over 3 runs: a fleet pays the mean), and the revolutions
   while acquiring (localisation from the scan alone: median and the worst). These run
   uncalibrated (no EC, no RPUM), the configuration 0.4.2 was measured in; **1b** runs ours
   as a gateway's node does, with a joint calibration (EC), without and with RPUM.
2. **Decode** of one revolution (``StreamDecoder.feed_many`` over the capture's records).
3. **Memory** of one node's engine after a 10 s walk (state and buffers, ``tracemalloc``: the
   Python and numpy allocations it keeps), and its checkpoint (``to_state`` JSON) size.
4. **Threads**: revolutions per second of 8 walking nodes on a pool of 1 and of 2 worker
   threads (wall time; each job is one node's next 6 revolutions, as the gateway's pool runs
   them); the kernels release the GIL, the Python between them does not.
5. **locate**: ``lidar-ips locate`` of a 90 s capture of walks and stops against a 10 s one
   (both processes, cache warm): the cost per revolution beyond start-up (decode, engine and
   CSV together).
6. **Batched**: N nodes stepped together with ``process_revolutions`` (which batches their
   reference searches) against one by one.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from lidar_ips.core._jit import warm_up
from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PositioningEngine, process_revolutions
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import PacketBatch, Revolution, RevolutionAssembler, StreamDecoder
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render

STANDING = "static:M"
WALKING = "line:1300,3720,3840,3720,1300,3720;wait=1;accel=1500;gait"
LOOP = "loop:N,L,G,H"
CASES = (
    ("standing at M", STANDING, 20.0),
    ("walking 1.4 m/s", WALKING, 10.0),
    # A loop through the marks, as the gateway's load benchmark walks: its revolutions with
    # fewer than three references fused are checked by a verified fix (the mean's share).
    ("loop N,L,G,H", LOOP, 20.0),
)
CLI = Path(sys.executable).parent / "lidar-ips"
WALKS_AND_STOPS = "line:1300,3720,3840,3720,3840,4300,1300,4300,1300,3720;dwell=3;accel=1500;gait"


def _capture(scene: Scene, path: str, seconds: float, seed: int) -> Capture:
    traj = parse_path(path, scene.site, node_id="cart-1")
    return render(scene, "cart-1", traj, seconds, seed=seed)


def _revolutions(cap: Capture) -> list[Revolution]:
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    return RevolutionAssembler().push(batch)


def _engine(site: Site, method: str = "ours") -> PositioningEngine:
    cfg = EngineConfig(method=method, use_ec=False, use_rpum=False)  # type: ignore[arg-type]
    return PositioningEngine(site, "cart-1", Calibration.uncalibrated(site), cfg)


def _us(a: list[float], q: float) -> float:
    return float(np.percentile(a, q)) * 1e6 if a else float("nan")


def per_revolution(scene: Scene, runs: int) -> None:
    print("1. per revolution, one node on one core (us; thread CPU time)")
    print(f"{'case':<18}{'method':<8}{'revs':>6}{'track median':>14}{'p99':>8}{'mean':>7}"
          f"{'acquiring median':>18}{'worst':>9}")  # fmt: skip
    for label, path, seconds in CASES:
        revs = _revolutions(_capture(scene, path, seconds, seed=1))
        for method in ("ours", "paper"):
            track: list[float] = []
            acquire: list[float] = []
            for _ in range(runs):
                eng = _engine(scene.site, method)
                fixed = False  # the paper's pipeline has no track: after its first fix
                for r in revs:
                    tracking = eng.tracking if method == "ours" else fixed
                    t0 = time.thread_time()
                    rec = eng.process_revolution(r)
                    (track if tracking else acquire).append(time.thread_time() - t0)
                    fixed = fixed or (rec is not None and rec.has_fix)
            mean = float(np.mean(track)) * 1e6 if track else float("nan")
            print(f"{label:<18}{method:<8}{len(revs):>6}{_us(track, 50):>14.0f}"
                  f"{_us(track, 99):>8.0f}{mean:>7.0f}{_us(acquire, 50):>18.0f}"
                  f"{max(acquire, default=float('nan')) * 1e6:>9.0f}")  # fmt: skip
    print("targets: tracking median <= 150 us, p99 <= 400 us (ours); paper median <= 150 us;")
    print("         a revolution while acquiring <= 20000 us")


def decode(scene: Scene, runs: int) -> None:
    """One revolution's records per call, as the gateway's pool decodes a node's job (its
    frames up to a ring start), and a whole capture in one ``feed_many`` (``locate``)."""
    cap = _capture(scene, WALKING, 10.0, seed=1)
    n_rev = len(_revolutions(cap))
    records = [(p, t) for t, p in cap.records]
    per_rev = max(1, round(len(records) / n_rev))
    jobs = [records[i : i + per_rev] for i in range(0, len(records), per_rev)]
    best_job = best_all = np.inf
    for _ in range(runs * 2):
        dec = StreamDecoder()
        t0 = time.thread_time()
        for job in jobs:
            dec.feed_many(job)
        dec.finish()
        best_job = min(best_job, time.thread_time() - t0)
        dec = StreamDecoder()
        t0 = time.thread_time()
        dec.feed_many(records)
        dec.finish()
        best_all = min(best_all, time.thread_time() - t0)
    print(f"2. decode per revolution: {best_job / len(jobs) * 1e6:.1f} us a call of one "
          f"revolution's {per_rev} records (the gateway's jobs), {best_all / n_rev * 1e6:.1f} us "
          f"in one call over the capture; target <= 25 us")  # fmt: skip


def memory(scene: Scene) -> None:
    revs = _revolutions(_capture(scene, WALKING, 10.0, seed=1))
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    eng = _engine(scene.site)
    for r in revs:
        eng.process_revolution(r)
    eng.events.clear()  # the diagnostic log (a consumer drains it), not the engine's state
    gc.collect()
    kept = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    state = len(json.dumps(eng.to_state()))
    print(f"3. memory of one engine after {len(revs)} revolutions: {kept / 1024:.0f} kB "
          f"(target <= 256 kB); its checkpoint: {state / 1024:.1f} kB of JSON")  # fmt: skip


def threads(scene: Scene, runs: int) -> None:
    nodes = [_revolutions(_capture(scene, WALKING, 8.0, seed=200 + j)) for j in range(8)]
    warm = [_engine(scene.site) for _ in nodes]
    k = [0] * len(nodes)
    for i, (e, revs) in enumerate(zip(warm, nodes, strict=True)):
        while not e.tracking and k[i] < len(revs):
            e.process_revolution(revs[k[i]])
            k[i] += 1
    states = [e.to_state() for e in warm]
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    rate: dict[int, float] = {}
    for workers in (1, 2):
        best = np.inf
        total = 0
        for _ in range(runs):
            engs = [PositioningEngine.from_state(s, scene.site, config=cfg) for s in states]
            jobs = []
            for e, revs, start in zip(engs, nodes, k, strict=True):
                rest = revs[start:]
                jobs += [(e, rest[i : i + 6]) for i in range(0, len(rest), 6)]
            total = sum(len(j[1]) for j in jobs)
            # One node's jobs in order: a job per node per round, as the gateway's pool runs
            # them (each engine only ever in one job at a time).
            rounds: list[list[tuple[PositioningEngine, list[Revolution]]]] = []
            for e in engs:
                mine = [j for j in jobs if j[0] is e]
                for r, j in enumerate(mine):
                    if r == len(rounds):
                        rounds.append([])
                    rounds[r].append(j)
            with ThreadPoolExecutor(workers) as pool:
                t0 = time.perf_counter()
                for rnd in rounds:
                    list(pool.map(lambda j: [j[0].process_revolution(r) for r in j[1]], rnd))
                best = min(best, time.perf_counter() - t0)
        rate[workers] = total / best
    print(f"4. threads, 8 walking nodes: {rate[1]:.0f} revolutions/s on 1 thread, "
          f"{rate[2]:.0f} on 2: x{rate[2] / rate[1]:.2f} (target >= x1.7)")  # fmt: skip


def locate() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        site = t / "site.json"
        times: dict[int, tuple[float, int]] = {}
        for seconds in (10, 90):
            cap = t / f"walk{seconds}.x2t"
            sim = [str(CLI), "sim", "--path", WALKS_AND_STOPS,
                   "--seconds", str(seconds), "--seed", "3", "-o", str(cap),
                   "--site-out", str(site)]  # fmt: skip
            subprocess.run(sim, check=True, capture_output=True)
            run = [str(CLI), "locate", str(cap), "--site", str(site),
                   "-o", str(t / "out.csv")]  # fmt: skip
            best = np.inf
            for _ in range(2):
                t0 = time.perf_counter()
                subprocess.run(run, check=True, capture_output=True)
                best = min(best, time.perf_counter() - t0)
            rows = sum(1 for _ in (t / "out.csv").open()) - 1
            times[seconds] = (best, rows)
        (t10, n10), (t90, n90) = times[10], times[90]
        per = (t90 - t10) / (n90 - n10)
        print(f"5. locate: 10 s capture {t10:.2f} s ({n10} rows), 90 s capture {t90:.2f} s "
              f"({n90} rows): {per * 1e6:.0f} us per revolution beyond start-up "
              f"(target <= 250 us)")  # fmt: skip


def batched(scene: Scene, runs: int) -> None:
    """us per revolution per node, N nodes stepped one by one and as one batch."""
    site = scene.site
    cfg = EngineConfig(method="ours", use_ec=False, use_rpum=False)
    print("6. batched: N nodes (half standing, half walking), once every node tracks")
    print(f"{'nodes':>6}{'revolutions':>13}{'one by one us/rev/node':>24}"
          f"{'batched us/rev/node':>21}")  # fmt: skip
    for n_nodes in (1, 10, 40):
        revs = [
            _revolutions(_capture(scene, CASES[j % 2][1], 10.0, seed=100 + j))
            for j in range(n_nodes)
        ]
        n = min(len(r) for r in revs)
        warm = [_engine(site) for _ in revs]
        k = 0
        while k < n and not all(e.tracking for e in warm):
            for e, r in zip(warm, revs, strict=True):
                e.process_revolution(r[k])
            k += 1
        states = [e.to_state() for e in warm]
        timed = n - k
        best_one = best_batch = np.inf
        for _ in range(runs):
            engs = [PositioningEngine.from_state(s, site, config=cfg) for s in states]
            t0 = time.thread_time()
            for i in range(k, n):
                for e, r in zip(engs, revs, strict=True):
                    e.process_revolution(r[i])
            best_one = min(best_one, time.thread_time() - t0)
            engs = [PositioningEngine.from_state(s, site, config=cfg) for s in states]
            t0 = time.thread_time()
            for i in range(k, n):
                process_revolutions([(e, r[i]) for e, r in zip(engs, revs, strict=True)])
            best_batch = min(best_batch, time.thread_time() - t0)
        per = 1e6 / (timed * n_nodes)
        print(f"{n_nodes:>6}{timed:>13}{best_one * per:>24.0f}{best_batch * per:>21.0f}")


def calibrated(scene: Scene, runs: int) -> None:
    """What a deployed node runs: ours with a joint calibration, without and with RPUM (the
    gateway's default), on the walk and the loop; calibrated as the accuracy benchmark
    calibrates (four marks and a walk)."""
    from lidar_ips.bench.accuracy import calibrate_installation

    site = scene.site
    heading = site.nodes[0].heading_deg or 90.0
    cal = calibrate_installation(scene, heading, 0, paper_seconds=0.0, needed={"joint"})["joint"]
    print("1b. calibrated, as deployed (ours; us per tracking revolution, thread CPU time)")
    print(f"{'case':<18}{'config':<10}{'revs':>6}{'track median':>14}{'p99':>8}{'mean':>7}")
    for label, path, seconds in CASES[1:]:
        revs = _revolutions(_capture(scene, path, seconds, seed=1))
        for name, rpum in (("EC", False), ("EC+RPUM", True)):
            track: list[float] = []
            for _ in range(runs):
                eng = PositioningEngine(site, "cart-1", cal, EngineConfig(use_rpum=rpum))
                for r in revs:
                    tracking = eng.tracking
                    t0 = time.thread_time()
                    eng.process_revolution(r)
                    if tracking:
                        track.append(time.thread_time() - t0)
            print(f"{label:<18}{name:<10}{len(revs):>6}{_us(track, 50):>14.0f}"
                  f"{_us(track, 99):>8.0f}{float(np.mean(track)) * 1e6:>7.0f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one run per figure, no locate")
    args = ap.parse_args()
    runs = 1 if args.quick else 3
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores; other jobs inflate the figures)")
    warm_up()  # kernels loaded (or compiled) before anything is timed
    scene = build_scene("paper-room", seed=0)
    per_revolution(scene, runs)
    calibrated(scene, runs)
    decode(scene, runs)
    memory(scene)
    threads(scene, runs)
    if not args.quick:
        locate()
    batched(scene, runs)


if __name__ == "__main__":
    main()
