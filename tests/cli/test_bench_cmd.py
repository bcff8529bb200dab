"""``lidar-ips bench accuracy`` through the real CLI: bad options fail before the run."""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path

import pytest

from lidar_ips.bench import accuracy
from lidar_ips.cli import main
from lidar_ips.cli.bench_cmd import _write_plots


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _one_error(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("lidar-ips bench accuracy: error: "), err
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--installations", "0"], "argument --installations: must be >= 1 (installations)"),
        (["--seed", "-1"], "argument --seed: must be >= 0 (seed), got -1"),
        (["--methods", "ours,bogus"], "--methods: unknown method 'ours', 'bogus'"),
        (["--variant", "round"], "unknown paper-room variant round"),
    ],
)
def test_bad_options_fail_before_the_run(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "accuracy", *argv]) == 2
    out, err = capsys.readouterr()
    assert out == ""  # no report: the benchmark never started
    assert message in _one_error(err)


def test_plots_into_an_unwritable_folder_fail_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "file").write_text("")
    cases = [
        (tmp_path / "file", "is not a folder"),
        (tmp_path / "no" / "plots", "does not exist"),
    ]
    if os.geteuid() == 0 or not os.access("/sys", os.W_OK):
        cases.append((Path("/sys/plots"), "cannot write in folder /sys"))
    for folder, message in cases:
        assert main(["bench", "accuracy", "--plots", str(folder)]) == 2
        out, err = capsys.readouterr()
        assert out == ""
        assert f"--plots {folder}: " in _one_error(err) and message in err


class InterruptedTerminal(FakeTerminal):
    """A terminal whose user presses Ctrl-C as soon as the first bar is drawn."""

    def write(self, text: str) -> int:
        n = super().write(text)
        if "installation" in text and not getattr(self, "pressed", False):
            self.pressed = True
            raise KeyboardInterrupt
        return n


def test_progress_bar_on_a_terminal_counts_installations(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    terminal = InterruptedTerminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    argv = ["bench", "accuracy", "--installations", "3", "--variant", "nominal",
            "--variant", "flush"]  # fmt: skip
    assert main(argv) == 130
    monkeypatch.undo()
    drawn = terminal.getvalue()
    assert "bench accuracy:" in drawn and "0/6" in drawn  # 3 installations x 2 variants
    assert drawn.endswith("lidar-ips bench accuracy: interrupted (Ctrl-C): no output written, "
                          "existing files left as they were\n")  # fmt: skip
    assert capsys.readouterr().out == ""


def test_plots_replace_their_files_only_when_complete(tmp_path: Path) -> None:
    plots = tmp_path / "plots"
    plots.mkdir()
    old = plots / "cdf-dynamic-nominal.png"
    old.write_bytes(b"old plot")
    written = _write_plots(accuracy, accuracy.Results("nominal", 1), plots, accuracy.METHODS)
    assert old in written and len(written) == 4
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in written)
    assert sorted(p.name for p in plots.iterdir()) == sorted(p.name for p in written)
