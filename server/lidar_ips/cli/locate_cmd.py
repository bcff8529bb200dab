"""``lidar-ips locate``: offline positioning of a capture with the engine the gateway runs."""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Iterable, Iterator
from typing import Any

from lidar_ips import calibration_document
from lidar_ips.cli.args import (
    EXIT_OK,
    Interrupted,
    NothingUsable,
    add_format_option,
    add_parser,
    capture_format,
    existing_file,
    output_path,
    progress,
)
from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.poses import PoseRecord
from lidar_ips.errors import UsageError
from lidar_ips.ingest.replay import Replay
from lidar_ips.outputs import STDIO_PATH, OutputSet, check_outputs
from lidar_ips.site_document import load_site

CSV_HEADER = ("t_s", "x_mm", "y_mm", "heading_deg", "sigma_mm", "refs_used", "quality")
SMOOTHED_SUFFIX = "+smoothed"
"""Appended to the quality of every row of ``--smooth``: such a pose used data after t_s."""

CSV_COLUMNS = """\
output: CSV, one row per pose (at least one per revolution), header
  t_s,x_mm,y_mm,heading_deg,sigma_mm,refs_used,quality
  t_s          s, capture (node) clock, 6 decimals: the pose uses data up to t_s only
  x_mm, y_mm   mm, site (room) frame, 2 decimals; empty while there is no fix
  heading_deg  deg, room bearing of the X2's 0-degree mark, 3 decimals
  sigma_mm     mm, 1-sigma semi-major axis of the position uncertainty, 2 decimals
  refs_used    reference ids fused for this pose, joined by ';'
  quality      ok | degraded | coasting | acquiring | reinit (+smoothed with --smooth)
exit status: 0 poses written; 1 no fix at all (nothing written); 2 bad input or usage;
130 interrupted (nothing written). See docs/cli.md and docs/positioning.md."""


def register(sub: Any) -> None:
    p = add_parser(
        sub,
        "locate",
        help="position a capture offline (same causal engine as the gateway)",
        description=(
            "Replay a capture through the positioning engine. Each row is the estimate at "
            "t_s (capture clock) from data acquired up to t_s; at least one row per revolution."
        ),
        epilog=CSV_COLUMNS,
    )
    p.add_argument(
        "capture",
        type=existing_file(stdin=True),
        help=".x2t timed capture or raw .bin dump; '-' reads standard input (needs --format)",
    )
    add_format_option(p)
    p.add_argument(
        "--site", required=True, type=existing_file(), help="site document (JSON or YAML)"
    )
    p.add_argument(
        "--calibration",
        type=existing_file(),
        help="calibration document from `lidar-ips calibrate` (default: none, raw ranges)",
    )
    p.add_argument(
        "--node", help="node id in the site: its heading and initial pose (default: the only node)"
    )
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
    p.add_argument(
        "-o",
        "--output",
        type=output_path,
        default=STDIO_PATH,
        metavar="CSV",
        help="CSV output, replaced only when complete ('-': standard output)",
    )
    p.set_defaults(func=run)


def load_calibration(path: str) -> Calibration:
    """Read a calibration document; :class:`CalibrationError` naming the file for anything
    that is not a calibration document (``lidar_ips.calibration_document``)."""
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
    check_outputs(
        [("-o/--output", args.output)],
        [("capture", args.capture), ("--site", args.site), ("--calibration", args.calibration)],
    )
    fmt = capture_format(args.capture, args.format)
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
        raise UsageError(
            "--method paper with EC needs a paper calibration "
            "(lidar-ips calibrate --method paper ...), or pass --no-ec"
        )
    if args.smooth and args.method != "ours":
        raise UsageError("--smooth needs --method ours (the paper's pipeline has no track)")
    node = args.node or (site.nodes[0].id if len(site.nodes) == 1 else None)
    if node is not None and node not in {n.id for n in site.nodes}:
        known = ", ".join(n.id for n in site.nodes) or "none"
        raise UsageError(f"--node {node}: no such node in site {site.name!r} (nodes: {known})")
    config = EngineConfig(method=args.method, use_ec=not args.no_ec, use_rpum=not args.no_rpum)
    engine = PositioningEngine(site, node, calibration if not args.no_ec else None, config)
    replay = Replay(args.capture, fmt)
    to_file = args.output != STDIO_PATH
    n = fixes = 0
    with OutputSet() as outs, progress("locate", unit="pose") as bar:
        out = outs.text("-o/--output", args.output)
        try:
            w = csv.writer(out, lineterminator="\n")
            w.writerow(CSV_HEADER)
            records: Iterable[PoseRecord] = bar_through(_records(engine, replay), bar)
            if args.smooth:  # causal rows stream as they come; the smoother needs the track
                records = engine.smooth(list(records))
            for rec in records:
                w.writerow(format_row(rec))
                n += 1
                fixes += rec.has_fix
        except KeyboardInterrupt:
            kept = f"{args.output} left as it was" if to_file else "rows so far on stdout"
            raise Interrupted(
                f"after {engine.revolutions} revolutions ({n} poses, {fixes} with a fix); {kept}"
            ) from None
        for event in engine.events:
            print(f"lidar-ips locate: {event}", file=sys.stderr)
        if replay.damage:
            print(f"lidar-ips locate: warning: capture damaged: {replay.damage}", file=sys.stderr)
        if fixes == 0:
            kept = f"; {args.output} not written" if to_file else ""
            raise NothingUsable(
                f"no fix in {engine.revolutions} revolutions ({replay.stats.packets} packets "
                f"of {replay.stats.bytes_in} bytes){kept}"
            )
        outs.commit()
    msg = f"lidar-ips locate: {n} poses ({fixes} with a fix) from {replay.stats.packets} packets"
    if to_file:
        msg += f", written to {args.output}"
    if args.smooth:
        msg += "; smoothed offline (each pose also used later data: not causal)"
    print(msg, file=sys.stderr)
    return EXIT_OK


def bar_through(records: Iterable[PoseRecord], bar: Any) -> Iterator[PoseRecord]:
    """``records`` unchanged, one tick of ``bar`` per pose."""
    for rec in records:
        bar.update(1)
        yield rec
