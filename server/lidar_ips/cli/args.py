"""What every ``lidar-ips`` command shares: exit statuses, parser, help format, option
types, the interrupt summary and the progress bar.

Option values are checked by argparse ``type=`` functions with their ranges, so a bad
value is a usage error (one line, exit 2) before any work: ``sim --seed -1`` fails the same
way ``decode --baud x`` does. Each type names its unit in the message. Input files are
checked to exist (and to be files) at parse time, so a missing input never gets as far as
an output being opened.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import textwrap
from collections.abc import Callable
from typing import Any, NoReturn, TextIO

from tqdm import tqdm

from lidar_ips.errors import UsageError
from lidar_ips.ingest.file_source import CaptureFormat, detect_format

EXIT_OK = 0
"""The command did what was asked."""
EXIT_NOTHING_USABLE = 1
"""It ran, but produced nothing usable (no fix at all, no byte recorded): outputs not written."""
EXIT_USAGE = 2
"""Bad input or usage: an option, a document, a capture, an output path. Nothing written."""
EXIT_INTERNAL = 70
"""A bug in lidar-ips (an exception that is not one of ours): ``EX_SOFTWARE`` of
``sysexits.h``; ``--debug`` shows where."""
EXIT_INTERRUPTED = 130
"""Ctrl-C (SIGINT): 128 + signal 2, as shells report it; outputs not written."""

EXIT_STATUSES = (
    (EXIT_OK, "done"),
    (
        EXIT_NOTHING_USABLE,
        "ran, but produced nothing usable (e.g. no fix at all); no output written",
    ),
    (EXIT_USAGE, "bad input or usage (option, document, capture, output path); nothing written"),
    (EXIT_INTERNAL, "internal error (a bug): one line, --debug for the traceback"),
    (EXIT_INTERRUPTED, "interrupted (Ctrl-C): one line saying what was done and kept"),
)
"""The documented table (``docs/cli.md``), also printed at the end of ``lidar-ips --help``."""

STDIO_PATH = "-"


class Interrupted(Exception):  # noqa: N818 - it is the event, not a failure
    """Ctrl-C caught by a command that can say what was done and kept.

    ``main`` prints ``lidar-ips CMD: interrupted: MESSAGE`` and exits 130. A plain
    ``KeyboardInterrupt`` gets a generic summary (nothing written).
    """


class NothingUsable(Exception):  # noqa: N818 - an outcome, not a failure of the program
    """The run ended normally but produced nothing usable (``main`` exits 1).

    The message says what is missing (``no fix in 61 revolutions``); the command has already
    aborted its outputs, so every existing file is as it was.
    """


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line: ``PROG: error: MESSAGE``."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions kept as written; every option with a default shows ``(default: X)``.

    Like ``ArgumentDefaultsHelpFormatter``, but silent for None and False (an option that
    is off, or whose default the help text explains) and for help that already says it.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or "default" in text
            or default is None
            or default is False
            or default == []
            or default is argparse.SUPPRESS
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)"


def add_parser(sub: Any, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """A sub-command parser with the shared class and help format."""
    kwargs.setdefault("formatter_class", HelpFormatter)
    for key in ("description", "epilog"):
        if kwargs.get(key):
            kwargs[key] = _wrap(kwargs[key])
    parser: argparse.ArgumentParser = sub.add_parser(name, **kwargs)
    parser.set_defaults(prog_name=parser.prog)  # "lidar-ips bench accuracy", for messages
    return parser


def _wrap(text: str, width: int = 88) -> str:
    """Long lines of a description or epilog wrapped (the formatter keeps text as written,
    so tables and indented lines stay; only lines over ``width`` are filled)."""
    return "\n".join(
        textwrap.fill(line, width, subsequent_indent=" " * (len(line) - len(line.lstrip())))
        if len(line) > width
        else line
        for line in text.splitlines()
    )


# --------------------------------------------------------------------------- option types


def number(
    unit: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
) -> Callable[[str], float]:
    """A finite float in the given range; ``unit`` names it in the message (``"s"``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number ({unit}), got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number ({unit}), got {text!r}")
        if gt is not None and not value > gt:
            raise argparse.ArgumentTypeError(f"must be > {gt:g} ({unit}), got {text}")
        if ge is not None and not value >= ge:
            raise argparse.ArgumentTypeError(f"must be >= {ge:g} ({unit}), got {text}")
        if le is not None and not value <= le:
            raise argparse.ArgumentTypeError(f"must be <= {le:g} ({unit}), got {text}")
        return value

    parse.__name__ = f"number ({unit})"  # argparse's fallback message names the type
    return parse


def integer(what: str, *, ge: int | None = None, le: int | None = None) -> Callable[[str], int]:
    """An int in the given range; ``what`` names it in the message (``"bytes"``)."""

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a whole number ({what}), got {text!r}"
            ) from None
        if ge is not None and value < ge:
            raise argparse.ArgumentTypeError(f"must be >= {ge} ({what}), got {text}")
        if le is not None and value > le:
            raise argparse.ArgumentTypeError(f"must be <= {le} ({what}), got {text}")
        return value

    parse.__name__ = what
    return parse


