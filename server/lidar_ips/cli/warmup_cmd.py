"""``lidar-ips warmup``: compile every kernel of the engine into the cache folder.

A container build or a service start runs it (``docs/deployment.md``), so no node's first
revolution pays the compilation: it prints the cache folder, then one line per kernel (how
it was made ready: compiled now, loaded from the cache) and the time taken.
"""

from __future__ import annotations

import argparse
from typing import Any

from lidar_ips.cli.args import EXIT_OK, add_parser
from lidar_ips.errors import UsageError


def register(sub: Any) -> None:
    p = add_parser(
        sub,
        "warmup",
        help="compile the engine's kernels into the cache folder (before a service starts)",
        description="Compile every compiled kernel of the engine (or load it from the cache "
        "folder, LIDAR_IPS_CACHE_DIR, default ~/.cache/lidar-ips/numba) by running each "
        "once on tiny inputs, and print what was compiled and the time taken.",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="compile in N worker processes first (default: one per core when the cache "
        "folder is empty, else none)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lidar_ips.core._jit import warm_up

    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    done = warm_up(args.jobs)
    print(f"lidar-ips warmup: cache folder {done.cache_dir}")
    width = max((len(k.name) for k in done.kernels), default=0)
    for k in done.kernels:
        print(f"  {k.name:<{width}}  {k.how:<9}  {k.signatures} signature(s)")
    for name, seconds in done.case_seconds:
        print(f"  warm-up {name}: {seconds:.2f} s")
    compiled = sum(k.how == "compiled" for k in done.kernels)
    cached = sum(k.how == "cached" for k in done.kernels)
    by = f", compiled by {done.workers} worker processes first" if done.workers > 1 else ""
    print(
        f"lidar-ips warmup: {len(done.kernels)} kernels ready in {done.total_s:.2f} s "
        f"({compiled} compiled, {cached} from the cache{by})"
    )
    return EXIT_OK
