"""Cost of a site's size: validation of its document, and the engine over a 10 s capture.

    .venv/bin/python benchmarks/site_scale.py            # every case, one process each
    .venv/bin/python benchmarks/site_scale.py --quick    # skips the largest cases

Each case runs in a fresh child process, so its peak resident memory (``ru_maxrss``, which
includes the ~100 MB of Python, numpy and pydantic themselves) is its own. Times are
wall-clock seconds on this machine (busy machines inflate them).

* ``validate N``: :func:`lidar_ips.site_document.loads_site` of the paper room's document with
  an elliptical outline of N vertices around it (text prepared untimed). Beyond
  ``MAX_OUTLINE_VERTICES`` the document is refused: the time is then the time to refuse it.
* ``locate outline N``: the positioning engine over a 10 s capture of a node walking in the
  paper room (rendered by the simulator, untimed) with the site's outline given as the room's
  rectangle with its walls cut into N vertices in all (the same walls, so the same poses).
  The Site is built directly, so outlines beyond the document limit can be measured too.
* ``locate refs N``: the same walk in the paper room with N poles (radius 40 mm) standing
  along its walls, 150 mm out, instead of the three plates (3: A, B, C as poles).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np

from lidar_ips.core.calibration import Calibration
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.site import ReferencePoint, Site
from lidar_ips.core.x2 import PacketBatch, StreamDecoder
from lidar_ips.errors import SiteError
from lidar_ips.sim.scene import make_scene
from lidar_ips.sim.scenes.paper_room import ROOM_LENGTH_MM, ROOM_WIDTH_MM, paper_room_site
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render
from lidar_ips.site_document import loads_site, site_to_document

WALK = "line:1300,3720,3840,3720,1300,3720;wait=1;accel=1500"
CASES: tuple[tuple[str, int], ...] = (
    ("validate", 4),
    ("validate", 200),
    ("validate", 1000),
    ("validate", 5000),
    ("validate", 20000),
    ("outline", 4),
    ("outline", 200),
    ("outline", 1000),
    ("outline", 5000),
    ("refs", 3),
    ("refs", 100),
)
QUICK_SKIP = {("validate", 20000), ("outline", 5000)}


def ellipse_document(n: int) -> str:
    """The paper room's document with an n-vertex ellipse around the room as its outline."""
    doc = site_to_document(paper_room_site())
    cx, cy = ROOM_WIDTH_MM / 2, ROOM_LENGTH_MM / 2
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    # The ellipse through the room's corners (semi-axes sqrt(2) times the half sides), grown
    # by 1 / cos(pi / n) so the polygon's edges, not only its vertices, clear the corners.
    k = math.sqrt(2) / math.cos(math.pi / n)
    doc["outline"] = [
        [round(cx + k * cx * math.cos(t), 3), round(cy + k * cy * math.sin(t), 3)] for t in a
    ]
    return json.dumps(doc)


