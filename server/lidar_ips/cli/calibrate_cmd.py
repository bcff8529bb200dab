"""``lidar-ips calibrate``: the installer's procedure (surveyed points, optional walk)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from lidar_ips.cli.args import (
    EXIT_OK,
    Interrupted,
    add_parser,
    existing_file,
    output_path,
    progress,
)
from lidar_ips.core.calibration import Calibration, PointCapture, WalkCapture, calibrate
from lidar_ips.core.site import Site
from lidar_ips.core.x2 import PacketBatch
from lidar_ips.errors import CalibrationError, UsageError
from lidar_ips.ingest.replay import Replay
from lidar_ips.outputs import OutputSet, check_outputs
from lidar_ips.procedures import point_capture, points_calibration, walk_capture
from lidar_ips.site_document import load_site


class _PointAction(argparse.Action):
    """``--point ID FILE`` (repeatable): FILE must be a readable capture, checked at parse
    time like every other input."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        assert isinstance(values, list) and len(values) == 2
        point_id, path = values
        if not point_id:
            raise argparse.ArgumentError(self, "expected a calibration point id, got ''")
        try:
            existing_file()(path)
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentError(self, str(exc)) from None
        items = list(getattr(namespace, self.dest) or [])
        items.append((point_id, path))
        setattr(namespace, self.dest, items)


def register(sub: Any) -> None:
    p = add_parser(
        sub,
        "calibrate",
        help="calibrate the reference points from captures on surveyed points (and a walk)",
        description=(
            "Estimate the reference points' true coordinates, range biases and the unit's "
            "range scale from captures taken while the node stood on surveyed calibration "
            "points of the site, plus optional walks with no ground truth."
        ),
        epilog=(
            "output: the calibration document (JSON, docs/calibration-document.md), replaced "
            "only when the calibration succeeded; the report goes to standard output. "
            "exit status: 0 written; 2 bad input (nothing written); 130 interrupted (nothing "
            "written). See docs/cli.md."
        ),
    )
    p.add_argument(
        "--site", required=True, type=existing_file(), help="site document (JSON or YAML)"
    )
    p.add_argument(
        "--point",
        nargs=2,
        action=_PointAction,
        metavar=("ID", "FILE"),
        default=[],
        help="a capture (.x2t or raw .bin) taken standing on calibration point ID (repeat; "
        "at least one required; default: none)",
    )
    p.add_argument(
        "--walk",
        action="append",
        default=[],
        type=existing_file(),
        metavar="FILE",
        help="a walk capture with no ground truth (repeat; joint method only; default: none)",
    )
    p.add_argument("--node", help="node id in the site: its heading (default: the only node)")
    p.add_argument(
        "--method",
        choices=("joint", "paper"),
        default="joint",
        help="'joint' (ours) or the paper's EC (offsets per region)",
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        type=output_path,
        metavar="JSON",
        help="calibration document to write (replaced only when complete)",
    )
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
        known = ", ".join(n.id for n in site.nodes) or "none"
        raise UsageError(
            f"--node {node}: no such node in site {site.name!r} (nodes: {known})"
        ) from exc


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

    with progress("calibrate", unit="rev") as bar:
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
    inputs = [("--site", args.site)]
    inputs += [(f"--point {pid}", path) for pid, path in args.point]
    inputs += [("--walk", path) for path in args.walk]
    check_outputs([("-o/--output", args.output)], inputs)
    site = load_site(args.site)
    node = _node_id(site, args.node)
    try:
        points, walks = collect(site, list(args.point), args.walk, node)
        cal = calibrate(site, points, walks if args.method == "joint" else (), method=args.method)
        with OutputSet() as outs:
            outs.write(
                "-o/--output",
                args.output,
                json.dumps(cal.to_document(), indent=2, allow_nan=False) + "\n",
            )
            outs.commit()
    except KeyboardInterrupt:
        raise Interrupted(f"calibration not finished; {args.output} left as it was") from None
    print(report(cal))
    print(f"\nwrote {args.output}")
    return EXIT_OK
