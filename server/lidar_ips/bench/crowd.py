"""The accuracy benchmark's ``crowd`` case family: people walking through the beams.

What it does (``lidar-ips bench accuracy --crowd`` or ``python benchmarks/accuracy.py
--crowd``): per simulated installation of each three-reference room (the paper's room and
the workshop, :mod:`lidar_ips.sim.scenes.workshop`; calibrated as the accuracy benchmark
calibrates: four marks and a walk), a node walks two laps of the loop N, L, G, H at 1.2 m/s
while 1, 2 or 5 passers-by (:mod:`lidar_ips.sim.crowd`: 400 mm wide, 1-1.5
m/s, random legs across the room) hide one reference or another. The engine (ours, EC and
RPUM) runs in real time from the node's rough initial pose; every revolution is scored:

* **in view**: how many references the beams could reach this revolution. A reference is
  in view when at least two of its returns reached it, or when it returned at all and no
  body hid any of its beams (a 160 mm plate at 4.5 m is two or three beams);
* **availability**: the share of the revolutions with two or more references in view that
  published a fix (issue 19's target: at least 95 %), beside the share that had two or
  more in view;
* the error of those fixes (mean, p95, worst; targets 20 and 50 mm), the worst outside
  re-initialisation (issue 3's bound: 100 mm) and the 95 % ellipse's coverage (90-98 %);
* **recovery**: after a revolution with no reference in view, the time from the first
  revolution with three in view again to the next ``ok`` fix (target 0.4 s).

The first second (the acquisition from the initial pose) is not scored.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lidar_ips.bench.accuracy import calibrate_installation, run_engine
from lidar_ips.core.engine import EngineConfig
from lidar_ips.core.metrics import ellipse_coverage, errors_mm
from lidar_ips.core.poses import PoseRecord
from lidar_ips.sim.crowd import Crowd
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render

F64 = npt.NDArray[np.float64]

ROOMS = ("paper-room", "workshop")
CROWD_SIZES = (1, 2, 5)
LOOP = "loop:N,L,G,H;speed=1200;dwell=0;accel=1500"
SECONDS = 15.0
"""Two laps of the loop (5.95 m a lap at 1.2 m/s in the paper's room, 10.4 m in the
workshop: one lap and a half there) and the start."""
SCORED_FROM_S = 1.0
TARGETS = {"availability": 0.95, "mean": 20.0, "p95": 50.0, "worst": 100.0, "recovery": 0.4}


@dataclass
class CrowdScore:
    """One crowd size's revolutions, pooled over installations."""

    revolutions: int = 0
    two_in_view: int = 0
    fixed_two_in_view: int = 0
    errors: list[float] = field(default_factory=list)
    worst_tracking: float = 0.0
    inside95: list[float] = field(default_factory=list)
    recoveries: list[float] = field(default_factory=list)
    losses: int = 0
    """Total losses (a revolution with no reference in view) followed by three in view."""


def refs_in_view(scene: Scene, capture: Capture, records: Sequence[PoseRecord]) -> list[int]:
    """Per record, how many references were in view during its revolution (the module
    docstring's rule), from the capture's truth (samples after the previous record)."""
    truth = capture.truth
    n_refs = len(scene.references)
    ref_surface = [scene.geometry.surface_index(r.id) for r in scene.references]
    order = np.argsort(truth.t_s, kind="stable")
    t = truth.t_s[order]
    surface = truth.surface[order]
    hidden = truth.hidden_surface[order]
    reached = truth.range_mm[order] > 0
    out = []
    t_prev = -np.inf
    for rec in records:
        lo, hi = np.searchsorted(t, [t_prev, rec.t_s], side="right")
        t_prev = rec.t_s
        s, h, ok = surface[lo:hi], hidden[lo:hi], reached[lo:hi]
        seen = 0
        for k in range(n_refs):
            returns = int(np.count_nonzero((s == ref_surface[k]) & ok))
            blocked = bool(np.any(h == ref_surface[k]))
            seen += returns >= 2 or (returns >= 1 and not blocked)
        out.append(seen)
    return out


