"""``lidar-ips bench``: the benchmarks that ship with the package.

``bench accuracy`` runs :func:`lidar_ips.bench.accuracy.run` per variant and prints its
report; ``--plots DIR`` is checked before the benchmark starts (a folder that cannot be
written fails at once, not after the run) and every plot is replaced only when complete.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from lidar_ips.cli.args import (
    EXIT_OK,
    Interrupted,
    add_parser,
    positive_int,
    progress,
    seed,
)
from lidar_ips.errors import UsageError
from lidar_ips.outputs import OutputSet, check_output_folder

INSTALLATIONS_MAX = 10_000


def register(sub: Any) -> None:
    from lidar_ips.bench.accuracy import METHODS

    p = add_parser(sub, "bench", help="run a benchmark (accuracy)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCHMARK", required=True)
    acc = add_parser(
        bsub,
        "accuracy",
        help="accuracy of every method on the simulated paper room",
        description="Accuracy of every method on the simulated paper room, many "
        "installations (docs/accuracy.md). The report (Markdown, errors in mm) goes to "
        "standard output; a progress bar to stderr when it is a terminal.",
    )
    acc.add_argument(
        "--installations",
        type=positive_int("installations", le=INSTALLATIONS_MAX),
        default=10,
        help="simulated installations (seeds) per variant",
    )
    acc.add_argument(
        "--variant",
        action="append",
        help="scene variant (repeat for several; default: nominal)",
    )
    acc.add_argument("--seed", type=seed, default=0, help="seed of the first installation")
    acc.add_argument("--quick", action="store_true", help="2 installations, shorter captures")
    acc.add_argument(
        "--plots",
        metavar="DIR",
        help="write PNG plots into this folder (created if its parent exists; default: none)",
    )
    acc.add_argument(
        "--no-outliers",
        action="store_true",
        help="nominal error model without its 1 %% bad ranges (the robustness comparison)",
    )
    acc.add_argument(
        "--methods",
        help="comma-separated subset of: " + ", ".join(m.name for m in METHODS) + " (default: all)",
    )
    acc.add_argument(
        "--walks-only",
        action="store_true",
        help="only the walks (the same ones the full run scores): a quick harness",
    )
    acc.add_argument(
        "--crowd",
        action="store_true",
        help="only the crowd case family: people walking through the beams (issue 19's "
        "availability, error and recovery; --installations of them, 2 crowds per size)",
    )
    acc.set_defaults(func=_accuracy)


def _accuracy(args: argparse.Namespace) -> int:
    from lidar_ips.bench import accuracy
    from lidar_ips.sim.error_model import ErrorModel
    from lidar_ips.sim.scenes import build_scene

    if args.crowd:
        return _crowd(args)
    if args.plots is not None:
        check_output_folder("--plots", args.plots)
    methods = list(accuracy.METHODS)
    if args.methods:
        wanted = [w.strip() for w in args.methods.split(",") if w.strip()]
        known = {m.name for m in accuracy.METHODS}
        unknown = [w for w in wanted if w not in known]
        if unknown or not wanted:
            names = ", ".join(map(repr, unknown)) or "''"
            raise UsageError(
                f"--methods: unknown method {names} (choose from {', '.join(sorted(known))})"
            )
        methods = [m for m in accuracy.METHODS if m.name in wanted]
    variants = args.variant or ["nominal"]
    for variant in variants:  # a bad variant fails now, not after the first variant's run
        build_scene("paper-room", seed=args.seed, variant=variant)
    n = 2 if args.quick else args.installations
    done = 0
    with progress("bench accuracy", unit="installation", total=n * len(variants)) as bar:

        def tick(_: str) -> None:
            nonlocal done
            done += 1
            bar.update(1)

        try:
            for variant in variants:
                t0 = time.perf_counter()
                res = accuracy.run(
                    n,
                    variant=variant,
                    seed0=args.seed,
                    methods=methods,
                    static_seconds=6.0 if args.quick else 8.0,
                    paper_seconds=10.0 if args.quick else 200 / 6.0,
                    progress=tick,
                    error_model=replace(ErrorModel.nominal(), outlier_rate=0.0)
                    if args.no_outliers
                    else None,
                    walks_only=args.walks_only,
                )
                if args.no_outliers:
                    res.variant = f"{variant}, no outliers"
                bar.clear()
                print(accuracy.report_markdown(res, methods))
                print(f"\n({time.perf_counter() - t0:.0f} s)\n", flush=True)
                if args.plots is not None:
                    for path in _write_plots(accuracy, res, Path(args.plots), methods):
                        print(f"wrote {path}")
        except KeyboardInterrupt:
            raise Interrupted(
                f"after {done} of {n * len(variants)} installations; the reports above are "
                f"complete, no plot of the unfinished variant written"
            ) from None
    return EXIT_OK


def _crowd(args: argparse.Namespace) -> int:
    from lidar_ips.bench import crowd

    for flag, given in (("--plots", args.plots), ("--methods", args.methods),
                        ("--variant", args.variant), ("--walks-only", args.walks_only),
                        ("--no-outliers", args.no_outliers)):  # fmt: skip
        if given:
            raise UsageError(f"--crowd runs its own scenes and method: drop {flag}")
    n = 1 if args.quick else args.installations
    with progress("bench accuracy --crowd", unit="installation", total=n * len(crowd.ROOMS)) as bar:

        def tick(_: str) -> None:
            bar.update(1)

        t0 = time.perf_counter()
        try:
            scores = crowd.run_crowd(
                n, seed0=args.seed, crowds_per_installation=1 if args.quick else 2,
                progress=tick,
            )  # fmt: skip
        except KeyboardInterrupt:
            raise Interrupted("the crowd family stopped before its report") from None
        bar.clear()
    print(crowd.report_markdown(scores, n))
    print(f"\n({time.perf_counter() - t0:.0f} s)\n", flush=True)
    return EXIT_OK


def _write_plots(accuracy: Any, res: Any, folder: Path, methods: Any) -> list[Path]:
    """Draw into a scratch folder, then put each plot in place through ``OutputSet``."""
    folder.mkdir(exist_ok=True)
    written: list[Path] = []
    with tempfile.TemporaryDirectory(prefix="lidar-ips-plots-") as scratch, OutputSet() as outs:
        for drawn in accuracy.plot(res, Path(scratch), methods):
            target = folder / drawn.name
            outs.write("--plots", target, drawn.read_bytes())
            written.append(target)
        outs.commit()
    return written
