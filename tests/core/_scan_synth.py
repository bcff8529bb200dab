"""Synthetic X2 revolutions for the extraction and localisation tests (test helper).

A deliberately small, independent ray caster (the full simulator lives in
``lidar_ips.sim``; these tests must not depend on it). Room frame mm, bearings CCW from
+x; X2 angles clockwise, a return at X2 angle ``a`` lies at room bearing ``heading - a``;
sample ``k`` of a revolution is taken at ``t0 + k / 3000`` s and X2 angle
``angle0 + k * 0.72`` deg (6 Hz). Range noise follows the accuracy study's nominal law
``sigma(d) = sqrt(2^2 + (0.5 d_m^2)^2)`` mm, quantised to 0.25 mm; no return (0) outside
0.12-8 m. Each object can carry a range bias (a rough surface) added to its returns.

The paper's room: 5970 x 7647 mm, references on the walls at A (0, 1406), B (2536, 7647),
C (5970, 1406), test points D G H I J K L M N (recovered from the accuracy study's range
table: a 3 x 3 grid, x 1750 / 2590 / 3390, y 3050 / 3720 / 4420).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lidar_ips.core.site import ReferencePoint, Site
from lidar_ips.core.x2 import Revolution

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

ROOM_W = 5970.0
ROOM_H = 7647.0
ROOM_OUTLINE = ((0.0, 0.0), (ROOM_W, 0.0), (ROOM_W, ROOM_H), (0.0, ROOM_H))
AIM = (2570.0, 3730.0)  # centre of the test area: plates face it
# Reference anchor on its wall and the wall's inward normal.
WALL_ANCHORS = {
    "A": ((0.0, 1406.0), (1.0, 0.0)),
    "B": ((2536.0, ROOM_H), (0.0, -1.0)),
    "C": ((ROOM_W, 1406.0), (-1.0, 0.0)),
}
TEST_POINTS = {
    "H": (1750.0, 4420.0),
    "D": (2590.0, 4420.0),
    "G": (3390.0, 4420.0),
    "K": (1750.0, 3720.0),
    "J": (2590.0, 3720.0),
    "I": (3390.0, 3720.0),
    "N": (1750.0, 3050.0),
    "M": (2590.0, 3050.0),
    "L": (3390.0, 3050.0),
}
SAMPLE_RATE_HZ = 3000.0
SIGMA0_MM = 2.0
K_MM_PER_M2 = 0.5


def noise_sigma(d_mm: F64) -> F64:
    d_m = d_mm * 1e-3
    return np.sqrt(SIGMA0_MM**2 + (K_MM_PER_M2 * d_m * d_m) ** 2)


@dataclass
class Scene:
    """Segments (s, 2, 2) and circles (c, 3) with an object id and a range bias each."""

    segments: F64 = field(default_factory=lambda: np.zeros((0, 2, 2)))
    segment_obj: I64 = field(default_factory=lambda: np.zeros(0, np.int64))
    circles: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    circle_obj: I64 = field(default_factory=lambda: np.zeros(0, np.int64))
    bias_mm: dict[int, float] = field(default_factory=dict)
    names: dict[str, int] = field(default_factory=dict)

    def _new_obj(self, name: str, bias_mm: float) -> int:
        obj = len(self.names)
        self.names[name] = obj
        self.bias_mm[obj] = bias_mm
        return obj

    def add_segments(self, name: str, segs: F64, bias_mm: float = 0.0) -> int:
        obj = self._new_obj(name, bias_mm)
        segs = np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)
        self.segments = np.concatenate([self.segments, segs])
        self.segment_obj = np.concatenate([self.segment_obj, np.full(len(segs), obj)])
        return obj

    def add_polygon(self, name: str, vertices: object, bias_mm: float = 0.0) -> int:
        v = np.asarray(vertices, dtype=np.float64)
        return self.add_segments(name, np.stack([v, np.roll(v, -1, axis=0)], axis=1), bias_mm)

    def add_plate(
        self,
        name: str,
        centre: tuple[float, float],
        facing_deg: float,
        *,
        width_mm: float = 160.0,
        thickness_mm: float = 6.0,
        bias_mm: float = 0.0,
    ) -> int:
        """A thin box whose front face is centred on ``centre`` and looks at ``facing_deg``."""
        f = math.radians(facing_deg)
        n = np.array([math.cos(f), math.sin(f)])
        t = np.array([-math.sin(f), math.cos(f)])
        c = np.asarray(centre, dtype=np.float64)
        hw = width_mm / 2
        p1, p2 = c + hw * t, c - hw * t
        q1, q2 = p1 - thickness_mm * n, p2 - thickness_mm * n
        return self.add_polygon(name, [p1, p2, q2, q1], bias_mm)

    def add_circle(self, name: str, x: float, y: float, r: float, bias_mm: float = 0.0) -> int:
        obj = self._new_obj(name, bias_mm)
        self.circles = np.concatenate([self.circles, [[x, y, r]]])
        self.circle_obj = np.concatenate([self.circle_obj, [obj]])
        return obj


def ray_cast(scene: Scene, origins: F64, bearings_rad: F64) -> tuple[F64, I64]:
    """Nearest hit of each ray: (m,) range (inf = none) and object id (-1 = none).

    ``origins``: (m, 2) or (2,); ``bearings_rad``: (m,) room bearings.
    """
    b = np.asarray(bearings_rad, dtype=np.float64)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), (b.shape[0], 2))
    ux, uy = np.cos(b)[:, None], np.sin(b)[:, None]
    ox, oy = o[:, 0:1], o[:, 1:2]
    best = np.full(b.shape[0], np.inf)
    obj = np.full(b.shape[0], -1, dtype=np.int64)
    if scene.segments.shape[0]:
        P = scene.segments[:, 0, :]
        E = scene.segments[:, 1, :] - P
        wx, wy = P[None, :, 0] - ox, P[None, :, 1] - oy
        ex, ey = E[None, :, 0], E[None, :, 1]
        den = ux * ey - uy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (wx * ey - wy * ex) / den
            mu = (wx * uy - wy * ux) / den
        lam = np.where((np.abs(den) > 1e-12) & (mu >= 0) & (mu <= 1) & (lam > 1e-9), lam, np.inf)
        j = np.argmin(lam, axis=1)
        lj = lam[np.arange(b.shape[0]), j]
        better = lj < best
        best = np.where(better, lj, best)
        obj = np.where(better, scene.segment_obj[j], obj)
    if scene.circles.shape[0]:
        cx, cy, r = (scene.circles[None, :, i] for i in range(3))
        bb = ux * (cx - ox) + uy * (cy - oy)
        cc = (cx - ox) ** 2 + (cy - oy) ** 2 - r * r
        disc = bb * bb - cc
        with np.errstate(invalid="ignore"):
            lam = bb - np.sqrt(disc)
        lam = np.where((disc >= 0) & (lam > 1e-9), lam, np.inf)
        j = np.argmin(lam, axis=1)
        lj = lam[np.arange(b.shape[0]), j]
        better = lj < best
        best = np.where(better, lj, best)
        obj = np.where(better, scene.circle_obj[j], obj)
    return best, obj


def synth_revolution(
    scene: Scene,
    pose: tuple[float, float, float],
    rng: np.random.Generator | None,
    *,
    t0: float = 0.0,
    index: int = 0,
    angle0_deg: float | None = None,
    n_samples: int = 500,
    velocity_mm_s: tuple[float, float] = (0.0, 0.0),
    noise_scale: float = 1.0,
) -> Revolution:
    """One revolution from ``pose = (x, y, heading_deg)`` at ``t0`` (moving at ``velocity``).

    ``rng`` None gives noise-free ranges (still quantised). ``angle0_deg``: X2 angle of the
    first sample (random in [0, 0.72) when None and ``rng`` is given, else 0.1).
    """
    step = 360.0 / n_samples
    if angle0_deg is None:
        angle0_deg = float(rng.uniform(0.0, step)) if rng is not None else 0.1
    k = np.arange(n_samples, dtype=np.float64)
    t = t0 + k / SAMPLE_RATE_HZ
    angle = np.mod(angle0_deg + k * step, 360.0)
    x, y, h = pose
    vx, vy = velocity_mm_s
    origins = np.stack([x + vx * (t - t0), y + vy * (t - t0)], axis=1)
    bearing = np.radians(h - angle)
    rng_mm, obj = ray_cast(scene, origins, bearing)
    bias = np.array([scene.bias_mm.get(int(o), 0.0) for o in range(len(scene.names))])
    d = rng_mm + np.where(obj >= 0, bias[np.maximum(obj, 0)] if bias.size else 0.0, 0.0)
    if rng is not None:
        finite = np.isfinite(d)
        d[finite] += rng.normal(0.0, 1.0, int(finite.sum())) * noise_sigma(d[finite]) * noise_scale
    d = np.round(d * 4.0) / 4.0
    d = np.where(np.isfinite(d) & (d >= 120.0) & (d <= 8000.0), d, 0.0)
    return Revolution(
        index=index,
        complete=True,
        t_start_s=t0,
        t_s=t,
        angle_deg=angle,
        distance_mm=d,
        reported_freq_hz=SAMPLE_RATE_HZ / n_samples,
        measured_freq_hz=SAMPLE_RATE_HZ / n_samples,
    )


def synth_revolutions(
    scene: Scene,
    pose: tuple[float, float, float],
    rng: np.random.Generator | None,
    n: int,
    *,
    velocity_mm_s: tuple[float, float] = (0.0, 0.0),
    n_samples: int = 500,
) -> list[Revolution]:
    """``n`` consecutive revolutions (moving at ``velocity`` from ``pose`` at t = 0)."""
    out = []
    period = n_samples / SAMPLE_RATE_HZ
    x, y, h = pose
    for i in range(n):
        t0 = i * period
        p = (x + velocity_mm_s[0] * t0, y + velocity_mm_s[1] * t0, h)
        out.append(
            synth_revolution(
                scene, p, rng, t0=t0, index=i, velocity_mm_s=velocity_mm_s, n_samples=n_samples
            )
        )
    return out


def _aim_facing(p: tuple[float, float], aim: tuple[float, float]) -> float:
    return math.degrees(math.atan2(aim[1] - p[1], aim[0] - p[0]))


def paper_scene(
    kind: str = "plate",
    *,
    facing: str = "aim",
    proud_mm: float = 20.0,
    width_mm: float = 160.0,
    radius_mm: float = 60.0,
    bias_mm: dict[str, float] | None = None,
    with_refs: bool = True,
    outline: bool = True,
) -> tuple[Site, Scene]:
    """The paper's room with plates (or poles) at A, B, C; the Site and the Scene.

    Plates stand ``proud_mm`` off their wall at their nearest corner (a plate tilted to
    ``facing="aim"`` the test-area centre stands further off at its centre); the site's
    reference point is the front-face centre. ``facing="wall"``: plates parallel to their
    wall. Poles stand ``proud_mm`` off the wall, the reference point is the axis.
    """
    bias_mm = bias_mm or {}
    scene = Scene()
    scene.add_polygon("walls", ROOM_OUTLINE)
    refs: list[ReferencePoint] = []
    if with_refs:
        for name, (anchor, n_in) in WALL_ANCHORS.items():
            ax, ay = anchor
            nx, ny = n_in
            b = bias_mm.get(name, 0.0)
            if kind == "pole":
                off = proud_mm + radius_mm
                cx, cy = ax + nx * off, ay + ny * off
                scene.add_circle(name, cx, cy, radius_mm, b)
                refs.append(ReferencePoint(name, cx, cy, "pole", radius_mm=radius_mm))
                continue
            normal_deg = math.degrees(math.atan2(ny, nx))
            f = _aim_facing(anchor, AIM) if facing == "aim" else normal_deg
            tilt = math.radians(f - normal_deg)
            off = proud_mm + width_mm / 2 * abs(math.sin(tilt))
            cx, cy = ax + nx * off, ay + ny * off
            if facing == "aim":  # re-aim from the actual centre (a small change)
                f = _aim_facing((cx, cy), AIM)
            scene.add_plate(name, (cx, cy), f, width_mm=width_mm, bias_mm=b)
            refs.append(ReferencePoint(name, cx, cy, "plate", facing_deg=f, width_mm=width_mm))
    site = Site(
        name="paper-room",
        reference_points=tuple(refs),
        outline=ROOM_OUTLINE if outline else None,
    )
    return site, scene


def true_range(site: Site, ref_index: int, xy: tuple[float, float]) -> float:
    r = site.reference_points[ref_index]
    return math.hypot(r.x - xy[0], r.y - xy[1])


def true_x2_angle(site: Site, ref_index: int, pose: tuple[float, float, float]) -> float:
    r = site.reference_points[ref_index]
    beta = math.degrees(math.atan2(r.y - pose[1], r.x - pose[0]))
    return (pose[2] - beta) % 360.0
