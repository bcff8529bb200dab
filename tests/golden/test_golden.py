"""Today's engine against its golden outputs (tests/golden/README.md): the guard of the
kernel rewrite (issue 18). Poses within 0.01 mm and 0.001 deg, counts, reference sets and
qualities exactly; calibration documents likewise (``_golden.compare_documents``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from _golden import (
    CALIBRATION_METHODS,
    LOCATE_CASES,
    LocateCase,
    calibration_document,
    calibration_path,
    compare_documents,
    compare_poses,
    locate,
    pose_path,
    pose_rows,
    read_poses,
)

from lidar_ips.cli import main
from lidar_ips.cli.locate_cmd import CSV_HEADER, format_row

# The turn captures and the paper calibration cost ~3 s more than the rest together; the
# other cases already run every stage they do except the turning state. `-m "not slow"`
# leaves them out (pyproject.toml declares the mark; the full suite runs them).
_SLOW_CAPTURES = {"turn"}


def _marks(slow: bool) -> list[pytest.MarkDecorator]:
    return [pytest.mark.slow] if slow else []


@pytest.mark.parametrize(
    "case",
    [pytest.param(c, id=c.name, marks=_marks(c.capture in _SLOW_CAPTURES)) for c in LOCATE_CASES],
)
def test_locate_matches_golden(case: LocateCase) -> None:
    diffs = compare_poses(pose_rows(locate(case)), read_poses(pose_path(case)))
    assert not diffs, "\n".join(diffs[:20])


@pytest.mark.parametrize(
    "method",
    [pytest.param(m, marks=_marks(m == "paper")) for m in CALIBRATION_METHODS],
)
def test_calibration_matches_golden(method: str) -> None:
    assert method in ("joint", "paper")
    old = json.loads(calibration_path(method).read_text())
    diffs = compare_documents(calibration_document(method), old)  # type: ignore[arg-type]
    assert not diffs, "\n".join(diffs[:20])


def test_golden_locate_is_what_the_command_writes(tmp_path: Path) -> None:
    """``_golden.locate`` runs what ``lidar-ips locate`` runs: the command's CSV is the
    golden path's records formatted (the case with a calibration, so its loading counts)."""
    case = next(c for c in LOCATE_CASES if c.capture == "walk" and c.calibration == "joint")
    out = tmp_path / "poses.csv"
    assert main([*case.argv(), "-o", str(out)]) == 0
    with out.open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_HEADER
    assert rows[1:] == [format_row(r) for r in locate(case)]


def test_a_difference_is_reported() -> None:
    """The comparison fails on a shift just beyond the tolerance, a changed quality and a
    missing pose, and on a changed number in a document."""
    old = read_poses(pose_path(LOCATE_CASES[0]))
    fixed = next(i for i, r in enumerate(old) if r["x_mm"])
    moved = [dict(r) for r in old]
    moved[fixed]["x_mm"] = repr(float(old[fixed]["x_mm"]) + 0.011)
    moved[fixed]["heading_deg"] = repr(float(old[fixed]["heading_deg"]) - 0.0011)
    moved[fixed]["quality"] = "coasting"
    diffs = compare_poses(moved, old)
    assert [d.split(":")[1].split()[0] for d in diffs] == ["quality", "x_mm", "heading_deg"]
    assert compare_poses(old[:-1], old) == [f"{len(old) - 1} poses, golden {len(old)}"]
    nudged = [dict(r) for r in old]
    nudged[fixed]["x_mm"] = repr(float(old[fixed]["x_mm"]) + 0.009)
    assert compare_poses(nudged, old) == []
    doc = json.loads(calibration_path("joint").read_text())
    bad = json.loads(json.dumps(doc))
    bad["references"][0]["facing_deg"] += 0.002
    bad["references"][0]["samples_used"] += 1
    assert len(compare_documents(bad, doc)) == 2
    # The solver's step count at machine precision is rounding's, not the maths'.
    steps = json.loads(json.dumps(doc))
    steps["solver"]["iterations"] += 3
    assert compare_documents(steps, doc) == []
    steps["solver"]["iterations"] = 0
    assert len(compare_documents(steps, doc)) == 1
