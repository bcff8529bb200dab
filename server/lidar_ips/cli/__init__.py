"""The ``lidar-ips`` command line.

Each sub-command lives in its own module under ``lidar_ips.cli`` and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a callable taking the
parsed namespace and returning an exit code. :func:`main` is the one place that turns what
can go wrong into one line on stderr and an exit status (``docs/cli.md``):

====  =====================================================================================
0     done
1     ran, but produced nothing usable (no fix at all, no byte recorded); outputs not written
2     bad input or usage: one line ``lidar-ips CMD: error: ...`` naming the option, file or
      field; nothing written
70    a bug (an exception that is not one of ours): one line, ``--debug`` for the traceback
130   interrupted (Ctrl-C): one line saying what was done and kept
====  =====================================================================================

``--debug`` (before or after the command name) prints the traceback of any error as well.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import logging
import os
import sys
import traceback
from collections.abc import Sequence

from lidar_ips import __version__
from lidar_ips.cli.args import (
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_NOTHING_USABLE,
    EXIT_STATUSES,
    EXIT_USAGE,
    HelpFormatter,
    Interrupted,
    NothingUsable,
    Parser,
)
from lidar_ips.errors import LidarIpsError

# Order here is the order in `lidar-ips --help`.
_COMMAND_MODULES = (
    "sim_cmd",
    "node_cmd",
    "decode_cmd",
    "calibrate_cmd",
    "locate_cmd",
    "bench_cmd",
    "serve_cmd",
    "db_cmd",
    "warmup_cmd",
)

_DEBUG_HELP = "on an error, also print the traceback"
_INTERRUPTED_PLAIN = "interrupted (Ctrl-C): no output written, existing files left as they were"


def _add_debug(parser: argparse.ArgumentParser) -> None:
    """``--debug`` on every sub-command too, so it may follow the command name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                child.add_argument(
                    "--debug", action="store_true", default=argparse.SUPPRESS, help=_DEBUG_HELP
                )
                _add_debug(child)


def _epilog() -> str:
    rows = "\n".join(f"  {code:>3}  {meaning}" for code, meaning in EXIT_STATUSES)
    return f"exit status:\n{rows}\nSee docs/cli.md."


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="lidar-ips",
        description="Indoor positioning from a YDLIDAR X2 and fixed reference targets.",
        epilog=_epilog(),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"lidar-ips {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (repeat: -vv)"
    )
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(f"lidar_ips.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"lidar_ips.cli.{name}":
                continue  # command not built yet in this tree
            raise
        module.register(sub)
    _add_debug(parser)
    return parser


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _os_error(exc: OSError) -> str:
    where = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    return f"{where}: {reason}" if where else reason


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit status (the table in the module docstring)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage error (already printed), --help, --version
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    except KeyboardInterrupt:
        print(f"lidar-ips: {_INTERRUPTED_PLAIN}", file=sys.stderr)
        return EXIT_INTERRUPTED
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    name: str = getattr(args, "prog_name", f"lidar-ips {args.command}")
    debug: bool = args.debug

    def fail(message: str, code: int) -> int:
        if debug:
            traceback.print_exc()
        print(f"{name}: {message}", file=sys.stderr, flush=True)
        return code

    try:
        code: int = args.func(args)
    except Interrupted as exc:
        return fail(f"interrupted: {_one_line(str(exc))}", EXIT_INTERRUPTED)
    except KeyboardInterrupt:
        return fail(_INTERRUPTED_PLAIN, EXIT_INTERRUPTED)
    except NothingUsable as exc:
        return fail(_one_line(str(exc)), EXIT_NOTHING_USABLE)
    except LidarIpsError as exc:
        return fail(f"error: {_one_line(str(exc))}", EXIT_USAGE)
    except BrokenPipeError:
        # The reader left (`lidar-ips decode x --csv - | head`): not an error of ours.
        # Point stdout at /dev/null so the interpreter's final flush does not complain.
        with contextlib.suppress(OSError, ValueError, io.UnsupportedOperation):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:  # a user path the command did not translate
        return fail(f"error: {_one_line(_os_error(exc))}", EXIT_USAGE)
    except UnicodeDecodeError as exc:  # user text the command did not translate
        return fail(f"error: not UTF-8 text ({exc.reason} at byte {exc.start})", EXIT_USAGE)
    except Exception as exc:
        hint = "" if debug else " (run with --debug for the traceback)"
        return fail(
            f"internal error: {type(exc).__name__}: {_one_line(str(exc))}{hint}", EXIT_INTERNAL
        )
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
