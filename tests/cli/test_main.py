"""``lidar_ips.cli.main``: help text, the exit-status table, ``--debug``, internal errors."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from lidar_ips.cli import build_parser, main
from lidar_ips.cli.args import EXIT_INTERNAL, EXIT_STATUSES, HelpFormatter

DOCS = Path(__file__).resolve().parents[2] / "docs"
COMMANDS = (["sim"], ["decode"], ["calibrate"], ["locate"], ["bench"], ["bench", "accuracy"])

# Flags whose absence is the default (store_true/store_false) say nothing more.
_NO_DEFAULT_NEEDED = (argparse._StoreTrueAction, argparse._HelpAction, argparse._VersionAction)


def _sub_parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                yield child
                yield from _sub_parsers(child)


def test_every_option_states_its_default() -> None:
    """Each option either shows ``(default: X)`` or says in its help what happens without it
    (``default: ...``), unless it is required or a plain on/off flag."""
    missing = []
    for parser in [build_parser(), *_sub_parsers(build_parser())]:
        fmt = HelpFormatter(parser.prog)
        for action in parser._actions:
            if not action.option_strings or isinstance(action, _NO_DEFAULT_NEEDED):
                continue
            if action.required or action.dest == "debug":
                continue
            shown = fmt._get_help_string(action) or ""
            if "default" not in shown.lower():
                missing.append(f"{parser.prog} {action.option_strings[0]}")
    assert missing == []


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_help_of_every_command(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: lidar-ips {' '.join(command)}")


def test_units_in_help(capsys: pytest.CaptureFixture[str]) -> None:
    main(["sim", "--help"])
    sim = " ".join(capsys.readouterr().out.split())
    for text in (
        "walking speed, mm/s (default: 1400.0)",
        "capture length, s",
        "HZ revolution rate, Hz (1..12; the X2 runs 5..8) (default: 6.0)",
        "truth CSV rate, Hz (default: 100.0)",
        "probability per packet (0..1)",
    ):
        assert text in sim
    main(["decode", "--help"])
    decode = " ".join(capsys.readouterr().out.split())
    assert "serial baud rate, bit/s (default: 115200)" in decode
    assert "after S s (> 0; default: until Ctrl-C)" in decode


def test_locate_help_lists_its_csv_columns_with_units(capsys: pytest.CaptureFixture[str]) -> None:
    main(["locate", "--help"])
    out = capsys.readouterr().out
    assert "t_s,x_mm,y_mm,heading_deg,sigma_mm,refs_used,quality" in out
    for column, unit in (("t_s", "s,"), ("x_mm, y_mm", "mm,"), ("heading_deg", "deg,"),
                         ("sigma_mm", "mm,")):  # fmt: skip
        assert re.search(rf"^  {re.escape(column)} +{unit}", out, re.MULTILINE), column


def test_exit_statuses_in_help_and_in_the_docs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    doc = (DOCS / "cli.md").read_text()
    for code, meaning in EXIT_STATUSES:
        assert re.search(rf"^ +{code}  {re.escape(meaning)}$", out, re.MULTILINE)
        assert re.search(rf"^\| {code} +\| {re.escape(meaning)} \|$", doc, re.MULTILINE), code


def test_no_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: lidar-ips" in capsys.readouterr().err


def test_unknown_option_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["locate", "--bogus"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lidar-ips locate: error: ") and len(err.splitlines()) == 1


def test_debug_shows_the_traceback_before_or_after_the_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site = tmp_path / "s.json"
    site.write_text("{}")
    argv = ["locate", "--site", str(site), str(site), "-o", str(tmp_path / "no" / "p.csv")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    for debug in (["--debug", *argv], [*argv, "--debug"]):
        assert main(debug) == 2
        err = capsys.readouterr().err
        assert "Traceback (most recent call last)" in err and "OutputError" in err
        assert err.splitlines()[-1].startswith("lidar-ips locate: error: -o/--output")


def test_a_bug_is_one_line_exit_70_and_debug_shows_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """An exception that is not one of ours (here injected into the sim's scene builder)."""

    def broken(*args: object, **kwargs: object) -> None:
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr("lidar_ips.cli.sim_cmd.build_scene", broken)
    argv = ["sim", "--seconds", "1", "-o", str(tmp_path / "x.x2t")]
    assert main(argv) == EXIT_INTERNAL == 70
    assert capsys.readouterr().err == (
        "lidar-ips sim: internal error: ZeroDivisionError: float division by zero "
        "(run with --debug for the traceback)\n"
    )
    assert main(["--debug", *argv]) == 70
    assert "Traceback" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_module_entry_point(tmp_path: Path) -> None:
    """``python -m lidar_ips.cli`` (the console script is tested in test_packaging)."""
    done = subprocess.run(
        [sys.executable, "-m", "lidar_ips.cli", "sim", "--seed", "-1", "-o", "x.x2t"],
        capture_output=True, text=True, check=False, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr == (
        "lidar-ips sim: error: argument --seed: must be >= 0 (seed), got -1 "
        "(see lidar-ips sim --help)\n"
    )
    assert list(tmp_path.iterdir()) == []
