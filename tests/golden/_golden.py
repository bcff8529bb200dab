"""Golden outputs of the engine: record them, and compare the current code against them.

The files under ``tests/golden/`` (``README.md`` there says what each is) hold, for a few
short simulated captures of the paper room, the poses ``lidar-ips locate`` computes
(ours and ``--method paper``, with and without a calibration, and ours ``--smooth``) and
the calibration documents ``lidar-ips calibrate`` writes (joint and paper). They were
recorded with the engine of 0.4.2, before its hot paths moved into compiled kernels
(issue 18); the rewrite must reproduce them within :data:`POSE_TOLERANCE`, or each
difference is explained.

The captures themselves are stored too (``captures/``), so the goldens depend on the
decoder, the engine and the calibration only, not on the simulator that rendered them.

    python tests/golden/_golden.py check    # compare (what the test does); exit 1 on a diff
    python tests/golden/_golden.py record   # re-record the outputs from the stored captures
    python tests/golden/_golden.py record --captures   # re-render the captures too (seeded)

``scripts/golden`` runs the same from the project's venv.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from lidar_ips.calibration_document import calibration_for_site, load_calibration
from lidar_ips.core.calibration import calibrate
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.poses import PoseRecord
from lidar_ips.ingest.replay import Replay
from lidar_ips.site_document import load_site

HERE = Path(__file__).resolve().parent
CAPTURES = HERE / "captures"
POSES = HERE / "poses"
SITE = CAPTURES / "site.json"

SEED = 4
"""Installation and capture seed of every rendered capture (``lidar-ips sim --seed``)."""

CAPTURE_PATHS: dict[str, tuple[str, float]] = {
    # name: (`lidar-ips sim --path`, seconds)
    "static": ("static:J", 4.0),
    # walk at 1.4 m/s with the gait, stop, walk back: tracking, re-acquiring, stopping
    "walk": ("line:1300,3720,3840,3720,1300,3720;wait=1;accel=1500;gait", 6.0),
    # rotate on the spot at 45 deg/s: the turning state
    "turn": ("turn:J", 4.0),
    # calibration points, standing
    "N": ("static:N", 2.0),
    "L": ("static:L", 2.0),
    "G": ("static:G", 2.0),
    "H": ("static:H", 2.0),
}
CALIBRATION_POINTS = ("N", "L", "G", "H")
CALIBRATION_WALK = "walk"

POSE_COLUMNS = (
    "t_s",
    "x_mm",
    "y_mm",
    "heading_deg",
    "sigma_mm",
    "cov_xx_mm2",
    "cov_xy_mm2",
    "cov_yy_mm2",
    "residual_rms_mm",
    "vx_mm_s",
    "vy_mm_s",
    "refs_used",
    "quality",
    "revolution",
    "smoothed",
)
EXACT_COLUMNS = ("refs_used", "quality", "revolution", "smoothed")

POSE_TOLERANCE: dict[str, tuple[float, float]] = {
    # column: (absolute, relative) tolerance; a value passes when
    # |new - golden| <= absolute + relative * |golden|
    "t_s": (1e-9, 0.0),
    "x_mm": (0.01, 0.0),
    "y_mm": (0.01, 0.0),
    "heading_deg": (0.001, 0.0),
    "sigma_mm": (0.01, 0.0),
    # mm^2: 0.01 mm on a sigma of s mm is ~0.02 s mm^2 on its variance
    "cov_xx_mm2": (0.01, 1e-4),
    "cov_xy_mm2": (0.01, 1e-4),
    "cov_yy_mm2": (0.01, 1e-4),
    "residual_rms_mm": (0.01, 0.0),
    "vx_mm_s": (0.01, 0.0),
    "vy_mm_s": (0.01, 0.0),
}


@dataclass(frozen=True)
class LocateCase:
    """One ``lidar-ips locate`` run: ``capture`` with ``method``, ``calibration`` (a golden
    calibration document, ``joint`` or ``paper``; None: ``--no-ec``) and ``--smooth``."""

    capture: str
    method: Literal["ours", "paper"]
    calibration: str | None
    smooth: bool = False

    @property
    def name(self) -> str:
        cal = f"-{self.calibration}-cal" if self.calibration else "-raw"
        return f"{self.capture}-{self.method}{cal}{'-smooth' if self.smooth else ''}"

    def argv(self, root: Path = HERE) -> list[str]:
        """The equivalent command line, paths under ``root`` (the golden folder)."""
        args = ["locate", "--site", str(SITE), str(CAPTURES / f"{self.capture}.x2t")]
        args += ["--method", self.method]
        if self.calibration:
            args += ["--calibration", str(calibration_path(self.calibration))]
        else:
            args += ["--no-ec"]
        args += ["--smooth"] if self.smooth else []
        return [a.replace(str(HERE), str(root)) for a in args]


_METHODS: tuple[tuple[Literal["ours", "paper"], str | None], ...] = (
    ("ours", None),
    ("ours", "joint"),
    ("paper", None),
    ("paper", "paper"),
)
LOCATE_CASES: tuple[LocateCase, ...] = (
    *(
        LocateCase(capture, method, cal)
        for capture in ("static", "walk", "turn")
        for method, cal in _METHODS
    ),
    LocateCase("walk", "ours", "joint", smooth=True),
)
CALIBRATION_METHODS: tuple[Literal["joint", "paper"], ...] = ("joint", "paper")


def calibration_path(method: str) -> Path:
    return HERE / f"calibration-{method}.json"


def pose_path(case: LocateCase) -> Path:
    return POSES / f"{case.name}.csv"


# --------------------------------------------------------------------------- running


def locate(case: LocateCase) -> list[PoseRecord]:
    """The poses ``lidar-ips locate`` writes for ``case`` (``cli/locate_cmd.run``'s engine,
    fed the same batches), at full precision."""
    from lidar_ips.cli.locate_cmd import _records

    site = load_site(SITE)
    cal = None
    if case.calibration is not None:
        cal, _ = calibration_for_site(load_calibration(calibration_path(case.calibration)), site)
    config = EngineConfig(method=case.method, use_ec=cal is not None, use_rpum=True)
    engine = PositioningEngine(site, site.nodes[0].id, cal, config)
    records = list(_records(engine, Replay(CAPTURES / f"{case.capture}.x2t")))
    return engine.smooth(records) if case.smooth else records


def calibration_document(method: Literal["joint", "paper"]) -> dict[str, Any]:
    """The document ``lidar-ips calibrate --method METHOD`` writes for the golden points
    (and, for ``joint``, the walk), as parsed JSON."""
    from lidar_ips.cli.calibrate_cmd import collect

    site = load_site(SITE)
    points = [(p, str(CAPTURES / f"{p}.x2t")) for p in CALIBRATION_POINTS]
    walks = [str(CAPTURES / f"{CALIBRATION_WALK}.x2t")] if method == "joint" else []
    stderr = sys.stderr
    sys.stderr = io.StringIO()  # collect's progress bar and damage warnings
    try:
        point_caps, walk_caps = collect(site, points, walks, site.nodes[0].id)
    finally:
        sys.stderr = stderr
    cal = calibrate(site, point_caps, walk_caps, method=method)
    # The same text calibrate_cmd writes, read back: what a golden file compares with.
    # Capture paths relative to this folder, so the goldens hold wherever the clone is.
    text = json.dumps(cal.to_document(), allow_nan=False)
    text = text.replace(json.dumps(str(CAPTURES))[1:-1], "captures")
    parsed: dict[str, Any] = json.loads(text)
    return parsed


# --------------------------------------------------------------------------- files


def _num(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ""


def pose_rows(records: Sequence[PoseRecord]) -> list[dict[str, str]]:
    """Each record as a golden CSV row (:data:`POSE_COLUMNS`, floats at full precision)."""
    rows = []
    for r in records:
        v = r.velocity.velocity_mm_s if r.velocity is not None else (math.nan, math.nan)
        values = (
            r.t_s, r.x_mm, r.y_mm, r.heading_deg, r.sigma_mm,
            r.cov[0, 0], r.cov[0, 1], r.cov[1, 1], r.residual_rms_mm, v[0], v[1],
        )  # fmt: skip
        row = dict(zip(POSE_COLUMNS, (_num(float(x)) for x in values), strict=False))
        row.update(
            refs_used=";".join(r.refs_used),
            quality=r.quality,
            revolution=str(r.revolution),
            smoothed=str(int(r.smoothed)),
        )
        rows.append(row)
    return rows


def write_poses(path: Path, rows: Sequence[dict[str, str]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, POSE_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def read_poses(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


# --------------------------------------------------------------------------- comparing


def _close(new: float, old: float, tol: tuple[float, float]) -> bool:
    if math.isnan(old) or math.isnan(new):
        return math.isnan(old) and math.isnan(new)
    return abs(new - old) <= tol[0] + tol[1] * abs(old)


def _float(text: str) -> float:
    return float(text) if text else math.nan


def compare_poses(new: Sequence[dict[str, str]], old: Sequence[dict[str, str]]) -> list[str]:
    """The differences beyond :data:`POSE_TOLERANCE` (counts, exact columns: equal)."""
    diffs = []
    if len(new) != len(old):
        diffs.append(f"{len(new)} poses, golden {len(old)}")
    for i, (a, b) in enumerate(zip(new, old, strict=False)):
        for col in EXACT_COLUMNS:
            if a[col] != b[col]:
                diffs.append(f"pose {i} (t {b['t_s']} s): {col} {a[col]!r}, golden {b[col]!r}")
        for col, tol in POSE_TOLERANCE.items():
            x, y = _float(a[col]), _float(b[col])
            if not _close(x, y, tol):
                diffs.append(f"pose {i} (t {b['t_s']} s): {col} {x!r}, golden {y!r}")
    return diffs


def _document_tolerance(key: str) -> tuple[float, float]:
    """Tolerance of a calibration document's number by its key: deg 0.001, the range scale
    (dimensionless) 1e-7 (0.001 mm in 10 m), seconds 1e-6, everything else (mm, mm^2, the
    solver's cost) 0.01 absolute plus 1e-6 relative."""
    if key.endswith("_deg"):
        return (0.001, 0.0)
    if key.startswith("scale"):
        return (1e-7, 0.0)
    if key.endswith("_s"):
        return (1e-6, 0.0)
    return (0.01, 1e-6)


ROUNDING_COUNTS = frozenset({".solver.iterations"})
"""Integers of a calibration document that rounding decides, compared as positive integers
only: the Levenberg-Marquardt solver stops when a step lowers the cost by no more than
1e-15 of it, so how many steps it takes at machine precision (costs equal to 1e-13) turns on
the last bits of the sums. Measured when the wall fit became a kernel (issue 18): its sums
in another order moved the first cost by 1e-12 and the joint solve took 7 steps, not 10,
every number of the document within its tolerance."""


def compare_documents(new: Any, old: Any, where: str = "", key: str = "") -> list[str]:
    """The differences beyond :func:`_document_tolerance` between two parsed JSON documents
    (structure, strings, ints and booleans: equal, except :data:`ROUNDING_COUNTS`)."""
    at = where or "document"
    if where in ROUNDING_COUNTS and type(new) is int and type(old) is int:
        return [] if new > 0 else [f"{at}: {new!r}, golden {old!r}"]
    if isinstance(old, dict):
        if not isinstance(new, dict) or set(new) != set(old):
            got = sorted(new) if isinstance(new, dict) else type(new).__name__
            return [f"{at}: keys {got}, golden {sorted(old)}"]
        return [d for k in old for d in compare_documents(new[k], old[k], f"{where}.{k}", k)]
    if isinstance(old, list):
        if not isinstance(new, list) or len(new) != len(old):
            n = len(new) if isinstance(new, list) else type(new).__name__
            return [f"{at}: length {n}, golden {len(old)}"]
        return [
            d
            for i, (a, b) in enumerate(zip(new, old, strict=True))
            for d in compare_documents(a, b, f"{where}[{i}]", key)
        ]
    if isinstance(old, float) and isinstance(new, int | float) and not isinstance(new, bool):
        if _close(float(new), old, _document_tolerance(key)):
            return []
    elif type(new) is type(old) and new == old:
        return []
    return [f"{at}: {new!r}, golden {old!r}"]


# --------------------------------------------------------------------------- commands


def render_captures() -> None:
    """Render every capture of :data:`CAPTURE_PATHS` with ``lidar-ips sim`` (seeded), and
    the surveyed site document with the first."""
    from lidar_ips.cli import main

    CAPTURES.mkdir(parents=True, exist_ok=True)
    for i, (name, (path, seconds)) in enumerate(CAPTURE_PATHS.items()):
        args = ["sim", "--scene", "paper-room", "--node", "cart-1", "--path", path]
        args += ["--seconds", str(seconds), "--seed", str(SEED)]
        args += ["-o", str(CAPTURES / f"{name}.x2t")]
        args += ["--site-out", str(SITE)] if i == 0 else []
        if main(args) != 0:
            raise SystemExit(f"golden: lidar-ips {' '.join(args)} failed")


def record() -> None:
    """Re-record every golden output from the stored captures with the current code."""
    for method in CALIBRATION_METHODS:
        doc = calibration_document(method)
        calibration_path(method).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"golden: wrote {calibration_path(method).relative_to(HERE)}")
    for case in LOCATE_CASES:
        rows = pose_rows(locate(case))
        write_poses(pose_path(case), rows)
        print(f"golden: wrote {pose_path(case).relative_to(HERE)} ({len(rows)} poses)")


def check_all() -> Iterator[tuple[str, list[str]]]:
    """(name, differences) of every golden output."""
    for method in CALIBRATION_METHODS:
        old = json.loads(calibration_path(method).read_text())
        yield f"calibration-{method}", compare_documents(calibration_document(method), old)
    for case in LOCATE_CASES:
        yield case.name, compare_poses(pose_rows(locate(case)), read_poses(pose_path(case)))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="re-record the golden outputs with the current code")
    rec.add_argument("--captures", action="store_true", help="re-render the captures first")
    sub.add_parser("check", help="compare the current code's outputs with the goldens")
    args = parser.parse_args(argv)
    if args.command == "record":
        if args.captures:
            render_captures()
        record()
        return 0
    failed = 0
    for name, diffs in check_all():
        print(f"golden: {name}: {'ok' if not diffs else f'{len(diffs)} differences'}")
        for d in diffs[:20]:
            print(f"  {d}")
        failed += bool(diffs)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
