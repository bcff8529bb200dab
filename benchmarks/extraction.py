"""Time of ``lidar_ips.core.extraction.extract`` per revolution, and of initial localisation.

Scenes are built (untimed) with the tests' small ray caster (``tests/core/_scan_synth.py``):
the paper's room, 3 references (plates, or poles), one 500-sample revolution at each of the
9 test points with a random heading. Timed, best of ``--repeat`` batches:

* ``extract`` with a tracking prior (sigma 10 mm, 0.2 deg), plates and poles;
* the same with a loose prior (sigma 100 mm, 3 deg: the chunked wide search);
* ``extract_widening`` after a prior 6 degrees off that claims 0.3 degrees;
* ``localise`` from 12 revolutions (2 s) without a heading, and ``estimate_heading``;
* ``--steps``: the engine's own requests of the walking capture's tracking revolutions
  (``benchmarks/pipeline.py``'s), replayed through ``extract_many``, with each step's time
  (the steps' wrappers add about 0.3 us a call).

The budget is 150 us per revolution per node for the whole engine, of which extraction
should take <= 60 us with 3-4 references (tracking prior).

Usage: ``.venv/bin/python benchmarks/extraction.py [--repeat 7] [--batches 20] [--steps]``
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "core"))

from _scan_synth import TEST_POINTS, paper_scene, synth_revolution, synth_revolutions

from lidar_ips.core import extraction
from lidar_ips.core.extraction import (
    Extracted,
    ExtractionRequest,
    PosePrior,
    ReferenceMap,
    extract,
    extract_widening,
)
from lidar_ips.core.localisation import estimate_heading, localise
from lidar_ips.core.x2 import Revolution


def _best_us(fn: Callable[[], object], calls: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


STEPS = ("_plan", "_prepare", "_score", "_stack", "_extract_batch", "_raw_of", "_package")


def _walking_requests() -> list[list[ExtractionRequest]]:
    """The extraction requests of the engine's tracking revolutions on the walking capture."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import pipeline  # its capture and engine, only for this section
    from lidar_ips.sim.scenes import build_scene

    scene = build_scene("paper-room", seed=0)
    revs = pipeline._revolutions(pipeline._capture(scene, pipeline.WALKING, 10.0, seed=1))
    eng = pipeline._engine(scene.site)
    seen: list[list[ExtractionRequest]] = []
    real = extraction.extract_many
    tracking = False

    def spy(requests: Sequence[ExtractionRequest]) -> list[Extracted]:
        if tracking:
            seen.append(list(requests))
        return real(requests)

    extraction.extract_many = spy  # serve calls the module's
    try:
        for r in revs:
            tracking = eng.tracking
            eng.process_revolution(r)
    finally:
        extraction.extract_many = real
    return seen


def steps(repeat: int) -> None:
    """Per tracking revolution: ``extract_many`` of the engine's requests, then each step."""
    reqs = _walking_requests()
    us = _best_us(lambda: [extraction.extract_many(q) for q in reqs], len(reqs), repeat)
    print(f"walking capture, {len(reqs)} tracking revolutions: extract_many {us:.1f} us")
    spent: dict[str, float] = dict.fromkeys(STEPS, 0.0)
    real = {n: getattr(extraction, n) for n in STEPS}

    def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def run(*args: Any) -> Any:
            t0 = time.perf_counter()
            out = fn(*args)
            spent[name] += time.perf_counter() - t0
            return out

        return run

    best = dict.fromkeys(STEPS, float("inf"))
    try:
        for n, fn in real.items():
            setattr(extraction, n, timed(n, fn))
        for _ in range(repeat):
            spent.update(dict.fromkeys(STEPS, 0.0))
            for q in reqs:
                extraction.extract_many(q)
            best = {n: min(best[n], spent[n]) for n in STEPS}
    finally:
        for n, fn in real.items():
            setattr(extraction, n, fn)
    for n in STEPS:
        print(f"  {n:16s} {best[n] / len(reqs) * 1e6:7.1f} us (inclusive)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--steps", action="store_true", help="only the walking replay, per step")
    args = ap.parse_args(argv)
    if args.steps:
        steps(args.repeat)
        return 0
    rng = np.random.default_rng(1)
    print("extraction, us per revolution (3 references, 500 samples), best of", args.repeat)
    for kind in ("plate", "pole"):
        site, scene = paper_scene(kind)
        rmap = ReferenceMap.from_site(site)
        cases = []
        for x, y in TEST_POINTS.values():
            h = float(rng.uniform(0, 360))
            cases.append((synth_revolution(scene, (x, y, h), rng), x, y, h))
        for label, sxy, sh, off in (
            ("tracking prior 10 mm / 0.2 deg", 10.0, 0.2, 0.0),
            ("loose prior 100 mm / 3 deg", 100.0, 3.0, 0.0),
        ):
            priors = [
                PosePrior(x + rng.normal(0, sxy), y + rng.normal(0, sxy), h + off, sxy, sh)
                for _, x, y, h in cases
            ]
            used = 0

            def run(
                priors: list[PosePrior] = priors,
                cases: list[tuple[Revolution, float, float, float]] = cases,
                rmap: ReferenceMap = rmap,
            ) -> None:
                nonlocal used
                used = 0
                for _ in range(args.batches):
                    for (rev, *_), p in zip(cases, priors, strict=True):
                        obs, _st = extract(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, p)
                        used += len(obs)

            us = _best_us(run, args.batches * len(cases), args.repeat)
            frac = used / (args.batches * len(cases) * 3)
            print(f"  {kind:5s} {label:34s} {us:8.1f} us   ({frac:.0%} of references used)")
        wrong = [PosePrior(x, y, h + 6.0, 10.0, 0.3) for _, x, y, h in cases]

        def run_widening(
            cases: list[tuple[Revolution, float, float, float]] = cases,
            wrong: list[PosePrior] = wrong,
            rmap: ReferenceMap = rmap,
        ) -> None:
            for (rev, *_), p in zip(cases, wrong, strict=True):
                extract_widening(rev.t_s, rev.angle_deg, rev.distance_mm, rmap, p)

        us = _best_us(run_widening, len(cases), max(1, args.repeat // 2))
        print(f"  {kind:5s} {'widening after a 6 deg error':34s} {us:8.1f} us")

    site, scene = paper_scene()
    revs = [synth_revolutions(scene, (x, y, 57.0), rng, 12) for x, y in TEST_POINTS.values()]
    t0 = time.perf_counter()
    for r in revs:
        localise(r, site)
    t_loc = (time.perf_counter() - t0) / len(revs)
    t0 = time.perf_counter()
    for r, (x, y) in zip(revs, TEST_POINTS.values(), strict=True):
        estimate_heading(r[:6], site, x, y)
    t_head = (time.perf_counter() - t0) / len(revs)
    print(f"localise (12 revolutions, no heading): {t_loc * 1e3:.0f} ms per call")
    print(f"estimate_heading (6 revolutions):      {t_head * 1e3:.0f} ms per call")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