def score_run(
    score: CrowdScore, scene: Scene, capture: Capture, records: Sequence[PoseRecord]
) -> None:
    """Add one run's revolutions to ``score`` (see the module docstring)."""
    in_view = refs_in_view(scene, capture, records)
    t = np.array([r.t_s for r in records])
    x, y, _ = capture.truth_at(t)
    lost = False
    back_at: float | None = None
    for rec, seen, tx, ty in zip(records, in_view, x, y, strict=True):
        if rec.t_s < SCORED_FROM_S:
            continue
        score.revolutions += 1
        if seen == 0:
            lost, back_at = True, None
        elif lost and seen >= 3 and back_at is None:
            back_at = rec.t_s
        if lost and back_at is not None and rec.quality == "ok":
            score.recoveries.append(rec.t_s - back_at)
            score.losses += 1
            lost, back_at = False, None
        if seen < 2:
            continue
        score.two_in_view += 1
        if not rec.has_fix:
            continue
        score.fixed_two_in_view += 1
        est = np.array([[rec.x_mm, rec.y_mm]])
        true = np.array([[tx, ty]])
        err = float(errors_mm(est, true)[0])
        score.errors.append(err)
        score.inside95.append(ellipse_coverage(est, true, rec.cov[None, :, :]))
        if rec.quality != "reinit":
            score.worst_tracking = max(score.worst_tracking, err)


def run_crowd(
    installations: int = 3,
    *,
    seed0: int = 0,
    rooms: Sequence[str] = ROOMS,
    sizes: Sequence[int] = CROWD_SIZES,
    crowds_per_installation: int = 2,
    progress: Callable[[str], None] | None = None,
) -> dict[tuple[str, int], CrowdScore]:
    """The crowd family on ``installations`` calibrated installations of each room,
    ``crowds_per_installation`` crowds of each size (their own seeds) per installation."""
    scores = {(room, n): CrowdScore() for room in rooms for n in sizes}
    for room, inst in ((room, inst) for room in rooms for inst in range(installations)):
        seed = seed0 + inst
        scene = build_scene(room, seed=seed)
        site = scene.site
        node = site.nodes[0]
        heading = node.heading_deg if node.heading_deg is not None else 90.0
        cal = calibrate_installation(scene, heading, seed, paper_seconds=0.0, needed={"joint"})
        traj = parse_path(LOOP, site, node_id=node.id)
        start_x, start_y, _ = traj.pose_at(0.0)
        rng = np.random.default_rng(seed0 + 777 + inst)
        box = _box(scene)
        for n in sizes:
            for c in range(crowds_per_installation):
                crowd = Crowd.random(box, n, SECONDS, seed=seed * 1000 + 10 * n + c)
                cap = render(scene, node.id, traj, SECONDS, seed=seed * 100 + 50 + c, crowd=crowd)
                start = (start_x + rng.normal(0, 50), start_y + rng.normal(0, 50))
                recs, _ = run_engine(
                    site, calibration=cal["joint"], config=EngineConfig(), capture=cap,
                    start_xy=start, heading=heading, clock=[0.0, 0.0],
                )  # fmt: skip
                score_run(scores[room, n], scene, cap, recs)
        if progress is not None:
            progress(f"{room} installation {seed}")
    return scores


def _box(scene: Scene) -> tuple[float, float, float, float]:
    outline = scene.site.outline_array()
    if outline is None:
        raise ValueError(f"scene {scene.name!r} has no outline for people to walk in")
    return (
        float(outline[:, 0].min()),
        float(outline[:, 0].max()),
        float(outline[:, 1].min()),
        float(outline[:, 1].max()),
    )


def report_markdown(scores: dict[tuple[str, int], CrowdScore], installations: int) -> str:
    """The crowd table: one row per room and crowd size, targets in the header."""
    lines = [
        f"### Crowd: people walking through the beams ({installations} installations of each "
        f"room, ours EC+RPUM)",
        "",
        "| room | passers-by | revolutions | >= 2 refs in view | availability (target >= 95 %) "
        "| mean mm (<= 20) | p95 mm (<= 50) | worst mm | worst tracking mm (<= 100) "
        "| 95 % ellipse coverage | recovery s (<= 0.4), losses |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (room, n), s in scores.items():
        e = np.array(s.errors)
        share = s.two_in_view / s.revolutions if s.revolutions else float("nan")
        avail = s.fixed_two_in_view / s.two_in_view if s.two_in_view else float("nan")
        mean = float(np.mean(e)) if e.size else float("nan")
        p95 = float(np.percentile(e, 95)) if e.size else float("nan")
        worst = float(np.max(e)) if e.size else float("nan")
        cover = float(np.mean(s.inside95)) if s.inside95 else float("nan")
        rec = (
            f"{max(s.recoveries):.2f} (mean {np.mean(s.recoveries):.2f}), {s.losses}"
            if s.recoveries
            else "no total loss"
        )
        lines.append(
            f"| {room} | {n} | {s.revolutions} | {100 * share:.1f} % | {100 * avail:.1f} % "
            f"| {mean:.1f} | {p95:.1f} | {worst:.1f} | {s.worst_tracking:.1f} "
            f"| {100 * cover:.1f} % | {rec} |"
        )
    return "\n".join(lines)
