"""Acquisition of a node already moving when its engine starts (walking or turning).

    python benchmarks/acquisition.py

A gateway restarted under moving carts, the installer's calibration walk, a track lost in a
turn: the engine has no heading and no initial pose, and the node walks at 1.4 m/s (with
the walking gait) or turns on the spot from the first revolution. Per case it prints the
time of the first fix, that fix's error, and the mean and worst error of the fixes while
the node still moves (truth at each pose's ``t_s``), and the cost of the revolutions while
acquiring (median and worst CPU time of the thread, ``time.thread_time``; issue 18's target:
<= 20 ms; the worst is the revolution that runs the scan match, ``localise``). Scenes:
``ideal`` (no errors, its true site) and ``nominal`` (the benchmark's error model, its
surveyed site, uncalibrated).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import numpy.typing as npt

from lidar_ips.core._jit import warm_up
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.site import NodeConfig
from lidar_ips.core.x2 import PacketBatch, RevolutionAssembler, StreamDecoder
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render

CASES = (
    "line:700,4420,5200,4420;gait",
    "line:5200,4420,700,4420;gait",
    "line:700,3720,5200,3720;gait",
    "line:5200,3058,700,3058;gait",
    "line:2600,1200,2600,6300;gait",
    "line:2600,6300,2600,1200;gait",
    "line:1800,1200,1800,6300;gait",
    "line:3400,6300,3400,1200;gait",
    "turn:M;rate=90",
    "turn:K;rate=-180",
)
SECONDS = 3.5
F64 = npt.NDArray[np.float64]


def _errors(
    eng: PositioningEngine, batch: PacketBatch, cap: Capture, acquiring: list[float]
) -> tuple[F64, F64, npt.NDArray[np.bool_]]:
    """Times, errors (mm) and a still-moving mask of the engine's fixes over the capture;
    appends the CPU time (s) of each revolution while acquiring to ``acquiring``."""
    assembler = RevolutionAssembler()  # what ``eng.feed`` and ``eng.finish`` do, timed
    fixes = []
    for rev in assembler.push(batch) + assembler.finish():
        tracking = eng.tracking
        t0 = time.thread_time()
        rec = eng.process_revolution(rev)
        if not tracking:
            acquiring.append(time.thread_time() - t0)
        if rec is not None and rec.has_fix:
            fixes.append(rec)
    t = np.array([r.t_s for r in fixes])
    x, y, _ = cap.truth_at(t)
    x2, y2, _ = cap.truth_at(t + 0.01)
    est = np.array([[r.x_mm, r.y_mm] for r in fixes]).reshape(-1, 2)
    err = np.hypot(est[:, 0] - x, est[:, 1] - y)
    moving = np.asarray(np.hypot(x2 - x, y2 - y) > 10.0)  # faster than 1 m/s
    return np.asarray(t, dtype=np.float64), np.asarray(err, dtype=np.float64), moving


def main() -> None:
    warm_up()  # no case pays the kernels' compilation
    cfg = EngineConfig(use_ec=False, use_rpum=False)
    # acquire_moving_mm_s beyond any walk: the revolution is never de-skewed (0.4.1).
    skewed = dataclasses.replace(cfg, acquire_moving_mm_s=1e9)
    print(
        f"{'scene':<9}{'path':<34}{'first fix s':>12}{'its error':>10}{'mean':>7}{'worst':>7}"
        f"{'without de-skew: first fix s / its error':>43}"
    )
    acquiring: list[float] = []
    for variant in ("ideal", "nominal"):
        scene = build_scene("paper-room", seed=3, variant=variant)
        site = scene.true_site() if variant == "ideal" else scene.site
        bare = dataclasses.replace(site, nodes=(NodeConfig("cart-1"),))  # no heading, no pose
        for path in CASES:
            traj = parse_path(path, site, node_id="cart-1")
            cap = render(scene, "cart-1", traj, SECONDS, seed=1)
            dec = StreamDecoder()
            batch = PacketBatch.concat(
                [dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()]
            )
            eng = PositioningEngine(bare, "cart-1", config=cfg)
            t, err, moving = _errors(eng, batch, cap, acquiring)
            eng0 = PositioningEngine(bare, "cart-1", config=skewed)
            t0, err0, _ = _errors(eng0, batch, cap, acquiring)
            before = f"{t0[0]:.2f} / {err0[0]:.0f}" if t0.size else "none"
            if not t.size:
                print(f"{variant:<9}{path:<34}{'none':>12}{'':>24}{before:>43}")
                continue
            m = err if path.startswith("turn") else err[moving]  # a turn never stops
            mean = f"{m.mean():.1f}" if m.size else "-"
            worst = f"{m.max():.0f}" if m.size else "-"
            print(
                f"{variant:<9}{path:<34}{t[0]:>12.2f}{err[0]:>10.0f}{mean:>7}{worst:>7}{before:>43}"
            )
    print("ideal: the true site; nominal: the surveyed site (30 mm survey errors), uncalibrated")
    print("mean / worst: the fixes while the node still moves; errors in mm against the truth")
    ms = np.array(acquiring) * 1e3
    print(
        f"a revolution while acquiring ({ms.size} of them): median {np.median(ms):.1f} ms, "
        f"p90 {np.percentile(ms, 90):.1f} ms, worst {ms.max():.1f} ms (target <= 20 ms)"
    )


if __name__ == "__main__":
    main()
