"""The README's walkthrough works as written: its shell block is run in a fresh folder."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARK = "<!-- walkthrough: tests/test_readme.py runs this block as written -->"


def _walkthrough() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert MARK in text, "the README lost its walkthrough marker"
    block = text.split(MARK, 1)[1]
    assert block.lstrip().startswith("```sh")
    return block.split("```sh", 1)[1].split("```", 1)[0]


def test_the_readme_walkthrough_runs_and_positions_m(tmp_path: Path) -> None:
    script = _walkthrough()
    # The block's first line puts the clone's .venv on PATH; here the running interpreter's
    # folder is that .venv (or whichever environment runs the suite).
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    out = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", script],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    with (tmp_path / "m-poses.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    with (tmp_path / "m-truth.csv").open(newline="") as fh:
        truth = next(csv.DictReader(fh))
    fixes = [r for r in rows if r["quality"] == "ok"]
    assert len(fixes) >= 0.9 * len(rows), f"{len(fixes)} fixes of {len(rows)}"
    last = fixes[-1]
    dx = float(last["x_mm"]) - float(truth["x_mm"])
    dy = float(last["y_mm"]) - float(truth["y_mm"])
    assert (dx * dx + dy * dy) ** 0.5 < 10.0, (last, truth)
