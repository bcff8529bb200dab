"""The ``lidar-ips`` command.

Each sub-command lives in its own module under ``lidar_ips.cli`` and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a callable taking the
parsed namespace and returning an exit code. Errors of our own (``LidarIpsError``) are
printed as one line and exit with code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from lidar_ips import __version__
from lidar_ips.errors import LidarIpsError

# Order here is the order in `lidar-ips --help`.
_COMMAND_MODULES = (
    "sim_cmd",
    "node_cmd",
    "decode_cmd",
    "calibrate_cmd",
    "locate_cmd",
    "bench_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lidar-ips",
        description="Indoor positioning from a YDLIDAR X2 and fixed reference targets.",
    )
    parser.add_argument("--version", action="version", version=f"lidar-ips {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(f"lidar_ips.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"lidar_ips.cli.{name}":
                continue  # command not built yet in this tree
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        code: int = args.func(args)
    except LidarIpsError as exc:
        print(f"lidar-ips {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
