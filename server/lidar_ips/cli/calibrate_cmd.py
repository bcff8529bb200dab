"""``lidar-ips calibrate``: the installer's procedure (surveyed points, optional walk)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lidar_ips.core.calibration import Calibration, PointCapture, WalkCapture, calibrate
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import PacketBatch
from lidar_ips.errors import CalibrationError, LidarIpsError
from lidar_ips.ingest.replay import Replay
from lidar_ips.procedures import point_capture, points_calibration, walk_capture
from lidar_ips.site_document import load_site


def register(sub: Any) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the reference points from captures on surveyed points (and a walk)",
        description=(
            "Estimate the reference points' true coordinates, range biases and the unit's "
            "range scale from captures taken while the node stood on surveyed calibration "
            "points of the site, plus optional walks with no ground truth."
        ),
    )
    p.add_argument("--site", required=True, help="site document (JSON or YAML)")
    p.add_argument(
        "--point",
        nargs=2,
        action="append",
        metavar=("ID", "FILE"),
        default=[],
        help="a capture taken standing on calibration point ID (repeat)",
    )
    p.add_argument("--walk", action="append", default=[], metavar="FILE", help="a walk capture")
    p.add_argument("--node", help="node id in the site (its heading)")
    p.add_argument(
        "--method",
        choices=("joint", "paper"),
        default="joint",
        help="'joint' (ours, default) or the paper's EC (offsets per region)",
    )
    p.add_argument("-o", "--output", required=True, help="calibration document (JSON) to write")
    p.set_defaults(func=run)


def _node_id(site: Site, requested: str | None) -> str | None:
    if requested is not None:
        return requested
    return site.nodes[0].id if len(site.nodes) == 1 else None


def _heading(site: Site, node: str | None) -> float | None:
    if node is None:
        return None
    try:
        return site.node(node).heading_deg
    except KeyError as exc:
        raise LidarIpsError(str(exc)) from exc


def collect(
    site: Site,
    points: list[tuple[str, str]],
    walks: list[str],
    node: str | None,
) -> tuple[list[PointCapture], list[WalkCapture]]:
    """Read every capture once (with a progress bar) into calibration data."""
    heading = _heading(site, node)
    initial = None
    if node is not None and site.node(node).initial is not None:
        init = site.node(node).initial
        assert init is not None
        initial = (init.x, init.y)
    by_point: dict[str, list[str]] = {}
    for point_id, path in points:
        by_point.setdefault(point_id, []).append(path)
    replays: list[Replay] = []

    def batches(path: str) -> Iterable[PacketBatch]:
        replay = Replay(path)
        replays.append(replay)
        return replay.batches()

    with tqdm(desc="revolutions", unit="rev", file=sys.stderr, disable=None) as bar:
        point_caps = []
        for point_id, paths in by_point.items():
            bar.set_postfix_str(f"point {point_id}")
            point_caps.append(
                point_capture(
                    site,
                    point_id,
                    [(p, batches(p)) for p in paths],
                    node_id=node,
                    heading_deg=heading,
                    progress=bar.update,
                )
            )
        walk_caps = []
        first = points_calibration(site, point_caps) if walks else None
        for path in walks:
            bar.set_postfix_str(f"walk {Path(path).name}")
            walk_caps.append(
                walk_capture(
                    site,
                    path,
                    batches(path),
                    node_id=node,
                    initial_xy=initial,
                    heading_deg=heading,
                    progress=bar.update,
                    calibration=first,
                )
            )
    for replay in replays:
        if replay.damage:
            print(f"warning: {replay.path}: {replay.damage}", file=sys.stderr)
    return point_caps, walk_caps


def _fmt(v: float | None, nd: int = 1) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def report(cal: Calibration) -> str:
    lines = [f"calibration ({cal.method}) of site {cal.site_name}", "", "references:"]
    lines.append(
        f"  {'id':<6}{'surveyed x,y':>18}{'estimated x,y':>18}{'+-':>8}"
        f"{'bias':>8}{'+-':>6}{'resid rms':>11}{'samples':>9}{'facing':>9}{'+-':>6}"
    )
    for r in cal.references:
        sig = None if r.xy_sigma_mm is None else max(r.xy_sigma_mm)
        # A facing not estimated is the surveyed one, marked "s".
        facing = _fmt(r.facing_deg) + ("" if r.facing_estimated or r.facing_deg is None else "s")
        lines.append(
            f"  {r.ref_id:<6}{r.surveyed_xy[0]:>9.1f},{r.surveyed_xy[1]:<8.1f}"
            f"{r.xy[0]:>9.1f},{r.xy[1]:<8.1f}{_fmt(sig):>8}{r.bias_mm:>8.1f}"
            f"{_fmt(r.bias_sigma_mm):>6}{_fmt(r.residual_rms_mm, 2):>11}{r.samples_used:>9}"
            f"{facing:>9}{_fmt(r.facing_sigma_deg):>6}"
        )
    if cal.scale_sigma is not None:
        lines.append(
            f"  range scale: {cal.scale * 1e6:+.0f} ppm +- {cal.scale_sigma * 1e6:.0f} ppm"
        )
    lines += ["", "calibration points (static fix error of the averaged ranges):"]
    lines.append(f"  {'id':<6}{'revs':>6}{'seconds':>9}{'before mm':>11}{'after mm':>10}")
    for p in cal.points:
        lines.append(
            f"  {p.point_id:<6}{p.n_revolutions:>6}{p.duration_s:>9.1f}"
            f"{_fmt(p.error_before_mm):>11}{_fmt(p.error_after_mm):>10}"
        )
    for w in cal.walks:
        lines.append(
            f"  walk {w.source}: {w.n_epochs_used}/{w.n_epochs} revolutions used, "
            f"{w.duration_s:.1f} s"
        )
    if cal.range_sigma_rms_mm is not None:
        lines.append(
            f"\npredicted-range uncertainty over the area: {cal.range_sigma_rms_mm:.2f} mm RMS"
        )
    for msg in cal.not_determined:
        lines.append(f"not determined by the data: {msg}")
    for msg in cal.warnings:
        lines.append(f"warning: {msg}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if not args.point:
        raise CalibrationError("no --point ID FILE given: calibration needs surveyed points")
    site = load_site(args.site)
    node = _node_id(site, args.node)
    points, walks = collect(site, [tuple(p) for p in args.point], args.walk, node)
    cal = calibrate(site, points, walks if args.method == "joint" else (), method=args.method)
    out = Path(args.output)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(cal.to_document(), indent=2, allow_nan=False) + "\n")
    tmp.replace(out)
    print(report(cal))
    print(f"\nwrote {out}")
    return 0
