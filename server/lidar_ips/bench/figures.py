"""Figures for the documentation (``python -m lidar_ips.bench.figures docs/img``).

``scan-m.png``: one decoded revolution of a simulated node standing at the paper's point M,
drawn in the room frame with the pose the engine found, the outline and the references.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.x2 import (
    PacketBatch,
    RevolutionAssembler,
    StreamDecoder,
    x2_to_room_bearing_deg,
)
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import render


def scan_figure(out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scene = build_scene("paper-room", seed=1)
    site = scene.site
    cap = render(scene, "cart-1", parse_path("static:M", site, node_id="cart-1"), 4.0, seed=3)
    dec = StreamDecoder()
    batch = PacketBatch.concat([dec.feed_many([(p, t) for t, p in cap.records]), dec.finish()])
    engine = PositioningEngine(site, "cart-1", config=EngineConfig(use_ec=False))
    poses = [r for r in engine.feed(batch) if r.has_fix]
    revs = RevolutionAssembler().push(batch)
    rev = revs[-1]
    pose = poses[-1]
    ok = rev.distance_mm > 0
    b = np.radians(x2_to_room_bearing_deg(rev.angle_deg[ok], pose.heading_deg))
    px = pose.x_mm + rev.distance_mm[ok] * np.cos(b)
    py = pose.y_mm + rev.distance_mm[ok] * np.sin(b)
    fig, ax = plt.subplots(figsize=(6.4, 7.6))
    outline = site.outline_array()
    if outline is not None:
        ring = np.vstack([outline, outline[:1]])
        ax.plot(ring[:, 0], ring[:, 1], color="0.6", lw=1.5, label="outline (site document)")
    ax.plot(px, py, ".", ms=2.5, color="tab:blue", label=f"X2 returns, revolution {rev.index}")
    for r in site.reference_points:
        ax.plot(r.x, r.y, "^", color="tab:red", ms=9)
        ax.annotate(r.id, (r.x, r.y), textcoords="offset points", xytext=(6, 6), color="tab:red")
    for ref_id in pose.refs_used:
        ref = site.reference(ref_id)
        ax.plot([pose.x_mm, ref.x], [pose.y_mm, ref.y], color="tab:red", lw=0.6, alpha=0.6)
    ax.plot(pose.x_mm, pose.y_mm, "o", color="k", ms=6, label="engine pose")
    for p in site.calibration_points:
        ax.plot(p.x, p.y, "+", color="tab:green", ms=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(
        f"node at M: ({pose.x_mm:.0f}, {pose.y_mm:.0f}) mm, heading {pose.heading_deg:.1f} deg, "
        f"sigma {pose.sigma_mm:.1f} mm",
        fontsize=9,
    )
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scan-m.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


if __name__ == "__main__":
    print(scan_figure(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/img")))