def cut_rectangle(n: int) -> tuple[tuple[float, float], ...]:
    """The room's rectangle with its four walls cut into n vertices in all (n >= 4)."""
    corners = [
        (0.0, 0.0),
        (ROOM_WIDTH_MM, 0.0),
        (ROOM_WIDTH_MM, ROOM_LENGTH_MM),
        (0.0, ROOM_LENGTH_MM),
    ]
    per = [n // 4 + (1 if k < n % 4 else 0) for k in range(4)]
    out: list[tuple[float, float]] = []
    for k in range(4):
        (x0, y0), (x1, y1) = corners[k], corners[(k + 1) % 4]
        for j in range(per[k]):
            f = j / per[k]
            out.append((x0 + f * (x1 - x0), y0 + f * (y1 - y0)))
    return tuple(out)


def pole_site(n: int) -> Site:
    """The paper room with n poles along its walls (150 mm out) instead of the plates."""
    base = paper_room_site()
    if n == 3:
        refs = tuple(
            ReferencePoint(id=r.id, x=r.x, y=r.y, kind="pole", radius_mm=40.0)
            for r in base.reference_points
        )
        return replace(base, reference_points=refs)
    perim = 2 * (ROOM_WIDTH_MM + ROOM_LENGTH_MM)
    inset = 150.0
    pts: list[ReferencePoint] = []
    for k in range(n):
        s = (k + 0.5) * perim / n
        if s < ROOM_WIDTH_MM:
            x, y = s, inset
        elif s < ROOM_WIDTH_MM + ROOM_LENGTH_MM:
            x, y = ROOM_WIDTH_MM - inset, s - ROOM_WIDTH_MM
        elif s < 2 * ROOM_WIDTH_MM + ROOM_LENGTH_MM:
            x, y = 2 * ROOM_WIDTH_MM + ROOM_LENGTH_MM - s, ROOM_LENGTH_MM - inset
        else:
            x, y = inset, perim - s
        x = min(max(x, inset), ROOM_WIDTH_MM - inset)
        y = min(max(y, inset), ROOM_LENGTH_MM - inset)
        pts.append(ReferencePoint(id=f"P{k}", x=x, y=y, kind="pole", radius_mm=40.0))
    return replace(base, reference_points=tuple(pts))


def run_case(kind: str, n: int) -> dict[str, float]:
    """One case in this process: seconds, fixes, and the error of the fixes (mm, median)."""
    if kind == "validate":
        text = ellipse_document(n)
        t0 = time.perf_counter()
        try:
            loads_site(text, "json")
        except SiteError:
            return {"seconds": time.perf_counter() - t0, "refused": 1.0}
        return {"seconds": time.perf_counter() - t0}
    base = paper_room_site()
    if kind == "outline":
        scene = make_scene(base, seed=0, rough_refs=("C",))
        site = replace(base, outline=cut_rectangle(n))
    else:
        site = pole_site(n)
        scene = make_scene(site, seed=0)
    traj = parse_path(WALK, base, node_id="cart-1")
    cap = render(scene, "cart-1", traj, 10.0, seed=1)
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    engine = PositioningEngine(
        site, "cart-1", Calibration.uncalibrated(site), EngineConfig(use_ec=False, use_rpum=False)
    )
    t0 = time.perf_counter()
    recs = engine.feed(batch) + engine.finish()
    dt = time.perf_counter() - t0
    fixed = [r for r in recs if r.has_fix]
    err = [
        math.hypot(r.x_mm - tx, r.y_mm - ty)
        for r in fixed
        for tx, ty, _ in [cap.trajectory.pose_at(r.t_s)]
    ]
    return {
        "seconds": dt,
        "poses": float(len(recs)),
        "fixes": float(len(fixed)),
        "median_error_mm": float(np.median(err)) if err else math.nan,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the largest cases")
    ap.add_argument("--case", nargs=2, metavar=("KIND", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per case (300)")
    ap.add_argument(
        "--memory-limit-mb", type=float, default=4096.0, help="address space per case (4096)"
    )
    args = ap.parse_args(argv)
    if args.case:
        # A case that would take the machine's memory fails with MemoryError instead.
        limit = int(args.memory_limit_mb * 2**20)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        out = run_case(args.case[0], int(args.case[1]))
        out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(out))
        return 0
    print(f"{'case':<22}{'seconds':>9}{'peak MB':>9}{'fixes':>7}{'poses':>7}{'median err mm':>15}")
    for kind, n in CASES:
        if args.quick and (kind, n) in QUICK_SKIP:
            continue
        label = f"{'validate' if kind == 'validate' else 'locate ' + kind} {n}"
        try:
            proc = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--case",
                    kind,
                    str(n),
                    "--memory-limit-mb",
                    str(args.memory_limit_mb),
                ],
                capture_output=True,
                text=True,
                timeout=args.timeout,
                check=False,
            )
        except subprocess.TimeoutExpired:
            print(f"{label:<22}  timed out after {args.timeout:g} s")
            continue
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
            print(f"{label:<22}  failed (exit {proc.returncode}): {tail[:80]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        fixes = f"{r['fixes']:.0f}" if "fixes" in r else ""
        poses = f"{r['poses']:.0f}" if "poses" in r else ""
        err = f"{r['median_error_mm']:.1f}" if "median_error_mm" in r else ""
        if r.get("refused"):
            err = "refused (limit)"
        print(
            f"{label:<22}{r['seconds']:>9.2f}{r['peak_rss_mb']:>9.0f}{fixes:>7}{poses:>7}{err:>15}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
