"""``lidar-ips locate``: offline positioning of a capture with the engine the gateway runs."""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TextIO

from lidar_ips import calibration_document
from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PoseRecord, PositioningEngine
from lidar_ips.errors import LidarIpsError
from lidar_ips.ingest.replay import Replay
from lidar_ips.site_document import load_site

CSV_HEADER = ("t_s", "x_mm", "y_mm", "heading_deg", "sigma_mm", "refs_used", "quality")
SMOOTHED_SUFFIX = "+smoothed"
"""Appended to the quality of every row of ``--smooth``: such a pose used data after t_s."""


def register(sub: Any) -> None:
    p = sub.add_parser(
        "locate",
        help="position a capture offline (same causal engine as the gateway)",
        description=(
            "Replay a capture through the positioning engine. Each row is the estimate at "
            "t_s (capture clock) from data acquired up to t_s; at least one row per revolution."
        ),
    )
    p.add_argument("capture", help=".x2t timed capture or raw .bin dump")
    p.add_argument("--site", required=True, help="site document (JSON or YAML)")
    p.add_argument("--calibration", help="calibration document from `lidar-ips calibrate`")
    p.add_argument("--node", help="node id in the site (its heading and initial pose)")
    p.add_argument(
        "--method",
        choices=("ours", "paper"),
        default="ours",
        help="'paper' runs the paper's pipeline as published (EC, EMA, linear, RPUM)",
    )
    p.add_argument("--no-ec", action="store_true", help="do not apply the calibration")
    p.add_argument("--no-rpum", action="store_true", help="no reference point updates")
    p.add_argument(
        "--smooth",
        action="store_true",
        help=(
            "offline smoother: each pose also uses the data after it (not causal; every row's "
            "quality then ends in '+smoothed')"
        ),
    )
    p.add_argument("-o", "--output", default="-", help="CSV output path (default stdout)")
    p.set_defaults(func=run)


def load_calibration(path: str) -> Calibration:
    return calibration_document.load_calibration(path)


def format_row(r: PoseRecord) -> list[str]:
    def f(v: float, nd: int) -> str:
        return f"{v:.{nd}f}" if math.isfinite(v) else ""

    return [
        f"{r.t_s:.6f}",
        f(r.x_mm, 2),
        f(r.y_mm, 2),
        f(r.heading_deg, 3),
        f(r.sigma_mm, 2),
        ";".join(r.refs_used),
        f"{r.quality}{SMOOTHED_SUFFIX}" if r.smoothed else r.quality,
    ]


def _records(engine: PositioningEngine, replay: Replay) -> Iterator[PoseRecord]:
    for batch in replay.batches():
        yield from engine.feed(batch)
    yield from engine.finish()


def run(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    calibration = load_calibration(args.calibration) if args.calibration else None
    if calibration is not None:
        # Refuses another site's calibration; warns when the survey moved since.
        calibration, warnings = calibration_document.calibration_for_site(calibration, site)
        for warning in warnings:
            print(f"lidar-ips locate: warning: {args.calibration}: {warning}", file=sys.stderr)
    if (
        args.method == "paper"
        and not args.no_ec
        and (calibration is None or calibration.method != "paper")
    ):
        raise LidarIpsError(
            "--method paper with EC needs a paper calibration "
            "(lidar-ips calibrate --method paper ...), or pass --no-ec"
        )
    if args.smooth and args.method != "ours":
        raise LidarIpsError("--smooth needs --method ours (the paper's pipeline has no track)")
    node = args.node or (site.nodes[0].id if len(site.nodes) == 1 else None)
    config = EngineConfig(method=args.method, use_ec=not args.no_ec, use_rpum=not args.no_rpum)
    engine = PositioningEngine(site, node, calibration if not args.no_ec else None, config)
    replay = Replay(args.capture)
    out: TextIO
    close = False
    if args.output == "-":
        out = sys.stdout
    else:
        out = Path(args.output).open("w", newline="")  # noqa: SIM115 - closed below
        close = True
    n = fixes = 0
    try:
        w = csv.writer(out, lineterminator="\n")
        w.writerow(CSV_HEADER)
        records: Iterable[PoseRecord] = _records(engine, replay)
        if args.smooth:  # causal rows stream as they come; the smoother needs the whole track
            records = engine.smooth(list(records))
        for rec in records:
            w.writerow(format_row(rec))
            n += 1
            fixes += rec.has_fix
    finally:
        if close:
            out.close()
    msg = f"lidar-ips locate: {n} poses ({fixes} with a fix) from {replay.stats.packets} packets"
    if args.smooth:
        msg += "; smoothed offline (each pose also used later data: not causal)"
    if replay.damage:
        msg += f"; capture damaged: {replay.damage}"
    for event in engine.events:
        print(f"lidar-ips locate: {event}", file=sys.stderr)
    print(msg, file=sys.stderr)
    return 0
