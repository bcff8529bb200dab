"""``lidar_ips.cli.args``: option types with their ranges, the capture format, progress."""

from __future__ import annotations

import argparse
import io
from collections.abc import Callable
from pathlib import Path

import pytest

from lidar_ips.cli.args import (
    capture_format,
    capture_format_arg,
    existing_file,
    integer,
    is_terminal,
    number,
    probability,
    progress,
    seconds,
    seed,
)
from lidar_ips.errors import UsageError
from lidar_ips.ingest.file_source import CaptureFormat


class FakeTerminal(io.StringIO):
    """A stderr that says it is a terminal (what tqdm and ``is_terminal`` ask)."""

    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize(
    ("parse", "text", "message"),
    [
        (seed, "-1", "must be >= 0 (seed), got -1"),
        (seed, "x", "expected a whole number (seed), got 'x'"),
        (seed, str(2**63), "must be <= 9223372036854775807 (seed)"),
        (seconds, "0", "must be > 0 (s), got 0"),
        (seconds, "-0.5", "must be > 0 (s)"),
        (seconds, "inf", "expected a finite number (s)"),
        (seconds, "nan", "expected a finite number (s)"),
        (seconds, "1e9", "must be <= 604800 (s)"),
        (probability, "1.5", "must be <= 1 (probability)"),
        (probability, "-0.1", "must be >= 0 (probability)"),
        (number("Hz", ge=1.0, le=12.0), "0.5", "must be >= 1 (Hz), got 0.5"),
        (integer("bytes", ge=1), "0", "must be >= 1 (bytes), got 0"),
    ],
)
def test_types_refuse_out_of_range_values(
    parse: Callable[[str], object], text: str, message: str
) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as info:
        parse(text)
    assert message in str(info.value)


def test_types_accept_their_range() -> None:
    assert seed("0") == 0 and seed(str(2**63 - 1)) == 2**63 - 1
    assert seconds("0.001") == 0.001 and seconds("604800") == 604800.0
    assert probability("0") == 0.0 and probability("1") == 1.0


def test_existing_file(tmp_path: Path) -> None:
    f = tmp_path / "c.x2t"
    f.write_bytes(b"")
    assert existing_file()(str(f)) == str(f)
    assert existing_file(stdin=True)("-") == "-"
    for text, message in (
        (str(tmp_path / "missing.x2t"), "missing.x2t: no such file"),
        (str(tmp_path), "is a directory, expected a file"),
        ("-", "standard input ('-') is not accepted here"),
        ("", "expected a file name"),
    ):
        with pytest.raises(argparse.ArgumentTypeError) as info:
            existing_file()(text)
        assert message in str(info.value)


def test_capture_format_from_option_suffix_or_refused_for_stdin() -> None:
    assert capture_format_arg("bin") is CaptureFormat.RAW
    assert capture_format_arg("X2T") is CaptureFormat.X2T
    with pytest.raises(argparse.ArgumentTypeError, match="expected x2t or raw"):
        capture_format_arg("csv")
    assert capture_format("run.x2t", None) is CaptureFormat.X2T
    assert capture_format("dump.bin", None) is CaptureFormat.RAW
    assert capture_format("-", CaptureFormat.X2T) is CaptureFormat.X2T
    with pytest.raises(UsageError, match=r"needs --format x2t or --format raw"):
        capture_format("-", None)


def test_progress_draws_on_a_terminal_only() -> None:
    tty = FakeTerminal()
    with progress("locate", unit="pose", stream=tty) as bar:
        bar.update(3)
    assert is_terminal(tty)
    assert "locate" in tty.getvalue() and "pose" in tty.getvalue()
    piped = io.StringIO()
    with progress("locate", unit="pose", stream=piped) as bar:
        bar.update(3)
    assert not is_terminal(piped)
    assert piped.getvalue() == ""
