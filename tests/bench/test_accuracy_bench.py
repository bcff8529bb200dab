"""A smoke run of the accuracy benchmark's code path (the figures come from the full run)."""

from __future__ import annotations

import math
from pathlib import Path

from lidar_ips.bench.accuracy import METHODS, plot, report_markdown, run


def test_benchmark_runs_end_to_end_and_reports(tmp_path: Path) -> None:
    methods = [m for m in METHODS if m.name in ("paper EC+RPUM", "ours EC")]
    res = run(
        1,
        methods=methods,
        static_seconds=5.0,
        paper_seconds=2.0,
        max_static=1,
        max_walks=1,
    )
    ours = res.score("ours EC", "static in-sample").summary()
    assert ours.n > 10 and math.isfinite(ours.mean)
    assert ours.mean < 20.0  # calibrated, standing still: millimetres, not centimetres
    walk = res.score("ours EC", "dynamic").summary()
    assert walk.n > 3
    # Availability counts every scored revolution, fixed or not.
    sc = res.score("ours EC", "dynamic")
    assert sc.expected >= walk.n and 0.0 < sc.availability <= 1.0
    text = report_markdown(res, methods)
    assert "| test | paper EC+RPUM | ours EC |" in text
    assert "208.71" in text
    assert "revolutions with a fix, walking" in text  # the paper's numbers are printed beside ours
    assert res.crlb_mean_mm > 0
    written = plot(res, tmp_path, methods)
    assert all(p.stat().st_size > 1000 for p in written)


def test_walks_only_scores_exactly_the_walks_of_the_full_run() -> None:
    """The quick harness (``--walks-only``) must not be a different experiment: it skips the
    static tests but draws the same numbers, so its walks are the full run's, error for
    error; and the walks over 100 mm are counted."""
    methods = [m for m in METHODS if m.name == "ours EC"]
    full = run(1, methods=methods, static_seconds=5.0, max_static=2, max_walks=2)
    quick = run(1, methods=methods, max_static=2, max_walks=2, walks_only=True)
    a, b = full.score("ours EC", "dynamic"), quick.score("ours EC", "dynamic")
    assert a.errors and a.errors == b.errors and a.along == b.along
    assert quick.score("ours EC", "static held-out").errors == []
    assert b.tests == 2 and b.tests_over_100 == 0  # both walks hold their fixes within 100 mm
    text = report_markdown(quick, methods)
    assert "| walks with a fix over 100 mm off | 0 of 2 |" in text
    assert "Static tests skipped" in text
