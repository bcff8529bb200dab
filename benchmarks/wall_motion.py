"""Cost of the walls' velocity fit per call (``wall_motion._wall_fit``), on this machine, printed.

    python benchmarks/wall_motion.py [--save FILE] [--compare FILE]

The engine is run over the simulator's standing and walking captures of the paper room (as
``benchmarks/pipeline.py`` renders them) and every call it makes to ``wall_velocity`` is
recorded; each recorded call is then timed on its own (``_wall_fit`` alone and
``wall_velocity`` around it: the best of several repeats, thread CPU time) and the median
over the calls printed. ``--save`` writes the calls and their outputs (a pickle),
``--compare`` reports the largest difference of this build's outputs from a saved file's.
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np

import lidar_ips.core.engine as engine_module
from lidar_ips.core import wall_motion
from lidar_ips.core._jit import warm_up
from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.x2 import PacketBatch, Revolution, RevolutionAssembler, StreamDecoder
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render

CASES = (
    ("standing", "static:M", 10.0),
    ("walking", "line:1300,3720,3840,3720,1300,3720;wait=1;accel=1500;gait", 10.0),
)
Call = tuple[tuple[Any, ...], dict[str, Any]]


def _calls() -> dict[str, list[Call]]:
    """Every ``wall_velocity`` call of the engine per case (its arguments, copied)."""
    scene = build_scene("paper-room", seed=0)
    real = wall_motion.wall_velocity
    recorded: list[Call] = []

    def record(*args: Any, **kwargs: Any) -> wall_motion.WallVelocity | None:
        recorded.append(
            (
                tuple(np.array(a) for a in args),
                {k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in kwargs.items()},
            )
        )
        return real(*args, **kwargs)

    out: dict[str, list[Call]] = {}
    vars(engine_module)["wall_velocity"] = record  # the engine's own name, recorded
    try:
        for label, path, seconds in CASES:
            traj = parse_path(path, scene.site, node_id="cart-1")
            cap = render(scene, "cart-1", traj, seconds, seed=1)
            dec = StreamDecoder()
            batch = PacketBatch.concat(
                [dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()]
            )
            revs: list[Revolution] = RevolutionAssembler().push(batch)
            cfg = EngineConfig(method="ours", use_ec=False, use_rpum=False)
            eng = PositioningEngine(scene.site, "cart-1", Calibration.uncalibrated(scene.site), cfg)
            recorded.clear()
            for r in revs:
                eng.process_revolution(r)
            out[label] = list(recorded)
    finally:
        vars(engine_module)["wall_velocity"] = real
    return out


def _kernel_args(call: Call) -> tuple[Any, ...]:
    """``_wall_fit``'s arguments for a recorded ``wall_velocity`` call (as it builds them)."""
    (t_s, angle, dist), kw = call
    cfg = kw.get("config") or wall_motion.WallMotionConfig()
    f = np.ascontiguousarray
    return (
        f(t_s, np.float64), f(angle, np.float64), f(dist, np.float64), float(kw["t0"]),
        float(kw["xy0"][0]), float(kw["xy0"][1]), float(kw["v0"][0]), float(kw["v0"][1]),
        float(kw["heading_deg"]), float(kw["omega_deg_s"]),
        f(kw["walls"], np.float64).reshape(-1, 2, 2),
        f(kw["target_xy"], np.float64).reshape(-1, 2), f(kw["target_half_mm"], np.float64),
        float(kw.get("position_sigma_mm", 0.0)), wall_motion._params(cfg),
    )  # fmt: skip


def _best(fn: Any, args: tuple[Any, ...], kwargs: dict[str, Any], repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.thread_time()
        for _ in range(20):
            fn(*args, **kwargs)
        best = min(best, (time.thread_time() - t0) / 20)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--save", type=Path, help="write the calls and their outputs here")
    ap.add_argument("--compare", type=Path, help="compare the outputs with a saved file's")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    warm_up()
    calls = _calls()
    outputs: dict[str, list[Any]] = {}
    print("wall_motion: us per call, median over the engine's calls (thread CPU time)")
    print(f"{'case':<10}{'calls':>6}{'returns':>9}{'_wall_fit':>11}{'wall_velocity':>15}")
    for label, cs in calls.items():
        kernel_us = []
        call_us = []
        outputs[label] = []
        for c in cs:
            kargs = _kernel_args(c)
            kernel_us.append(_best(wall_motion._wall_fit, kargs, {}, args.repeats) * 1e6)
            call_us.append(_best(wall_motion.wall_velocity, c[0], c[1], args.repeats) * 1e6)
            ok, out = wall_motion._wall_fit(*kargs)
            outputs[label].append((bool(ok), np.array(out)))
        n_ret = np.median([int(np.count_nonzero(c[0][2] > 0)) for c in cs]) if cs else 0
        print(f"{label:<10}{len(cs):>6}{n_ret:>9.0f}{np.median(kernel_us):>11.1f}"
              f"{np.median(call_us):>15.1f}")  # fmt: skip
    if args.save is not None:
        with args.save.open("wb") as fh:
            pickle.dump({"calls": calls, "outputs": outputs}, fh)
    if args.compare is not None:
        with args.compare.open("rb") as fh:
            saved = pickle.load(fh)
        for label, cs in saved["calls"].items():
            worst = 0.0
            flips = 0
            for c, (ok0, out0) in zip(cs, saved["outputs"][label], strict=True):
                ok, out = wall_motion._wall_fit(*_kernel_args(c))
                if bool(ok) != ok0:
                    flips += 1
                elif ok0:
                    rel = np.abs(out - out0) / np.maximum(np.abs(out0), 1e-9)
                    worst = max(worst, float(np.max(rel)))
            print(f"compare {label}: {len(cs)} calls, {flips} outcomes changed, "
                  f"largest relative difference {worst:.3g}")  # fmt: skip


if __name__ == "__main__":
    main()
