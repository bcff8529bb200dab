"""The accuracy benchmark: the paper's scenes on the simulator, every method, many installations.

What it does (``lidar-ips bench accuracy`` or ``python benchmarks/accuracy.py``):

* For each simulated installation (a seed: survey errors N(0, 30) mm, surface biases with the
  rough surface on C, range scale error, motor drift; ``lidar_ips.sim.error_model``):
* calibrate: ours from 4 surveyed points (N, L, G, H; 3 s each) plus a 15 s walk loop at
  1 m/s (27 s of captures); the paper's EC from its 9 points x 200 scans (33 s each);
* static tests at the paper's nine measurement points and at eight held-out points between
  them (cell centres and edge midpoints), 8 s standing each; scored per revolution as it comes
  and after standing 4 s;
* dynamic tests: lateral walks (along x at y = 3050, 3720, 4420) and longitudinal walks
  (along y at x = 1750, 2590, 3390), both directions, 1.4 m/s with the walking gait, scored in
  the cruise phase inside the test area;
* each method with and without EC and RPUM, all scored in real time: the pose the engine
  published at ``t_s`` against the truth at ``t_s``.

Every engine starts from a rough initial pose (truth + N(0, 50) mm, the known heading) as an
operator would give it; initialisation from the scan alone is tested separately.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from lidar_ips.core.calibration import Calibration, calibrate
from lidar_ips.core.engine import EngineConfig, PositioningEngine
from lidar_ips.core.metrics import (
    ErrorSummary,
    along_cross_track,
    ellipse_coverage,
    errors_mm,
    summarise,
)
from lidar_ips.core.poses import PoseRecord
from lidar_ips.core.site import Site
from lidar_ips.core.trilateration import crlb_cov, range_sigma_mm
from lidar_ips.core.x2 import PacketBatch, StreamDecoder
from lidar_ips.procedures import point_capture, points_calibration, walk_capture
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes import build_scene
from lidar_ips.sim.trajectories import parse_path
from lidar_ips.sim.x2_emulator import Capture, render

F64 = npt.NDArray[np.float64]

MEASUREMENT_POINTS = ("D", "G", "H", "I", "J", "K", "L", "M", "N")
HELD_OUT_POINTS: tuple[tuple[float, float], ...] = (
    (2170.0, 3385.0),
    (2990.0, 3395.0),
    (2170.0, 4065.0),
    (2990.0, 4080.0),
    (2170.0, 3050.0),
    (2990.0, 3075.0),
    (2170.0, 4415.0),
    (2990.0, 4425.0),
)
"""Cell centres and edge midpoints of the grid of measurement points (accuracy.md section 5)."""
OURS_POINTS = ("N", "L", "G", "H")
"""The four surveyed marks of our calibration (accuracy.md section 6: corners of the area)."""
TEST_BOX = (1600.0, 3540.0, 2885.0, 4580.0)
"""x0, x1, y0, y1: the measurement area +-150 mm, where walks are scored."""
CRUISE_MM_S = 1250.0
"""Walks are scored while the true speed exceeds this: the cruise phase at 1.4 m/s (the
gait swings it 1302-1498 mm/s), not the 1.5 m/s^2 start and stop ramps."""
LATERAL_Y = (3050.0, 3720.0, 4420.0)
LONGITUDINAL_X = (1750.0, 2590.0, 3390.0)

PAPER = {
    "static": 7.4,
    "dynamic EC": 21.8,
    "dynamic before RPUM": 208.71,
    "dynamic RPUM": 20.34,
    "longitudinal before RPUM": 320.7,
    "longitudinal RPUM": 22.3,
    "lateral before RPUM": 96.7,
    "lateral RPUM": 18.38,
}


@dataclass(frozen=True)
class Method:
    name: str
    config: EngineConfig
    calibration: str  # "none" | "paper" | "joint"


METHODS: tuple[Method, ...] = (
    Method("paper raw", EngineConfig(method="paper", use_ec=False, use_rpum=False), "none"),
    Method("paper EC", EngineConfig(method="paper", use_ec=True, use_rpum=False), "paper"),
    Method("paper EC+RPUM", EngineConfig(method="paper", use_ec=True, use_rpum=True), "paper"),
    Method("ours no EC", EngineConfig(method="ours", use_ec=False, use_rpum=False), "none"),
    Method("ours EC", EngineConfig(method="ours", use_ec=True, use_rpum=False), "joint"),
    Method("ours EC+RPUM", EngineConfig(method="ours", use_ec=True, use_rpum=True), "joint"),
)


@dataclass
class Scored:
    """Errors of one method in one kind of test, pooled over installations."""

    errors: list[float] = field(default_factory=list)
    along: list[float] = field(default_factory=list)
    inside95: list[float] = field(default_factory=list)
    worst: float = 0.0
    expected: int = 0
    """Revolutions that should have carried a fix (scored part of the test), fixed or not."""
    tests: int = 0
    tests_over_100: int = 0
    """Tests (captures) added, and those with a fix more than 100 mm off (issue 3's bound)."""

    def add(
        self,
        err: F64,
        along: F64 | None = None,
        inside: float | None = None,
        expected: int | None = None,
    ) -> None:
        self.expected += err.size if expected is None else expected
        self.errors += [float(e) for e in err]
        if along is not None:
            self.along += [float(a) for a in along if math.isfinite(a)]
        if inside is not None and math.isfinite(inside):
            self.inside95.append(inside)
        self.tests += 1
        if err.size:
            self.worst = max(self.worst, float(np.max(err)))
            self.tests_over_100 += int(float(np.max(err)) > 100.0)

    def summary(self) -> ErrorSummary:
        return summarise(np.array(self.errors))

    @property
    def availability(self) -> float:
        """Share of the scored revolutions that published a fix (a lost track scores no
        error, so the error columns alone flatter a method that loses it)."""
        return len(self.errors) / self.expected if self.expected else math.nan


@dataclass
class Results:
    variant: str
    installations: int
    scores: dict[tuple[str, str], Scored] = field(default_factory=dict)
    crlb_mean_mm: float = math.nan
    calibration_seconds_ours: float = 0.0
    calibration_seconds_paper: float = 0.0
    engine_us_per_rev: dict[str, float] = field(default_factory=dict)
    trajectories: dict[str, tuple[F64, F64]] = field(default_factory=dict)

    def score(self, method: str, test: str) -> Scored:
        return self.scores.setdefault((method, test), Scored())


# --------------------------------------------------------------------------- simulation


def capture_batches(capture: Capture) -> Iterator[PacketBatch]:
    """A rendered capture decoded as a node's stream: its packet batches (body and tail)."""
    dec = StreamDecoder()
    batch = dec.feed_many([(payload, t_us) for t_us, payload in capture.records])
    if batch.n_packets:
        yield batch
    tail = dec.finish()
    if tail.n_packets:
        yield tail


def run_engine(
    site: Site,
    *,
    calibration: Calibration | None,
    config: EngineConfig,
    capture: Capture,
    start_xy: tuple[float, float],
    heading: float,
    clock: list[float],
) -> tuple[list[PoseRecord], PositioningEngine]:
    engine = PositioningEngine(
        site, None, calibration, config, initial_xy=start_xy, heading_deg=heading
    )
    t0 = time.perf_counter()
    out: list[PoseRecord] = []
    for b in capture_batches(capture):
        out += engine.feed(b)
    out += engine.finish()
    clock[0] += time.perf_counter() - t0
    clock[1] += len(out)
    return out, engine


def _truth(capture: Capture, t: F64) -> tuple[F64, F64]:
    x, y, _ = capture.truth_at(t)
    xy = np.stack([x, y], axis=1)
    dt = 1e-3
    x2, y2, _ = capture.truth_at(t + dt)
    v = (np.stack([x2, y2], axis=1) - xy) / dt
    return xy, v


Keep = Callable[[F64, F64, F64], npt.NDArray[np.bool_]]
ScoredArrays = tuple[F64, F64, F64, F64, F64]


def _expected(records: Sequence[PoseRecord], capture: Capture, keep: Keep) -> int:
    """Revolutions, fixed or not, in the scored part of a test."""
    if not records:
        return 0
    t = np.array([r.t_s for r in records])
    true, vel = _truth(capture, t)
    return int(np.count_nonzero(keep(t, true, vel)))


def _score(records: Sequence[PoseRecord], capture: Capture, keep: Keep) -> ScoredArrays:
    rec = [r for r in records if r.has_fix]
    if not rec:
        return (
            np.zeros(0),
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            np.zeros((0, 2, 2)),
            np.zeros((0, 2)),
        )
    t = np.array([r.t_s for r in rec])
    est = np.array([[r.x_mm, r.y_mm] for r in rec])
    cov = np.array([r.cov for r in rec])
    true, vel = _truth(capture, t)
    mask = keep(t, true, vel)
    return t[mask], est[mask], true[mask], cov[mask], vel[mask]


def calibrate_installation(
    scene: Scene,
    heading: float,
    seed: int,
    res: Results | None = None,
    *,
    paper_seconds: float,
    needed: set[str],
) -> dict[str, Calibration | None]:
    """An installation calibrated as an installer would: ours ("joint") from four marks and a
    walk, the paper's ("paper", when ``needed``) from its nine points; "none": None. The
    captures' seconds go into ``res`` when given."""
    res = res if res is not None else Results(scene.variant, 1)
    site = scene.site
    node = scene.site.nodes[0].id if scene.site.nodes else None
    # The node stands on the *true* floor marks; the calibration believes their survey.
    marks = {p.id: (p.x, p.y) for p in scene.calibration_points}
    caps = []
    for k, pid in enumerate(OURS_POINTS):
        traj = parse_path(f"static:{marks[pid][0]},{marks[pid][1]}", site, node_id=node)
        caps.append((pid, render(scene, node or "cart-1", traj, 3.0, seed=seed * 100 + k)))
    walk_traj = parse_path("loop:N,L,G,H;speed=1000;dwell=0", site, node_id=node)
    walk = render(scene, node or "cart-1", walk_traj, 15.0, seed=seed * 100 + 9)
    res.calibration_seconds_ours = 4 * 3.0 + 15.0
    points = [
        point_capture(site, pid, [(pid, capture_batches(c))], node_id=None, heading_deg=heading)
        for pid, c in caps
    ]
    start = walk_traj.pose(np.array([0.0]))
    walks = [
        walk_capture(
            site,
            "walk",
            capture_batches(walk),
            node_id=None,
            initial_xy=(float(start[0][0]), float(start[1][0])),
            heading_deg=heading,
            calibration=points_calibration(site, points),
        )
    ]
    joint = calibrate(site, points, walks, method="joint")
    if "paper" not in needed:
        return {"none": None, "joint": joint, "paper": None}
    paper_points = []
    for k, pid in enumerate(MEASUREMENT_POINTS):
        traj = parse_path(f"static:{marks[pid][0]},{marks[pid][1]}", site, node_id=node)
        c = render(scene, node or "cart-1", traj, paper_seconds, seed=seed * 100 + 20 + k)
        paper_points.append(
            point_capture(site, pid, [(pid, capture_batches(c))], node_id=None, heading_deg=heading)
        )
    res.calibration_seconds_paper = len(MEASUREMENT_POINTS) * paper_seconds
    paper = calibrate(site, paper_points, method="paper")
    return {"none": None, "joint": joint, "paper": paper}


def _static_tests(site: Site) -> list[tuple[str, str, tuple[float, float]]]:
    out = [("static in-sample", p, (site.calibration_point(p).x, site.calibration_point(p).y))
           for p in MEASUREMENT_POINTS]  # fmt: skip
    out += [("static held-out", f"{x:.0f},{y:.0f}", (x, y)) for x, y in HELD_OUT_POINTS]
    return out


def _cruise(t: F64, p: F64, v: F64) -> npt.NDArray[np.bool_]:
    """Scored part of a walk: inside the test area and at cruise speed."""
    x0, x1, y0, y1 = TEST_BOX
    inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
    return np.asarray(inside & (np.hypot(v[:, 0], v[:, 1]) > CRUISE_MM_S))


def _static_keep(t: F64, p: F64, v: F64) -> npt.NDArray[np.bool_]:
    return np.asarray(t >= 0.5)


def _walk_tests() -> list[tuple[str, str]]:
    x0, x1, y0, y1 = TEST_BOX
    m = 300.0  # start/stop outside the scored box so the cruise phase covers it
    out = []
    for y in LATERAL_Y:
        out.append(
            ("lateral", f"line:{x0 - m:.0f},{y:.0f},{x1 + m:.0f},{y:.0f};wait=1.5;accel=1500;gait")
        )
        out.append(
            ("lateral", f"line:{x1 + m:.0f},{y:.0f},{x0 - m:.0f},{y:.0f};wait=1.5;accel=1500;gait")
        )
    for x in LONGITUDINAL_X:
        out.append(
            (
                "longitudinal",
                f"line:{x:.0f},{y0 - m:.0f},{x:.0f},{y1 + m:.0f};wait=1.5;accel=1500;gait",
            )
        )
        out.append(
            (
                "longitudinal",
                f"line:{x:.0f},{y1 + m:.0f},{x:.0f},{y0 - m:.0f};wait=1.5;accel=1500;gait",
            )
        )
    return out


def run(
    installations: int = 10,
    *,
    variant: str = "nominal",
    seed0: int = 0,
    methods: Sequence[Method] = METHODS,
    static_seconds: float = 8.0,
    paper_seconds: float = 200 / 6.0,
    progress: Callable[[str], None] | None = None,
    max_static: int | None = None,
    max_walks: int | None = None,
    error_model: ErrorModel | None = None,
    walks_only: bool = False,
) -> Results:
    """Run the benchmark; ``max_static``/``max_walks`` keep only the first tests (smoke runs).

    ``walks_only`` skips the static tests (and the paper's 300 s calibration unless a paper
    method is asked for) but draws the same random numbers, so every walk is exactly the one
    the full run scores: a quick harness over many installations (``--walks-only``)."""
    res = Results(variant=variant, installations=installations)
    clocks = {m.name: [0.0, 0] for m in methods}
    crlb: list[float] = []
    rng = np.random.default_rng(seed0 + 12345)
    for inst in range(installations):
        seed = seed0 + inst
        scene = build_scene("paper-room", seed=seed, variant=variant, error_model=error_model)
        site = scene.site
        node = site.nodes[0]
        heading = node.heading_deg if node.heading_deg is not None else 90.0
        cals = calibrate_installation(
            scene,
            heading,
            seed,
            res,
            paper_seconds=paper_seconds,
            needed={m.calibration for m in methods},
        )
        true_ref = np.array([(r.x, r.y) for r in scene.references])

        def engine_run(
            m: Method,
            cap: Capture,
            start: tuple[float, float],
            *,
            site: Site = site,
            heading: float = heading,
            cals: dict[str, Calibration | None] = cals,
        ) -> tuple[list[PoseRecord], PositioningEngine]:
            return run_engine(
                site,
                calibration=cals[m.calibration],
                config=m.config,
                capture=cap,
                start_xy=start,
                heading=heading,
                clock=clocks[m.name],
            )

        for kind, _label, xy in _static_tests(site)[:max_static]:
            if walks_only:
                rng.normal(0, 50)  # the start's two draws below: keep the walks' in step
                rng.normal(0, 50)
                continue
            traj = parse_path(f"static:{xy[0]},{xy[1]}", site, node_id=node.id)
            cap = render(scene, node.id, traj, static_seconds, seed=seed * 1000 + len(crlb))
            d = np.hypot(*(true_ref - np.array(xy)).T)
            c = crlb_cov(true_ref, np.array(xy), range_sigma_mm(d))
            crlb.append(float(np.sqrt(np.trace(c))))
            start = (xy[0] + rng.normal(0, 50), xy[1] + rng.normal(0, 50))
            for m in methods:
                recs, eng = engine_run(m, cap, start)
                t, est, true, cov, _ = _score(recs, cap, _static_keep)
                res.score(m.name, kind).add(
                    errors_mm(est, true),
                    inside=ellipse_coverage(est, true, cov),
                    expected=_expected(recs, cap, _static_keep),
                )
                t4 = t >= 4.0
                res.score(m.name, kind + " (after 4 s)").add(
                    errors_mm(est[t4], true[t4]),
                    expected=_expected(recs, cap, lambda t, p, v: np.asarray(t >= 4.0)),
                )
                if m.config.method == "ours" and kind == "static held-out":  # the row printed
                    t, est, true, _, _ = _score(eng.smooth(recs), cap, _static_keep)
                    t4 = t >= 4.0
                    res.score(m.name, kind + " (after 4 s), smoothed").add(
                        errors_mm(est[t4], true[t4])
                    )
        walks = _walk_tests()
        for kind, path in walks[:max_walks]:
            traj = parse_path(path, site, node_id=node.id)
            seconds = min(traj.motion_end_s + 0.5, 30.0)
            cap = render(scene, node.id, traj, seconds, seed=seed * 1000 + 500 + len(path))
            p0 = traj.pose(np.array([0.0]))
            start = (float(p0[0][0]) + rng.normal(0, 50), float(p0[1][0]) + rng.normal(0, 50))

            for m in methods:
                recs, eng = engine_run(m, cap, start)
                t, est, true, cov, vel = _score(recs, cap, _cruise)
                ac = along_cross_track(est, true, vel)
                err = errors_mm(est, true)
                inside = ellipse_coverage(est, true, cov) if err.size else math.nan
                n_exp = _expected(recs, cap, _cruise)
                res.score(m.name, kind).add(err, along=ac[:, 0], inside=inside, expected=n_exp)
                res.score(m.name, "dynamic").add(err, along=ac[:, 0], inside=inside, expected=n_exp)
                if m.config.method == "ours":
                    _, est_s, true_s, _, vel_s = _score(eng.smooth(recs), cap, _cruise)
                    along_s = along_cross_track(est_s, true_s, vel_s)[:, 0]
                    res.score(m.name, "dynamic, smoothed").add(
                        errors_mm(est_s, true_s), along=along_s
                    )
                if inst == 0 and path in (walks[0][1], walks[6][1]):
                    res.trajectories[f"{m.name}|{kind}"] = (est, true)
        if progress is not None:
            progress(f"installation {inst + 1}/{installations} done")
    res.crlb_mean_mm = float(np.mean(crlb)) if crlb else math.nan
    res.engine_us_per_rev = {k: 1e6 * v[0] / max(v[1], 1) for k, v in clocks.items()}
    return res


# --------------------------------------------------------------------------- report

TESTS = (
    ("static in-sample", "static, 9 measurement points, every revolution"),
    ("static held-out", "static, 8 held-out points, every revolution"),
    ("static held-out (after 4 s)", "static, held-out, after standing 4 s"),
    ("static in-sample (after 4 s)", "static, measurement points, after standing 4 s"),
    ("lateral", "walking 1.4 m/s, lateral"),
    ("longitudinal", "walking 1.4 m/s, longitudinal"),
    ("dynamic", "walking 1.4 m/s, pooled"),
    ("static held-out (after 4 s), smoothed", "static, held-out, after 4 s, offline smoother"),
    ("dynamic, smoothed", "walking 1.4 m/s, pooled, offline smoother"),
)


def _cell(s: ErrorSummary) -> str:
    if s.n == 0:
        return "-"
    return f"{s.mean:.1f} / {s.median:.1f} / {s.p95:.1f}"


def report_markdown(res: Results, methods: Sequence[Method] = METHODS) -> str:
    """The benchmark table (mean / median / p95 in mm; CE95 = p95 for one set of fixes)."""
    names = [m.name for m in methods if any(k[0] == m.name for k in res.scores)]
    lines = [
        f"Variant `{res.variant}`, {res.installations} installations; "
        "cells are mean / median / p95 (= CE95) in mm, scored in real time against the "
        "truth at t_s.",
        "",
        "| test | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key, label in TESTS:
        row = [_cell(res.score(n, key).summary()) for n in names]
        if all(c == "-" for c in row):
            continue
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    along = []
    cover = []
    worst = []
    for n in names:
        a = res.score(n, "dynamic").along
        along.append(f"{np.mean(a):+.1f}" if a else "-")
        cov = res.score(n, "dynamic").inside95 + res.score(n, "static held-out").inside95
        cover.append(f"{100 * np.mean(cov):.0f} %" if cov else "-")
        worst.append(f"{res.score(n, 'dynamic').worst:.0f}")
    lines.append("| along-track bias while walking (mm) | " + " | ".join(along) + " |")
    along_s = [res.score(n, "dynamic, smoothed").along for n in names]
    if any(along_s):
        cells = [f"{np.mean(a):+.1f}" if a else "-" for a in along_s]
        lines.append("| along-track bias, offline smoother (mm) | " + " | ".join(cells) + " |")
    lines.append("| fixes inside their own 95 % ellipse | " + " | ".join(cover) + " |")
    lines.append("| worst walking fix (mm) | " + " | ".join(worst) + " |")
    over = [
        f"{res.score(n, 'dynamic').tests_over_100} of {res.score(n, 'dynamic').tests}"
        for n in names
    ]
    lines.append("| walks with a fix over 100 mm off | " + " | ".join(over) + " |")
    for key, label in (("static held-out", "static held-out"), ("dynamic", "walking")):
        av = [res.score(n, key).availability for n in names]
        cells = [f"{100 * a:.1f} %" if math.isfinite(a) else "-" for a in av]
        lines.append(f"| revolutions with a fix, {label} | " + " | ".join(cells) + " |")
    cost = [f"{res.engine_us_per_rev.get(n, math.nan):.0f}" for n in names]
    lines.append("| engine cost (us per revolution) | " + " | ".join(cost) + " |")
    lines += [
        "",
        f"Per-scan Cramér-Rao bound at the static points (RMS over the points, true geometry, "
        f"nominal noise): {res.crlb_mean_mm:.1f} mm."
        if math.isfinite(res.crlb_mean_mm)
        else "Static tests skipped (--walks-only).",
        f"Calibration captures: ours {res.calibration_seconds_ours:.0f} s "
        "(4 points x 3 s + a 15 s walk); the paper's EC "
        + (
            f"{res.calibration_seconds_paper:.0f} s (9 points x 200 scans)."
            if res.calibration_seconds_paper > 0
            else "not run (no paper method asked for)."
        ),
        "",
        "The paper (room 209, real X2): static 7.4 mm; walking with EC 21.8 mm; RPUM "
        "208.71 -> 20.34 mm (longitudinal 320.7 -> 22.3, lateral 96.7 -> 18.38).",
    ]
    return "\n".join(lines)


def plot(res: Results, out_dir: Path, methods: Sequence[Method] = METHODS) -> list[Path]:
    """CDF and trajectory plots like the paper's Figures 10-19 (PNG). Needs matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lidar_ips.core.metrics import cdf

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for key, label in (
        ("static held-out", "static (held-out points)"),
        ("dynamic", "walking 1.4 m/s"),
    ):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for m in methods:
            sc = res.scores.get((m.name, key))
            if sc is None or not sc.errors:
                continue
            x, p = cdf(sc.errors)
            ax.plot(x, p, label=m.name)
        ax.set_xscale("log")
        ax.set_xlabel("position error (mm)")
        ax.set_ylabel("CDF")
        ax.set_title(f"{label}, variant {res.variant}")
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        path = out_dir / f"cdf-{key.replace(' ', '-')}-{res.variant}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    for kind in ("lateral", "longitudinal"):
        fig, ax = plt.subplots(figsize=(7, 5))
        truth_drawn = False
        for m in methods:
            tr = res.trajectories.get(f"{m.name}|{kind}")
            if tr is None or tr[0].shape[0] == 0:
                continue
            est, true = tr
            if not truth_drawn:
                ax.plot(true[:, 0], true[:, 1], "k-", lw=1, zorder=5, label="RP (truth)")
                truth_drawn = True
            ax.plot(est[:, 0], est[:, 1], "o-", ms=3, lw=0.6, label=f"EP {m.name}")
        if truth_drawn:
            # Like the paper's Figures 16-19: the track across the area, the spread magnified.
            tr_all = np.vstack([v[1] for k, v in res.trajectories.items() if k.endswith(kind)])
            across = 1 if kind == "lateral" else 0
            mid = float(np.median(tr_all[:, across]))
            lim = (mid - 250.0, mid + 250.0)
            (ax.set_ylim if across == 1 else ax.set_xlim)(*lim)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_title(f"{kind} walk at 1.4 m/s (installation 0), variant {res.variant}")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        path = out_dir / f"trajectory-{kind}-{res.variant}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """``python benchmarks/accuracy.py ARGS``: the same as ``lidar-ips bench accuracy ARGS``
    (one parser, one set of checks: ``lidar_ips.cli.bench_cmd``)."""
    import sys

    from lidar_ips.cli import main as cli_main

    return cli_main(["bench", "accuracy", *(sys.argv[1:] if argv is None else argv)])