def positive_int(what: str, *, le: int | None = None) -> Callable[[str], int]:
    """An int >= 1 (``what``: its unit or role, for the message)."""
    return integer(what, ge=1, le=le)


def nonneg_int(what: str, *, le: int | None = None) -> Callable[[str], int]:
    """An int >= 0."""
    return integer(what, ge=0, le=le)


def positive_float(unit: str, *, le: float | None = None) -> Callable[[str], float]:
    """A finite float > 0 in ``unit``."""
    return number(unit, gt=0.0, le=le)


def nonneg_float(unit: str, *, le: float | None = None) -> Callable[[str], float]:
    """A finite float >= 0 in ``unit``."""
    return number(unit, ge=0.0, le=le)


probability = number("probability", ge=0.0, le=1.0)
"""A probability, 0 .. 1."""

SEED_MAX = 2**63 - 1
seed = integer("seed", ge=0, le=SEED_MAX)
"""A random seed: 0 .. 2**63-1 (numpy's generators refuse negative seeds)."""

SECONDS_MAX = 7 * 24 * 3600.0
seconds = number("s", gt=0.0, le=SECONDS_MAX)
"""``--seconds``, one meaning in every command: how long to run, > 0 s and at most a week.
Omitted: until the natural end (the end of a file) or, for a live stream, until Ctrl-C.
0 is refused everywhere (it once meant "forever" in ``sim`` and "at once" in ``decode``)."""


def existing_file(*, stdin: bool = False) -> Callable[[str], str]:
    """An input path that exists, is not a folder and can be read (a FIFO or a device is
    fine); ``-`` (standard input) when ``stdin``. The path is returned as given."""

    def parse(text: str) -> str:
        if text == STDIO_PATH:
            if stdin:
                return text
            raise argparse.ArgumentTypeError("standard input ('-') is not accepted here")
        if not text:
            raise argparse.ArgumentTypeError("expected a file name, got ''")
        if not os.path.exists(text):
            raise argparse.ArgumentTypeError(f"{text}: no such file")
        if os.path.isdir(text):
            raise argparse.ArgumentTypeError(f"{text}: is a directory, expected a file")
        if not os.access(text, os.R_OK):
            raise argparse.ArgumentTypeError(f"{text}: permission denied (cannot read)")
        return text

    parse.__name__ = "input file"
    return parse


def output_path(text: str) -> str:
    """An output path as given (``-`` for standard output where allowed). The checks that
    need the whole run (same file as an input, folder writable) are
    :func:`lidar_ips.outputs.check_outputs`, called before any work."""
    if not text:
        raise argparse.ArgumentTypeError("expected a file name, got ''")
    return text


output_path.__name__ = "output file"


# --------------------------------------------------------------------------- progress


def is_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default: the current ``sys.stderr``) is a terminal."""
    s = sys.stderr if stream is None else stream
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):  # closed or not a real file
        return False


def progress(
    desc: str,
    *,
    unit: str,
    total: float | None = None,
    stream: TextIO | None = None,
) -> tqdm[Any]:
    """The progress bar of long work: on stderr, shown only when stderr is a terminal.

    Piped or redirected (scripts, CI, ``2> log``) it writes nothing at all, so logs carry
    only the one-line summaries. ``stream`` replaces ``sys.stderr`` (tests).
    """
    s = sys.stderr if stream is None else stream
    bar: tqdm[Any] = tqdm(
        desc=desc,
        unit=unit,
        total=total,
        file=s,
        disable=not is_terminal(s),
        leave=False,
        dynamic_ncols=True,
        mininterval=0.2,
    )
    return bar


# --------------------------------------------------------------------------- captures

FORMAT_HELP = (
    "capture format: x2t (timed records) or raw (bare X2 bytes, a .bin dump; 'bin' is "
    "accepted too). Default: from the suffix (.x2t is x2t, anything else raw); required "
    "for '-' (standard input), which has no suffix"
)


def capture_format_arg(text: str) -> CaptureFormat:
    """``--format``: ``x2t``, ``raw`` or its alias ``bin``."""
    value = {"bin": "raw"}.get(text.lower(), text.lower())
    try:
        return CaptureFormat(value)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected x2t or raw (a .bin dump), got {text!r}"
        ) from None


capture_format_arg.__name__ = "capture format"


def add_format_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--format", type=capture_format_arg, default=None, metavar="{x2t,raw}", help=FORMAT_HELP
    )


def capture_format(path: str, forced: CaptureFormat | None) -> CaptureFormat:
    """The format to read ``path`` in: ``forced``, else from the suffix; standard input
    must be told (a ``.x2t`` stream read as raw bytes would decode as damaged packets)."""
    if forced is not None:
        return forced
    if path == STDIO_PATH:
        raise UsageError("reading standard input ('-') needs --format x2t or --format raw")
    return detect_format(path)
