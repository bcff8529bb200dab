"""``lidar-ips bench``: the benchmarks that ship with the package."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="run a benchmark (accuracy)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCHMARK", required=True)
    acc = bsub.add_parser("accuracy", help="accuracy of every method on the simulated paper room")
    from lidar_ips.bench.accuracy import add_arguments

    add_arguments(acc)
    acc.set_defaults(func=_accuracy)


def _accuracy(args: argparse.Namespace) -> int:
    from lidar_ips.bench.accuracy import run_from_args

    return run_from_args(args)
